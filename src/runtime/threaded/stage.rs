//! What every stage thread shares: the environment a loop runs in (`StageEnv`), the
//! report it returns through its join handle, and the wrapper that turns its error or
//! panic into the run's shutdown reason.

use super::faults::StageFaults;
use super::shutdown::Shutdown;
use super::sim::SimEnd;
use super::timebase::Timebase;
use crate::estimation::Learnt;
use crate::runlog::{Level, Record};
use crate::runtime::stats::LoopStats;
use crate::runtime::{PipelineError, RunOutcome};
use crate::time::Time;
use std::collections::BTreeMap;

/// What every stage loop shares: the clock, the shutdown and the injected faults.
#[derive(Clone, Copy)]
pub(super) struct StageEnv<'a> {
    /// The clock.
    pub tb: &'a dyn Timebase,
    /// The run's shutdown.
    pub shutdown: &'a Shutdown,
    /// Deliberate faults.
    pub faults: &'a StageFaults,
}

/// Per-stage results returned through the join handles.
#[derive(Debug, Default)]
pub(super) struct StageReport {
    /// Loop statistics of a periodic stage.
    pub loops: Option<LoopStats>,
    /// Named counters.
    pub counters: BTreeMap<&'static str, u64>,
    /// The simulator's end state.
    pub sim: Option<SimEnd>,
    /// What the filter learnt (the EKF stage's).
    pub learnt: Option<Learnt>,
}

impl StageReport {
    /// Count one more `k`.
    pub fn count(&mut self, k: &'static str) {
        *self.counters.entry(k).or_default() += 1;
    }
}

/// Sets the shutdown flag when the stage ends for any reason other than a clean
/// return (an error or a panic unwinding through it).
struct StageGuard<'a> {
    /// The stage's name, for the reason.
    name: &'static str,
    /// The run's shutdown.
    shutdown: &'a Shutdown,
    /// Cleared when the stage returns normally.
    armed: bool,
}

impl Drop for StageGuard<'_> {
    fn drop(&mut self) {
        if self.armed {
            self.shutdown
                .request(RunOutcome::Aborted(format!("{} stage panicked", self.name)));
        }
    }
}

/// Run one stage body; its error ends the run with the stage's name in the reason.
pub(super) fn stage<F>(name: &'static str, shutdown: &Shutdown, body: F) -> StageReport
where
    F: FnOnce() -> Result<StageReport, PipelineError>,
{
    let mut guard = StageGuard {
        name,
        shutdown,
        armed: true,
    };
    let _span = tracing::info_span!("stage", name).entered();
    let r = body();
    guard.armed = false;
    match r {
        Ok(rep) => rep,
        Err(e) => {
            tracing::error!("{name}: {e}");
            shutdown.request(RunOutcome::Aborted(format!("{name}: {e}")));
            StageReport::default()
        }
    }
}

/// A warning event record.
pub(super) fn warn(t: Time, text: &str) -> Record {
    Record::Event {
        t,
        level: Level::Warn,
        text: text.to_string(),
    }
}

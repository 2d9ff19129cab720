//! How a threaded run ends and how the wheels are stopped on request: the shared
//! `Shutdown` (first reason wins, SIGINT/SIGTERM/SIGHUP/SIGQUIT), the `EStop` latch
//! (SIGUSR1/SIGUSR2) and their signal installation.

use crate::runtime::{PipelineError, RunOutcome};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

/// Why and whether the run is ending; shared by every stage, the signal handlers and
/// the supervisor. The first reason given wins.
#[derive(Debug, Clone, Default)]
pub struct Shutdown {
    /// Set by any stage (done, fatal fault) through [`Shutdown::request`].
    flag: Arc<AtomicBool>,
    /// Set asynchronously by SIGINT, SIGTERM, SIGHUP or SIGQUIT (signal-hook writes
    /// only this flag).
    interrupted: Arc<AtomicBool>,
    /// The reason of the first request.
    outcome: Arc<Mutex<Option<RunOutcome>>>,
}

impl Shutdown {
    /// End the run for `why` (ignored when a reason is already set).
    pub fn request(&self, why: RunOutcome) {
        let mut g = match self.outcome.lock() {
            Ok(g) => g,
            Err(p) => p.into_inner(),
        };
        if g.is_none() {
            *g = Some(why);
        }
        self.flag.store(true, Ordering::SeqCst);
    }

    /// True once the run is ending.
    pub fn requested(&self) -> bool {
        self.flag.load(Ordering::SeqCst) || self.interrupted.load(Ordering::SeqCst)
    }

    /// The flag a signal handler sets (Ctrl-C): async-signal-safe, a plain store.
    pub fn interrupt_flag(&self) -> Arc<AtomicBool> {
        self.interrupted.clone()
    }

    /// Why the run ended (a signal when nothing else was given).
    pub fn outcome(&self) -> RunOutcome {
        let g = match self.outcome.lock() {
            Ok(g) => g,
            Err(p) => p.into_inner(),
        };
        match (&*g, self.interrupted.load(Ordering::SeqCst)) {
            (Some(o), _) => o.clone(),
            (None, true) => {
                RunOutcome::Aborted("interrupted (SIGINT/SIGTERM/SIGHUP/SIGQUIT)".into())
            }
            (None, false) => RunOutcome::Aborted("shutdown without a reason".into()),
        }
    }

    /// Register SIGINT, SIGTERM, SIGHUP (a closed terminal or ssh session) and SIGQUIT
    /// to end the run through the shutdown path, stop frames last.
    pub fn on_signals(&self) -> Result<(), PipelineError> {
        for sig in crate::hw::signals::STOP_SIGNALS {
            signal_hook::flag::register(sig, self.interrupt_flag())
                .map_err(|e| PipelineError::Stage(format!("cannot install signal {sig}: {e}")))?;
        }
        Ok(())
    }
}

/// The e-stop latch: while set, the driver sends zeros and ignores commands; only an
/// explicit reset clears it. SIGUSR1 sets it, SIGUSR2 resets it (see
/// [`EStop::on_signals`]).
#[derive(Debug, Clone, Default)]
pub struct EStop {
    /// Latched request.
    latched: Arc<AtomicBool>,
    /// Reset request (consumed by the driver stage).
    reset: Arc<AtomicBool>,
}

impl EStop {
    /// Latch the e-stop.
    pub fn trigger(&self) {
        self.latched.store(true, Ordering::SeqCst);
    }
    /// Ask for the latch to be cleared.
    pub fn reset(&self) {
        self.reset.store(true, Ordering::SeqCst);
    }
    /// True while latched.
    pub fn is_latched(&self) -> bool {
        self.latched.load(Ordering::SeqCst)
    }
    /// Apply a pending reset; true when one was applied.
    pub(super) fn take_reset(&self) -> bool {
        if self.reset.swap(false, Ordering::SeqCst) {
            self.latched.store(false, Ordering::SeqCst);
            true
        } else {
            false
        }
    }
    /// SIGUSR1 latches, SIGUSR2 resets.
    pub fn on_signals(&self) -> Result<(), PipelineError> {
        let reg = |sig, flag: &Arc<AtomicBool>| {
            signal_hook::flag::register(sig, flag.clone())
                .map(|_| ())
                .map_err(|e| PipelineError::Stage(format!("cannot install signal {sig}: {e}")))
        };
        reg(signal_hook::consts::SIGUSR1, &self.latched)?;
        reg(signal_hook::consts::SIGUSR2, &self.reset)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shutdown_keeps_the_first_reason() {
        let s = Shutdown::default();
        assert!(!s.requested());
        s.request(RunOutcome::Done);
        s.request(RunOutcome::Timeout);
        assert!(s.requested());
        assert_eq!(s.outcome(), RunOutcome::Done);
        let i = Shutdown::default();
        i.interrupt_flag().store(true, Ordering::SeqCst);
        assert!(matches!(i.outcome(), RunOutcome::Aborted(r) if r.contains("interrupted")));
    }
}

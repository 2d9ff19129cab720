//! The signals that must stop the wheels (SIGINT, SIGTERM, SIGHUP, SIGQUIT): a shared
//! flag their handlers set (a plain atomic store, async-signal-safe), read by whatever
//! drives the motors between and during its steps.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

/// Errors of the signal installation.
#[derive(Debug, thiserror::Error)]
pub enum SignalError {
    /// The handler could not be registered.
    #[error("cannot install a handler for {name}: {source}")]
    Install {
        /// The signal's name.
        name: &'static str,
        /// Why.
        source: std::io::Error,
    },
}

/// The signals every motor-moving command turns into "stop the wheels and exit":
/// Ctrl-C, `kill`, a closed terminal or ssh session, Ctrl-\.
pub const STOP_SIGNALS: [i32; 4] = [
    signal_hook::consts::SIGINT,
    signal_hook::consts::SIGTERM,
    signal_hook::consts::SIGHUP,
    signal_hook::consts::SIGQUIT,
];

/// The name of a signal number (`SIGINT`), or `signal N`.
pub fn signal_name(sig: i32) -> &'static str {
    match sig {
        signal_hook::consts::SIGINT => "SIGINT",
        signal_hook::consts::SIGTERM => "SIGTERM",
        signal_hook::consts::SIGHUP => "SIGHUP",
        signal_hook::consts::SIGQUIT => "SIGQUIT",
        _ => "a signal",
    }
}

/// Set once one of [`STOP_SIGNALS`] arrived (or [`StopSignal::trigger`] was called):
/// cheap to clone, shared by the handlers and the code that drives the wheels.
#[derive(Debug, Clone, Default)]
pub struct StopSignal {
    /// The last signal number received; 0 while none.
    got: Arc<AtomicUsize>,
}

impl StopSignal {
    /// A flag with the handlers for every one of [`STOP_SIGNALS`] registered.
    pub fn install() -> Result<Self, SignalError> {
        let s = Self::default();
        s.register()?;
        Ok(s)
    }

    /// Register the handlers for [`STOP_SIGNALS`] on this flag. The default actions
    /// (terminate, core dump) are replaced: the process ends only after the wheels
    /// are stopped.
    pub fn register(&self) -> Result<(), SignalError> {
        for sig in STOP_SIGNALS {
            let value = usize::try_from(sig).unwrap_or(usize::MAX);
            signal_hook::flag::register_usize(sig, self.got.clone(), value).map_err(|source| {
                SignalError::Install {
                    name: signal_name(sig),
                    source,
                }
            })?;
        }
        Ok(())
    }

    /// The signal that arrived, if any.
    pub fn raised(&self) -> Option<i32> {
        match self.got.load(Ordering::SeqCst) {
            0 => None,
            n => Some(i32::try_from(n).unwrap_or(i32::MAX)),
        }
    }

    /// Act as if `sig` arrived (a test, or another reason to stop).
    pub fn trigger(&self, sig: i32) {
        self.got
            .store(usize::try_from(sig).unwrap_or(usize::MAX), Ordering::SeqCst);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trigger_is_seen_by_every_clone_and_named() {
        let s = StopSignal::default();
        let c = s.clone();
        assert_eq!(c.raised(), None);
        s.trigger(signal_hook::consts::SIGHUP);
        assert_eq!(c.raised(), Some(signal_hook::consts::SIGHUP));
        assert_eq!(signal_name(signal_hook::consts::SIGQUIT), "SIGQUIT");
    }
}

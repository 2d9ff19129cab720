//! The motor driver stage: fixed-rate frames to the board, the deadman, the e-stop
//! latch, and the stop frames on the way out, whatever ended the run.

use super::shutdown::EStop;
use super::stage::{warn, StageEnv, StageReport};
use super::POLL;
use crate::config::Config;
use crate::hw::serial::{MotorDriver, SerialConnector, TickOutcome};
use crate::msg::WheelPwm;
use crate::runlog::sink::Sink;
use crate::runlog::Record;
use crate::runtime::stats::LoopStats;
use crate::runtime::{PipelineError, RunOutcome};
use crate::time::Stamped;
use crossbeam_channel::{Receiver, RecvTimeoutError};

/// What the driver stage is given.
pub(super) struct DriverLoop<'a> {
    /// Clock, shutdown, faults.
    pub env: StageEnv<'a>,
    /// Validated configuration (the `[drive]` section).
    pub config: &'a Config,
    /// From the follower; its hang-up ends this stage.
    pub commands: Receiver<Stamped<WheelPwm>>,
    /// The e-stop latch and its reset.
    pub estop: &'a EStop,
}

/// The motor driver stage. It never returns early: every way out of the loop goes
/// through the stop frames below.
pub(super) fn driver_loop(
    ctx: &DriverLoop<'_>,
    serial: SerialConnector,
    sink: &mut dyn Sink,
) -> Result<StageReport, PipelineError> {
    let DriverLoop {
        env: StageEnv {
            tb,
            shutdown,
            faults,
        },
        config,
        commands,
        estop,
    } = ctx;
    let mut driver = MotorDriver::new(&config.drive, serial);
    crate::hw::serial::install_panic_stop(driver.stop_handle());
    let mut loops = LoopStats::new("driver", config.drive.period());
    let mut rep = StageReport::default();
    while !shutdown.requested() {
        let deadline = driver.next_deadline();
        let wait = tb.wall_until(deadline).min(POLL);
        // The e-stop latch lives in the driver (zeros from its next tick, commands
        // refused); the signal flags only request it and its reset.
        if estop.take_reset() && driver.is_estopped() {
            driver.reset_estop();
            sink.put(warn(tb.now(), "e-stop reset"));
        }
        if estop.is_latched() && !driver.is_estopped() {
            driver.estop();
            sink.put(warn(tb.now(), "e-stop latched: zeros until reset"));
        }
        match commands.recv_timeout(wait) {
            Ok(c) => {
                if driver.try_command(tb.now(), c.value).is_err() {
                    rep.count("refused_commands");
                }
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
        let now = tb.now();
        // The driver never leaves early: an error ends the run through the stop below.
        if let Err(e) = faults.check("driver", now) {
            shutdown.request(RunOutcome::Aborted(format!("driver: {e}")));
            break;
        }
        if now >= driver.next_deadline() {
            loops.tick(now, deadline);
            if let TickOutcome::Sent(pwm) = driver.tick(now) {
                sink.put(Record::Pwm { t: now, pwm });
            }
        }
        if let Some(fault) = driver.fault() {
            shutdown.request(RunOutcome::Aborted(format!("motor driver: {fault}")));
            break;
        }
    }
    let now = tb.now();
    driver.command(now, WheelPwm::STOP);
    match driver.stop() {
        Ok(()) => sink.put(Record::Pwm {
            t: now,
            pwm: WheelPwm::STOP,
        }),
        Err(e) => sink.put(warn(now, &format!("stop frames not sent: {e}"))),
    }
    let st = driver.stats();
    rep.counters.insert("cycles", st.cycles);
    rep.counters.insert("stale_cycles", st.stale_cycles);
    rep.loops = Some(loops);
    Ok(rep)
}

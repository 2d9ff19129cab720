//! The MegaPi motor driver over a serial port: open, wait for the `Version:` banner,
//! reset, re-send all four motors at a fixed rate, zeros when commands go stale, stop
//! frames on every exit path (explicit stop, Drop, a panic hook), lost-port detection
//! and reconnect with backoff, a fault latch, and a latched e-stop any thread can
//! request through the [`StopHandle`]. Driven by `tick(now)`: it never sleeps or reads
//! a clock, so tests step it with a simulated clock.

use crate::drive::megapi::{encode_motor_run, encode_reset, Reply, ReplyDecoder};
use crate::drive::{DriveParams, PortMap};
use crate::msg::WheelPwm;
use crate::time::{Stamped, Time};
use std::io::{self, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Errors of the serial driver, each with what it was doing and the value involved.
#[derive(Debug, thiserror::Error)]
pub enum SerialError {
    /// The port could not be opened.
    #[error("cannot open serial port {path} at {baud} baud: {source}")]
    Open {
        /// Device path.
        path: PathBuf,
        /// Requested baud rate.
        baud: u32,
        /// Why.
        source: io::Error,
    },
    /// Writing to the board failed (the port is treated as lost).
    #[error("write of {bytes} bytes to the MegaPi failed: {source}")]
    Write {
        /// How many bytes were being written.
        bytes: usize,
        /// Why.
        source: io::Error,
    },
    /// Reading from the board failed or hit end of file (the port is treated as lost).
    #[error("read from the MegaPi failed: {source}")]
    Read {
        /// Why.
        source: io::Error,
    },
    /// Too many consecutive failures: the driver latched a fault and sends only stops.
    #[error("motor driver fault latched after {failures} consecutive failures; last: {last}")]
    Fault {
        /// How many failures in a row.
        failures: u32,
        /// The last failure's message.
        last: String,
    },
    /// The board stopped acknowledging (hung firmware, lost power behind the adapter).
    #[error("the MegaPi acknowledged nothing for {silent:.2} s (ack_timeout {timeout} s)")]
    NoAck {
        /// How long it has been silent, s.
        silent: f64,
        /// The configured limit, s.
        timeout: f64,
    },
    /// There is no open link to send on.
    #[error("no open link to the MegaPi (state: {state})")]
    NotConnected {
        /// The driver's state.
        state: &'static str,
    },
    /// An e-stop is latched: commands are refused and zeros are sent until
    /// [`MotorDriver::reset_estop`] (or [`StopHandle::reset_estop`]).
    #[error("e-stop latched: wheel command {pwm:?} refused until the e-stop is reset")]
    EStopped {
        /// The refused command (FL, FR, BL, BR).
        pwm: [i16; 4],
    },
}

/// A byte pipe to the board. Both calls must return at once (no waiting).
pub trait Link: Send {
    /// Write all of `bytes`, or fail (a failure means the port is lost).
    fn send(&mut self, bytes: &[u8]) -> io::Result<()>;
    /// Read what is available now into `buf`; `Ok(0)` when nothing is. End of file or a
    /// hang-up is an error (the port is lost).
    fn poll_read(&mut self, buf: &mut [u8]) -> io::Result<usize>;
    /// A second writer on the same device for the panic hook, if the link can make one.
    fn emergency_writer(&self) -> Option<Box<dyn Write + Send>>;
}

/// Opens links to the board (again after a loss).
pub trait Connector: Send {
    /// The link type.
    type Link: Link;
    /// Open a fresh link; must not wait long (the driver's backoff does the waiting).
    fn connect(&mut self) -> Result<Self::Link, SerialError>;
}

/// A serial port opened with `serialport` (8N1, no flow control, non-blocking I/O).
pub struct SerialLink {
    /// The open port.
    port: serialport::TTYPort,
}

impl SerialLink {
    /// Wrap an already-open port (e.g. one end of a `TTYPort::pair`), switched to
    /// non-blocking reads and writes.
    pub fn from_port(mut port: serialport::TTYPort) -> Result<Self, SerialError> {
        use serialport::SerialPort;
        port.set_timeout(Duration::ZERO)
            .map_err(|e| SerialError::Open {
                path: PathBuf::from(port.name().unwrap_or_default()),
                baud: 0,
                source: e.into(),
            })?;
        Ok(Self { port })
    }
}

impl Link for SerialLink {
    fn send(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.port.write_all(bytes)
    }

    fn poll_read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        match self.port.read(buf) {
            // poll() said readable and read() found nothing: the other end hung up.
            Ok(0) => Err(io::Error::new(
                io::ErrorKind::UnexpectedEof,
                "serial port closed by the other end",
            )),
            Ok(n) => Ok(n),
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::TimedOut | io::ErrorKind::WouldBlock
                ) =>
            {
                Ok(0)
            }
            Err(e) if e.kind() == io::ErrorKind::Interrupted => Ok(0),
            Err(e) => Err(e),
        }
    }

    fn emergency_writer(&self) -> Option<Box<dyn Write + Send>> {
        self.port
            .try_clone_native()
            .ok()
            .map(|p| Box::new(p) as Box<dyn Write + Send>)
    }
}

/// Opens the configured device path (a `/dev/serial/by-id/...` link works: it is
/// resolved on every attempt, so a re-plugged board is found again).
#[derive(Debug, Clone)]
pub struct SerialConnector {
    /// Device path.
    pub path: PathBuf,
    /// Baud rate.
    pub baud: u32,
}

impl SerialConnector {
    /// For `path` at `baud`.
    pub fn new(path: &Path, baud: u32) -> Self {
        Self {
            path: path.to_path_buf(),
            baud,
        }
    }
}

impl Connector for SerialConnector {
    type Link = SerialLink;
    fn connect(&mut self) -> Result<SerialLink, SerialError> {
        let open_err = |source: io::Error| SerialError::Open {
            path: self.path.clone(),
            baud: self.baud,
            source,
        };
        let path = self.path.to_string_lossy().into_owned();
        let port = serialport::new(path, self.baud)
            .data_bits(serialport::DataBits::Eight)
            .parity(serialport::Parity::None)
            .stop_bits(serialport::StopBits::One)
            .flow_control(serialport::FlowControl::None)
            .timeout(Duration::ZERO)
            .open_native()
            .map_err(|e| open_err(e.into()))?;
        Ok(SerialLink { port })
    }
}

/// Send `bytes` on `link`, naming the byte count on failure.
fn send_on<L: Link>(link: &mut L, bytes: &[u8]) -> Result<(), SerialError> {
    link.send(bytes).map_err(|source| SerialError::Write {
        bytes: bytes.len(),
        source,
    })
}

/// The bytes that stop every motor: a zero run for each wheel's port, then a reset.
pub fn stop_bytes(map: &PortMap) -> Vec<u8> {
    let mut out = motor_bytes(map, &WheelPwm::STOP);
    out.extend_from_slice(&encode_reset());
    out
}

/// One cycle's frames: a motor run for each wheel (FL, FR, BL, BR) in one buffer.
pub fn motor_bytes(map: &PortMap, pwm: &WheelPwm) -> Vec<u8> {
    let mut out = Vec::with_capacity(36);
    for (port, speed) in map.to_wire(pwm) {
        out.extend_from_slice(&encode_motor_run(0, port, speed));
    }
    out
}

/// A handle the panic hook (or any other thread) uses to stop the motors without the
/// driver: it holds a second writer on the current port and the stop bytes, and the
/// e-stop latch the driver checks on every tick. Cheap to clone, `Send + Sync`.
#[derive(Clone)]
pub struct StopHandle {
    /// Writer on the current link, replaced on every reconnect.
    writer: Arc<Mutex<Option<Box<dyn Write + Send>>>>,
    /// Precomputed stop frames.
    bytes: Arc<Vec<u8>>,
    /// The e-stop latch: set by [`StopHandle::estop`] from any thread (a signal
    /// handler's thread, a command), cleared only by an explicit reset.
    estop: Arc<AtomicBool>,
}

impl StopHandle {
    fn new(bytes: Vec<u8>) -> Self {
        Self {
            writer: Arc::new(Mutex::new(None)),
            bytes: Arc::new(bytes),
            estop: Arc::new(AtomicBool::new(false)),
        }
    }

    /// Request an e-stop: from the driver's next tick (at most one send period away)
    /// only zero frames go out and commands are refused, until [`Self::reset_estop`].
    /// Lock-free, so it is safe from any thread at any time.
    pub fn estop(&self) {
        self.estop.store(true, Ordering::SeqCst);
    }

    /// Clear the e-stop latch (an explicit operator action). The wheels stay stopped
    /// until a new command arrives: commands refused while latched are not replayed.
    pub fn reset_estop(&self) {
        self.estop.store(false, Ordering::SeqCst);
    }

    /// Whether an e-stop is latched.
    pub fn is_estopped(&self) -> bool {
        self.estop.load(Ordering::SeqCst)
    }

    fn replace(&self, w: Option<Box<dyn Write + Send>>) {
        // A poisoned lock still holds a usable writer slot.
        let mut g = match self.writer.lock() {
            Ok(g) => g,
            Err(p) => p.into_inner(),
        };
        *g = w;
    }

    /// Write the stop frames now, best effort. Never blocks on the lock (a panic may
    /// have happened while it was held) and never panics; true if the bytes went out.
    pub fn emergency_stop(&self) -> bool {
        let mut g = match self.writer.try_lock() {
            Ok(g) => g,
            Err(std::sync::TryLockError::Poisoned(p)) => p.into_inner(),
            Err(std::sync::TryLockError::WouldBlock) => return false,
        };
        match g.as_mut() {
            Some(w) => w.write_all(&self.bytes).and_then(|_| w.flush()).is_ok(),
            None => false,
        }
    }
}

/// Chain a panic hook that stops the motors before the previous hook runs. The pipeline
/// installs it once with the driver's [`MotorDriver::stop_handle`].
pub fn install_panic_stop(handle: StopHandle) {
    let prev = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        handle.emergency_stop();
        prev(info);
    }));
}

/// Whether a banner's version is Makeblock's Firmware_for_MegaPi (`0e.01.018`), whose
/// every RUN is acknowledged.
pub fn is_megapi_firmware(version: &str) -> bool {
    version.starts_with("0e.01")
}

/// Where the driver is.
enum State<L> {
    /// No link; the next attempt is due at `retry_at`.
    Disconnected {
        /// When to try opening again.
        retry_at: Time,
    },
    /// Link open, waiting for the board's banner (it reboots when the port opens).
    AwaitBanner {
        /// The link.
        link: L,
        /// Give up waiting (boards without auto-reset print nothing) at this time.
        deadline: Time,
    },
    /// The board rebooted mid-run (a banner while running): nothing is sent until
    /// `until`, then a reset and zeros, as after a connect.
    RebootPause {
        /// The link.
        link: L,
        /// When the pause ends.
        until: Time,
    },
    /// Sending at the fixed rate.
    Running {
        /// The link.
        link: L,
        /// When the link came up.
        since: Time,
    },
}

/// A running link that stayed up this long clears the failure count: a port that
/// connects and dies at once keeps counting towards the fault latch.
const HEALTHY_AFTER: f64 = 5.0;

/// Read buffer per tick; the board sends a 4-byte ack per 9-byte frame, so this covers
/// several cycles of replies.
const READ_CHUNK: usize = 256;

/// Counters for the run log.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct DriverStats {
    /// Motor cycles sent (four frames each).
    pub cycles: u64,
    /// Cycles that sent zeros because the command was stale or missing.
    pub stale_cycles: u64,
    /// Acks received.
    pub acks: u64,
    /// Successful connections (the first included).
    pub connects: u64,
    /// Links lost while open.
    pub losses: u64,
    /// Banners seen while running: the board rebooted (e.g. a brown-out).
    pub board_reboots: u64,
    /// The last banner's version text.
    pub version: Option<String>,
    /// Bytes of unparseable replies.
    pub garbage_bytes: u64,
    /// Attempts to open the port (successful or not): with the backoff, a lost port
    /// costs a bounded number per second, never a busy loop.
    pub connect_attempts: u64,
    /// Commands refused because a fault or an e-stop was latched.
    pub refused_commands: u64,
    /// Cycles that sent zeros because an e-stop was latched.
    pub estop_cycles: u64,
}

/// What a tick did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TickOutcome {
    /// Not connected (waiting to retry, or retrying failed).
    Disconnected,
    /// Connected, waiting for the banner (or pausing after a reboot banner mid-run).
    AwaitingBanner,
    /// Nothing was due this tick.
    Idle,
    /// One cycle was sent with these PWMs (zeros if stale).
    Sent(WheelPwm),
}

/// The MegaPi watchdog driver. Call [`MotorDriver::tick`] at least at `rate`
/// (ideally at [`MotorDriver::next_deadline`]); commands come in via
/// [`MotorDriver::command`].
pub struct MotorDriver<C: Connector> {
    /// Opens links.
    connector: C,
    /// Port map and signs.
    map: PortMap,
    /// Send period, s.
    period: f64,
    /// Stale-command timeout, s.
    cmd_timeout: f64,
    /// Banner wait, s.
    banner_timeout: f64,
    /// First and largest reconnect backoff, s.
    backoff_min: f64,
    /// Largest reconnect backoff, s.
    backoff_max: f64,
    /// Failures that latch the fault.
    fault_after: u32,
    /// Silence that counts as a lost link, s (0 = off).
    ack_timeout: f64,
    /// The ack timeout a Firmware_for_MegaPi banner switches on when it is off, s.
    auto_ack_timeout: f64,
    /// Quiet pause after a reboot banner mid-run, s.
    reboot_pause: f64,
    /// When the board last acknowledged (or the link came up).
    last_ack: Time,
    /// Current link state.
    state: State<C::Link>,
    /// Latest command and when it was given.
    cmd: Option<Stamped<WheelPwm>>,
    /// Next cycle due.
    next_send: Time,
    /// Current backoff, s.
    backoff: f64,
    /// Consecutive failures.
    failures: u32,
    /// The latched fault: the failure count when it latched and the last failure's
    /// message; once set only zeros are sent.
    fault: Option<(u32, String)>,
    /// Last failure message.
    last_error: String,
    /// Board reply parser.
    replies: ReplyDecoder,
    /// Counters.
    stats: DriverStats,
    /// Second writer for the panic hook, and the e-stop latch.
    stop_handle: StopHandle,
    /// The e-stop latch was seen set by a tick that sent zeros for it: until then the
    /// next tick sends at once instead of waiting for the cycle.
    estop_acted: bool,
}

impl<C: Connector> MotorDriver<C> {
    /// A driver that will connect on the first tick.
    pub fn new(p: &DriveParams, connector: C) -> Self {
        let map = PortMap::new(p);
        Self {
            connector,
            map,
            period: p.period(),
            cmd_timeout: p.cmd_timeout,
            banner_timeout: p.banner_timeout,
            backoff_min: p.reconnect_backoff,
            backoff_max: p.reconnect_backoff_max,
            fault_after: p.fault_after,
            ack_timeout: p.ack_timeout,
            auto_ack_timeout: p.auto_ack_timeout,
            reboot_pause: p.reboot_pause,
            last_ack: 0.0,
            state: State::Disconnected {
                retry_at: f64::NEG_INFINITY,
            },
            cmd: None,
            next_send: f64::NEG_INFINITY,
            backoff: p.reconnect_backoff,
            failures: 0,
            fault: None,
            last_error: String::new(),
            replies: ReplyDecoder::new(),
            stats: DriverStats::default(),
            stop_handle: StopHandle::new(stop_bytes(&map)),
            estop_acted: false,
        }
    }

    /// The handle for [`install_panic_stop`].
    pub fn stop_handle(&self) -> StopHandle {
        self.stop_handle.clone()
    }

    /// The newest wheel command, valid from `now`; it is sent until it is older than
    /// `cmd_timeout`, then zeros are sent. Refused (and counted) while a fault or an
    /// e-stop is latched; [`Self::try_command`] says so.
    pub fn command(&mut self, now: Time, pwm: WheelPwm) {
        if let Err(e) = self.try_command(now, pwm) {
            tracing::debug!("{e}");
        }
    }

    /// [`Self::command`], returning why a command was refused: a latched fault
    /// ([`SerialError::Fault`]) or e-stop ([`SerialError::EStopped`]). A refused command
    /// is dropped, not queued: after a reset the wheels stay still until the next one.
    pub fn try_command(&mut self, now: Time, pwm: WheelPwm) -> Result<(), SerialError> {
        if self.stop_handle.is_estopped() {
            self.cmd = None;
            self.stats.refused_commands += 1;
            return Err(SerialError::EStopped { pwm: pwm.0 });
        }
        if let Some(fault) = self.fault() {
            self.cmd = None;
            self.stats.refused_commands += 1;
            return Err(fault);
        }
        self.cmd = Some(Stamped::new(now, pwm));
        Ok(())
    }

    /// Latch an e-stop (the same as [`StopHandle::estop`] on this driver's handle).
    pub fn estop(&mut self) {
        self.stop_handle.estop();
    }

    /// Clear the e-stop latch; the wheels stay stopped until the next command.
    pub fn reset_estop(&mut self) {
        self.stop_handle.reset_estop();
        self.estop_acted = false;
    }

    /// Whether an e-stop is latched.
    pub fn is_estopped(&self) -> bool {
        self.stop_handle.is_estopped()
    }

    /// Counters.
    pub fn stats(&self) -> &DriverStats {
        &self.stats
    }

    /// The latched fault, if any.
    pub fn fault(&self) -> Option<SerialError> {
        self.fault
            .as_ref()
            .map(|(failures, last)| SerialError::Fault {
                failures: *failures,
                last: last.clone(),
            })
    }

    /// Consecutive failures so far.
    pub fn failures(&self) -> u32 {
        self.failures
    }

    /// Whether a link is open and the banner wait is over.
    pub fn is_running(&self) -> bool {
        matches!(self.state, State::Running { .. })
    }

    /// When the next tick has something to do: the pipeline sleeps until then, so a
    /// lost port costs one attempt per backoff period, never a busy loop.
    pub fn next_deadline(&self) -> Time {
        match &self.state {
            State::Disconnected { retry_at } => *retry_at,
            State::AwaitBanner { deadline, .. } => (*deadline).min(self.next_send),
            State::RebootPause { until, .. } => (*until).min(self.next_send),
            State::Running { .. } => self.next_send,
        }
    }

    /// The PWM the watchdog would send at `now`: the command if fresh, else zeros; zeros
    /// always once a fault has latched.
    pub fn effective(&self, now: Time) -> Option<WheelPwm> {
        if self.fault.is_some() || self.stop_handle.is_estopped() {
            return None;
        }
        self.cmd
            .filter(|c| now - c.stamp <= self.cmd_timeout && c.stamp <= now)
            .map(|c| c.value)
    }

    /// Advance the driver to `now`: connect or retry, read replies, send a cycle when due.
    pub fn tick(&mut self, now: Time) -> TickOutcome {
        let state = std::mem::replace(
            &mut self.state,
            State::Disconnected {
                retry_at: f64::INFINITY,
            },
        );
        let (next, outcome) = match state {
            State::Disconnected { retry_at } if now < retry_at => {
                (State::Disconnected { retry_at }, TickOutcome::Disconnected)
            }
            State::Disconnected { .. } => match self.connect() {
                Ok(link) => {
                    self.stats.connects += 1;
                    self.replies = ReplyDecoder::new();
                    self.stop_handle.replace(link.emergency_writer());
                    self.next_send = now + self.period;
                    (
                        State::AwaitBanner {
                            link,
                            deadline: now + self.banner_timeout,
                        },
                        TickOutcome::AwaitingBanner,
                    )
                }
                Err(e) => (self.failed(now, e.to_string()), TickOutcome::Disconnected),
            },
            State::AwaitBanner { mut link, deadline } => match self.read(&mut link, false) {
                Err(e) => (self.lost(now, e), TickOutcome::Disconnected),
                Ok(banner) if banner || now >= deadline => {
                    if !banner {
                        tracing::warn!(
                            "no MegaPi banner within {} s; resetting anyway",
                            self.banner_timeout
                        );
                    }
                    self.start_still(now, link)
                }
                Ok(_) => {
                    // Poll for the banner once a period, not in a busy loop.
                    self.next_send = now + self.period;
                    (
                        State::AwaitBanner { link, deadline },
                        TickOutcome::AwaitingBanner,
                    )
                }
            },
            State::RebootPause { mut link, until } => match self.read(&mut link, false) {
                Err(e) => (self.lost(now, e), TickOutcome::Disconnected),
                Ok(_) if now >= until => self.start_still(now, link),
                Ok(_) => {
                    // Nothing goes to the board while it boots; a command given now
                    // is kept (and goes stale as usual), never sent before the reset.
                    self.next_send = now + self.period;
                    (
                        State::RebootPause { link, until },
                        TickOutcome::AwaitingBanner,
                    )
                }
            },
            State::Running { mut link, since } => {
                if now - since >= HEALTHY_AFTER && self.fault.is_none() {
                    self.failures = 0;
                    self.backoff = self.backoff_min;
                }
                let acks = self.stats.acks;
                let read = self.read(&mut link, true);
                if self.stats.acks > acks {
                    self.last_ack = now;
                }
                let silent = now - self.last_ack;
                let read = match read {
                    Ok(_) if self.ack_timeout > 0.0 && silent > self.ack_timeout => {
                        Err(SerialError::NoAck {
                            silent,
                            timeout: self.ack_timeout,
                        })
                    }
                    other => other,
                };
                let estopped = self.stop_handle.is_estopped();
                if !estopped {
                    self.estop_acted = false;
                }
                // A new e-stop is acted on at once, not at the next cycle.
                let estop_now = estopped && !self.estop_acted;
                match read {
                    Err(e) => (self.lost(now, e), TickOutcome::Disconnected),
                    Ok(true) => {
                        // The board rebooted (brown-out): let it boot in peace, then
                        // start still; the old command is not sent into its boot.
                        tracing::warn!(
                            "the MegaPi rebooted mid-run; pausing {} s before commanding again",
                            self.reboot_pause
                        );
                        self.cmd = None;
                        self.next_send = now + self.period;
                        (
                            State::RebootPause {
                                link,
                                until: now + self.reboot_pause,
                            },
                            TickOutcome::AwaitingBanner,
                        )
                    }
                    Ok(_) if now < self.next_send && !estop_now => {
                        (State::Running { link, since }, TickOutcome::Idle)
                    }
                    Ok(_) => {
                        if estopped {
                            self.cmd = None;
                            self.estop_acted = true;
                            self.stats.estop_cycles += 1;
                        }
                        let pwm = match self.effective(now) {
                            Some(p) => p,
                            None => {
                                if !estopped {
                                    self.stats.stale_cycles += 1;
                                }
                                WheelPwm::STOP
                            }
                        };
                        let bytes = motor_bytes(&self.map, &pwm);
                        match send_on(&mut link, &bytes) {
                            Ok(()) => {
                                self.stats.cycles += 1;
                                // Fixed rate without bursts after a late tick; an
                                // off-cycle e-stop send keeps the schedule.
                                if now >= self.next_send {
                                    self.next_send = (self.next_send + self.period).max(now);
                                    if self.next_send <= now {
                                        self.next_send = now + self.period;
                                    }
                                }
                                (State::Running { link, since }, TickOutcome::Sent(pwm))
                            }
                            Err(e) => (self.lost(now, e), TickOutcome::Disconnected),
                        }
                    }
                }
            }
        };
        self.state = next;
        outcome
    }

    /// Send stop frames now (zeros on every port, then reset) and forget the command.
    /// Called by Drop too; call it explicitly to see the error.
    pub fn stop(&mut self) -> Result<(), SerialError> {
        self.cmd = None;
        let bytes = stop_bytes(&self.map);
        let link = match &mut self.state {
            State::Running { link, .. }
            | State::AwaitBanner { link, .. }
            | State::RebootPause { link, .. } => link,
            State::Disconnected { .. } => {
                // No link of our own: the panic-hook writer may still reach the board.
                return if self.stop_handle.emergency_stop() {
                    Ok(())
                } else {
                    Err(SerialError::NotConnected {
                        state: "disconnected",
                    })
                };
            }
        };
        send_on(link, &bytes)
    }

    /// Reset, then zeros: the first frames after a (re)connect or a reboot never move.
    fn start_still(&mut self, now: Time, mut link: C::Link) -> (State<C::Link>, TickOutcome) {
        let mut bytes = encode_reset().to_vec();
        bytes.extend(motor_bytes(&self.map, &WheelPwm::STOP));
        match send_on(&mut link, &bytes) {
            Ok(()) => {
                self.stats.cycles += 1;
                self.next_send = now + self.period;
                self.last_ack = now;
                (
                    State::Running { link, since: now },
                    TickOutcome::Sent(WheelPwm::STOP),
                )
            }
            Err(e) => (self.lost(now, e), TickOutcome::Disconnected),
        }
    }

    /// The ack timeout in force (configured, or switched on by the banner).
    pub fn ack_timeout(&self) -> f64 {
        self.ack_timeout
    }

    /// One counted attempt to open the port.
    fn connect(&mut self) -> Result<C::Link, SerialError> {
        self.stats.connect_attempts += 1;
        self.connector.connect()
    }

    /// Drain available replies; true if a banner was among them.
    fn read(&mut self, link: &mut C::Link, running: bool) -> Result<bool, SerialError> {
        let mut banner = false;
        let mut buf = [0u8; READ_CHUNK];
        loop {
            let n = link
                .poll_read(&mut buf)
                .map_err(|source| SerialError::Read { source })?;
            if n == 0 {
                break;
            }
            let before = self.replies.skipped_bytes();
            for r in self.replies.push(&buf[..n]) {
                match r {
                    Reply::Ack => self.stats.acks += 1,
                    Reply::Banner(v) => {
                        banner = true;
                        if running {
                            self.stats.board_reboots += 1;
                        }
                        tracing::info!("MegaPi banner: Version: {v}");
                        if self.ack_timeout == 0.0
                            && self.auto_ack_timeout > 0.0
                            && is_megapi_firmware(&v)
                        {
                            tracing::info!(
                                "Firmware_for_MegaPi acks every RUN: ack_timeout {} s",
                                self.auto_ack_timeout
                            );
                            self.ack_timeout = self.auto_ack_timeout;
                        }
                        self.stats.version = Some(v);
                    }
                    Reply::Value { .. } | Reply::Line(_) => {}
                }
            }
            self.stats.garbage_bytes += self.replies.skipped_bytes() - before;
            if n < buf.len() {
                break;
            }
        }
        Ok(banner)
    }

    /// An open link died: count it, drop it, schedule a retry.
    fn lost(&mut self, now: Time, e: SerialError) -> State<C::Link> {
        self.stats.losses += 1;
        self.stop_handle.replace(None);
        tracing::warn!("MegaPi link lost: {e}");
        self.failed(now, e.to_string())
    }

    /// Count a failure, latch the fault if there were too many, back off.
    fn failed(&mut self, now: Time, msg: String) -> State<C::Link> {
        self.failures = self.failures.saturating_add(1);
        self.last_error = msg;
        if self.failures >= self.fault_after && self.fault.is_none() {
            tracing::error!(
                "motor driver fault after {} failures: {}",
                self.failures,
                self.last_error
            );
            self.fault = Some((self.failures, self.last_error.clone()));
        }
        let wait = self.backoff;
        self.backoff = (self.backoff * 2.0).min(self.backoff_max);
        State::Disconnected {
            retry_at: now + wait,
        }
    }
}

impl<C: Connector> Drop for MotorDriver<C> {
    fn drop(&mut self) {
        if let Err(e) = self.stop() {
            tracing::warn!("stop on drop: {e}");
        }
        // Release the panic hook's second handle so the port can be opened again.
        self.stop_handle.replace(None);
    }
}

/// A serial connector that counts the bytes its links send, so the lock-step runner
/// can wait until the virtual board has read them (the pty is a real kernel device).
pub struct CountingConnector {
    /// The real connector.
    pub inner: SerialConnector,
    /// Bytes sent by every link it made.
    pub sent: Arc<AtomicU64>,
}

/// A link of a [`CountingConnector`].
pub struct CountingLink<L: Link> {
    inner: L,
    sent: Arc<AtomicU64>,
}

impl<L: Link> Link for CountingLink<L> {
    fn send(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.inner.send(bytes)?;
        self.sent.fetch_add(bytes.len() as u64, Ordering::SeqCst);
        Ok(())
    }

    fn poll_read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        self.inner.poll_read(buf)
    }

    fn emergency_writer(&self) -> Option<Box<dyn io::Write + Send>> {
        self.inner.emergency_writer()
    }
}

impl Connector for CountingConnector {
    type Link = CountingLink<<SerialConnector as Connector>::Link>;
    fn connect(&mut self) -> Result<Self::Link, SerialError> {
        let inner = self.inner.connect()?;
        Ok(CountingLink {
            inner,
            sent: self.sent.clone(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::drive::megapi::{encode_banner, Decoder, Frame};

    /// Both directions of an in-memory wire, plus fault switches.
    #[derive(Default)]
    struct Wire {
        /// Host → board bytes.
        written: Vec<u8>,
        /// Board → host bytes not yet read.
        to_read: Vec<u8>,
        /// The link is dead: every call fails.
        broken: bool,
        /// Connect attempts fail.
        refuse: bool,
        /// Connect attempts made.
        attempts: u32,
    }

    type Shared = Arc<Mutex<Wire>>;

    struct MemLink(Shared);
    struct MemWriter(Shared);

    impl Write for MemWriter {
        fn write(&mut self, b: &[u8]) -> io::Result<usize> {
            self.0.lock().unwrap().written.extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    impl Link for MemLink {
        fn send(&mut self, bytes: &[u8]) -> io::Result<()> {
            let mut w = self.0.lock().unwrap();
            if w.broken {
                return Err(io::ErrorKind::BrokenPipe.into());
            }
            w.written.extend_from_slice(bytes);
            Ok(())
        }
        fn poll_read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
            let mut w = self.0.lock().unwrap();
            if w.broken {
                return Err(io::ErrorKind::UnexpectedEof.into());
            }
            let n = w.to_read.len().min(buf.len());
            buf[..n].copy_from_slice(&w.to_read[..n]);
            w.to_read.drain(..n);
            Ok(n)
        }
        fn emergency_writer(&self) -> Option<Box<dyn Write + Send>> {
            Some(Box::new(MemWriter(self.0.clone())))
        }
    }

    struct MemConnector(Shared);

    impl Connector for MemConnector {
        type Link = MemLink;
        fn connect(&mut self) -> Result<MemLink, SerialError> {
            let mut w = self.0.lock().unwrap();
            w.attempts += 1;
            if w.refuse {
                return Err(SerialError::Open {
                    path: "/dev/null".into(),
                    baud: 115_200,
                    source: io::ErrorKind::NotFound.into(),
                });
            }
            w.broken = false;
            Ok(MemLink(self.0.clone()))
        }
    }

    fn setup() -> (MotorDriver<MemConnector>, Shared) {
        let wire = Shared::default();
        let d = MotorDriver::new(&DriveParams::default(), MemConnector(wire.clone()));
        (d, wire)
    }

    fn frames(wire: &Shared) -> Vec<Frame> {
        let bytes = std::mem::take(&mut wire.lock().unwrap().written);
        Decoder::new().push(&bytes).collect()
    }

    /// Speeds per wheel (FL, FR, BL, BR) of the last complete cycle in `f`.
    fn last_cycle(f: &[Frame]) -> [i16; 4] {
        let map = PortMap::new(&DriveParams::default());
        let mut out = [i16::MIN; 4];
        for fr in f.iter().rev().take(4) {
            if let Frame::MotorRun { port, speed } = fr {
                let (i, pwm) = map.from_wire(*port, *speed).unwrap();
                out[i] = pwm;
            }
        }
        out
    }

    #[test]
    fn banner_then_reset_then_zeros_then_commands() {
        let (mut d, wire) = setup();
        assert_eq!(d.tick(0.0), TickOutcome::AwaitingBanner);
        assert!(
            frames(&wire).is_empty(),
            "nothing is sent before the banner"
        );
        wire.lock().unwrap().to_read = encode_banner("0e.01.018");
        d.command(0.05, WheelPwm([50, 60, 70, 80]));
        assert_eq!(d.tick(0.05), TickOutcome::Sent(WheelPwm::STOP));
        let f = frames(&wire);
        assert_eq!(f[0], Frame::Reset);
        assert_eq!(
            last_cycle(&f),
            [0; 4],
            "first frames after connect are zeros"
        );
        assert_eq!(d.stats().version.as_deref(), Some("0e.01.018"));
        assert_eq!(d.tick(0.07), TickOutcome::Idle);
        assert_eq!(d.tick(0.10), TickOutcome::Sent(WheelPwm([50, 60, 70, 80])));
        assert_eq!(last_cycle(&frames(&wire)), [50, 60, 70, 80]);
    }

    #[test]
    fn banner_timeout_resets_anyway() {
        let (mut d, wire) = setup();
        d.tick(0.0);
        let mut t = 0.0;
        while !d.is_running() {
            t = d.next_deadline();
            d.tick(t);
        }
        assert!((t - DriveParams::default().banner_timeout).abs() < 1e-9);
        assert_eq!(frames(&wire)[0], Frame::Reset);
    }

    #[test]
    fn watchdog_zeros_within_timeout_plus_one_period() {
        let (mut d, wire) = setup();
        let p = DriveParams::default();
        d.tick(0.0);
        wire.lock().unwrap().to_read = encode_banner("1");
        d.tick(0.0);
        d.command(0.0, WheelPwm([100; 4]));
        let mut t = 0.0;
        let mut first_zero = None;
        while t < 1.0 {
            t = d.next_deadline();
            if let TickOutcome::Sent(pwm) = d.tick(t) {
                if pwm == WheelPwm::STOP && first_zero.is_none() && t > 0.0 {
                    first_zero = Some(t);
                }
            }
        }
        let z = first_zero.unwrap();
        assert!(
            z > p.cmd_timeout - 1e-9 && z <= p.cmd_timeout + p.period() + 1e-9,
            "{z}"
        );
        assert_eq!(last_cycle(&frames(&wire)), [0; 4]);
        assert!(d.stats().stale_cycles > 0);
    }

    #[test]
    fn lost_link_backs_off_and_fault_latches() {
        let (mut d, wire) = setup();
        let p = DriveParams::default();
        d.tick(0.0);
        d.tick(p.banner_timeout);
        assert!(d.is_running());
        {
            let mut w = wire.lock().unwrap();
            w.broken = true;
            w.refuse = true;
        }
        let t0 = d.next_deadline();
        assert_eq!(d.tick(t0), TickOutcome::Disconnected);
        assert_eq!(d.stats().losses, 1);
        // Ticking often does not retry before the backoff is over (no busy reconnect).
        let attempts = wire.lock().unwrap().attempts;
        for k in 1..10 {
            d.tick(t0 + 0.04 * f64::from(k));
        }
        assert_eq!(wire.lock().unwrap().attempts, attempts);
        let mut gaps = Vec::new();
        let mut last = t0;
        while d.fault().is_none() {
            let t = d.next_deadline();
            gaps.push(t - last);
            last = t;
            d.tick(t);
        }
        assert_eq!(d.failures(), p.fault_after);
        assert!((gaps[0] - p.reconnect_backoff).abs() < 1e-9, "{gaps:?}");
        assert!(gaps.windows(2).all(|g| g[1] >= g[0] - 1e-9), "{gaps:?}");
        // Fault latched: after reconnecting only zeros go out, whatever is commanded.
        wire.lock().unwrap().refuse = false;
        let t = d.next_deadline();
        d.tick(t);
        d.tick(t + p.banner_timeout);
        d.command(t + p.banner_timeout, WheelPwm([90; 4]));
        let t2 = d.next_deadline();
        assert_eq!(d.tick(t2), TickOutcome::Sent(WheelPwm::STOP));
        assert!(d.fault().unwrap().to_string().contains("latched"));
    }

    #[test]
    fn drop_and_panic_handle_send_stop_frames() {
        let (mut d, wire) = setup();
        d.tick(0.0);
        d.tick(10.0);
        d.command(10.0, WheelPwm([80; 4]));
        d.tick(10.05);
        frames(&wire);
        assert!(d.stop_handle().emergency_stop());
        let f = frames(&wire);
        assert_eq!(last_cycle(&f[..4]), [0; 4]);
        assert_eq!(f[4], Frame::Reset);
        drop(d);
        let f = frames(&wire);
        assert_eq!(f.len(), 5);
        assert_eq!(last_cycle(&f[..4]), [0; 4]);
        assert_eq!(f[4], Frame::Reset);
    }

    #[test]
    fn silent_board_counts_as_lost_when_acks_are_checked() {
        let wire = Shared::default();
        let p = DriveParams {
            ack_timeout: 0.2,
            ..DriveParams::default()
        };
        let mut d = MotorDriver::new(&p, MemConnector(wire.clone()));
        d.tick(0.0);
        d.tick(p.banner_timeout);
        // An acking board keeps the link.
        let mut t = p.banner_timeout;
        for _ in 0..20 {
            wire.lock()
                .unwrap()
                .to_read
                .extend_from_slice(&crate::drive::megapi::ACK);
            t = d.next_deadline();
            assert!(matches!(d.tick(t), TickOutcome::Sent(_)));
        }
        // Silence: lost within ack_timeout + one period.
        let silent_from = t;
        let lost_at = loop {
            t = d.next_deadline();
            if d.tick(t) == TickOutcome::Disconnected {
                break t;
            }
        };
        assert!(lost_at - silent_from <= p.ack_timeout + p.period() + 1e-9);
        assert_eq!(d.stats().losses, 1);
    }

    #[test]
    fn reboot_banner_is_counted() {
        let (mut d, wire) = setup();
        d.tick(0.0);
        wire.lock().unwrap().to_read = encode_banner("1");
        d.tick(0.01);
        wire.lock().unwrap().to_read = encode_banner("1");
        d.tick(0.2);
        assert_eq!(d.stats().board_reboots, 1);
    }

    #[test]
    fn firmware_for_megapi_banner_switches_the_ack_timeout_on() {
        let p = DriveParams::default();
        // Another firmware (or none): the check stays off, silence is not a loss.
        let (mut d, wire) = setup();
        d.tick(0.0);
        wire.lock().unwrap().to_read = encode_banner("1.2-other");
        d.tick(0.0);
        assert_eq!(d.ack_timeout(), 0.0);
        for k in 1..60 {
            assert_ne!(d.tick(0.05 * f64::from(k)), TickOutcome::Disconnected);
        }
        // Firmware_for_MegaPi: on, and a board that stops acking is noticed.
        let (mut d, wire) = setup();
        d.tick(0.0);
        wire.lock().unwrap().to_read = encode_banner("0e.01.018");
        d.tick(0.0);
        assert_eq!(d.ack_timeout(), p.auto_ack_timeout);
        let mut t = 0.0;
        while d.tick(t) != TickOutcome::Disconnected {
            t = d.next_deadline();
            assert!(
                t <= p.auto_ack_timeout + p.period() + 1e-9,
                "not lost by {t}"
            );
        }
        assert!(t > p.auto_ack_timeout - 1e-9, "lost too early, at {t}");
        assert_eq!(d.stats().losses, 1);
        // A configured ack_timeout is kept.
        let wire = Shared::default();
        let q = DriveParams {
            ack_timeout: 0.5,
            ..DriveParams::default()
        };
        let mut d = MotorDriver::new(&q, MemConnector(wire.clone()));
        d.tick(0.0);
        wire.lock().unwrap().to_read = encode_banner("0e.01.018");
        d.tick(0.0);
        assert_eq!(d.ack_timeout(), 0.5);
    }

    #[test]
    fn a_reboot_banner_pauses_then_starts_still_before_commanding_again() {
        let p = DriveParams::default();
        let (mut d, wire) = setup();
        d.tick(0.0);
        wire.lock().unwrap().to_read = encode_banner("1");
        d.tick(0.0);
        d.command(0.0, WheelPwm([100; 4]));
        assert_eq!(d.tick(0.05), TickOutcome::Sent(WheelPwm([100; 4])));
        frames(&wire);
        // Brown-out: the board reboots and prints its banner again.
        wire.lock().unwrap().to_read = encode_banner("1");
        let t0 = 0.1;
        d.command(t0, WheelPwm([100; 4]));
        assert_eq!(d.tick(t0), TickOutcome::AwaitingBanner);
        assert_eq!(d.stats().board_reboots, 1);
        let t = loop {
            let t = d.next_deadline();
            d.command(t, WheelPwm([100; 4]));
            let out = d.tick(t);
            if t < t0 + p.reboot_pause - 1e-9 {
                assert_eq!(out, TickOutcome::AwaitingBanner, "at {t}");
                assert!(frames(&wire).is_empty(), "sent into the boot at {t}");
            } else {
                assert_eq!(out, TickOutcome::Sent(WheelPwm::STOP), "at {t}");
                break t;
            }
        };
        assert!(t - t0 <= p.reboot_pause + p.period() + 1e-9, "{t}");
        let f = frames(&wire);
        assert_eq!(f[0], Frame::Reset, "a reset first after the pause");
        assert_eq!(last_cycle(&f), [0; 4]);
        // Only now are the wheels commanded again.
        d.command(t, WheelPwm([100; 4]));
        let t = d.next_deadline();
        assert_eq!(d.tick(t), TickOutcome::Sent(WheelPwm([100; 4])));
    }

    #[test]
    fn estop_zeros_at_once_refuses_commands_until_reset() {
        let (mut d, wire) = setup();
        d.tick(0.0);
        wire.lock().unwrap().to_read = encode_banner("1");
        d.tick(0.0);
        d.command(0.0, WheelPwm([120; 4]));
        assert_eq!(d.tick(0.05), TickOutcome::Sent(WheelPwm([120; 4])));
        frames(&wire);
        // Requested from another thread between cycles: the next tick sends zeros at
        // once, without waiting for the cycle.
        let h = d.stop_handle();
        std::thread::spawn(move || h.estop()).join().unwrap();
        assert_eq!(d.tick(0.06), TickOutcome::Sent(WheelPwm::STOP));
        assert_eq!(last_cycle(&frames(&wire)), [0; 4]);
        assert!(matches!(
            d.try_command(0.07, WheelPwm([90; 4])),
            Err(SerialError::EStopped {
                pwm: [90, 90, 90, 90]
            })
        ));
        for k in 0..40 {
            let t = d.next_deadline();
            assert!(t <= 0.06 + 0.05 * f64::from(k + 1) + 1e-9);
            d.command(t, WheelPwm([90; 4]));
            assert_eq!(d.tick(t), TickOutcome::Sent(WheelPwm::STOP));
        }
        assert!(d.stats().refused_commands >= 41);
        assert_eq!(
            d.stats().stale_cycles,
            0,
            "e-stop cycles are not stale cycles"
        );
        // Reset: still zeros (nothing is replayed) until a new command.
        d.reset_estop();
        let t = d.next_deadline();
        assert_eq!(d.tick(t), TickOutcome::Sent(WheelPwm::STOP));
        d.command(t, WheelPwm([30; 4]));
        let t = d.next_deadline();
        assert_eq!(d.tick(t), TickOutcome::Sent(WheelPwm([30; 4])));
    }

    #[test]
    fn fault_refuses_commands_and_counts_attempts() {
        let wire = Shared::default();
        wire.lock().unwrap().refuse = true;
        let p = DriveParams::default();
        let mut d = MotorDriver::new(&p, MemConnector(wire.clone()));
        while d.fault().is_none() {
            let t = d.next_deadline().max(0.0);
            d.tick(t);
        }
        assert_eq!(d.stats().connect_attempts, u64::from(p.fault_after));
        assert!(matches!(
            d.try_command(100.0, WheelPwm([10; 4])),
            Err(SerialError::Fault { .. })
        ));
        assert_eq!(d.stats().refused_commands, 1);
    }
}

//! The virtual MegaPi: a pseudo-terminal pair whose far end the real serial driver
//! opens (through a stable symlink, as it would open a `/dev/serial/by-id/...` link),
//! parsing the host's bytes as the firmware does with the drive's shared decoder, with
//! fault injection (dropped bytes, latency, unplug and re-plug). Polled without a
//! thread, so the lock-step runner stays deterministic.
//!
//! Like the real board: it reboots (prints `Version: ...`, motors stopped) when the
//! host opens the port (the Arduino auto-reset on DTR), acknowledges RUN and RESET with
//! `FF 55 0D 0A`, skips garbage up to the next `FF 55`, and has no watchdog: when the
//! host goes quiet or the cable is pulled the wheels keep turning at the last PWM.

use super::config::FaultParams;
use super::noise::{self, NoiseSource};
use super::SimError;
use crate::drive::megapi::{self, Decoder, Frame};
use crate::time::Time;
use nix::poll::{poll, PollFd, PollFlags};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serialport::{SerialPort, TTYPort};
use std::collections::VecDeque;
use std::io::Write;
use std::os::unix::io::{AsRawFd, RawFd};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// The firmware version the virtual board announces.
pub const VERSION: &str = "0e.01.016-sim";
/// Bytes read from the pty per system call.
const READ_CHUNK: usize = 512;
/// Frames kept in the log for tests and the run log.
const FRAME_LOG_CAPACITY: usize = 65_536;

/// Distinguishes the links of several boards in one process.
static NEXT_LINK: AtomicU64 = AtomicU64::new(0);

/// Something the board did that the simulator must apply.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BoardEvent {
    /// The board (re)booted: every motor stopped.
    Booted,
    /// A frame was decoded and acted on.
    Frame(Frame),
}

/// Counters, for logs and fault tests.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BoardStats {
    /// Bytes read from the host.
    pub bytes_received: u64,
    /// Bytes lost to the `drop_bytes` fault.
    pub bytes_dropped: u64,
    /// Bytes the decoder skipped (garbage, torn frames).
    pub bytes_skipped: u64,
    /// Frames decoded.
    pub frames: u64,
    /// Acknowledgements written.
    pub acks: u64,
    /// Boots (each host open).
    pub boots: u64,
    /// Times the cable was pulled.
    pub disconnects: u64,
    /// Writes to the host that failed (host gone).
    pub write_errors: u64,
}

/// The live pty: the board's end (master).
#[derive(Debug)]
struct Pty {
    /// The board's side of the pair.
    master: TTYPort,
    /// The host side's device, `/dev/pts/N`.
    device: PathBuf,
}

/// What the pty master has for us.
enum Readable {
    /// This many bytes were read.
    Bytes(usize),
    /// A host has the port open; nothing to read.
    Quiet,
    /// No host has the port open and nothing is left to read.
    HungUp,
}

/// Read without blocking: data first (a host that wrote and closed is still heard),
/// then the hang-up.
fn read_ready(fd: RawFd, buf: &mut [u8]) -> nix::Result<Readable> {
    let mut p = [PollFd::new(fd, PollFlags::POLLIN)];
    if poll(&mut p, 0)? == 0 {
        return Ok(Readable::Quiet);
    }
    let ev = p[0].revents().unwrap_or(PollFlags::empty());
    if ev.contains(PollFlags::POLLIN) {
        match nix::unistd::read(fd, buf) {
            Ok(0) => Ok(Readable::HungUp),
            Ok(n) => Ok(Readable::Bytes(n)),
            // EIO: the last host fd closed between poll and read.
            Err(nix::errno::Errno::EIO) => Ok(Readable::HungUp),
            Err(e) => Err(e),
        }
    } else if ev.intersects(PollFlags::POLLHUP | PollFlags::POLLERR | PollFlags::POLLNVAL) {
        Ok(Readable::HungUp)
    } else {
        Ok(Readable::Quiet)
    }
}

/// The virtual board.
#[derive(Debug)]
pub struct VirtualMegaPi {
    /// Stable path the host opens (symlink to the current pty device).
    link: PathBuf,
    /// The pty while "plugged in".
    pty: Option<Pty>,
    /// Whether a host has the port open (the pty is not hung up).
    host_open: bool,
    /// Firmware-like parser (shared with the drive's encoder).
    decoder: Decoder,
    /// Received bytes waiting for their injected latency: (due time, byte).
    inbox: VecDeque<(Time, u8)>,
    /// Injected faults.
    faults: FaultParams,
    /// When the scheduled re-plug happens.
    replug_at: Option<Time>,
    /// Whether the scheduled unplug already happened.
    unplugged_once: bool,
    /// Byte-drop decisions.
    drop_rng: ChaCha8Rng,
    /// Counters.
    stats: BoardStats,
    /// The most recent frames acted on, with the time.
    log: VecDeque<(Time, Frame)>,
}

fn pty_err(e: impl std::fmt::Display) -> SimError {
    SimError::Pty(e.to_string())
}

impl VirtualMegaPi {
    /// A board on a new pty, reachable at `link` (a fresh path under the temp dir when
    /// `None`). Fails when the pty or the link cannot be created.
    pub fn new(faults: &FaultParams, seed: u64, link: Option<&Path>) -> Result<Self, SimError> {
        let link = match link {
            Some(p) => p.to_path_buf(),
            None => std::env::temp_dir().join(format!(
                "roomba-sim-megapi-{}-{}",
                std::process::id(),
                NEXT_LINK.fetch_add(1, Ordering::Relaxed)
            )),
        };
        let mut board = VirtualMegaPi {
            link,
            pty: None,
            host_open: false,
            decoder: Decoder::new(),
            inbox: VecDeque::new(),
            faults: faults.clone(),
            replug_at: None,
            unplugged_once: false,
            drop_rng: noise::rng(seed, NoiseSource::SerialDrops),
            stats: BoardStats::default(),
            log: VecDeque::new(),
        };
        board.plug()?;
        Ok(board)
    }

    /// The path the host opens.
    pub fn path(&self) -> &Path {
        &self.link
    }

    /// The pty device behind the link now (`None` while unplugged).
    pub fn device(&self) -> Option<&Path> {
        self.pty.as_ref().map(|p| p.device.as_path())
    }

    /// Whether the cable is in.
    pub fn is_plugged(&self) -> bool {
        self.pty.is_some()
    }

    /// Whether a host has the port open.
    pub fn host_open(&self) -> bool {
        self.host_open
    }

    /// Counters.
    pub fn stats(&self) -> BoardStats {
        let mut s = self.stats;
        s.bytes_skipped = self.decoder.stats().skipped_bytes;
        s
    }

    /// The most recent frames acted on (up to 65536), oldest first.
    pub fn frame_log(&self) -> impl Iterator<Item = &(Time, Frame)> {
        self.log.iter()
    }

    /// Pull the cable: the host's port errors, the link path disappears. The motors
    /// keep their PWM (no watchdog).
    pub fn unplug(&mut self) {
        if self.pty.take().is_some() {
            self.stats.disconnects += 1;
            tracing::warn!(link = %self.link.display(), "sim: MegaPi unplugged");
        }
        self.host_open = false;
        self.inbox.clear();
        // Best effort: a missing link is what we want anyway.
        let _ = std::fs::remove_file(&self.link);
    }

    /// Plug the cable back in: a new pty, the link re-pointed at it.
    pub fn plug(&mut self) -> Result<(), SimError> {
        if self.pty.is_some() {
            return Ok(());
        }
        let (mut master, slave) = TTYPort::pair().map_err(pty_err)?;
        let device = slave
            .name()
            .map(PathBuf::from)
            .ok_or_else(|| SimError::Pty("pty pair has no device name".into()))?;
        // The host opens its own fd by path; ours would hide its hang-ups.
        drop(slave);
        master.set_timeout(Duration::ZERO).map_err(pty_err)?;
        // Atomically re-point the link: symlink beside it, then rename over it.
        let tmp = self.link.with_extension("new");
        let _ = std::fs::remove_file(&tmp);
        std::os::unix::fs::symlink(&device, &tmp).map_err(|e| SimError::Link {
            path: tmp.clone(),
            source: e,
        })?;
        std::fs::rename(&tmp, &self.link).map_err(|e| SimError::Link {
            path: self.link.clone(),
            source: e,
        })?;
        tracing::info!(link = %self.link.display(), device = %device.display(), "sim: MegaPi plugged in");
        self.pty = Some(Pty { master, device });
        self.host_open = false;
        self.decoder = Decoder::new();
        Ok(())
    }

    /// Read what the host sent, apply the faults, decode, acknowledge; returns what the
    /// simulator must apply, in order. Never blocks.
    pub fn poll(&mut self, now: Time) -> Vec<BoardEvent> {
        self.scheduled_faults(now);
        let mut events = Vec::new();
        let Some(pty) = self.pty.as_mut() else {
            return events;
        };
        let mut buf = [0u8; READ_CHUNK];
        let fd = pty.master.as_raw_fd();
        loop {
            match read_ready(fd, &mut buf) {
                Ok(Readable::Bytes(n)) => {
                    if !self.host_open {
                        self.host_open = true;
                        Self::boot(pty, &mut self.stats, &mut self.decoder, &mut events);
                    }
                    self.stats.bytes_received += n as u64;
                    let due = now + self.faults.latency;
                    for &b in &buf[..n] {
                        if self.faults.drop_bytes > 0.0
                            && self.drop_rng.gen::<f64>() < self.faults.drop_bytes
                        {
                            self.stats.bytes_dropped += 1;
                        } else {
                            self.inbox.push_back((due, b));
                        }
                    }
                }
                Ok(Readable::Quiet) => {
                    // The host has the port open and is quiet.
                    if !self.host_open {
                        self.host_open = true;
                        Self::boot(pty, &mut self.stats, &mut self.decoder, &mut events);
                    }
                    break;
                }
                Ok(Readable::HungUp) | Err(_) => {
                    // No host has the port open (everything it wrote has been read).
                    if self.host_open {
                        tracing::info!("sim: MegaPi host closed the port");
                    }
                    self.host_open = false;
                    break;
                }
            }
        }
        let ready = self.inbox.iter().take_while(|(due, _)| *due <= now).count();
        if ready > 0 {
            let bytes: Vec<u8> = self.inbox.drain(..ready).map(|(_, b)| b).collect();
            for frame in self.decoder.push(&bytes) {
                self.stats.frames += 1;
                let acked = matches!(
                    frame,
                    Frame::MotorRun { .. } | Frame::EncoderMotorSpeed { .. } | Frame::Reset
                ) || matches!(frame, Frame::Other { action, .. } if action == megapi::ACTION_RUN);
                if acked {
                    if pty.master.write_all(&megapi::ACK).is_ok() {
                        self.stats.acks += 1;
                    } else {
                        self.stats.write_errors += 1;
                    }
                }
                if self.log.len() == FRAME_LOG_CAPACITY {
                    self.log.pop_front();
                }
                self.log.push_back((now, frame.clone()));
                events.push(BoardEvent::Frame(frame));
            }
        }
        events
    }

    /// The board's `setup()`: motors stopped, parser reset, banner printed.
    fn boot(
        pty: &mut Pty,
        stats: &mut BoardStats,
        decoder: &mut Decoder,
        out: &mut Vec<BoardEvent>,
    ) {
        stats.boots += 1;
        *decoder = Decoder::new();
        if pty
            .master
            .write_all(&megapi::encode_banner(VERSION))
            .is_err()
        {
            stats.write_errors += 1;
        }
        out.push(BoardEvent::Booted);
    }

    fn scheduled_faults(&mut self, now: Time) {
        if let Some(at) = self.faults.disconnect_at {
            if !self.unplugged_once && now >= at {
                self.unplugged_once = true;
                self.unplug();
                self.replug_at = Some(at + self.faults.reconnect_after);
            }
        }
        if let Some(at) = self.replug_at {
            if now >= at {
                self.replug_at = None;
                if let Err(e) = self.plug() {
                    tracing::error!("sim: MegaPi re-plug failed: {e}");
                }
            }
        }
    }
}

impl Drop for VirtualMegaPi {
    fn drop(&mut self) {
        // Best effort: the link is ours and points at a pty that is now gone.
        let _ = std::fs::remove_file(&self.link);
    }
}

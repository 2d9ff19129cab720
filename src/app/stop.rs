//! `roomba stop`: stop the wheels now. Opens the board's port, sends a zero run to
//! every configured wheel port and a reset, again after a reboot banner, and reports
//! what it sent and whether the board acknowledged.

use crate::config::Config;
use crate::drive::megapi::{Reply, ReplyDecoder};
use crate::drive::{DriveParams, PortMap};
use crate::hw::serial::{stop_bytes, Connector, Link, SerialConnector};
use anyhow::Context;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

/// Frames in one stop: a zero run per wheel, then a reset.
const STOP_FRAMES: u64 = 5;
/// How often the replies are polled while waiting, s.
const POLL: Duration = Duration::from_millis(5);
/// The wait for acknowledgements when no reboot banner is due, s (the board acks
/// within a few ms; this is for a slow adapter).
const ACK_WAIT: f64 = 0.5;

/// Arguments of `roomba stop`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The config file (`[drive]` gives the port and the wheels' motor ports). If it
    /// cannot be read, the default ports are stopped and it says so.
    #[arg(long, short, default_value = "config.toml")]
    pub config: PathBuf,
    /// The MegaPi's serial port (default `[drive] serial_path`).
    #[arg(long)]
    pub port: Option<PathBuf>,
}

/// Run `roomba stop`.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let mut drive = match Config::load(&args.config) {
        Ok(cfg) => cfg.drive,
        Err(e) => {
            eprintln!("warning: {e}; stopping the default [drive] ports");
            DriveParams::default()
        }
    };
    if let Some(p) = &args.port {
        drive.serial_path = p.clone();
    }
    let map = PortMap::new(&drive);
    let bytes = stop_bytes(&map);
    let mut link = SerialConnector::new(&drive.serial_path, drive.baud)
        .connect()
        .context("cannot stop the wheels")?;
    // At once (a board that does not reboot on open stops now), and again after a
    // reboot banner (one that does reboots stopped, and this makes sure).
    link.send(&bytes)
        .with_context(|| format!("writing to {}", drive.serial_path.display()))?;
    let started = Instant::now();
    // A board that reboots on open prints its banner first (within banner_timeout).
    let mut deadline = drive.banner_timeout.max(ACK_WAIT);
    let (mut acks, mut banner) = (0u64, None::<String>);
    let mut replies = ReplyDecoder::new();
    let mut buf = [0u8; 256];
    while started.elapsed().as_secs_f64() < deadline && acks < STOP_FRAMES {
        let n = link
            .poll_read(&mut buf)
            .with_context(|| format!("reading from {}", drive.serial_path.display()))?;
        if n == 0 {
            std::thread::sleep(POLL);
            continue;
        }
        for r in replies.push(&buf[..n]) {
            match r {
                Reply::Ack => acks += 1,
                Reply::Banner(v) => {
                    banner = Some(v);
                    link.send(&bytes)
                        .with_context(|| format!("writing to {}", drive.serial_path.display()))?;
                    // The first send went into the boot: count the new one's acks.
                    acks = 0;
                    deadline = started.elapsed().as_secs_f64() + ACK_WAIT;
                }
                Reply::Value { .. } | Reply::Line(_) => {}
            }
        }
    }
    let ports: Vec<String> = drive.ports.iter().map(u8::to_string).collect();
    println!(
        "sent to {}: a zero run on ports {} (FL, FR, BL, BR) and a reset",
        drive.serial_path.display(),
        ports.join(", ")
    );
    if let Some(v) = &banner {
        println!("the board rebooted on open (Version: {v}); sent the stop again");
    }
    if acks >= STOP_FRAMES {
        println!("the board acknowledged all {STOP_FRAMES} frames: wheels stopped");
        Ok(ExitCode::SUCCESS)
    } else {
        println!(
            "the board acknowledged {acks} of {STOP_FRAMES} frames within {deadline:.1} s: \
             check its power and the cable, or switch the robot off"
        );
        Ok(ExitCode::FAILURE)
    }
}

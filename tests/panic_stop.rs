//! The panic hook stops the motors: a panic anywhere in the process writes stop frames
//! through the driver's second handle on the port, before the previous hook runs.
//! (Its own test binary: a panic hook is process-wide.)

use roomba::drive::megapi::{encode_banner, Decoder, Frame};
use roomba::drive::DriveParams;
use roomba::hw::serial::{install_panic_stop, MotorDriver, SerialConnector, TickOutcome};
use roomba::msg::WheelPwm;
use serialport::{SerialPort, TTYPort};
use std::io::{Read, Write};
use std::path::PathBuf;
use std::time::Duration;

/// Bounded polling for the banner to cross the pty: 200 x 5 ms.
const POLL_TRIES: usize = 200;
const POLL_STEP: Duration = Duration::from_millis(5);

#[test]
fn panic_hook_sends_stop_frames() {
    let (mut master, slave) = TTYPort::pair().expect("pty pair");
    master.set_timeout(Duration::from_secs(2)).unwrap();
    let p = DriveParams::default();
    let path = PathBuf::from(slave.name().unwrap());
    let mut d = MotorDriver::new(&p, SerialConnector::new(&path, p.baud));
    assert_eq!(d.tick(0.0), TickOutcome::AwaitingBanner);
    master.write_all(&encode_banner("1")).unwrap();
    let mut t = 0.0;
    for _ in 0..POLL_TRIES {
        t += p.period();
        if d.tick(t) != TickOutcome::AwaitingBanner {
            break;
        }
        std::thread::sleep(POLL_STEP);
    }
    assert!(d.is_running());
    d.command(t, WheelPwm([200; 4]));
    d.tick(t + p.period());
    let mut dec = Decoder::new();
    let mut buf = [0u8; 256];
    let mut got = Vec::new();
    while got.len() < 9 {
        let n = master.read(&mut buf).unwrap();
        got.extend(dec.push(&buf[..n]));
    }

    install_panic_stop(d.stop_handle());
    let r = std::panic::catch_unwind(|| panic!("simulated crash in another stage"));
    assert!(r.is_err());
    let mut stop = Vec::new();
    while stop.len() < 5 {
        let n = master.read(&mut buf).unwrap();
        stop.extend(dec.push(&buf[..n]));
    }
    assert!(stop[..4]
        .iter()
        .all(|f| matches!(f, Frame::MotorRun { speed: 0, .. })));
    assert_eq!(stop[4], Frame::Reset);
    drop(slave);
}

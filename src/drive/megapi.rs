//! The Makeblock MegaPi serial protocol: encoders for the host's commands, a streaming
//! [`Decoder`] for host→board frames (used by the simulator's virtual MegaPi) and a
//! streaming [`ReplyDecoder`] for board→host bytes (acks, value replies, the
//! `Version:` banner; used by the real serial driver). Pure byte logic, no I/O.
//!
//! Wire format (DESIGN.md): `FF 55 len idx action device port data…`, `len` = number of
//! bytes after itself, integers little-endian. The board answers a RUN or RESET with
//! `FF 55 0D 0A`, a GET with `FF 55 idx type value… 0D 0A`, and prints
//! `Version: …\r\n` when it boots. The protocol has no checksum, so the decoders resync
//! on the next `FF 55` after anything they cannot parse and count what they skipped.

/// The two bytes that start every frame in both directions.
pub const HEADER: [u8; 2] = [0xFF, 0x55];

/// The board's acknowledgement of a RUN or RESET command (`FF 55` + CR LF).
pub const ACK: [u8; 4] = [0xFF, 0x55, 0x0D, 0x0A];

/// Line terminator the firmware's `println` writes.
pub const CRLF: [u8; 2] = [0x0D, 0x0A];

/// Action byte: read a sensor value (the board replies with a value frame).
pub const ACTION_GET: u8 = 0x01;
/// Action byte: run a device (motor speed, …).
pub const ACTION_RUN: u8 = 0x02;
/// Action byte: reset, which stops every motor.
pub const ACTION_RESET: u8 = 0x04;
/// Action byte: start (the firmware treats it like reset and acks).
pub const ACTION_START: u8 = 0x05;

/// Device byte of a plain DC motor on a MegaPi port.
pub const DEVICE_DC_MOTOR: u8 = 0x0A;
/// Device byte of an encoder motor driven by the board's PID (MegaPi encoder slots).
pub const DEVICE_ENCODER_PID_MOTOR: u8 = 0x3E;
/// Sub-command of [`DEVICE_ENCODER_PID_MOTOR`]: run at a speed (RPM).
pub const ENCODER_SUBCMD_SPEED: u8 = 0x02;

/// Largest PWM magnitude the firmware accepts for a DC motor.
pub const MAX_SPEED: i16 = 255;

/// Largest `len` byte a real frame can carry: the firmware's receive buffer is 52 bytes
/// including `FF 55 len`, so anything longer is garbage that happened to follow `FF 55`
/// and must not make the decoder swallow the frames behind it.
pub const MAX_FRAME_LEN: u8 = 49;

/// Smallest `len`: every frame carries at least `idx` and `action`.
pub const MIN_FRAME_LEN: u8 = 2;

/// Longest text line the reply decoder buffers before dropping it as garbage (the
/// banner is about 20 bytes; a runaway stream without newlines must not grow memory).
pub const MAX_LINE_LEN: usize = 128;

/// The banner's prefix, printed by the firmware's `setup()` after every reset.
pub const BANNER_PREFIX: &str = "Version:";

/// Clamp a signed speed to the firmware's ±255 range.
pub fn clamp_speed(speed: i32) -> i16 {
    // Lossless: the clamp bounds fit an i16.
    speed.clamp(-i32::from(MAX_SPEED), i32::from(MAX_SPEED)) as i16
}

/// `FF 55 06 idx 02 0A port lo hi`: run the DC motor on `port` at `speed` PWM
/// (clamped to ±255; sign is the firmware's direction).
pub fn encode_motor_run(idx: u8, port: u8, speed: i16) -> [u8; 9] {
    let [lo, hi] = clamp_speed(i32::from(speed)).to_le_bytes();
    [
        HEADER[0],
        HEADER[1],
        0x06,
        idx,
        ACTION_RUN,
        DEVICE_DC_MOTOR,
        port,
        lo,
        hi,
    ]
}

/// `FF 55 07 idx 02 3E 02 slot lo hi`: run the encoder motor in `slot` at `rpm`
/// (the board's own speed PID; for boards with encoder motors).
pub fn encode_encoder_motor_speed(idx: u8, slot: u8, rpm: i16) -> [u8; 10] {
    let [lo, hi] = rpm.to_le_bytes();
    [
        HEADER[0],
        HEADER[1],
        0x07,
        idx,
        ACTION_RUN,
        DEVICE_ENCODER_PID_MOTOR,
        ENCODER_SUBCMD_SPEED,
        slot,
        lo,
        hi,
    ]
}

/// `FF 55 02 00 04`: reset, which stops all motors.
pub fn encode_reset() -> [u8; 5] {
    [HEADER[0], HEADER[1], 0x02, 0x00, ACTION_RESET]
}

/// The banner bytes a board prints at boot, `Version: <version>\r\n` (for the
/// simulator's virtual board).
pub fn encode_banner(version: &str) -> Vec<u8> {
    let mut out = format!("{BANNER_PREFIX} {version}").into_bytes();
    out.extend_from_slice(&CRLF);
    out
}

/// The version in a banner line (`Version: 0e.01.018` → `0e.01.018`), or `None` if the
/// line is not a banner. Leading garbage before `Version:` (boot noise) is tolerated.
pub fn parse_banner(line: &str) -> Option<&str> {
    let at = line.find(BANNER_PREFIX)?;
    let version = line[at + BANNER_PREFIX.len()..].trim();
    if version.is_empty() {
        None
    } else {
        Some(version)
    }
}

/// One host→board command, as the board's firmware would understand it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Frame {
    /// Run the DC motor on `port` at `speed` PWM (the value as sent; the board clamps).
    MotorRun {
        /// MegaPi port number (1-4 for the on-board drivers, 9-12 on some wirings).
        port: u8,
        /// Signed PWM.
        speed: i16,
    },
    /// Run the encoder motor in `slot` at `rpm` under the board's PID.
    EncoderMotorSpeed {
        /// Encoder slot (1-4).
        slot: u8,
        /// Signed speed, RPM.
        rpm: i16,
    },
    /// Reset (or start): stop every motor.
    Reset,
    /// A well-delimited frame this decoder does not interpret (a GET, another device, or
    /// a known device with the wrong payload length); kept so a caller can log it.
    Other {
        /// The `idx` byte.
        idx: u8,
        /// The `action` byte.
        action: u8,
        /// Everything after `action`.
        payload: Vec<u8>,
    },
}

impl Frame {
    /// The bytes of this frame (index 0), so tests and the simulator can round-trip.
    pub fn encode(&self) -> Vec<u8> {
        match self {
            Frame::MotorRun { port, speed } => encode_motor_run(0, *port, *speed).to_vec(),
            Frame::EncoderMotorSpeed { slot, rpm } => {
                encode_encoder_motor_speed(0, *slot, *rpm).to_vec()
            }
            Frame::Reset => encode_reset().to_vec(),
            Frame::Other {
                idx,
                action,
                payload,
            } => {
                let len = u8::try_from(payload.len() + 2).unwrap_or(u8::MAX);
                let mut out = vec![HEADER[0], HEADER[1], len, *idx, *action];
                out.extend_from_slice(payload);
                out
            }
        }
    }

    /// Interpret a frame body (`idx action rest…`, i.e. the `len` bytes after `len`).
    fn from_body(body: &[u8]) -> (Frame, bool) {
        let (idx, action, rest) = match body {
            [idx, action, rest @ ..] => (*idx, *action, rest),
            // Unreachable with MIN_FRAME_LEN = 2, but never panic on input.
            _ => {
                return (
                    Frame::Other {
                        idx: 0,
                        action: 0,
                        payload: body.to_vec(),
                    },
                    false,
                )
            }
        };
        let other = |ok| {
            (
                Frame::Other {
                    idx,
                    action,
                    payload: rest.to_vec(),
                },
                ok,
            )
        };
        match (action, rest) {
            (ACTION_RUN, [DEVICE_DC_MOTOR, port, lo, hi]) => (
                Frame::MotorRun {
                    port: *port,
                    speed: i16::from_le_bytes([*lo, *hi]),
                },
                true,
            ),
            (ACTION_RUN, [DEVICE_DC_MOTOR, ..]) => other(false),
            (ACTION_RUN, [DEVICE_ENCODER_PID_MOTOR, ENCODER_SUBCMD_SPEED, slot, lo, hi]) => (
                Frame::EncoderMotorSpeed {
                    slot: *slot,
                    rpm: i16::from_le_bytes([*lo, *hi]),
                },
                true,
            ),
            (ACTION_RESET | ACTION_START, []) => (Frame::Reset, true),
            (ACTION_RESET | ACTION_START, _) => other(false),
            _ => other(true),
        }
    }
}

/// What a decoder has thrown away, for logs and fault counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecodeStats {
    /// Bytes skipped while looking for a header (noise, a torn frame, a bad `len`).
    pub skipped_bytes: u64,
    /// Frames whose header and length were fine but whose payload did not fit their
    /// device (e.g. a motor run of the wrong length); yielded as [`Frame::Other`].
    pub malformed: u64,
    /// Frames decoded.
    pub frames: u64,
}

/// Streaming host→board decoder: feed whatever bytes arrive, get whole frames. Bytes
/// before a header are skipped; a `len` outside `[MIN_FRAME_LEN, MAX_FRAME_LEN]`
/// drops that header and resyncs on the next `FF 55`; a partial frame waits for more.
#[derive(Debug, Default, Clone)]
pub struct Decoder {
    /// Bytes received but not yet consumed (at most one partial frame once drained).
    buf: Vec<u8>,
    /// Running counts.
    stats: DecodeStats,
}

impl Decoder {
    /// An empty decoder.
    pub fn new() -> Self {
        Self::default()
    }

    /// Append `bytes` and return every frame now complete, in order.
    pub fn push(&mut self, bytes: &[u8]) -> impl Iterator<Item = Frame> {
        self.buf.extend_from_slice(bytes);
        let mut out = Vec::new();
        while let Some(frame) = self.next_frame() {
            out.push(frame);
        }
        out.into_iter()
    }

    /// What has been skipped or decoded so far.
    pub fn stats(&self) -> DecodeStats {
        self.stats
    }

    /// Bytes held waiting for the rest of a frame.
    pub fn pending(&self) -> usize {
        self.buf.len()
    }

    fn next_frame(&mut self) -> Option<Frame> {
        loop {
            let skipped = sync_to_header(&mut self.buf);
            self.stats.skipped_bytes += skipped as u64;
            if self.buf.len() < 3 {
                return None;
            }
            let len = self.buf[2];
            if !(MIN_FRAME_LEN..=MAX_FRAME_LEN).contains(&len) {
                // Not a real frame: drop this header's first byte and resync.
                self.buf.drain(..1);
                self.stats.skipped_bytes += 1;
                continue;
            }
            let total = 3 + usize::from(len);
            if self.buf.len() < total {
                return None;
            }
            let (frame, well_formed) = Frame::from_body(&self.buf[3..total]);
            self.buf.drain(..total);
            self.stats.frames += 1;
            if !well_formed {
                self.stats.malformed += 1;
            }
            return Some(frame);
        }
    }
}

/// Drop bytes up to the first `FF 55` (keeping a trailing `FF` that may start one);
/// returns how many were dropped.
fn sync_to_header(buf: &mut Vec<u8>) -> usize {
    let at = buf
        .windows(2)
        .position(|w| w == HEADER)
        .unwrap_or_else(|| match buf.last() {
            Some(&b) if b == HEADER[0] => buf.len() - 1,
            _ => buf.len(),
        });
    buf.drain(..at);
    at
}

/// A value carried by a GET reply; the type byte says which.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// Type 1.
    Byte(u8),
    /// Type 2 (and 5: `double` is 4 bytes on the AVR).
    Float(f32),
    /// Type 3.
    Short(i16),
    /// Type 4: length-prefixed text.
    Text(String),
    /// Type 6.
    Long(i32),
}

/// Type bytes of GET replies.
const TYPE_BYTE: u8 = 1;
const TYPE_FLOAT: u8 = 2;
const TYPE_SHORT: u8 = 3;
const TYPE_STRING: u8 = 4;
const TYPE_DOUBLE: u8 = 5;
const TYPE_LONG: u8 = 6;

/// One thing the board said.
#[derive(Debug, Clone, PartialEq)]
pub enum Reply {
    /// `FF 55 0D 0A`: a RUN or RESET was accepted.
    Ack,
    /// `FF 55 idx type value 0D 0A`: the answer to a GET.
    Value {
        /// The `idx` of the GET it answers.
        idx: u8,
        /// The value.
        value: Value,
    },
    /// The boot banner, `Version: …`; the board has (re)started.
    Banner(String),
    /// Any other text line (debug prints), without its line ending.
    Line(String),
}

/// Streaming board→host decoder. Text lines and `FF 55` frames interleave on the wire;
/// an unparseable frame drops its header and resyncs, an over-long line is dropped.
#[derive(Debug, Default, Clone)]
pub struct ReplyDecoder {
    /// Bytes received but not yet consumed.
    buf: Vec<u8>,
    /// Bytes thrown away (bad frames, over-long lines).
    skipped: u64,
}

/// Outcome of looking at the front of the reply buffer.
enum Step {
    /// A reply, consuming this many bytes.
    Got(Reply, usize),
    /// Drop this many bytes as garbage.
    Skip(usize),
    /// Wait for more bytes.
    More,
}

impl ReplyDecoder {
    /// An empty decoder.
    pub fn new() -> Self {
        Self::default()
    }

    /// Append `bytes` and return every reply now complete, in order.
    pub fn push(&mut self, bytes: &[u8]) -> impl Iterator<Item = Reply> {
        self.buf.extend_from_slice(bytes);
        let mut out = Vec::new();
        loop {
            match self.step() {
                Step::Got(reply, n) => {
                    self.buf.drain(..n);
                    out.push(reply);
                }
                Step::Skip(n) => {
                    self.buf.drain(..n);
                    self.skipped += n as u64;
                }
                Step::More => break,
            }
        }
        out.into_iter()
    }

    /// Bytes thrown away so far.
    pub fn skipped_bytes(&self) -> u64 {
        self.skipped
    }

    fn step(&self) -> Step {
        let b = &self.buf;
        if b.is_empty() {
            return Step::More;
        }
        if b[0] == HEADER[0] {
            if b.len() < 2 {
                return Step::More;
            }
            if b[1] == HEADER[1] {
                return Self::frame(b);
            }
        }
        Self::line(b)
    }

    /// A frame at the front of `b` (which starts with `FF 55`).
    fn frame(b: &[u8]) -> Step {
        if b.len() < 4 {
            return Step::More;
        }
        if b[2..4] == CRLF {
            return Step::Got(Reply::Ack, 4);
        }
        let idx = b[2];
        let ty = b[3];
        let body = &b[4..];
        let (value, used) = match ty {
            TYPE_BYTE => match body {
                [v, ..] => (Value::Byte(*v), 1),
                _ => return Step::More,
            },
            TYPE_FLOAT | TYPE_DOUBLE => match body {
                [a, b1, c, d, ..] => (Value::Float(f32::from_le_bytes([*a, *b1, *c, *d])), 4),
                _ => return Step::More,
            },
            TYPE_SHORT => match body {
                [a, b1, ..] => (Value::Short(i16::from_le_bytes([*a, *b1])), 2),
                _ => return Step::More,
            },
            TYPE_LONG => match body {
                [a, b1, c, d, ..] => (Value::Long(i32::from_le_bytes([*a, *b1, *c, *d])), 4),
                _ => return Step::More,
            },
            TYPE_STRING => match body {
                [n, rest @ ..] => {
                    let n = usize::from(*n);
                    if rest.len() < n {
                        return Step::More;
                    }
                    (
                        Value::Text(String::from_utf8_lossy(&rest[..n]).into_owned()),
                        1 + n,
                    )
                }
                _ => return Step::More,
            },
            // Unknown type: not a frame we can delimit; drop the header byte.
            _ => return Step::Skip(1),
        };
        let end = 4 + used;
        match b.get(end..end + 2) {
            None => Step::More,
            Some(t) if t == CRLF => Step::Got(Reply::Value { idx, value }, end + 2),
            Some(_) => Step::Skip(1),
        }
    }

    /// A text line at the front of `b`.
    fn line(b: &[u8]) -> Step {
        // A header inside the pending text means the text was a torn line: emit what
        // came before it as garbage so the frame is not swallowed.
        let header_at = b
            .windows(2)
            .skip(1)
            .position(|w| w == HEADER)
            .map(|p| p + 1);
        let nl_at = b.iter().position(|&c| c == b'\n');
        match (nl_at, header_at) {
            (Some(nl), h) if h.is_none_or(|h| nl < h) => {
                let text = String::from_utf8_lossy(&b[..nl]);
                let text = text.trim_end_matches('\r').trim();
                let reply = match parse_banner(text) {
                    Some(v) => Reply::Banner(v.to_string()),
                    None => Reply::Line(text.to_string()),
                };
                Step::Got(reply, nl + 1)
            }
            (_, Some(h)) => Step::Skip(h),
            (None, None) if b.len() > MAX_LINE_LEN => Step::Skip(b.len()),
            (None, None) => Step::More,
            // Covered by the first arm's guard failing only when a header precedes.
            (Some(_), None) => Step::More,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn motor_run_matches_design() {
        // DESIGN.md: FF 55 06 00 02 0A <port> <speed lo> <speed hi>.
        assert_eq!(
            encode_motor_run(0, 2, 100),
            [0xFF, 0x55, 0x06, 0x00, 0x02, 0x0A, 0x02, 0x64, 0x00]
        );
        assert_eq!(
            encode_motor_run(0, 11, -100),
            [0xFF, 0x55, 0x06, 0x00, 0x02, 0x0A, 0x0B, 0x9C, 0xFF]
        );
        // Clamped to ±255.
        assert_eq!(encode_motor_run(3, 10, 1000)[7..], [0xFF, 0x00]);
        assert_eq!(encode_motor_run(3, 10, i16::MIN)[7..], [0x01, 0xFF]);
        assert_eq!(encode_motor_run(3, 10, 0)[3], 3);
    }

    #[test]
    fn reset_and_ack_bytes() {
        assert_eq!(encode_reset(), [0xFF, 0x55, 0x02, 0x00, 0x04]);
        assert_eq!(ACK, [0xFF, 0x55, 0x0D, 0x0A]);
    }

    #[test]
    fn decoder_skips_garbage_and_waits_for_partials() {
        let mut d = Decoder::new();
        let mut bytes = vec![0x00, 0xFF, 0x13, 0x55];
        bytes.extend_from_slice(&encode_motor_run(0, 2, -7));
        let (a, b) = bytes.split_at(7);
        assert_eq!(d.push(a).count(), 0);
        let frames: Vec<_> = d.push(b).collect();
        assert_eq!(frames, vec![Frame::MotorRun { port: 2, speed: -7 }]);
        assert_eq!(d.stats().skipped_bytes, 4);
        assert_eq!(d.pending(), 0);
    }

    #[test]
    fn decoder_rejects_bad_lengths() {
        let mut d = Decoder::new();
        // len 0xF0 is impossible: resync finds the real frame right behind it.
        let mut bytes = vec![0xFF, 0x55, 0xF0];
        bytes.extend_from_slice(&encode_reset());
        let frames: Vec<_> = d.push(&bytes).collect();
        assert_eq!(frames, vec![Frame::Reset]);
        // len 1 (no action byte) likewise.
        let mut bytes = vec![0xFF, 0x55, 0x01];
        bytes.extend_from_slice(&encode_motor_run(0, 3, 5));
        let frames: Vec<_> = d.push(&bytes).collect();
        assert_eq!(frames, vec![Frame::MotorRun { port: 3, speed: 5 }]);
    }

    #[test]
    fn wrong_payload_is_other_and_counted() {
        let mut d = Decoder::new();
        let frames: Vec<_> = d
            .push(&[0xFF, 0x55, 0x05, 0x01, 0x02, 0x0A, 0x02, 0x10])
            .collect();
        assert_eq!(
            frames,
            vec![Frame::Other {
                idx: 1,
                action: 2,
                payload: vec![0x0A, 0x02, 0x10]
            }]
        );
        assert_eq!(d.stats().malformed, 1);
    }

    #[test]
    fn replies_ack_banner_value() {
        let mut r = ReplyDecoder::new();
        let mut bytes = encode_banner("0e.01.018");
        bytes.extend_from_slice(&ACK);
        bytes.extend_from_slice(&[0xFF, 0x55, 0x07, 0x03, 0x2C, 0x01, 0x0D, 0x0A]);
        bytes.extend_from_slice(b"hello\r\n");
        let mut got = Vec::new();
        for chunk in bytes.chunks(3) {
            got.extend(r.push(chunk));
        }
        assert_eq!(
            got,
            vec![
                Reply::Banner("0e.01.018".into()),
                Reply::Ack,
                Reply::Value {
                    idx: 7,
                    value: Value::Short(300)
                },
                Reply::Line("hello".into()),
            ]
        );
    }

    #[test]
    fn torn_line_does_not_swallow_ack() {
        let mut r = ReplyDecoder::new();
        let mut bytes = b"garb".to_vec();
        bytes.extend_from_slice(&ACK);
        let got: Vec<_> = r.push(&bytes).collect();
        assert_eq!(got, vec![Reply::Ack]);
        assert_eq!(r.skipped_bytes(), 4);
    }

    #[test]
    fn banner_parse() {
        assert_eq!(parse_banner("Version: 0e.01.018"), Some("0e.01.018"));
        assert_eq!(parse_banner("\u{0}xVersion:1.2"), Some("1.2"));
        assert_eq!(parse_banner("Version:"), None);
        assert_eq!(parse_banner("hello"), None);
    }
}

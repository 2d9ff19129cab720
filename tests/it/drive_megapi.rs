//! Byte-exact MegaPi frames and property tests of the streaming decoders.

use proptest::prelude::*;
use roomba::drive::megapi::{
    encode_banner, encode_encoder_motor_speed, encode_motor_run, encode_reset, Decoder, Frame,
    Reply, ReplyDecoder, ACK,
};

#[test]
fn frames_are_byte_exact_against_design() {
    // DESIGN.md: DC motor run `FF 55 06 00 02 0A <port> <lo> <hi>`, int16 LE clamped ±255.
    assert_eq!(
        encode_motor_run(0, 10, 255),
        [0xFF, 0x55, 0x06, 0x00, 0x02, 0x0A, 0x0A, 0xFF, 0x00]
    );
    assert_eq!(
        encode_motor_run(0, 3, -255),
        [0xFF, 0x55, 0x06, 0x00, 0x02, 0x0A, 0x03, 0x01, 0xFF]
    );
    assert_eq!(
        encode_motor_run(0, 11, 300),
        encode_motor_run(0, 11, 255),
        "clamped"
    );
    assert_eq!(encode_reset(), [0xFF, 0x55, 0x02, 0x00, 0x04]);
    assert_eq!(
        encode_encoder_motor_speed(0, 1, -60),
        [0xFF, 0x55, 0x07, 0x00, 0x02, 0x3E, 0x02, 0x01, 0xC4, 0xFF]
    );
    assert_eq!(ACK, [0xFF, 0x55, 0x0D, 0x0A]);
    assert_eq!(
        encode_banner("0e.01.018"),
        b"Version: 0e.01.018\r\n".to_vec()
    );
}

fn frame_strategy() -> impl Strategy<Value = Frame> {
    prop_oneof![
        (any::<u8>(), -255i16..=255).prop_map(|(port, speed)| Frame::MotorRun { port, speed }),
        (any::<u8>(), any::<i16>()).prop_map(|(slot, rpm)| Frame::EncoderMotorSpeed { slot, rpm }),
        Just(Frame::Reset),
    ]
}

/// Garbage that cannot contain a header (no 0xFF byte at all).
fn noise() -> impl Strategy<Value = Vec<u8>> {
    proptest::collection::vec(0u8..0xFF, 0..6)
}

proptest! {
    #[test]
    fn decoder_recovers_every_frame(
        items in proptest::collection::vec((noise(), frame_strategy()), 0..20),
        split in 1usize..11,
    ) {
        let mut bytes = Vec::new();
        for (junk, f) in &items {
            bytes.extend_from_slice(junk);
            bytes.extend_from_slice(&f.encode());
        }
        let mut d = Decoder::new();
        let mut got = Vec::new();
        for chunk in bytes.chunks(split) {
            got.extend(d.push(chunk));
        }
        let want: Vec<Frame> = items.into_iter().map(|(_, f)| f).collect();
        prop_assert_eq!(got, want);
        prop_assert_eq!(d.pending(), 0);
    }

    #[test]
    fn decoder_never_panics_and_stays_bounded(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
        let mut d = Decoder::new();
        for chunk in bytes.chunks(7) {
            let _ = d.push(chunk).count();
            // At most one partial frame (header + len + MAX_FRAME_LEN) is held.
            prop_assert!(d.pending() <= 3 + 49);
        }
        let mut r = ReplyDecoder::new();
        for chunk in bytes.chunks(5) {
            let _ = r.push(chunk).count();
        }
    }

    #[test]
    fn reply_decoder_finds_acks_between_lines(
        lines in proptest::collection::vec("[a-z ]{0,20}", 0..8),
    ) {
        let mut bytes = encode_banner("1.0");
        for l in &lines {
            bytes.extend_from_slice(l.as_bytes());
            bytes.extend_from_slice(b"\r\n");
            bytes.extend_from_slice(&ACK);
        }
        let mut r = ReplyDecoder::new();
        let got: Vec<Reply> = bytes.chunks(3).flat_map(|c| r.push(c).collect::<Vec<_>>()).collect();
        let acks = got.iter().filter(|x| **x == Reply::Ack).count();
        prop_assert_eq!(acks, lines.len());
        prop_assert_eq!(&got[0], &Reply::Banner("1.0".into()));
    }
}

//! Fuzz target: the MegaPi byte decoders, both directions — the host-to-board frame
//! decoder (the virtual board's parser, as the firmware parses) and the board-to-host
//! reply decoder (the driver's) — fed in chunks split where the first byte says. The
//! frame decoder's pending buffer must stay within one maximal frame.
#![no_main]

use libfuzzer_sys::fuzz_target;
use roomba::drive::megapi::{Decoder, ReplyDecoder, MAX_FRAME_LEN};

fuzz_target!(|data: &[u8]| {
    let Some((&split, rest)) = data.split_first() else {
        return;
    };
    let chunk = usize::from(split).max(1);
    let mut frames = Decoder::new();
    let mut replies = ReplyDecoder::new();
    for c in rest.chunks(chunk) {
        let _ = frames.push(c).count();
        assert!(frames.pending() <= 3 + usize::from(MAX_FRAME_LEN));
        let _ = replies.push(c).count();
    }
});

//! Fuzz target: `Config::parse` (TOML, then every section's validation) on any text.
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    let _ = roomba::config::Config::parse(&text, Path::new("fuzz/config.toml"));
});

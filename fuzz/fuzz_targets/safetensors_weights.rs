//! Any bytes through the weights loader: a refusal is fine, a panic, an abort or an
//! allocation beyond the file's size (libFuzzer's -rss_limit_mb / -malloc_limit_mb)
//! is a bug. The header's JSON also goes through the config parser on its own, which
//! reaches `Config::from_json` with inputs the loader would refuse earlier.
#![no_main]

use libfuzzer_sys::fuzz_target;
use s2smvs_network::{Config, Weights};

fuzz_target!(|data: &[u8]| {
    let _ = Weights::from_bytes(data, "fuzz.safetensors");
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = Config::from_json(text);
    }
});

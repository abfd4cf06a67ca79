//! The image header checks (format, size, decode limits) on arbitrary bytes, and the
//! decoder behind them for images whose header passes.
#![no_main]

use libfuzzer_sys::fuzz_target;
use s2smvs_input::{decode_image, image_header_size};
use std::path::Path;

/// Headers within the limits may still declare 120 megapixels; decoding those is
/// bounded but takes seconds, so only small images are decoded here.
const MAX_FUZZ_PIXELS: u64 = 1 << 20;

fuzz_target!(|data: &[u8]| {
    let path = Path::new("fuzz.img");
    match image_header_size(path, data) {
        Ok((w, h)) if u64::from(w) * u64::from(h) <= MAX_FUZZ_PIXELS => {
            if let Ok(image) = decode_image(path, data) {
                assert_eq!((image.width, image.height), (w, h), "the decoder disagrees with the header");
                assert_eq!(image.data.len(), 3 * w as usize * h as usize);
            }
        }
        Ok(_) => {}
        Err(e) => {
            let _ = e.to_string();
        }
    }
});

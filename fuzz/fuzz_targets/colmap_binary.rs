//! The COLMAP binary model parsers and the model checks after them, on arbitrary
//! bytes; every declared count must be checked before it sizes an allocation.
//!
//! An input is the three files of one model: a 4-byte header holds the lengths of
//! `cameras.bin` and `images.bin` (u16 little-endian each, cut to what is there) and
//! the rest is `points3D.bin`, so that mutations reach the cross-file checks
//! (unknown cameras, duplicate ids) as well as each parser.
#![no_main]

use libfuzzer_sys::fuzz_target;
use s2smvs_input::{parse_colmap, ColmapEncoding};
use std::path::Path;

/// The three files of an input (crates/input/tests/fuzz_regressions.rs splits alike).
fn split(data: &[u8]) -> [&[u8]; 3] {
    let Some((head, rest)) = data.split_first_chunk::<4>() else { return [data, &[], &[]] };
    let cameras_len = usize::from(u16::from_le_bytes([head[0], head[1]])).min(rest.len());
    let (cameras, rest) = rest.split_at(cameras_len);
    let images_len = usize::from(u16::from_le_bytes([head[2], head[3]])).min(rest.len());
    let (images, points) = rest.split_at(images_len);
    [cameras, images, points]
}

fuzz_target!(|data: &[u8]| {
    let [cameras, images, points] = split(data);
    if let Err(e) = parse_colmap(
        ColmapEncoding::Binary,
        Path::new("sparse"),
        cameras,
        images,
        points,
        Path::new("images"),
    ) {
        let _ = e.to_string();
    }
});

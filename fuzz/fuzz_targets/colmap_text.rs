//! The COLMAP text model parsers and the model checks after them, on arbitrary bytes.
//!
//! An input is the three files of one model: a 4-byte header holds the lengths of
//! `cameras.txt` and `images.txt` (u16 little-endian each, cut to what is there) and
//! the rest is `points3D.txt`, so that mutations reach the cross-file checks
//! (unknown cameras, duplicate ids) as well as each parser.
#![no_main]

use libfuzzer_sys::fuzz_target;
use s2smvs_input::{parse_colmap, ColmapEncoding};
use std::path::Path;

#[path = "../colmap_split.rs"]
mod colmap_split;
use colmap_split::split;

fuzz_target!(|data: &[u8]| {
    let [cameras, images, points] = split(data);
    if let Err(e) =
        parse_colmap(ColmapEncoding::Text, Path::new("sparse"), cameras, images, points, Path::new("images"))
    {
        let _ = e.to_string();
    }
});

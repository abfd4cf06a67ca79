//! The camera JSON reader on arbitrary bytes. Images without a width and height get
//! a fixed size instead of a header read: the fuzzer has no image files, and reading
//! paths it makes up could block (`/dev/stdin`).
#![no_main]

use libfuzzer_sys::fuzz_target;
use s2smvs_input::parse_camera_json;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    if let Err(e) = parse_camera_json(Path::new("cameras/cameras.json"), data, &|_| Ok((64, 48))) {
        let _ = e.to_string();
    }
});

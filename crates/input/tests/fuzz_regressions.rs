//! Replays every input kept in fuzz/regressions/<target>/ (inputs that once crashed a
//! cargo-fuzz target, or that reached code the seeds did not) through the entry point
//! of that target, the way the target calls it: each must give Ok or Err, never a
//! panic, and an Err must format.

use s2smvs_input::{decode_image, image_header_size, parse_camera_json, parse_colmap, ColmapEncoding};
use std::path::{Path, PathBuf};

#[path = "../../../fuzz/colmap_split.rs"]
mod colmap_split;
use colmap_split::split;

fn regressions(target: &str) -> Vec<(PathBuf, Vec<u8>)> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz/regressions").join(target);
    let mut files: Vec<(PathBuf, Vec<u8>)> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|entry| {
            let path = entry.unwrap().path();
            let bytes = std::fs::read(&path).unwrap();
            (path, bytes)
        })
        .collect();
    files.sort();
    assert!(!files.is_empty(), "{} holds no inputs", dir.display());
    files
}

fn colmap(target: &str, encoding: ColmapEncoding) {
    for (path, data) in regressions(target) {
        let [cameras, images, points] = split(&data);
        match parse_colmap(encoding, Path::new("sparse"), cameras, images, points, Path::new("images")) {
            Ok(scene) => println!("{}: ok, {} views", path.display(), scene.views.len()),
            Err(e) => println!("{}: {e}", path.display()),
        }
    }
}

#[test]
fn colmap_text_regressions() {
    colmap("colmap_text", ColmapEncoding::Text);
}

#[test]
fn colmap_binary_regressions() {
    colmap("colmap_binary", ColmapEncoding::Binary);
}

#[test]
fn camera_json_regressions() {
    for (path, data) in regressions("camera_json") {
        match parse_camera_json(Path::new("cameras/cameras.json"), &data, &|_| Ok((64, 48))) {
            Ok(scene) => println!("{}: ok, {} views", path.display(), scene.views.len()),
            Err(e) => println!("{}: {e}", path.display()),
        }
    }
}

/// As in fuzz/fuzz_targets/image_header.rs: only small images are decoded.
const MAX_FUZZ_PIXELS: u64 = 1 << 20;

#[test]
fn image_header_regressions() {
    for (path, data) in regressions("image_header") {
        match image_header_size(&path, &data) {
            Ok((w, h)) => {
                let small = u64::from(w) * u64::from(h) <= MAX_FUZZ_PIXELS;
                if let Some(Ok(image)) = small.then(|| decode_image(&path, &data)) {
                    assert_eq!((image.width, image.height), (w, h), "{}", path.display());
                }
                println!("{}: {w}x{h}", path.display());
            }
            Err(e) => println!("{}: {e}", path.display()),
        }
    }
}

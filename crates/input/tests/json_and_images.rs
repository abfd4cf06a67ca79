//! The camera JSON reader and image loading.

mod common;

use common::{png_declaring, TempDir};
use glam::{DMat3, DVec3};
use image::{ImageBuffer, Luma, LumaA, Rgb, Rgba};
use s2smvs_geometry::{Camera, Intrinsics};
use s2smvs_input::{
    decode_image, image_header_size, load_image, load_view_image, read_camera_json, InputError, InputView,
};
use std::path::Path;

fn write_json(dir: &Path, json: &str) -> std::path::PathBuf {
    let path = dir.join("cameras.json");
    std::fs::write(&path, json).unwrap();
    path
}

fn json_error(json: &str) -> String {
    let dir = TempDir::new("json-err");
    let path = write_json(dir.path(), json);
    let err = read_camera_json(&path).expect_err("the JSON should be refused");
    assert!(matches!(err, InputError::Json { .. }), "{err:?}");
    let msg = err.to_string();
    assert!(msg.contains("cameras.json"), "{msg}");
    msg
}

const K: &str = "[[500, 0, 320], [0, 510, 240], [0, 0, 1]]";
const I: &str = "[[1, 0, 0], [0, 1, 0], [0, 0, 1]]";

#[test]
fn the_json_file_gives_views_in_list_order_with_paths_resolved() {
    let dir = TempDir::new("json");
    std::fs::create_dir(dir.path().join("img")).unwrap();
    // No width/height for this one: the PNG header gives 6x4.
    ImageBuffer::<Rgb<u8>, _>::new(6, 4).save(dir.path().join("img/b.png")).unwrap();
    let absolute = dir.path().join("abs/a.png");
    let json = format!(
        r#"{{"images": [
            {{"path": "img/a.png", "K": {K}, "R": [[0, -1, 0], [1, 0, 0], [0, 0, 1]], "t": [1, 2, 3],
              "width": 640, "height": 480}},
            {{"path": "img/b.png", "K": {K}, "R": {I}, "t": [0, 0, 0]}},
            {{"path": {:?}, "K": {K}, "R": {I}, "t": [0, 0, 0], "width": 640, "height": 480}}
        ],
        "points": [[1, 2, 3], [4.5, 5, 6]]}}"#,
        absolute.display().to_string()
    );
    let path = write_json(dir.path(), &json);
    let scene = read_camera_json(&path).unwrap();

    assert_eq!(scene.views.len(), 3);
    let ids: Vec<u32> = scene.views.iter().map(|v| v.image_id).collect();
    assert_eq!(ids, [0, 1, 2]);
    assert_eq!(scene.views[0].image_path, dir.path().join("img/a.png"));
    assert_eq!(scene.views[2].image_path, absolute);
    let stems: Vec<&str> = scene.views.iter().map(|v| v.stem.as_str()).collect();
    // Both a.png collide on "a", so both take their paths (the absolute one without its root).
    assert_eq!(stems[..2], ["img__a", "b"]);
    assert!(stems[2].ends_with("__abs__a") && !stems[2].starts_with('_'), "{}", stems[2]);

    let cam = scene.views[0].camera;
    assert_eq!(cam.intrinsics, Intrinsics { fx: 500.0, fy: 510.0, cx: 320.0, cy: 240.0 });
    assert_eq!((cam.width, cam.height), (640, 480));
    // R is given as rows: the first row (0, -1, 0) makes x_cam = -Y.
    assert!((cam.rotation * DVec3::Y - DVec3::new(-1.0, 0.0, 0.0)).length() < 1e-12);
    assert_eq!(cam.translation, DVec3::new(1.0, 2.0, 3.0));
    assert_eq!((scene.views[1].camera.width, scene.views[1].camera.height), (6, 4));

    assert_eq!(scene.points.len(), 2);
    assert_eq!(scene.points[1].xyz, DVec3::new(4.5, 5.0, 6.0));
    assert!(scene.points[1].views.is_empty());
}

#[test]
fn json_errors_name_the_field() {
    let one = |image: &str| format!(r#"{{"images": [{image}]}}"#);
    let msg = json_error(&one(&format!(
        r#"{{"path": "a.png", "K": [[500, 1, 320], [0, 500, 240], [0, 0, 1]], "R": {I}, "t": [0, 0, 0], "width": 1, "height": 1}}"#
    )));
    assert!(msg.contains("images[0].K") && msg.contains("skew"), "{msg}");

    let msg = json_error(&format!(
        r#"{{"images": [{{"path": "a.png", "K": {K}, "R": {I}, "t": [0, 0, 0], "width": 1, "height": 1}},
                        {{"path": "b.png", "K": {K}, "R": {I}, "width": 1, "height": 1}}]}}"#
    ));
    assert!(msg.contains("images[1].t") && msg.contains("missing"), "{msg}");

    let msg = json_error(&one(&format!(
        r#"{{"path": "a.png", "K": {K}, "R": [[1, 0, 0], [0, 2, 0], [0, 0, 1]], "t": [0, 0, 0]}}"#
    )));
    assert!(msg.contains("images[0].R") && msg.contains("not a rotation"), "{msg}");

    let msg = json_error(&one(&format!(r#"{{"path": "a.png", "K": {K}, "R": {I}, "t": [0, "x", 0]}}"#)));
    assert!(msg.contains("images[0].t[1]"), "{msg}");

    let msg =
        json_error(&one(&format!(r#"{{"path": "a.png", "K": {K}, "R": {I}, "t": [0, 0, 0], "heigth": 4}}"#)));
    assert!(msg.contains("images[0]") && msg.contains("\"heigth\""), "{msg}");

    let msg =
        json_error(&one(&format!(r#"{{"path": "a.png", "K": {K}, "R": {I}, "t": [0, 0, 0], "width": 4}}"#)));
    assert!(msg.contains("together"), "{msg}");

    let msg = json_error(&one(&format!(r#"{{"path": "missing.png", "K": {K}, "R": {I}, "t": [0, 0, 0]}}"#)));
    assert!(msg.contains("images[0].path") && msg.contains("missing.png"), "{msg}");

    let msg = json_error(r#"{"images": [], "points": []}"#);
    assert!(msg.contains("images") && msg.contains("empty"), "{msg}");

    let msg = json_error(r#"{"images": [1, 2}"#);
    assert!(msg.contains("line 1") && msg.contains("not valid JSON"), "{msg}");

    let msg = json_error(&format!(
        r#"{{"images": [{{"path": "a.png", "K": {K}, "R": {I}, "t": [0, 0, 0], "width": 1, "height": 1}}], "points": [[1, 2]]}}"#
    ));
    assert!(msg.contains("points[0]") && msg.contains("3 entries"), "{msg}");
}

#[test]
fn rgb_and_grey_pngs_load_as_planar_rgb_in_unit_range() {
    let dir = TempDir::new("png");
    let rgb = dir.path().join("rgb.png");
    ImageBuffer::from_fn(3, 2, |x, y| Rgb([255u8, (x * 100) as u8, (y * 51) as u8])).save(&rgb).unwrap();
    let img = load_image(&rgb).unwrap();
    assert_eq!((img.width, img.height, img.data.len()), (3, 2, 18));
    assert!(img.channel(0).iter().all(|&v| v == 1.0));
    assert_eq!(img.channel(1), [0.0, 100.0 / 255.0, 200.0 / 255.0, 0.0, 100.0 / 255.0, 200.0 / 255.0]);
    assert_eq!(img.channel(2)[3], 51.0 / 255.0);

    let grey16 = dir.path().join("grey16.png");
    ImageBuffer::from_fn(2, 1, |x, _| Luma([[65535u16, 32768][x as usize]])).save(&grey16).unwrap();
    let img = load_image(&grey16).unwrap();
    for c in 0..3 {
        assert_eq!(img.channel(c), [1.0, 32768.0 / 65535.0]);
    }

    let grey_alpha = dir.path().join("ga.png");
    ImageBuffer::from_fn(1, 1, |_, _| LumaA([128u8, 0])).save(&grey_alpha).unwrap();
    assert_eq!(load_image(&grey_alpha).unwrap().data, [128.0 / 255.0; 3]);

    let rgba16 = dir.path().join("rgba16.png");
    ImageBuffer::from_fn(1, 1, |_, _| Rgba([0u16, 65535, 13107, 7])).save(&rgba16).unwrap();
    assert_eq!(load_image(&rgba16).unwrap().data, [0.0, 1.0, 0.2]);

    // The content decides the format, not the extension.
    let jpeg = dir.path().join("grey.png.jpg");
    ImageBuffer::from_fn(8, 8, |_, _| Rgb([100u8, 100, 100])).save(&jpeg).unwrap();
    let renamed = dir.path().join("actually_jpeg.png");
    std::fs::rename(&jpeg, &renamed).unwrap();
    let img = load_image(&renamed).unwrap();
    assert!(img.data.iter().all(|v| (v - 100.0 / 255.0).abs() < 3.0 / 255.0), "{:?}", &img.data[..4]);
}

fn view(path: &Path, width: u32, height: u32) -> InputView {
    let intrinsics = Intrinsics { fx: 10.0, fy: 10.0, cx: width as f64 / 2.0, cy: height as f64 / 2.0 };
    InputView {
        image_id: 1,
        name: "x.png".into(),
        stem: "x".into(),
        image_path: path.to_path_buf(),
        camera: Camera { intrinsics, rotation: DMat3::IDENTITY, translation: DVec3::ZERO, width, height },
    }
}

#[test]
fn a_view_image_of_the_wrong_size_is_refused_with_both_sizes() {
    let dir = TempDir::new("size");
    let path = dir.path().join("x.png");
    ImageBuffer::<Rgb<u8>, _>::new(2, 3).save(&path).unwrap();
    assert_eq!(load_view_image(&view(&path, 2, 3)).unwrap().data.len(), 18);
    let msg = load_view_image(&view(&path, 4, 5)).unwrap_err().to_string();
    assert!(msg.contains("x.png") && msg.contains("2x3") && msg.contains("4x5"), "{msg}");
    let msg = load_view_image(&view(&path, 3, 2)).unwrap_err().to_string();
    assert!(msg.contains("rotated"), "{msg}");
}

#[test]
fn broken_missing_or_oversized_images_are_errors_naming_the_file() {
    let dir = TempDir::new("bad-images");
    let garbage = dir.path().join("garbage.png");
    std::fs::write(&garbage, b"\x89PNG\r\n\x1a\nnot really").unwrap();
    let msg = load_image(&garbage).unwrap_err().to_string();
    assert!(msg.contains("garbage.png"), "{msg}");

    let missing = dir.path().join("missing.jpg");
    assert!(matches!(load_image(&missing), Err(InputError::Io { .. })));

    // A valid header claiming 20000 x 20000 RGB pixels (1.2 GB) and an empty IDAT:
    // refused from the header, naming the size it declares.
    let huge = dir.path().join("huge.png");
    // Without any IDAT the header is incomplete: still an error naming the file.
    std::fs::write(&huge, png_declaring(20000, 20000, false)).unwrap();
    assert!(load_image(&huge).unwrap_err().to_string().contains("huge.png"));
    let png = png_declaring(20000, 20000, true);
    std::fs::write(&huge, &png).unwrap();
    let err = load_image(&huge).unwrap_err();
    assert!(matches!(&err, InputError::BadImage { .. }), "{err:?}");
    let msg = err.to_string();
    assert!(
        msg.contains("huge.png") && msg.contains("20000x20000") && msg.contains("before decoding"),
        "{msg}"
    );
    assert_eq!(image_header_size(&huge, &png).unwrap_err().to_string(), msg);
}

#[test]
fn truncated_jpegs_and_pngs_are_refused() {
    let dir = TempDir::new("truncated");
    let img = ImageBuffer::from_fn(40, 30, |x, y| Rgb([(x * 6) as u8, (y * 8) as u8, 90u8]));
    let mut jpeg = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut jpeg), image::ImageFormat::Jpeg).unwrap();
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
    let path = dir.path().join("x.jpg");
    assert_eq!(decode_image(&path, &jpeg).unwrap().width, 40);
    assert_eq!(decode_image(&path, &png).unwrap().width, 40);
    // Every cut past the header (the size is readable) must still be refused: the
    // JPEG decoder alone would fill the missing scan with grey.
    let header =
        |bytes: &[u8]| (1..bytes.len()).find(|&n| image_header_size(&path, &bytes[..n]).is_ok()).unwrap();
    // A PNG cut in its last 20 bytes (IEND, the chunk CRC, zlib's Adler-32, which the
    // decoder does not check) may still hold every pixel.
    for (bytes, keep) in [(&jpeg, 1), (&png, 20)] {
        for len in header(bytes)..bytes.len() - keep {
            let err = decode_image(&path, &bytes[..len]).expect_err("a truncated image must be refused");
            assert!(err.to_string().contains("x.jpg"), "{err}");
        }
    }
    let msg = decode_image(&path, &jpeg[..jpeg.len() - 2]).unwrap_err().to_string();
    assert!(msg.contains("truncated"), "{msg}");
}

//! COLMAP models written here in both encodings and read back.

mod common;

use common::TempDir;
use glam::{DMat3, DVec3};
use s2smvs_input::{load_view_image, read_colmap, InputError, InputScene};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

#[derive(Clone)]
struct TestCamera {
    id: u32,
    model: &'static str,
    model_id: i32,
    width: u64,
    height: u64,
    params: Vec<f64>,
}

#[derive(Clone)]
struct TestImage {
    id: u32,
    q: [f64; 4],
    t: [f64; 3],
    camera_id: u32,
    name: String,
    points2d: Vec<(f64, f64, i64)>,
}

#[derive(Clone)]
struct TestPoint {
    id: u64,
    xyz: [f64; 3],
    rgb: [u8; 3],
    error: f64,
    track: Vec<(u32, u32)>,
}

#[derive(Clone)]
struct TestModel {
    cameras: Vec<TestCamera>,
    images: Vec<TestImage>,
    points: Vec<TestPoint>,
}

fn put<const N: usize>(out: &mut Vec<u8>, bytes: [u8; N]) {
    out.extend_from_slice(&bytes);
}

impl TestModel {
    /// The layout of COLMAP's reconstruction_io_binary.cc.
    fn write_binary(&self, dir: &Path) {
        let mut cameras = Vec::new();
        put(&mut cameras, (self.cameras.len() as u64).to_le_bytes());
        for c in &self.cameras {
            put(&mut cameras, c.id.to_le_bytes());
            put(&mut cameras, c.model_id.to_le_bytes());
            put(&mut cameras, c.width.to_le_bytes());
            put(&mut cameras, c.height.to_le_bytes());
            c.params.iter().for_each(|p| put(&mut cameras, p.to_le_bytes()));
        }
        let mut images = Vec::new();
        put(&mut images, (self.images.len() as u64).to_le_bytes());
        for i in &self.images {
            put(&mut images, i.id.to_le_bytes());
            i.q.iter().chain(&i.t).for_each(|v| put(&mut images, v.to_le_bytes()));
            put(&mut images, i.camera_id.to_le_bytes());
            images.extend_from_slice(i.name.as_bytes());
            images.push(0);
            put(&mut images, (i.points2d.len() as u64).to_le_bytes());
            for (x, y, id) in &i.points2d {
                put(&mut images, x.to_le_bytes());
                put(&mut images, y.to_le_bytes());
                put(&mut images, id.to_le_bytes());
            }
        }
        let mut points = Vec::new();
        put(&mut points, (self.points.len() as u64).to_le_bytes());
        for p in &self.points {
            put(&mut points, p.id.to_le_bytes());
            p.xyz.iter().for_each(|v| put(&mut points, v.to_le_bytes()));
            points.extend_from_slice(&p.rgb);
            put(&mut points, p.error.to_le_bytes());
            put(&mut points, (p.track.len() as u64).to_le_bytes());
            for (image, idx) in &p.track {
                put(&mut points, image.to_le_bytes());
                put(&mut points, idx.to_le_bytes());
            }
        }
        std::fs::write(dir.join("cameras.bin"), cameras).unwrap();
        std::fs::write(dir.join("images.bin"), images).unwrap();
        std::fs::write(dir.join("points3D.bin"), points).unwrap();
    }

    /// The layout of COLMAP's reconstruction_io_text.cc, with its comment headers.
    fn write_text(&self, dir: &Path) {
        let mut cameras = String::from("# Camera list with one line of data per camera:\n");
        writeln!(cameras, "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]").unwrap();
        writeln!(cameras, "# Number of cameras: {}", self.cameras.len()).unwrap();
        for c in &self.cameras {
            let params: Vec<String> = c.params.iter().map(|p| format!("{p:?}")).collect();
            writeln!(cameras, "{} {} {} {} {}", c.id, c.model, c.width, c.height, params.join(" ")).unwrap();
        }
        let mut images = String::from("# Image list with two lines of data per image:\n");
        writeln!(images, "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME").unwrap();
        writeln!(images, "#   POINTS2D[] as (X, Y, POINT3D_ID)").unwrap();
        for i in &self.images {
            let [qw, qx, qy, qz] = i.q;
            let [tx, ty, tz] = i.t;
            writeln!(
                images,
                "{} {qw:?} {qx:?} {qy:?} {qz:?} {tx:?} {ty:?} {tz:?} {} {}",
                i.id, i.camera_id, i.name
            )
            .unwrap();
            let pts: Vec<String> = i.points2d.iter().map(|(x, y, id)| format!("{x:?} {y:?} {id}")).collect();
            writeln!(images, "{}", pts.join(" ")).unwrap();
        }
        let mut points = String::from("# 3D point list with one line of data per point:\n");
        writeln!(points, "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)")
            .unwrap();
        for p in &self.points {
            let [x, y, z] = p.xyz;
            let [r, g, b] = p.rgb;
            let track: Vec<String> = p.track.iter().map(|(i, k)| format!("{i} {k}")).collect();
            writeln!(points, "{} {x:?} {y:?} {z:?} {r} {g} {b} {:?} {}", p.id, p.error, track.join(" "))
                .unwrap();
        }
        std::fs::write(dir.join("cameras.txt"), cameras).unwrap();
        std::fs::write(dir.join("images.txt"), images).unwrap();
        std::fs::write(dir.join("points3D.txt"), points).unwrap();
    }
}

/// Two cameras, three images (ids out of order, two sharing a file name, one without
/// keypoints, one with a space in its name), points with repeated track images.
fn model() -> TestModel {
    let s = std::f64::consts::FRAC_1_SQRT_2;
    TestModel {
        cameras: vec![
            TestCamera {
                id: 7,
                model: "PINHOLE",
                model_id: 1,
                width: 640,
                height: 480,
                params: vec![500.0, 510.0, 320.0, 240.0],
            },
            TestCamera {
                id: 2,
                model: "SIMPLE_PINHOLE",
                model_id: 0,
                width: 320,
                height: 240,
                params: vec![250.0, 160.5, 120.25],
            },
        ],
        images: vec![
            TestImage {
                id: 9,
                q: [1.0, 0.0, 0.0, 0.0],
                t: [0.0, 0.0, 0.0],
                camera_id: 7,
                name: "left/IMG_1.jpg".into(),
                points2d: vec![(10.5, 20.25, 1), (30.0, 40.0, -1)],
            },
            // 90° about z, stored with length 1.0005 (components rounded by an
            // exporter): within the tolerance, so the reader must normalise it.
            TestImage {
                id: 3,
                q: [1.0005 * s, 0.0, 0.0, 1.0005 * s],
                t: [0.5, -0.25, 1.0],
                camera_id: 2,
                name: "right/IMG_1.jpg".into(),
                points2d: vec![],
            },
            TestImage {
                id: 5,
                q: [0.9, 0.1, -0.2, 0.14f64.sqrt()],
                t: [-1.0, 0.0, 0.125],
                camera_id: 7,
                name: "my photo.png".into(),
                points2d: vec![(1.0, 2.0, 4)],
            },
        ],
        points: vec![
            TestPoint {
                id: 4,
                xyz: [0.0, 0.0, 5.0],
                rgb: [10, 20, 30],
                error: 0.5,
                track: vec![(9, 0), (5, 0), (9, 1)],
            },
            TestPoint { id: 1, xyz: [1.0, 2.0, 3.0], rgb: [255, 0, 128], error: 1.25, track: vec![(3, 0)] },
        ],
    }
}

fn read_binary(model: &TestModel) -> Result<InputScene, InputError> {
    let dir = TempDir::new("bin");
    model.write_binary(dir.path());
    read_colmap(dir.path(), Path::new("/images"))
}

fn read_text(model: &TestModel) -> Result<InputScene, InputError> {
    let dir = TempDir::new("txt");
    model.write_text(dir.path());
    read_colmap(dir.path(), Path::new("/images"))
}

/// The message of the error both encodings of `model` give (they must agree on the
/// record, which the message names as a line or a record index, so only its text
/// after the location is compared by the callers).
fn both_fail(model: &TestModel) -> [String; 2] {
    let bin = read_binary(model).expect_err("binary model should be refused").to_string();
    let txt = read_text(model).expect_err("text model should be refused").to_string();
    [bin, txt]
}

#[test]
fn binary_and_text_give_the_same_scene() {
    let bin = read_binary(&model()).unwrap();
    let txt = read_text(&model()).unwrap();
    assert_eq!(bin, txt);

    let ids: Vec<u32> = bin.views.iter().map(|v| v.image_id).collect();
    assert_eq!(ids, [3, 5, 9]);
    let stems: Vec<&str> = bin.views.iter().map(|v| v.stem.as_str()).collect();
    assert_eq!(stems, ["right__IMG_1", "my_photo", "left__IMG_1"]);
    assert_eq!(bin.views[1].name, "my photo.png");
    assert_eq!(bin.views[0].image_path, PathBuf::from("/images/right/IMG_1.jpg"));

    let k = bin.views[0].camera.intrinsics;
    assert_eq!((k.fx, k.fy, k.cx, k.cy), (250.0, 250.0, 160.5, 120.25));
    assert_eq!((bin.views[0].camera.width, bin.views[0].camera.height), (320, 240));
    let k = bin.views[2].camera.intrinsics;
    assert_eq!((k.fx, k.fy, k.cx, k.cy), (500.0, 510.0, 320.0, 240.0));

    // 90° about z maps x to y; t is taken as it is.
    let cam = bin.views[0].camera;
    assert!((cam.rotation * DVec3::X - DVec3::Y).length() < 1e-12);
    assert_eq!(cam.translation, DVec3::new(0.5, -0.25, 1.0));
    for view in &bin.views {
        let r = view.camera.rotation;
        assert!((r * r.transpose() - DMat3::IDENTITY).to_cols_array().iter().all(|v| v.abs() < 1e-12));
    }

    // Points in id order, track images as sorted, unique view indices.
    assert_eq!(bin.points.len(), 2);
    assert_eq!(bin.points[0].xyz, DVec3::new(1.0, 2.0, 3.0));
    assert_eq!(bin.points[0].rgb, [255, 0, 128]);
    assert_eq!(bin.points[0].error, 1.25);
    assert_eq!(bin.points[0].views, [0]);
    assert_eq!(bin.points[1].views, [1, 2]);
}

#[test]
fn the_binary_model_wins_when_both_are_present() {
    let dir = TempDir::new("both");
    model().write_binary(dir.path());
    let mut other = model();
    other.images[0].t = [9.0, 9.0, 9.0];
    other.write_text(dir.path());
    assert_eq!(read_colmap(dir.path(), Path::new("/images")).unwrap(), read_binary(&model()).unwrap());
    // An incomplete binary model does not count: the text one is read.
    std::fs::remove_file(dir.path().join("points3D.bin")).unwrap();
    assert_eq!(read_colmap(dir.path(), Path::new("/images")).unwrap(), read_text(&other).unwrap());
}

#[test]
fn a_folder_without_a_model_says_what_it_expected() {
    let dir = TempDir::new("empty");
    let err = read_colmap(dir.path(), Path::new("/images")).unwrap_err();
    assert!(matches!(err, InputError::NoModel { .. }));
    let msg = err.to_string();
    assert!(msg.contains(&dir.path().display().to_string()) && msg.contains("cameras.bin"), "{msg}");
}

#[test]
fn distorted_cameras_are_refused_unless_their_distortion_is_zero() {
    let mut m = model();
    m.cameras[1] = TestCamera {
        model: "SIMPLE_RADIAL",
        model_id: 2,
        params: vec![250.0, 160.0, 120.0, -0.05],
        ..m.cameras[1].clone()
    };
    for msg in both_fail(&m) {
        assert!(msg.contains("SIMPLE_RADIAL") && msg.contains("camera 2"), "{msg}");
        assert!(msg.contains("image_undistorter") && msg.contains("cameras."), "{msg}");
    }
    m.cameras[1] = TestCamera {
        model: "OPENCV_FISHEYE",
        model_id: 5,
        params: vec![250.0, 250.0, 160.0, 120.0, 0.0, 0.0, 0.0, 0.0],
        ..m.cameras[1].clone()
    };
    for msg in both_fail(&m) {
        assert!(msg.contains("OPENCV_FISHEYE"), "{msg}");
    }

    let mut m = model();
    m.cameras[1] = TestCamera {
        model: "OPENCV",
        model_id: 4,
        params: vec![250.0, 260.0, 160.0, 120.0, 0.0, 0.0, 0.0, 0.0],
        ..m.cameras[1].clone()
    };
    let scene = read_binary(&m).unwrap();
    assert_eq!(scene, read_text(&m).unwrap());
    let k = scene.views[0].camera.intrinsics;
    assert_eq!((k.fx, k.fy, k.cx, k.cy), (250.0, 260.0, 160.0, 120.0));
}

#[test]
fn broken_references_and_duplicates_name_the_record() {
    let mut m = model();
    m.images[2].camera_id = 99;
    for msg in both_fail(&m) {
        assert!(msg.contains("images.") && msg.contains("image 5") && msg.contains("camera 99"), "{msg}");
    }

    let mut m = model();
    m.points[1].track.push((42, 0));
    for msg in both_fail(&m) {
        assert!(msg.contains("points3D.") && msg.contains("point 1") && msg.contains("image 42"), "{msg}");
    }

    let mut m = model();
    m.images[1].id = 9;
    let [bin, txt] = both_fail(&m);
    assert!(bin.contains("images.bin, record 1 (byte ") && bin.contains("image id 9"), "{bin}");
    assert!(txt.contains("images.txt, line 6") && txt.contains("image id 9"), "{txt}");

    let mut m = model();
    m.cameras.push(m.cameras[0].clone());
    for msg in both_fail(&m) {
        assert!(msg.contains("camera id 7 appears more than once"), "{msg}");
    }
    let mut m = model();
    m.points.push(m.points[0].clone());
    for msg in both_fail(&m) {
        assert!(msg.contains("point id 4"), "{msg}");
    }
}

#[test]
fn non_finite_values_and_empty_models_are_refused() {
    let mut m = model();
    m.images[0].t[1] = f64::NAN;
    let [bin, txt] = both_fail(&m);
    assert!(bin.contains("images.bin, record 0") && bin.contains("translation value 2 is NaN"), "{bin}");
    assert!(txt.contains("images.txt, line 4") && txt.contains("translation value 2 is NaN"), "{txt}");

    let mut m = model();
    m.points[0].xyz[2] = f64::INFINITY;
    for msg in both_fail(&m) {
        assert!(msg.contains("points3D.") && msg.contains("position value 3 is inf"), "{msg}");
    }

    let mut m = model();
    m.cameras[0].params[0] = -1.0;
    for msg in both_fail(&m) {
        assert!(msg.contains("camera 7") && msg.contains("focal length"), "{msg}");
    }

    for q in [[0.0; 4], [2.0, 0.0, 0.0, 0.0], [0.998, 0.0, 0.0, 0.0]] {
        let mut m = model();
        m.images[0].q = q;
        for msg in both_fail(&m) {
            assert!(msg.contains("image 9") && msg.contains("quaternion of length"), "{msg}");
        }
    }

    let mut m = model();
    m.images.clear();
    m.points.clear();
    for msg in both_fail(&m) {
        assert!(msg.contains("no registered images"), "{msg}");
    }
}

#[test]
fn image_names_that_leave_the_image_folder_are_refused() {
    for name in ["../outside.jpg", "/etc/passwd", "a/../../b.jpg"] {
        let mut m = model();
        m.images[1].name = name.into();
        for msg in both_fail(&m) {
            assert!(msg.contains("image 3") && msg.contains(name), "{msg}");
        }
    }
}

#[test]
fn text_errors_name_the_line_and_field() {
    let dir = TempDir::new("text-errors");
    model().write_text(dir.path());
    let cameras = dir.path().join("cameras.txt");
    let text = std::fs::read_to_string(&cameras).unwrap();
    std::fs::write(&cameras, text.replace("500.0 510.0", "500.0 5x0")).unwrap();
    let msg = read_colmap(dir.path(), Path::new("/images")).unwrap_err().to_string();
    assert!(msg.contains("cameras.txt, line 4") && msg.contains("parameter 2 \"5x0\""), "{msg}");

    std::fs::write(&cameras, text.replace(" 500.0 510.0 320.0 240.0", " 500.0 510.0 320.0")).unwrap();
    let msg = read_colmap(dir.path(), Path::new("/images")).unwrap_err().to_string();
    assert!(msg.contains("line 4") && msg.contains("PINHOLE model takes 4 parameters"), "{msg}");

    std::fs::write(&cameras, text.replace("PINHOLE 640", "PINHOLEX 640")).unwrap();
    let msg = read_colmap(dir.path(), Path::new("/images")).unwrap_err().to_string();
    assert!(msg.contains("unknown camera model \"PINHOLEX\""), "{msg}");

    // An images.txt cut after an image line has lost that image's POINTS2D line.
    std::fs::write(&cameras, &text).unwrap();
    let images = dir.path().join("images.txt");
    let text = std::fs::read_to_string(&images).unwrap();
    let cut = text.trim_end().rsplit_once('\n').unwrap().0;
    std::fs::write(&images, cut).unwrap();
    let msg = read_colmap(dir.path(), Path::new("/images")).unwrap_err().to_string();
    assert!(msg.contains("images.txt, line") && msg.contains("POINTS2D"), "{msg}");
}

/// A deterministic byte stream for corrupting files.
struct XorShift(u64);

impl XorShift {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
}

#[test]
fn truncated_corrupt_or_garbage_binary_files_give_errors_not_panics() {
    let dir = TempDir::new("fuzz");
    model().write_binary(dir.path());
    let read = || read_colmap(dir.path(), Path::new("/images"));
    assert!(read().is_ok());
    let mut rng = XorShift(0x9E37_79B9_7F4A_7C15);
    for file in ["cameras.bin", "images.bin", "points3D.bin"] {
        let path = dir.path().join(file);
        let good = std::fs::read(&path).unwrap();

        for len in 0..good.len() {
            std::fs::write(&path, &good[..len]).unwrap();
            let err = read().expect_err("a truncated file must be refused");
            assert!(err.to_string().contains(file), "{err}");
        }

        let mut longer = good.clone();
        longer.push(0);
        std::fs::write(&path, &longer).unwrap();
        assert!(read().unwrap_err().to_string().contains("unexpected data after the last of"));

        // A huge count must be refused before anything is reserved for it.
        let mut huge = good.clone();
        huge[..8].copy_from_slice(&u64::MAX.to_le_bytes());
        std::fs::write(&path, &huge).unwrap();
        assert!(read().unwrap_err().to_string().contains("declares 18446744073709551615"));

        // Corrupt bytes may or may not make a valid model; reading must return either way.
        for _ in 0..100 {
            let mut bad = good.clone();
            for _ in 0..1 + rng.next() % 4 {
                let i = (rng.next() % bad.len() as u64) as usize;
                bad[i] = rng.next() as u8;
            }
            std::fs::write(&path, &bad).unwrap();
            let _ = read();
        }
        for _ in 0..30 {
            let garbage: Vec<u8> = (0..rng.next() % 300).map(|_| rng.next() as u8).collect();
            std::fs::write(&path, &garbage).unwrap();
            let _ = read();
        }
        std::fs::write(&path, &good).unwrap();
    }
}

/// The real model in shared/data (absent from a user's clone, so the test skips).
#[test]
fn the_monstree_model_reads_and_its_points_project_into_their_views() {
    let root = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/data/monstree"));
    if !root.is_dir() {
        println!("skipped: {} is absent", root.display());
        return;
    }
    let scene = read_colmap(&root.join("sparse"), &root.join("images")).unwrap();
    assert_eq!(scene.views.len(), 19);
    let first = scene.views[0].camera;
    assert_eq!((first.width, first.height), (754, 1006));
    assert!(scene.views.iter().all(|v| v.camera.intrinsics == first.intrinsics));
    assert!(scene.views.iter().all(|v| v.image_path.is_file() && v.stem.starts_with("IMG_")));
    assert!((8900..=9100).contains(&scene.points.len()), "{} points", scene.points.len());

    let mut worst_outside = 0.0f64;
    for point in &scene.points {
        assert!(point.views.len() >= 2);
        for &v in &point.views {
            let cam = scene.views[v].camera;
            let x = cam.world_to_camera(point.xyz);
            assert!(x.z > 0.0, "point behind view {v}");
            let px = cam.camera_to_image(x);
            let outside = (-px.x).max(px.x - cam.width as f64).max(-px.y).max(px.y - cam.height as f64);
            worst_outside = worst_outside.max(outside);
        }
    }
    println!(
        "monstree: {} views, {} points, worst projection {worst_outside:.2} px past the border",
        scene.views.len(),
        scene.points.len()
    );
    // Keypoints lie inside the image; projections are within the reprojection error.
    assert!(worst_outside <= 0.0, "a projection lands {worst_outside} px outside its image");

    let image = load_view_image(&scene.views[0]).unwrap();
    assert_eq!((image.width, image.height), (754, 1006));
    assert!(image.data.iter().all(|v| (0.0..=1.0).contains(v)));
}

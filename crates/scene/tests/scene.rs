//! The public contract of the synthetic scenes: determinism, dense ground truth, texture
//! a matcher can use, and files a COLMAP reader accepts.

use glam::{DMat3, DQuat, DVec2, DVec3};
use s2smvs_scene::{render, write_scene, SceneSpec, SyntheticScene};
use std::fs;
use std::path::{Path, PathBuf};

fn small(seed: u64) -> SceneSpec {
    SceneSpec::demo(4, 168, 112, seed)
}

/// A fresh folder under the system temp dir, removed on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new(label: &str) -> Self {
        let path = std::env::temp_dir().join(format!("s2smvs-scene-{}-{label}", std::process::id()));
        let _ = fs::remove_dir_all(&path);
        TempDir(path)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = fs::remove_dir_all(&self.0);
    }
}

fn files(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    for sub in ["images", "gt", "sparse"] {
        let mut entries: Vec<_> = fs::read_dir(dir.join(sub)).unwrap().map(|e| e.unwrap().path()).collect();
        entries.sort();
        out.extend(
            entries.into_iter().map(|p| (p.strip_prefix(dir).unwrap().to_path_buf(), fs::read(&p).unwrap())),
        );
    }
    out
}

#[test]
fn same_seed_gives_identical_bytes_and_another_seed_differs() {
    let (a, b, c) = (render(&small(5)), render(&small(5)), render(&small(6)));
    for ((va, vb), vc) in a.views.iter().zip(&b.views).zip(&c.views) {
        assert_eq!(va.image.as_raw(), vb.image.as_raw(), "{}", va.name);
        assert!(va.depth.iter().zip(&vb.depth).all(|(x, y)| x.to_bits() == y.to_bits()), "{}", va.name);
        assert_eq!(va.camera, vb.camera);
        let changed = va.image.as_raw().iter().zip(vc.image.as_raw()).filter(|(x, y)| x != y).count();
        assert!(
            changed > va.image.as_raw().len() / 2,
            "{}: only {changed} bytes differ across seeds",
            va.name
        );
    }
    assert_eq!(a.points, b.points);

    let (da, db) = (TempDir::new("det-a"), TempDir::new("det-b"));
    write_scene(&a, &da.0).unwrap();
    write_scene(&b, &db.0).unwrap();
    let (fa, fb) = (files(&da.0), files(&db.0));
    assert_eq!(fa.len(), 4 + 4 + 3);
    assert!(fa == fb, "written files differ between two renders of the same spec");
}

#[test]
fn ground_truth_covers_nearly_every_pixel_at_any_aspect() {
    let specs = [small(1), SceneSpec::demo(3, 40, 96, 2)];
    for spec in specs {
        for view in render(&spec).views {
            assert_eq!(view.depth.len(), (spec.width * spec.height) as usize);
            let valid = view.depth.iter().filter(|&&d| d > 0.0 && d.is_finite()).count();
            let ratio = valid as f64 / view.depth.len() as f64;
            assert!(ratio >= 0.95, "{spec:?} {}: only {ratio:.3} of pixels have depth", view.name);
        }
    }
}

/// Share of 8x8 blocks of `image` whose grey standard deviation (0-255) exceeds `min_std`.
fn textured_share(image: &image::RgbImage, min_std: f64) -> f64 {
    let grey = |x, y| {
        let p = image.get_pixel(x, y).0;
        0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64
    };
    let (bw, bh) = (image.width() / 8, image.height() / 8);
    let mut textured = 0;
    for by in 0..bh {
        for bx in 0..bw {
            let values: Vec<f64> = (0..64).map(|i| grey(bx * 8 + i % 8, by * 8 + i / 8)).collect();
            let mean = values.iter().sum::<f64>() / 64.0;
            let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 64.0;
            textured += (var.sqrt() > min_std) as u32;
        }
    }
    textured as f64 / (bw * bh) as f64
}

#[test]
fn every_matching_window_is_textured_at_small_and_default_size() {
    let default_view_zero = SceneSpec { views: 1, ..SceneSpec::default_demo() };
    for spec in [small(3), default_view_zero] {
        for view in render(&spec).views {
            let share = textured_share(&view.image, 8.0);
            assert!(share >= 0.9, "{spec:?} {}: only {share:.3} of 8x8 blocks are textured", view.name);
        }
    }
}

#[test]
fn sparse_points_are_seen_where_their_views_say() {
    let scene = render(&small(4));
    assert!((500..=2000).contains(&scene.points.len()), "{} sparse points", scene.points.len());
    let (mut observations, mut agreeing) = (0, 0);
    for (point, _, seen) in &scene.points {
        assert!(seen.len() >= 2 && seen.windows(2).all(|w| w[0] < w[1]), "track {seen:?}");
        for &v in seen {
            let view = &scene.views[v];
            let cam = view.camera.world_to_camera(*point);
            let xy = view.camera.camera_to_image(cam);
            assert!(cam.z > 0.0, "point {point} behind view {v}");
            assert!(xy.x >= 0.0 && xy.y >= 0.0 && xy.x < 168.0 && xy.y < 112.0, "{point} outside view {v}");
            // The point is on the surface the view sees, so the ground-truth depth at
            // the nearest pixel agrees unless that pixel straddles a depth edge.
            let gt = view.depth[xy.y as usize * 168 + xy.x as usize] as f64;
            observations += 1;
            agreeing += ((gt - cam.z).abs() < 0.03 * cam.z) as usize;
        }
    }
    assert!(agreeing as f64 >= 0.9 * observations as f64, "{agreeing} of {observations} agree with GT depth");
}

/// The data lines of a COLMAP text file (comments dropped).
fn data_lines(path: &Path) -> Vec<String> {
    fs::read_to_string(path).unwrap().lines().filter(|l| !l.starts_with('#')).map(str::to_string).collect()
}

fn numbers(line: &str) -> Vec<f64> {
    line.split_whitespace().map(|t| t.parse().unwrap()).collect()
}

#[test]
fn colmap_text_model_parses_back_to_the_scene() {
    let scene: SyntheticScene = render(&small(8));
    let dir = TempDir::new("colmap");
    write_scene(&scene, &dir.0).unwrap();

    let cameras = data_lines(&dir.0.join("sparse/cameras.txt"));
    assert_eq!(cameras.len(), 1, "identical intrinsics share one camera");
    let fields: Vec<&str> = cameras[0].split_whitespace().collect();
    assert_eq!(&fields[..4], ["1", "PINHOLE", "168", "112"]);
    let k = scene.views[0].camera.intrinsics;
    assert_eq!(numbers(&fields[4..].join(" ")), vec![k.fx, k.fy, k.cx, k.cy]);

    // POINTS2D per image, as (x, y, point id).
    let images = data_lines(&dir.0.join("sparse/images.txt"));
    assert_eq!(images.len(), 2 * scene.views.len());
    let mut observations: Vec<Vec<(DVec2, usize)>> = Vec::new();
    for (i, (pose, points2d)) in images.iter().step_by(2).zip(images.iter().skip(1).step_by(2)).enumerate() {
        let f: Vec<&str> = pose.split_whitespace().collect();
        assert_eq!((f[0], f[8], f[9]), (&*(i + 1).to_string(), "1", &*scene.views[i].name));
        let q = numbers(&f[1..8].join(" "));
        assert!(q[0] >= 0.0);
        let rotation = DMat3::from_quat(DQuat::from_xyzw(q[1], q[2], q[3], q[0]));
        let camera = &scene.views[i].camera;
        let err = (rotation - camera.rotation).to_cols_array().iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert!(err < 1e-9, "image {i}: rotation off by {err}");
        assert!((DVec3::new(q[4], q[5], q[6]) - camera.translation).length() < 1e-12);
        let p = numbers(points2d);
        observations.push(p.chunks(3).map(|o| (DVec2::new(o[0], o[1]), o[2] as usize)).collect());
    }

    let points = data_lines(&dir.0.join("sparse/points3D.txt"));
    assert_eq!(points.len(), scene.points.len());
    for (line, (xyz, rgb, seen)) in points.iter().zip(&scene.points) {
        let f = numbers(line);
        let id = f[0] as usize;
        assert_eq!(DVec3::new(f[1], f[2], f[3]), *xyz);
        assert_eq!([f[4], f[5], f[6]], rgb.map(f64::from));
        let track: Vec<(usize, usize)> = f[8..].chunks(2).map(|t| (t[0] as usize, t[1] as usize)).collect();
        assert_eq!(track.iter().map(|t| t.0 - 1).collect::<Vec<_>>(), *seen);
        for (image, index) in track {
            let (xy, back) = observations[image - 1][index];
            assert_eq!(back, id, "POINTS2D entry {index} of image {image} names another point");
            let camera = &scene.views[image - 1].camera;
            assert!((camera.camera_to_image(camera.world_to_camera(*xyz)) - xy).length() < 1e-9);
        }
    }
    let listed: usize = observations.iter().map(Vec::len).sum();
    assert_eq!(listed, scene.points.iter().map(|p| p.2.len()).sum::<usize>());

    // The engine's own reader agrees on every camera and point.
    let read = s2smvs_input::read_colmap(&dir.0.join("sparse"), &dir.0.join("images")).unwrap();
    assert_eq!(read.views.len(), scene.views.len());
    for (got, want) in read.views.iter().zip(&scene.views) {
        let (a, b) = (&got.camera, &want.camera);
        assert_eq!(
            (&got.name, a.intrinsics, a.width, a.height),
            (&want.name, b.intrinsics, b.width, b.height)
        );
        let err = (a.rotation - b.rotation).to_cols_array().iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert!(err < 1e-9 && (a.translation - b.translation).length() < 1e-9, "{}: pose differs", got.name);
    }
    assert_eq!(read.points.len(), scene.points.len());
    for (got, (xyz, rgb, seen)) in read.points.iter().zip(&scene.points) {
        assert_eq!((got.xyz, got.rgb, &got.views), (*xyz, *rgb, seen));
    }

    for view in &scene.views {
        let png = image::open(dir.0.join("images").join(&view.name)).unwrap().to_rgb8();
        assert_eq!(png, view.image);
        let stem = view.name.trim_end_matches(".png");
        let (shape, depth) = s2smvs_outputs::npy::read_f32(&dir.0.join(format!("gt/{stem}.npy"))).unwrap();
        assert_eq!((shape, depth), (vec![112, 168], view.depth.clone()));
    }
}

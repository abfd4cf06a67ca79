//! The `s2smvs` tool end to end, on small synthetic scenes with exact ground truth (and,
//! when `../shared/data/monstree` is there, on real photos): the output contract, the
//! world frame of the cloud, the COLMAP workspace, evaluation, chunking, refusals of bad
//! input and of unsafe writes, and the binary's command line.

use glam::DVec2;
use s2smvs::tool::demo::{self, DemoArgs, MARKER};
use s2smvs::tool::eval::{self, EvalArgs};
use s2smvs::tool::processing_size::ProcessingSize;
use s2smvs::tool::reconstruct::{self, Input, ReconstructArgs, Summary};
use s2smvs::tool::ToolError;
use s2smvs_geometry::Camera;
use s2smvs_input::{load_view_image, read_colmap, InputScene};
use s2smvs_outputs::colmap_dense::{read_depth_map, read_normal_map};
use s2smvs_outputs::{depth_to_turbo_png, npy, read_ply};
use s2smvs_scene::{render, write_scene, SceneSpec};
use serde_json::Value;
use std::collections::BTreeSet;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

mod common;
use common::copy_dir;

const SMALL: SceneSpec = SceneSpec::demo(4, 168, 112, 1);
const FULL_SIZE: ProcessingSize = ProcessingSize { height: 112, width: 168 };
const THIRD_SIZE: ProcessingSize = ProcessingSize { height: 56, width: 84 };

fn fresh_dir(label: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("s2smvs-tool").join(label);
    let _ = fs::remove_dir_all(&dir);
    fs::create_dir_all(&dir).unwrap();
    dir
}

fn colmap_input(scene: &Path) -> Input {
    Input::Colmap { sparse: scene.join("sparse"), images: scene.join("images") }
}

fn read_scene(scene: &Path) -> InputScene {
    read_colmap(&scene.join("sparse"), &scene.join("images")).unwrap()
}

/// Every file under `dir`, recursively.
fn files_under(dir: &Path) -> BTreeSet<PathBuf> {
    let mut out = BTreeSet::new();
    for entry in fs::read_dir(dir).into_iter().flatten().flatten() {
        if entry.file_type().unwrap().is_dir() {
            out.extend(files_under(&entry.path()));
        } else {
            out.insert(entry.path());
        }
    }
    out
}

fn map(path: &Path) -> (Vec<usize>, Vec<f32>) {
    npy::read_f32(path).unwrap_or_else(|e| panic!("{e}"))
}

/// The 4-view scene, rendered once.
fn small_scene() -> &'static Path {
    static SCENE: OnceLock<PathBuf> = OnceLock::new();
    SCENE.get_or_init(|| {
        let dir = fresh_dir("small-scene");
        write_scene(&render(&SMALL), &dir).unwrap();
        dir
    })
}

/// Its reconstruction at the images' own size, shared by the tests that only read it.
fn small() -> &'static (PathBuf, Summary) {
    static RUN: OnceLock<(PathBuf, Summary)> = OnceLock::new();
    RUN.get_or_init(|| {
        let out = fresh_dir("small-out").join("out");
        let args = ReconstructArgs {
            size: Some(FULL_SIZE),
            ..ReconstructArgs::new(colmap_input(small_scene()), out.clone())
        };
        let summary = reconstruct::run(&args).unwrap_or_else(|e| panic!("{e}"));
        (out, summary)
    })
}

/// `(status, stdout, stderr lines of our own)`: the Vulkan loader may print lines of its own.
fn binary(args: &[&str]) -> (Option<i32>, String, Vec<String>) {
    let out = Command::new(env!("CARGO_BIN_EXE_s2smvs")).args(args).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    let ours = stderr.lines().filter(|l| l.starts_with("s2smvs")).map(String::from).collect();
    (out.status.code(), String::from_utf8_lossy(&out.stdout).into_owned(), ours)
}

fn s(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// Median of `|a − b| / b` over pixels valid in both.
fn median_relative_error(pred: &[f32], truth: &[f32]) -> f64 {
    let mut errors: Vec<f64> = pred
        .iter()
        .zip(truth)
        .filter(|(p, t)| **p > 0.0 && **t > 0.0)
        .map(|(p, t)| ((p - t) / t).abs() as f64)
        .collect();
    errors.sort_by(f64::total_cmp);
    errors[errors.len() / 2]
}

#[test]
fn outputs_follow_the_contract() {
    let (out, summary) = small();
    let scene = read_scene(small_scene());
    for view in &scene.views {
        let (shape, depth) = map(&out.join(format!("depth/{}.npy", view.stem)));
        assert_eq!(shape, [112, 168], "{}", view.stem);
        let (shape, confidence) = map(&out.join(format!("confidence/{}.npy", view.stem)));
        assert_eq!(shape, [112, 168]);
        assert!(depth.iter().all(|d| d.is_finite() && *d >= 0.0));
        assert!(depth.iter().zip(&confidence).all(|(d, c)| c.is_finite() && (*d > 0.0 || *c == 0.0)));
        // The preview is a PNG of the image's size (IHDR width and height, big-endian).
        let png = fs::read(out.join(format!("depth_vis/{}.png", view.stem))).unwrap();
        assert_eq!(&png[1..4], b"PNG");
        let be = |at: usize| u32::from_be_bytes(png[at..at + 4].try_into().unwrap());
        assert_eq!((be(16), be(20)), (168, 112));
        // Against the truth: depth in the model's units.
        let (_, truth) = map(&small_scene().join(format!("gt/{}.npy", view.stem)));
        let error = median_relative_error(&depth, &truth);
        assert!(error < 0.01, "{}: median relative depth error {error}", view.stem);
    }
    let report: Value = serde_json::from_slice(&fs::read(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["chunks"].as_array().unwrap().len(), 1);
    let names: Vec<&str> = scene.views.iter().map(|v| v.name.as_str()).collect();
    let chunk_views: Vec<&str> =
        report["chunks"][0]["views"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
    assert_eq!(chunk_views, names, "one chunk in image order");
    assert!(
        report["chunks"][0]["depth_range"]["source"]["sparse_points"]["observations"].as_u64().unwrap() > 20
    );
    assert!(!report["adapter"]["name"].as_str().unwrap().is_empty());
    assert!(!report["timings"]["stages"].as_array().unwrap().is_empty());
    assert_eq!(report["views"].as_array().unwrap().len(), 4);
    assert_eq!(report["fused_points"].as_u64().unwrap() as usize, summary.report.fused_points);
    assert_eq!(report["processing_size"]["height"], 112);
}

#[test]
fn point_cloud_is_in_the_models_world_frame() {
    let (out, _) = small();
    let scene = read_scene(small_scene());
    let truth: Vec<Vec<f32>> =
        scene.views.iter().map(|v| map(&small_scene().join(format!("gt/{}.npy", v.stem))).1).collect();
    let points = read_ply(&out.join("points.ply")).unwrap();
    assert!(points.len() > 5000, "{} points", points.len());
    // Each point against the true depth where it projects in the first view that sees it
    // in front of a surface: a cloud in another frame would miss by metres.
    let mut errors: Vec<f64> = points
        .iter()
        .filter_map(|p| {
            let world = glam::DVec3::new(p.position[0] as f64, p.position[1] as f64, p.position[2] as f64);
            scene.views.iter().zip(&truth).find_map(|(v, gt)| relative_depth_error(&v.camera, gt, world))
        })
        .collect();
    assert!(errors.len() > points.len() * 9 / 10, "{} of {} points project", errors.len(), points.len());
    errors.sort_by(f64::total_cmp);
    let (median, p90) = (errors[errors.len() / 2], errors[errors.len() * 9 / 10]);
    println!(
        "cloud: {} points, relative depth error median {median:.4}, 90th percentile {p90:.4}",
        points.len()
    );
    assert!(median < 0.005 && p90 < 0.03, "median {median}, 90th percentile {p90}");
}

fn relative_depth_error(camera: &Camera, depth: &[f32], world: glam::DVec3) -> Option<f64> {
    let cam = camera.world_to_camera(world);
    let px: DVec2 = camera.camera_to_image(cam);
    let inside = cam.z > 0.0
        && px.x >= 0.0
        && px.y >= 0.0
        && px.x < camera.width as f64
        && px.y < camera.height as f64;
    let truth = inside.then(|| depth[px.y as usize * camera.width as usize + px.x as usize])?;
    (truth > 0.0).then(|| (cam.z - truth as f64).abs() / truth as f64)
}

#[test]
fn colmap_workspace_reads_back() {
    let (out, _) = small();
    let scene = read_scene(small_scene());
    let workspace = out.join("colmap");
    let model = read_colmap(&workspace.join("sparse"), &workspace.join("images")).unwrap();
    assert_eq!(model.views.len(), scene.views.len());
    for (ours, input) in model.views.iter().zip(&scene.views) {
        assert_eq!(ours.name, input.name);
        assert_eq!(ours.camera.intrinsics, input.camera.intrinsics);
        assert!(ours.camera.rotation.abs_diff_eq(input.camera.rotation, 1e-9));
        assert!((ours.camera.translation - input.camera.translation).abs().max_element() < 1e-12);
        assert_eq!(load_view_image(ours).unwrap().width, 168);

        let (w, h, depth) =
            read_depth_map(&workspace.join(format!("stereo/depth_maps/{}.geometric.bin", ours.name)))
                .unwrap();
        assert_eq!((w, h), (168, 112));
        assert_eq!(depth, map(&out.join(format!("depth/{}.npy", input.stem))).1);
        let (w, h, normals) =
            read_normal_map(&workspace.join(format!("stereo/normal_maps/{}.geometric.bin", ours.name)))
                .unwrap();
        assert_eq!((w, h), (168, 112));
        // Unit normals where there is depth (zero where undefined), facing the camera.
        let k_inv = input.camera.intrinsics.inverse_matrix();
        let mut facing = 0;
        for (i, (n, d)) in normals.iter().zip(&depth).enumerate().filter(|(_, (_, d))| **d > 0.0) {
            let n = glam::DVec3::new(n[0] as f64, n[1] as f64, n[2] as f64);
            assert!(n.length() < 1e-6 || (n.length() - 1.0).abs() < 1e-4, "pixel {i}: {n}");
            let ray = k_inv * glam::DVec3::new((i % w) as f64 + 0.5, (i / w) as f64 + 0.5, 1.0);
            facing += (n.dot(ray * *d as f64) < 0.0) as usize;
        }
        assert!(facing > depth.iter().filter(|d| **d > 0.0).count() * 9 / 10);
    }
    let listed = fs::read_to_string(workspace.join("stereo/fusion.cfg")).unwrap();
    assert_eq!(
        listed.lines().collect::<Vec<_>>(),
        scene.views.iter().map(|v| v.name.as_str()).collect::<Vec<_>>()
    );
}

#[test]
fn eval_scores_the_reconstruction_against_the_scene() {
    let (out, _) = small();
    let json = fresh_dir("eval").join("scores.json");
    let e =
        eval::run(&EvalArgs { pred: out.clone(), gt: small_scene().to_path_buf(), json: Some(json.clone()) })
            .unwrap_or_else(|e| panic!("{e}"));
    print!("{}", e.table());
    // AbsRel recomputed from the files: the scores come from the right maps.
    let scene = read_scene(small_scene());
    let (mut sum, mut n, mut kept_sum, mut kept) = (0.0, 0, 0.0, 0);
    let mut ranked = Vec::new();
    for v in &scene.views {
        let pred = map(&out.join(format!("depth/{}.npy", v.stem))).1;
        let confidence = map(&out.join(format!("confidence/{}.npy", v.stem))).1;
        let truth = map(&small_scene().join(format!("gt/{}.npy", v.stem))).1;
        for ((p, t), c) in pred.iter().zip(&truth).zip(&confidence).filter(|((_, t), _)| **t > 0.0) {
            let valid = p.is_finite() && *p > 0.0;
            let err = ((p - t) / t).abs() as f64;
            sum += if valid { err } else { 1.0 };
            n += 1;
            if valid {
                kept_sum += err;
                kept += 1;
                ranked.push((*c, err));
            }
        }
    }
    assert!((sum / n as f64 - e.overall.abs_rel).abs() < 1e-9, "{} vs {}", sum / n as f64, e.overall.abs_rel);
    assert!((kept_sum / kept as f64 - e.overall.abs_rel_kept).abs() < 1e-9);
    // AUSE over the pixels valid in both, ranked by the written confidence.
    let (ause, random) = s2smvs_outputs::ause(ranked);
    assert!((ause - e.overall.ause).abs() < 1e-9 && (random - e.overall.ause_random).abs() < 1e-9);
    assert_eq!(e.overall.scored_pixels, n);
    let m = &e.overall;
    // Measured at 112x168: coverage 0.985, inliers 0.913, AbsRel 0.027, AUC@0.05 0.773.
    assert!(m.coverage > 0.9 && m.inlier_103 > 0.8 && m.abs_rel < 0.05 && m.auc_05 > 0.65, "{m:?}");
    let written: Value = serde_json::from_slice(&fs::read(&json).unwrap()).unwrap();
    assert_eq!(written["overall"]["abs_rel"].as_f64().unwrap(), m.abs_rel);
    assert_eq!(written["views"][2]["stem"], "view_002");
    // The binary prints the same and writes DIR/eval.json by default.
    let (code, stdout, _) = binary(&["eval", "--pred", s(out), "--gt", s(small_scene())]);
    assert_eq!(code, Some(0));
    assert!(
        stdout.contains("AUC@0.05")
            && stdout.contains("AUC@0.10")
            && stdout.contains(&format!("{:.4}", m.abs_rel))
    );
    assert!(out.join("eval.json").is_file());
    // A prediction that lacks a view is an error naming its file.
    let partial = fresh_dir("eval-partial");
    copy_dir(out, &partial);
    fs::remove_file(partial.join("depth/view_003.npy")).unwrap();
    let err =
        eval::run(&EvalArgs { pred: partial, gt: small_scene().to_path_buf(), json: None }).unwrap_err();
    assert!(err.to_string().contains("view_003.npy"), "{err}");
}

#[test]
fn rerun_without_overwrite_refuses_and_keeps_the_files() {
    let (out, _) = small();
    let watched = [out.join("report.json"), out.join("depth/view_001.npy"), out.join("points.ply")];
    let before: Vec<Vec<u8>> = watched.iter().map(|p| fs::read(p).unwrap()).collect();
    let scene = small_scene();
    let (code, _, stderr) = binary(&[
        "reconstruct",
        "--colmap",
        s(&scene.join("sparse")),
        "--images",
        s(&scene.join("images")),
        "--out",
        s(out),
    ]);
    assert_eq!(code, Some(1));
    assert_eq!(stderr.len(), 1, "{stderr:?}");
    assert!(stderr[0].contains("--overwrite") && stderr[0].contains(s(out)), "{}", stderr[0]);
    let after: Vec<Vec<u8>> = watched.iter().map(|p| fs::read(p).unwrap()).collect();
    assert!(before == after, "files changed");
}

#[test]
fn smaller_processing_size_still_writes_native_maps() {
    let out = fresh_dir("third").join("out");
    let args = ReconstructArgs {
        size: Some(THIRD_SIZE),
        colmap: false,
        ..ReconstructArgs::new(colmap_input(small_scene()), out.clone())
    };
    let summary = reconstruct::run(&args).unwrap_or_else(|e| panic!("{e}"));
    assert!(!out.join("colmap").exists());
    assert_eq!(summary.report.processing_size, THIRD_SIZE);
    let scene = read_scene(small_scene());
    for v in &scene.views {
        let (shape, depth) = map(&out.join(format!("depth/{}.npy", v.stem)));
        assert_eq!(shape, [112, 168]);
        let (_, truth) = map(&small_scene().join(format!("gt/{}.npy", v.stem)));
        let error = median_relative_error(&depth, &truth);
        assert!(error < 0.02, "{}: median relative error {error} after resampling", v.stem);
    }
    let resampled = eval::run(&EvalArgs { pred: out, gt: small_scene().to_path_buf(), json: None }).unwrap();
    println!("at 56x84, resampled to 112x168:\n{}", resampled.table());

    // The same scene rendered at the processing size itself, so nothing is resampled:
    // resampling must not cost accuracy beyond the few pixels along depth edges.
    let root = fresh_dir("third-native");
    write_scene(&render(&SceneSpec { width: 84, height: 56, ..SMALL }), &root.join("scene")).unwrap();
    let args = ReconstructArgs {
        colmap: false,
        ..ReconstructArgs::new(colmap_input(&root.join("scene")), root.join("out"))
    };
    reconstruct::run(&args).unwrap_or_else(|e| panic!("{e}"));
    let direct = eval::run(&EvalArgs { pred: root.join("out"), gt: root.join("scene"), json: None }).unwrap();
    println!("at 56x84 without resampling:\n{}", direct.table());
    let (r, d) = (&resampled.overall, &direct.overall);
    assert!(r.coverage > 0.9 * d.coverage, "coverage {} resampled, {} direct", r.coverage, d.coverage);
    assert!(
        r.inlier_103 > d.inlier_103 - 0.05,
        "inliers {} resampled, {} direct",
        r.inlier_103,
        d.inlier_103
    );
    assert!(r.abs_rel < d.abs_rel + 0.01, "AbsRel {} resampled, {} direct", r.abs_rel, d.abs_rel);
}

#[test]
fn many_views_are_chunked_and_each_is_reconstructed_once() {
    let root = fresh_dir("chunks");
    let spec = SceneSpec { views: 7, seed: 2, ..SMALL };
    write_scene(&render(&spec), &root.join("scene")).unwrap();
    let out = root.join("out");
    let args = ReconstructArgs {
        size: Some(THIRD_SIZE),
        views_per_chunk: 3,
        colmap: false,
        ..ReconstructArgs::new(colmap_input(&root.join("scene")), out.clone())
    };
    let report = reconstruct::run(&args).unwrap_or_else(|e| panic!("{e}")).report;
    let scene = read_scene(&root.join("scene"));
    let names: BTreeSet<&str> = scene.views.iter().map(|v| v.name.as_str()).collect();
    assert!(report.chunks.len() >= 3, "{:?}", report.chunks);
    assert_eq!(report.chunks[0].views[0], "view_000.png");
    let mut outputs = Vec::new();
    for (i, chunk) in report.chunks.iter().enumerate() {
        assert!(chunk.views.len() <= 3 && chunk.views.len() >= 2, "{chunk:?}");
        assert!(chunk.outputs.contains(&chunk.views[0]), "the anchor is reconstructed by its chunk");
        assert!(chunk.outputs.iter().all(|o| chunk.views.contains(o)));
        assert!(matches!(
            chunk.depth_range.source,
            s2smvs::tool::depth_range::RangeSource::SparsePoints { .. }
        ));
        for o in &chunk.outputs {
            assert_eq!(report.views.iter().find(|v| &v.name == o).unwrap().chunk, i);
        }
        outputs.extend(chunk.outputs.iter().map(String::as_str));
    }
    assert_eq!(outputs.len(), names.len(), "each view once: {outputs:?}");
    assert_eq!(outputs.into_iter().collect::<BTreeSet<_>>(), names);
    for v in &scene.views {
        assert_eq!(map(&out.join(format!("depth/{}.npy", v.stem))).0, [112, 168]);
    }
    let e = eval::run(&EvalArgs { pred: out, gt: root.join("scene"), json: None }).unwrap();
    println!("7 views in {} chunks of 3 at 56x84:\n{}", report.chunks.len(), e.table());
    assert!(e.overall.coverage > 0.7, "{:?}", e.overall);
}

/// A camera JSON file whose image paths leave its folder ("../photos/...", absolute).
fn write_camera_json(root: &Path) -> PathBuf {
    let scene = read_scene(small_scene());
    fs::create_dir_all(root.join("photos")).unwrap();
    fs::create_dir_all(root.join("cameras")).unwrap();
    let images: Vec<Value> = scene
        .views
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let file = format!("{}.png", v.stem);
            fs::copy(&v.image_path, root.join("photos").join(&file)).unwrap();
            let path = if i == 1 {
                s(&root.join("photos").join(&file)).to_string()
            } else {
                format!("../photos/{file}")
            };
            let c = &v.camera;
            let k = &c.intrinsics;
            let row = |r: usize| c.rotation.row(r).to_array().to_vec();
            serde_json::json!({
                "path": path,
                "K": [[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]],
                "R": [row(0), row(1), row(2)],
                "t": c.translation.to_array(),
            })
        })
        .collect();
    let json = root.join("cameras/cameras.json");
    fs::write(&json, serde_json::to_vec_pretty(&serde_json::json!({ "images": images })).unwrap()).unwrap();
    json
}

#[test]
fn image_paths_that_leave_their_folder_never_write_outside_out() {
    let root = fresh_dir("json");
    let json = write_camera_json(&root);
    let out = root.join("cameras/out");
    let before = files_under(&root);
    let args =
        ReconstructArgs { size: Some(THIRD_SIZE), ..ReconstructArgs::new(Input::Cameras(json), out.clone()) };
    let report = reconstruct::run(&args).unwrap_or_else(|e| panic!("{e}")).report;
    let outside: Vec<PathBuf> =
        files_under(&root).difference(&before).filter(|p| !p.starts_with(&out)).cloned().collect();
    assert!(outside.is_empty(), "written outside --out: {outside:?}");
    // No sparse points in the file: the range comes from the baselines (MODEL.md §1).
    assert_eq!(report.chunks[0].depth_range.source, s2smvs::tool::depth_range::RangeSource::Baselines);
    // COLMAP names fall back to the stems, inside the workspace.
    for stem in ["view_000", "view_001", "view_003"] {
        assert!(out.join(format!("colmap/stereo/depth_maps/{stem}.png.geometric.bin")).is_file(), "{stem}");
        assert!(out.join(format!("colmap/images/{stem}.png")).is_file());
        assert_eq!(map(&out.join(format!("depth/{stem}.npy"))).0, [112, 168]);
    }

    // In a COLMAP model such names are refused outright, before anything is written.
    for bad in ["../evil.png", s(&root.join("photos/view_000.png"))] {
        let scene = root.join("bad-names");
        copy_dir(small_scene(), &scene);
        let images = fs::read_to_string(scene.join("sparse/images.txt")).unwrap();
        fs::write(scene.join("sparse/images.txt"), images.replace("view_003.png", bad)).unwrap();
        let out = root.join("bad-names-out");
        let err = reconstruct::run(&ReconstructArgs::new(colmap_input(&scene), out.clone())).unwrap_err();
        let message = err.to_string();
        assert!(message.contains("images.txt") && message.contains(bad), "{message}");
        assert!(!out.exists() && !root.join("evil.png").exists());
    }
}

#[test]
fn bad_inputs_are_refused_naming_the_file() {
    let root = fresh_dir("bad-inputs");
    // A camera with lens distortion.
    let distorted = root.join("distorted");
    copy_dir(small_scene(), &distorted);
    let cameras = fs::read_to_string(distorted.join("sparse/cameras.txt")).unwrap();
    let line = cameras.lines().find(|l| l.contains("PINHOLE")).unwrap();
    let opencv = line.replace("PINHOLE", "OPENCV") + " 0.05 0 0 0";
    fs::write(distorted.join("sparse/cameras.txt"), cameras.replace(line, &opencv)).unwrap();
    let out = root.join("out");
    let (code, _, stderr) = binary(&[
        "reconstruct",
        "--colmap",
        s(&distorted.join("sparse")),
        "--images",
        s(&distorted.join("images")),
        "--out",
        s(&out),
    ]);
    assert_eq!(code, Some(1));
    assert_eq!(stderr.len(), 1, "{stderr:?}");
    assert!(stderr[0].contains("cameras.txt") && stderr[0].contains("OPENCV"), "{}", stderr[0]);
    assert!(!out.exists());

    // An image whose size is not its camera's.
    let resized = root.join("resized");
    copy_dir(small_scene(), &resized);
    let image = resized.join("images/view_002.png");
    depth_to_turbo_png(&image, 84, 56, &[1.0; 84 * 56]).unwrap();
    let err = reconstruct::run(&ReconstructArgs::new(colmap_input(&resized), out.clone())).unwrap_err();
    assert!(matches!(err, ToolError::Input(_)), "{err:?}");
    let message = err.to_string();
    assert!(
        message.contains("view_002.png") && message.contains("84x56") && message.contains("168x112"),
        "{message}"
    );
}

#[test]
fn unreadable_weights_are_refused_naming_the_file() {
    let out = fresh_dir("weights").join("out");
    let scene = small_scene();
    let (code, _, stderr) = binary(&[
        "reconstruct",
        "--colmap",
        s(&scene.join("sparse")),
        "--images",
        s(&scene.join("images")),
        "--out",
        s(&out),
        "--weights",
        "model.safetensors",
    ]);
    assert_eq!(code, Some(1));
    assert!(
        stderr[0].contains("--weights") && stderr[0].contains("weights file model.safetensors:"),
        "{stderr:?}"
    );
    assert!(!out.exists());
}

#[test]
fn the_binary_helps_and_rejects_bad_command_lines() {
    let (code, stdout, _) = binary(&["--help"]);
    assert_eq!(code, Some(0));
    assert!(["demo", "reconstruct", "eval"].iter().all(|c| stdout.contains(c)));
    for command in ["demo", "reconstruct", "eval"] {
        let (code, stdout, _) = binary(&[command, "--help"]);
        assert_eq!(code, Some(0));
        assert!(stdout.contains(&format!("Usage: s2smvs {command}")), "{stdout}");
    }
    for (args, says) in [
        (&["reconstruct", "--cameras", "c.json", "--out", "o", "--bogus"][..], "--bogus"),
        (&["eval", "--pred"][..], "--pred needs a value"),
        (&["demo", "--size", "100x100"][..], "multiple of 28"),
        (&[][..], "no command"),
    ] {
        let (code, _, stderr) = binary(args);
        assert_eq!(code, Some(2), "{args:?}");
        assert_eq!(stderr.len(), 1);
        assert!(stderr[0].contains(says), "{args:?}: {stderr:?}");
    }
}

#[test]
fn demo_writes_over_only_its_own_folder() {
    let root = fresh_dir("demo");
    let args = DemoArgs { out: root.join("demo"), size: Some(THIRD_SIZE), views: 2, progress: false };
    let first = demo::run(&args).unwrap_or_else(|e| panic!("{e}"));
    assert!(root.join("demo").join(MARKER).is_file());
    assert!(root.join("demo/reconstruction/eval.json").is_file());
    assert_eq!(first.evaluation.views.len(), 2);
    assert_eq!(map(&root.join("demo/reconstruction/depth/view_001.npy")).0, [476, 644]);
    demo::run(&args).unwrap_or_else(|e| panic!("second run: {e}"));

    let foreign = root.join("theirs");
    fs::create_dir_all(&foreign).unwrap();
    fs::write(foreign.join("notes.txt"), b"mine").unwrap();
    let err = demo::run(&DemoArgs { out: foreign.clone(), ..args }).unwrap_err().to_string();
    assert!(err.contains(s(&foreign)) && err.contains("--out"), "{err}");
    assert_eq!(files_under(&foreign).len(), 1);
    assert_eq!(fs::read(foreign.join("notes.txt")).unwrap(), b"mine");
}

/// The 19 real photos of `shared/data/monstree` (COLMAP binary model): our depth against
/// the sparse points, each in every view that observes it.
#[test]
fn monstree_depths_agree_with_the_sparse_points() {
    let data = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/data/monstree"));
    if !data.join("sparse").is_dir() {
        println!("skipped: {} is absent", data.display());
        return;
    }
    let out = fresh_dir("monstree").join("out");
    let input = Input::Colmap { sparse: data.join("sparse"), images: data.join("images") };
    let size = ProcessingSize { height: 224, width: 168 };
    let args = ReconstructArgs {
        size: Some(size),
        colmap: false,
        ..ReconstructArgs::new(input.clone(), out.clone())
    };
    let report = reconstruct::run(&args).unwrap_or_else(|e| panic!("{e}")).report;
    let scene = input.read().unwrap();
    let depths: Vec<Vec<f32>> = scene
        .views
        .iter()
        .map(|v| {
            let (shape, depth) = map(&out.join(format!("depth/{}.npy", v.stem)));
            assert_eq!(shape, [v.camera.height as usize, v.camera.width as usize]);
            depth
        })
        .collect();
    // Per view: observations, those where we have a depth, those within 5% of it.
    let tally = eval::sparse_agreement(&scene, &depths);
    println!("monstree at {size} in {} chunks, {:.0} s:", report.chunks.len(), report.timings.total_seconds);
    println!("{:<14}{:>7}{:>12}{:>14}{:>10}", "view", "chunk", "points", "within 5%", "coverage");
    for ((v, t), r) in scene.views.iter().zip(&tally).zip(&report.views) {
        let anchor = report.chunks[r.chunk].views[0] == v.name;
        println!(
            "{:<14}{:>6}{}{:>12}{:>14.3}{:>10.3}",
            v.name,
            r.chunk,
            if anchor { "*" } else { " " },
            t.observations,
            t.share(),
            r.valid_share
        );
    }
    let mut total = eval::SparseAgreement::default();
    tally.iter().for_each(|t| total.add(t));
    let agree = total.share();
    let agree_where_valid = total.within_5_percent as f64 / total.with_depth as f64;
    let coverage = report.views.iter().map(|v| v.valid_share).sum::<f64>() / report.views.len() as f64;
    println!(
        "all: {} observations, {:.3} within 5% ({:.3} of those with a depth), coverage {coverage:.3}, {} fused points",
        total.observations, agree, agree_where_valid, report.fused_points
    );
    // Measured at 224x168 (7 chunks): 0.898 within 5% with coverage 0.906 (0.932 of the
    // observations with a depth), and 0.898 with coverage 1.0 after a change of the
    // engine's defaults; the share within 5% over all observations counts a missing depth
    // as a miss, so it is the bound that holds either way.
    assert!(agree > 0.85 && coverage > 0.85, "within 5%: {agree}, coverage {coverage}");
}

/// `--weights` runs the network: random tiny weights (MODEL.md §6's test config) on the
/// small scene at 56x84 give every output of the contract, `points_head/S.npy` included,
/// at the images' own size; depth lies in the §1 range and Σ = 1 + exp(u) > 1 everywhere.
#[test]
fn weights_run_the_network_end_to_end() {
    let dir = fresh_dir("network");
    let weights = dir.join("tiny.safetensors");
    let config = s2smvs_network::Config::tiny();
    s2smvs_network::save_safetensors(&weights, &config, &s2smvs_network::init_weights(&config, 1)).unwrap();
    let scene = small_scene();
    let out = dir.join("out");
    let (code, _, stderr) = binary(&[
        "reconstruct",
        "--colmap",
        s(&scene.join("sparse")),
        "--images",
        s(&scene.join("images")),
        "--out",
        s(&out),
        "--size",
        "56x84",
        "--weights",
        s(&weights),
    ]);
    assert_eq!(code, Some(0), "{stderr:?}");
    let input = read_scene(scene);
    let cameras: Vec<_> = input.views.iter().map(|v| v.camera.resized(84, 56)).collect();
    let range = s2smvs_geometry::DepthRange::from_baselines(&s2smvs_geometry::rebase_to_first_view(&cameras))
        .unwrap();
    for view in &input.views {
        let (shape, depth) =
            s2smvs_outputs::npy::read_f32(&out.join(format!("depth/{}.npy", view.stem))).unwrap();
        assert_eq!(shape, [view.camera.height as usize, view.camera.width as usize]);
        let slack = 1e-3;
        assert!(depth
            .iter()
            .all(|d| *d as f64 >= range.min * (1.0 - slack) && *d as f64 <= range.max * (1.0 + slack)));
        let (_, confidence) =
            s2smvs_outputs::npy::read_f32(&out.join(format!("confidence/{}.npy", view.stem))).unwrap();
        assert!(confidence.iter().all(|c| *c > 1.0));
        let (shape, points) =
            s2smvs_outputs::npy::read_f32(&out.join(format!("points_head/{}.npy", view.stem))).unwrap();
        assert_eq!(shape, [view.camera.height as usize, view.camera.width as usize, 3]);
        assert!(points.iter().all(|p| p.is_finite()));
    }
}

/// Weights that record their training size (MODEL.md §6 `training.size`) run at it when
/// no `--size` is given (the small scene's own default would be 112x168). One run only:
/// building the network's pipelines takes most of a minute on lavapipe.
#[test]
fn weights_run_at_their_training_size_without_size() {
    let dir = fresh_dir("network-training-size");
    let weights = dir.join("trained.safetensors");
    let config = s2smvs_network::Config::tiny();
    let training = r#"{"size":"56x84","views":3,"note":"random weights"}"#;
    s2smvs_network::save_safetensors_with_training(
        &weights,
        &config,
        Some(training),
        &s2smvs_network::init_weights(&config, 1),
    )
    .unwrap();
    let scene = small_scene();
    let out = dir.join("out");
    let (code, _, stderr) = binary(&[
        "reconstruct",
        "--colmap",
        s(&scene.join("sparse")),
        "--images",
        s(&scene.join("images")),
        "--out",
        s(&out),
        "--weights",
        s(&weights),
        "--no-colmap",
    ]);
    assert_eq!(code, Some(0), "{stderr:?}");
    let report: Value = serde_json::from_slice(&fs::read(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["processing_size"], serde_json::json!({ "height": 56, "width": 84 }));
}

//! The bad-input table at the tool's level: scenes the engine cannot reconstruct,
//! arguments out of range, output folders that cannot or must not be written, a run
//! killed half way, a GPU request beyond the adapter and a lost device, and the
//! determinism of a rerun. One test per row; each refusal goes through the real binary
//! ([`assert_refused`]): exit 1 or 2, the culprit named, the output folder untouched.

mod common;
use common::*;

use s2smvs::classical::{Classical, ClassicalSettings, Views};
use s2smvs::tool::reconstruct::{self, Input, ReconstructArgs};
use s2smvs::tool::ToolError;
use s2smvs::{EngineError, Gpu, GpuError};
use s2smvs_geometry::{rebase_to_first_view, Camera, DepthRange};
use s2smvs_input::{load_image, read_colmap};
use s2smvs_outputs::colmap_dense::read_dense_map;
use s2smvs_outputs::{npy, read_ply};
use s2smvs_runtime::wgpu;
use s2smvs_scene::{render, write_scene, SceneSpec};
use serde_json::Value;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

const TABLE: &str = "bad_runs";

fn with(mut args: Vec<String>, extra: &[&str]) -> Vec<String> {
    args.extend(extra.iter().map(|s| s.to_string()));
    args
}

fn without_overwrite(args: Vec<String>) -> Vec<String> {
    args.into_iter().filter(|a| a != "--overwrite").collect()
}

/// Rewrites the text model of `scene` line by line: `image` gets each image's pose line
/// (`IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`) and its POINTS2D line and returns
/// the two lines to keep (None drops the image), `track` keeps or drops each
/// `(IMAGE_ID, POINT2D_IDX)` pair of a point; points left without a track are dropped.
fn edit_model(
    scene: &Path,
    image: impl Fn(u32, &str, &str) -> Option<(String, String)>,
    track: impl Fn(u32) -> bool,
) {
    let sparse = scene.join("sparse");
    let text = fs::read_to_string(sparse.join("images.txt")).unwrap();
    let mut lines = text.lines().filter(|l| !l.starts_with('#'));
    let mut images = String::new();
    while let (Some(pose), Some(points)) = (lines.next(), lines.next()) {
        let id: u32 = pose.split_whitespace().next().unwrap().parse().unwrap();
        if let Some((pose, points)) = image(id, pose, points) {
            images.push_str(&format!("{pose}\n{points}\n"));
        }
    }
    fs::write(sparse.join("images.txt"), images).unwrap();
    let text = fs::read_to_string(sparse.join("points3D.txt")).unwrap();
    let mut points = String::new();
    for line in text.lines().filter(|l| !l.starts_with('#')) {
        let fields: Vec<&str> = line.split_whitespace().collect();
        let kept: Vec<&[&str]> =
            fields[8..].chunks(2).filter(|pair| track(pair[0].parse().unwrap())).collect();
        if !kept.is_empty() {
            points.push_str(&fields[..8].join(" "));
            kept.iter().for_each(|pair| points.push_str(&format!(" {} {}", pair[0], pair[1])));
            points.push('\n');
        }
    }
    fs::write(sparse.join("points3D.txt"), points).unwrap();
}

/// The pose line of image `id` with `camera`'s pose.
fn pose_line(line: &str, camera: &Camera) -> String {
    let fields: Vec<&str> = line.split_whitespace().collect();
    let q = glam::DQuat::from_mat3(&camera.rotation).normalize();
    let t = camera.translation;
    format!("{} {} {} {} {} {} {} {} {}", fields[0], q.w, q.x, q.y, q.z, t.x, t.y, t.z, fields[8..].join(" "))
}

fn cameras_of(scene: &Path) -> Vec<Camera> {
    read_colmap(&scene.join("sparse"), &scene.join("images")).unwrap().cameras()
}

/// `camera` moved to `centre`, turned as it is.
fn moved_to(camera: &Camera, centre: glam::DVec3) -> Camera {
    Camera { translation: -(camera.rotation * centre), ..*camera }
}

#[test]
fn one_image_only_is_refused() {
    let scene = scene_copy(TABLE, "one-image");
    edit_model(&scene, |id, pose, points| (id == 1).then(|| (pose.into(), points.into())), |id| id == 1);
    let out = previous_run_copy(TABLE, "one-image");
    let sparse = scene.join("sparse");
    assert_refused(&strs(&reconstruct_args(&scene, &out)), Some(&out), &[s(&sparse), "1 view(s)"]);
}

#[test]
fn cameras_at_one_centre_are_refused_as_no_baseline() {
    let scene = scene_copy(TABLE, "one-centre");
    let cameras = cameras_of(&scene);
    let centre = cameras[0].centre();
    edit_model(
        &scene,
        |id, pose, points| {
            Some((pose_line(pose, &moved_to(&cameras[id as usize - 1], centre)), points.into()))
        },
        |_| true,
    );
    // The rotations still differ: only the centres coincide.
    let moved = cameras_of(&scene);
    assert!(moved.windows(2).all(|c| !c[0].rotation.abs_diff_eq(c[1].rotation, 1e-6)));
    let out = previous_run_copy(TABLE, "one-centre");
    assert_refused(
        &strs(&reconstruct_args(&scene, &out)),
        Some(&out),
        &["view_000.png, view_001.png, view_002.png are all at the same centre", "no baseline"],
    );
}

/// The rule (see `tool::scene_checks`): a view must share a sparse point or a piece of
/// its frustum within the depth range with another view of its chunk. View 1 turned
/// round at its own centre, its observations dropped (as SfM would have none), meets
/// neither.
#[test]
fn a_view_that_sees_nothing_the_others_see_is_named() {
    let scene = scene_copy(TABLE, "turned-away");
    let cameras = cameras_of(&scene);
    let half_turn = glam::DMat3::from_rotation_y(std::f64::consts::PI);
    let turned =
        moved_to(&Camera { rotation: half_turn * cameras[1].rotation, ..cameras[1] }, cameras[1].centre());
    edit_model(
        &scene,
        |id, pose, points| {
            Some(if id == 2 {
                (pose_line(pose, &turned), String::new())
            } else {
                (pose.into(), points.into())
            })
        },
        |id| id != 2,
    );
    let out = previous_run_copy(TABLE, "turned-away");
    assert_refused(
        &strs(&reconstruct_args(&scene, &out)),
        Some(&out),
        &["view_001.png sees nothing", "(view_000.png, view_002.png)", "no sparse point"],
    );
}

#[test]
fn depth_range_with_min_not_below_max_is_refused() {
    let out = previous_run_copy(TABLE, "range-order");
    for (min, max) in [("2", "1"), ("3", "3")] {
        let args = with(reconstruct_args(scene(TABLE), &out), &["--depth-range", min, max]);
        let refusal =
            assert_refused(&strs(&args), Some(&out), &[&format!("--depth-range {min} {max}"), "min < max"]);
        assert_eq!(refusal.code, 2);
    }
}

#[test]
fn depth_range_with_non_positive_values_is_refused() {
    let out = previous_run_copy(TABLE, "range-sign");
    for (min, max) in [("0", "5"), ("-1", "5"), ("-5", "-1")] {
        let args = with(reconstruct_args(scene(TABLE), &out), &["--depth-range", min, max]);
        assert_refused(&strs(&args), Some(&out), &[&format!("--depth-range {min} {max}"), "0 < min"]);
    }
}

#[test]
fn depth_range_with_non_finite_values_is_refused() {
    let out = previous_run_copy(TABLE, "range-finite");
    for (min, max, shown) in [("1", "inf", "1 inf"), ("NaN", "5", "NaN 5"), ("-inf", "1", "-inf 1")] {
        let args = with(reconstruct_args(scene(TABLE), &out), &["--depth-range", min, max]);
        assert_refused(&strs(&args), Some(&out), &[&format!("--depth-range {shown}"), "finite"]);
    }
}

#[test]
fn one_view_per_chunk_is_refused() {
    let out = previous_run_copy(TABLE, "per-chunk");
    for n in ["1", "0"] {
        let args = with(reconstruct_args(scene(TABLE), &out), &["--views-per-chunk", n]);
        assert_refused(&strs(&args), Some(&out), &[&format!("--views-per-chunk {n}"), "at least 2"]);
    }
}

#[test]
fn size_not_a_multiple_of_28_is_refused() {
    let out = previous_run_copy(TABLE, "size-multiple");
    let args = with(reconstruct_args(scene(TABLE), &out), &["--size", "84x100"]);
    assert_refused(&strs(&args), Some(&out), &["--size 84x100", "multiple of 28", "nearest: 112"]);
}

#[test]
fn size_zero_is_refused() {
    let out = previous_run_copy(TABLE, "size-zero");
    for size in ["0x112", "84x0"] {
        let args = with(reconstruct_args(scene(TABLE), &out), &["--size", size]);
        assert_refused(&strs(&args), Some(&out), &[&format!("--size {size}"), "positive multiple of 28"]);
    }
}

#[test]
fn a_non_empty_folder_without_overwrite_is_refused() {
    let out = previous_run_copy(TABLE, "no-overwrite");
    let args = without_overwrite(reconstruct_args(scene(TABLE), &out));
    assert_refused(&strs(&args), Some(&out), &[s(&out), "not empty", "--overwrite"]);
}

/// Tests run as root, whom permissions do not stop: a folder that cannot be created is
/// one whose parent is a regular file.
#[test]
fn an_output_folder_under_a_regular_file_is_refused() {
    let dir = fresh_dir(TABLE, "under-a-file");
    fs::write(dir.join("file"), b"mine").unwrap();
    let out = dir.join("file").join("out");
    assert_refused(&strs(&reconstruct_args(scene(TABLE), &out)), Some(&dir), &[s(&out), "is a file"]);
}

#[test]
fn an_output_path_that_is_a_regular_file_is_refused() {
    let dir = fresh_dir(TABLE, "is-a-file");
    let out = dir.join("out");
    fs::write(&out, b"mine").unwrap();
    assert_refused(&strs(&reconstruct_args(scene(TABLE), &out)), Some(&dir), &[s(&out), "not a folder"]);
}

/// An image that does not decode refuses the run before the output folder exists, and
/// leaves an earlier run untouched under `--overwrite`.
#[test]
fn an_image_that_does_not_decode_is_refused_before_anything_is_written() {
    let scene = scene_copy(TABLE, "bad-image");
    let png = scene.join("images/view_002.png");
    let bytes = fs::read(&png).unwrap();
    fs::write(&png, &bytes[..bytes.len() / 2]).unwrap();
    let fresh = fresh_dir(TABLE, "bad-image-fresh").join("out");
    assert_refused(&strs(&reconstruct_args(&scene, &fresh)), None, &["view_002.png"]);
    assert!(!fresh.exists(), "a refused run created {}", fresh.display());
    let out = previous_run_copy(TABLE, "bad-image");
    assert_refused(&strs(&reconstruct_args(&scene, &out)), Some(&out), &["view_002.png"]);
}

#[test]
fn unreadable_weights_leave_the_earlier_run_untouched() {
    let dir = fresh_dir(TABLE, "bad-weights");
    let weights = dir.join("model.safetensors");
    fs::write(&weights, b"not a safetensors file").unwrap();
    let out = previous_run_copy(TABLE, "bad-weights");
    let args = with(reconstruct_args(scene(TABLE), &out), &["--weights", s(&weights)]);
    assert_refused(&strs(&args), Some(&out), &["--weights", &format!("weights file {}", s(&weights))]);
}

/// A size whose point maps alone exceed any adapter's binding limit (3 views at
/// 28000x28000: 28 GB) is refused before the images are even resized, naming the tensor;
/// in network mode, the images tensor (9 GB).
#[test]
fn a_size_beyond_the_adapters_limits_is_refused_naming_the_tensor() {
    let out = previous_run_copy(TABLE, "huge-size");
    let args = with(reconstruct_args(scene(TABLE), &out), &["--size", "28000x28000"]);
    assert_refused(&strs(&args), Some(&out), &["--size 28000x28000", "tensor `points`", "binds at most"]);
    let weights = fresh_dir(TABLE, "huge-size-weights").join("tiny.safetensors");
    let config = s2smvs_network::Config::tiny();
    s2smvs_network::save_safetensors(&weights, &config, &s2smvs_network::init_weights(&config, 1)).unwrap();
    let args = with(args, &["--weights", s(&weights)]);
    assert_refused(&strs(&args), Some(&out), &["--size 28000x28000", "tensor `images`", "binds at most"]);
}

/// Polls `future` to completion: wgpu's native futures are ready at once, and the tests
/// must not pull in an executor for that.
fn block_on<F: std::future::Future>(future: F) -> F::Output {
    let mut future = std::pin::pin!(future);
    let mut context = std::task::Context::from_waker(std::task::Waker::noop());
    loop {
        if let std::task::Poll::Ready(value) = future.as_mut().poll(&mut context) {
            return value;
        }
        std::thread::yield_now();
    }
}

/// A device made the way an application makes one, wrapped with `Gpu::from_device`.
fn application_gpu() -> Gpu {
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let adapter = block_on(instance.request_adapter(&wgpu::RequestAdapterOptions::default())).unwrap();
    let (device, queue) = block_on(adapter.request_device(&wgpu::DeviceDescriptor::default())).unwrap();
    Gpu::from_device(device, queue, &adapter.get_info())
}

fn is_device_lost(e: &EngineError) -> bool {
    matches!(e, EngineError::Gpu(GpuError::DeviceLost(_)))
}

/// A device the application destroys (as a driver reset would lose it) makes the
/// pipeline and the tool return `GpuError::DeviceLost`, not hang or panic, and the tool
/// writes nothing.
#[test]
fn a_lost_device_is_a_typed_error() {
    let model = read_colmap(&scene(TABLE).join("sparse"), &scene(TABLE).join("images")).unwrap();
    let gpu = application_gpu();
    let kernels = Classical::new(&gpu).unwrap();
    gpu.device.destroy();
    let cameras = rebase_to_first_view(&model.cameras());
    let (w, h) = (cameras[0].width as usize, cameras[0].height as usize);
    let images = vec![0.5f32; cameras.len() * 3 * w * h];
    let views = Views { images: &images, cameras: &cameras };
    let range = DepthRange::new(0.5, 20.0).unwrap();
    match kernels.reconstruct(&gpu, &views, range, &ClassicalSettings::default()) {
        Err(e) if is_device_lost(&e) => {}
        Err(e) => panic!("expected a lost device, got {e:?}"),
        Ok(_) => panic!("a destroyed device reconstructed"),
    }

    let gpu = application_gpu();
    gpu.device.destroy();
    let out = fresh_dir(TABLE, "device-lost").join("out");
    let input = Input::Colmap { sparse: scene(TABLE).join("sparse"), images: scene(TABLE).join("images") };
    match reconstruct::run_on(&gpu, &ReconstructArgs::new(input, out.clone())) {
        Err(ToolError::Engine { source, .. }) if is_device_lost(&source) => {}
        other => panic!("expected the tool to report a lost device, got {other:?}"),
    }
    assert!(!out.exists());
}

#[test]
fn a_rerun_on_the_same_adapter_is_bit_identical() {
    let first = previous_run_copy(TABLE, "determinism");
    let second = fresh_dir(TABLE, "determinism-again").join("out");
    let run = Command::new(env!("CARGO_BIN_EXE_s2smvs"))
        .args(reconstruct_args(scene(TABLE), &second))
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let (a, b) = (run_files(&first), run_files(&second));
    assert_eq!(a.iter().map(|f| &f.0).collect::<Vec<_>>(), b.iter().map(|f| &f.0).collect::<Vec<_>>());
    let differ: Vec<&PathBuf> = a.iter().zip(&b).filter(|(x, y)| x.1 != y.1).map(|(x, _)| &x.0).collect();
    assert!(differ.is_empty(), "files differ between two identical runs: {differ:?}");
}

/// The writer's pid if `name` is one of the temp names of `s2smvs_outputs::atomic`.
fn temp_pid(name: &str) -> Option<u32> {
    name.rsplit_once(".tmp-").and_then(|(_, pid)| pid.parse().ok())
}

/// Asserts that every result file under `out` is complete (it parses), and returns the
/// temp files found.
fn complete_files_and_temps(out: &Path) -> Vec<PathBuf> {
    let mut temps = Vec::new();
    for (relative, bytes) in snapshot(out) {
        let Some(bytes) = bytes else { continue };
        let path = out.join(&relative);
        let name = relative.file_name().unwrap().to_str().unwrap();
        if temp_pid(name).is_some() {
            temps.push(relative);
            continue;
        }
        let problem = match relative.extension().and_then(|e| e.to_str()) {
            Some("npy") => npy::read_f32(&path).err().map(|e| e.to_string()),
            Some("png") => load_image(&path).err().map(|e| e.to_string()),
            Some("bin") => read_dense_map(&path).err().map(|e| e.to_string()),
            Some("ply") => read_ply(&path).err().map(|e| e.to_string()),
            Some("json") => serde_json::from_slice::<Value>(&bytes).err().map(|e| e.to_string()),
            _ => None,
        };
        assert!(problem.is_none(), "{} is not a complete file: {problem:?}", relative.display());
    }
    temps
}

/// A run killed (SIGKILL) half way through writing over an earlier complete run: only
/// complete files, no report.json (the earlier one went before the first new file),
/// `eval` refuses the folder, and a rerun completes and clears the dead run's temp files.
#[test]
fn a_run_killed_half_way_leaves_a_recognisably_incomplete_folder() {
    // Enough chunks that the run is still going when its first maps appear.
    let root = fresh_dir(TABLE, "killed");
    let scene = root.join("scene");
    write_scene(&render(&SceneSpec { views: 10, ..SCENE }), &scene).unwrap();
    let out = previous_run_copy(TABLE, "killed");
    let earlier = snapshot(&out);
    let args = with(reconstruct_args(&scene, &out), &["--views-per-chunk", "2"]);
    let mut child = Command::new(env!("CARGO_BIN_EXE_s2smvs")).args(&args).spawn().unwrap();
    // Not `snapshot`: a temp file listed may be renamed before it is read.
    let new_maps = || {
        fs::read_dir(out.join("depth")).into_iter().flatten().flatten().any(|entry| {
            let relative = Path::new("depth").join(entry.file_name());
            let written = fs::read(entry.path()).ok().map(Some);
            temp_pid(&entry.file_name().to_string_lossy()).is_none()
                && written.is_some_and(|bytes| earlier.get(&relative) != Some(&bytes))
        })
    };
    while !new_maps() {
        assert!(child.try_wait().unwrap().is_none(), "the run ended before it wrote a depth map");
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap();
    let status = child.wait().unwrap();
    assert!(status.code().is_none(), "the run finished before it was killed; the scene is too small");

    assert!(!out.join("report.json").exists(), "a report beside a killed run's maps");
    let temps = complete_files_and_temps(&out);
    let pid = child.id();
    assert!(
        temps.iter().all(|t| temp_pid(t.file_name().unwrap().to_str().unwrap()) == Some(pid)),
        "temp files of another writer: {temps:?}"
    );

    assert_refused(
        &["eval", "--pred", s(&out), "--gt", s(&scene)],
        Some(&out),
        &["report.json", "not a complete reconstruction"],
    );

    // Whatever the kill interrupted, the dead run has a temp file here; the user's file stays.
    fs::write(out.join(format!("depth/view_000.npy.tmp-{pid}")), b"half").unwrap();
    fs::write(out.join("notes.txt"), b"mine").unwrap();
    let rerun = Command::new(env!("CARGO_BIN_EXE_s2smvs")).args(&args).output().unwrap();
    assert!(rerun.status.success(), "{}", String::from_utf8_lossy(&rerun.stderr));
    assert!(out.join("report.json").is_file());
    let temps = complete_files_and_temps(&out);
    assert!(temps.is_empty(), "stale temp files after a complete rerun: {temps:?}");
    assert_eq!(fs::read(out.join("notes.txt")).unwrap(), b"mine");
}

/// The device destroyed from another thread at 20 points of a running reconstruction
/// (0 to 152 ms in; a run takes about 100 ms on lavapipe here): every run either
/// completes or returns `GpuError::DeviceLost` — no panic, no hang, no other error, even
/// when the loss lands between a submission and its readback.
#[test]
fn a_device_lost_mid_run_is_a_typed_error() {
    let model = read_colmap(&scene(TABLE).join("sparse"), &scene(TABLE).join("images")).unwrap();
    let cameras = rebase_to_first_view(&model.cameras());
    let (w, h) = (cameras[0].width as usize, cameras[0].height as usize);
    let images = vec![0.5f32; cameras.len() * 3 * w * h];
    let views = Views { images: &images, cameras: &cameras };
    let range = DepthRange::new(0.5, 20.0).unwrap();
    let mut lost = 0;
    for delay_ms in (0u64..20).map(|i| i * 8) {
        let gpu = application_gpu();
        let kernels = Classical::new(&gpu).unwrap();
        let device = gpu.device.clone();
        let destroyer = std::thread::spawn(move || {
            std::thread::sleep(std::time::Duration::from_millis(delay_ms));
            device.destroy();
        });
        let result = kernels.reconstruct(&gpu, &views, range, &ClassicalSettings::default());
        destroyer.join().unwrap();
        match result {
            Ok(_) => {}
            Err(e) if is_device_lost(&e) => lost += 1,
            Err(e) => panic!("destroyed {delay_ms} ms in: expected a lost device, got {e:?}"),
        }
    }
    assert!(lost > 0, "no run saw its device lost");
}

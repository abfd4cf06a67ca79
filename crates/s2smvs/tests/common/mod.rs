//! The harness of the bad-input tables (`bad_*.rs`): a valid small scene and a complete
//! earlier run to spoil, and [`assert_refused`], which runs the real binary and checks
//! the four promises of a refusal: a non-zero exit that is not a panic, a message that
//! names the culprit, no panic text, and an output folder holding exactly what it held
//! before (names and bytes; no temp files, no new folders).

#![allow(dead_code)] // each table uses the part of the harness it needs

use s2smvs_scene::{render, write_scene, SceneSpec};
use serde_json::Value;
use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

/// 3 views of the synthetic room, small enough that a full run takes seconds on lavapipe.
pub const SCENE: SceneSpec = SceneSpec::demo(3, 112, 84, 7);

/// A fresh, empty folder for one test of `table` (a test binary's name).
pub fn fresh_dir(table: &str, label: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("s2smvs-refusals").join(table).join(label);
    let _ = fs::remove_dir_all(&dir);
    fs::create_dir_all(&dir).unwrap();
    dir
}

/// The valid scene of `table` (COLMAP text model in `sparse/`, PNGs in `images/`), written
/// once per test binary. Tests copy it before spoiling anything.
pub fn scene(table: &str) -> &'static Path {
    static SCENE_DIR: OnceLock<PathBuf> = OnceLock::new();
    SCENE_DIR.get_or_init(|| {
        let dir = fresh_dir(table, "scene");
        write_scene(&render(&SCENE), &dir).unwrap();
        dir
    })
}

/// A private copy of the valid scene to spoil.
pub fn scene_copy(table: &str, label: &str) -> PathBuf {
    let dir = fresh_dir(table, &format!("{label}-scene"));
    copy_dir(scene(table), &dir);
    dir
}

/// The output folder of one complete classical run on the valid scene, made once.
fn previous_run(table: &str) -> &'static Path {
    static RUN: OnceLock<PathBuf> = OnceLock::new();
    RUN.get_or_init(|| {
        let out = fresh_dir(table, "previous-run").join("out");
        let scene = scene(table);
        let status = Command::new(env!("CARGO_BIN_EXE_s2smvs"))
            .args(["reconstruct", "--colmap"])
            .arg(scene.join("sparse"))
            .arg("--images")
            .arg(scene.join("images"))
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        assert!(
            status.status.success(),
            "the valid scene must reconstruct: {}",
            String::from_utf8_lossy(&status.stderr)
        );
        assert!(out.join("report.json").is_file());
        out
    })
}

/// A private copy of a complete earlier run's output folder: a refused run given
/// `--overwrite` into it must leave it exactly as it is.
pub fn previous_run_copy(table: &str, label: &str) -> PathBuf {
    let out = fresh_dir(table, &format!("{label}-out"));
    copy_dir(previous_run(table), &out);
    out
}

pub fn copy_dir(from: &Path, to: &Path) {
    fs::create_dir_all(to).unwrap();
    for entry in fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            fs::copy(entry.path(), target).unwrap();
        }
    }
}

/// Every entry under `dir` (folders too, so a stray empty folder counts) with its bytes
/// (`None` for folders). A missing `dir` is an empty snapshot.
pub fn snapshot(dir: &Path) -> BTreeMap<PathBuf, Option<Vec<u8>>> {
    let mut out = BTreeMap::new();
    fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<PathBuf, Option<Vec<u8>>>) {
        for entry in fs::read_dir(dir).into_iter().flatten().flatten() {
            let path = entry.path();
            let relative = path.strip_prefix(root).unwrap().to_path_buf();
            if entry.file_type().unwrap().is_dir() {
                out.insert(relative, None);
                walk(root, &path, out);
            } else {
                out.insert(relative, Some(fs::read(&path).unwrap()));
            }
        }
    }
    walk(dir, dir, &mut out);
    out
}

/// What a refused run printed.
#[derive(Debug)]
pub struct Refusal {
    pub code: i32,
    pub stderr: String,
}

/// Runs `s2smvs args` and asserts it is refused cleanly: exit status 1 or 2 (never a
/// panic's 101 or a signal), stderr naming every one of `culprits`, no panic text, and
/// `out` (if given) unchanged. Returns what it printed, for row-specific checks.
pub fn assert_refused(args: &[&str], out: Option<&Path>, culprits: &[&str]) -> Refusal {
    let before = out.map(snapshot);
    let run = Command::new(env!("CARGO_BIN_EXE_s2smvs")).args(args).output().unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr).into_owned();
    let code = run.status.code();
    assert!(
        matches!(code, Some(1) | Some(2)),
        "{args:?}: expected exit status 1 or 2, got {code:?}; stderr:\n{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{args:?} panicked:\n{stderr}");
    let ours: Vec<&str> = stderr.lines().filter(|l| l.starts_with("s2smvs")).collect();
    assert!(!ours.is_empty(), "{args:?}: no `s2smvs: error:` line; stderr:\n{stderr}");
    for culprit in culprits {
        assert!(
            ours.iter().any(|l| l.contains(culprit)),
            "{args:?}: the message does not name `{culprit}`:\n{stderr}"
        );
    }
    if let (Some(out), Some(before)) = (out, before) {
        let after = snapshot(out);
        let changed: Vec<_> = before
            .keys()
            .chain(after.keys())
            .filter(|k| before.get(*k) != after.get(*k))
            .collect::<std::collections::BTreeSet<_>>()
            .into_iter()
            .collect();
        assert!(changed.is_empty(), "{args:?}: the output folder changed at {changed:?}");
    }
    Refusal { code: code.unwrap(), stderr }
}

/// `reconstruct` arguments for a COLMAP scene folder, writing over `out`.
pub fn reconstruct_args(scene: &Path, out: &Path) -> Vec<String> {
    let show = |p: &Path| p.display().to_string();
    vec![
        "reconstruct".into(),
        "--colmap".into(),
        show(&scene.join("sparse")),
        "--images".into(),
        show(&scene.join("images")),
        "--out".into(),
        show(out),
        "--overwrite".into(),
    ]
}

pub fn s(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// `&[String]` as the `&[&str]` that [`assert_refused`] takes.
pub fn strs(args: &[String]) -> Vec<&str> {
    args.iter().map(String::as_str).collect()
}

/// Every file of a run and its bytes, with the wall-clock fields of report.json and of
/// the chunks' markers dropped (`tool::report` names them: `timings`, `*_seconds`, `stages`).
pub fn run_files(out: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    fn drop_timings(value: &mut Value) {
        match value {
            Value::Object(map) => {
                map.retain(|k, _| k != "timings" && k != "stages" && !k.ends_with("_seconds"));
                map.values_mut().for_each(drop_timings);
            }
            Value::Array(items) => items.iter_mut().for_each(drop_timings),
            _ => {}
        }
    }
    snapshot(out)
        .into_iter()
        .filter_map(|(path, bytes)| Some((path, bytes?)))
        .map(|(path, bytes)| {
            // Every marker carries its run's costs: report.json and the chunks' markers.
            if path == Path::new("report.json") || path.starts_with("chunks") {
                let mut report: Value = serde_json::from_slice(&bytes).unwrap();
                drop_timings(&mut report);
                (path, serde_json::to_vec(&report).unwrap())
            } else {
                (path, bytes)
            }
        })
        .collect()
}

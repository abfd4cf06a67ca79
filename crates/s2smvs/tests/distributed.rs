//! One run spread over processes: `s2smvs plan`, `reconstruct --plan DIR/plan.json --chunk
//! K` and `fuse DIR`, through the real binary. Their outputs are the plain run's bytes;
//! a chunk is idempotent and is run again in full after a crash; `fuse` refuses missing
//! or incomplete chunks by name; every refusal (of `plan`, of a chunk, of `fuse`) leaves
//! the folder exactly as it was.

mod common;
use common::*;

use s2smvs_scene::{render, write_scene, SceneSpec};
use serde_json::Value;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

const TABLE: &str = "distributed";
/// 7 views in chunks of 3: four chunks, each view output once, some views in two chunks.
const SCENE7: SceneSpec = SceneSpec::demo(7, 112, 84, 5);
const PER_CHUNK: &str = "3";

fn run_ok(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_s2smvs")).args(args).output().unwrap();
    assert!(out.status.success(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn scene7() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = fresh_dir(TABLE, "scene7");
        write_scene(&render(&SCENE7), &dir).unwrap();
        dir
    })
}

/// `plan` arguments for `scene` into `out`.
fn plan_args(scene: &Path, out: &Path) -> Vec<String> {
    let mut args = reconstruct_args(scene, out);
    args[0] = "plan".into();
    args.retain(|a| a != "--overwrite");
    args.extend(["--views-per-chunk".into(), PER_CHUNK.into()]);
    args
}

fn chunk_count(dir: &Path) -> usize {
    let plan: Value = serde_json::from_slice(&fs::read(dir.join("plan.json")).unwrap()).unwrap();
    plan["chunk_count"].as_u64().unwrap() as usize
}

fn run_chunk(dir: &Path, k: usize) -> String {
    run_ok(&["reconstruct", "--plan", s(&dir.join("plan.json")), "--chunk", &k.to_string()])
}

/// A folder planned (not run) for the 7-view scene, made once; tests copy it.
fn planned() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let out = fresh_dir(TABLE, "planned").join("out");
        run_ok(&strs(&plan_args(scene7(), &out)));
        out
    })
}

/// The planned folder with every chunk run, in reverse order, and fused; made once.
fn distributed() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let out = fresh_dir(TABLE, "distributed").join("out");
        copy_dir(planned(), &out);
        let chunks = chunk_count(&out);
        assert!(chunks >= 3, "the scene should make several chunks, not {chunks}");
        for k in (0..chunks).rev() {
            assert!(run_chunk(&out, k).starts_with("Reconstructed chunk"));
        }
        run_ok(&["fuse", s(&out)]);
        out
    })
}

#[test]
fn plan_then_every_chunk_then_fuse_gives_the_plain_runs_bytes() {
    let planned = snapshot(planned());
    assert_eq!(planned.keys().map(|p| p.to_str().unwrap()).collect::<Vec<_>>(), ["plan.json"]);
    let plain = fresh_dir(TABLE, "plain").join("out");
    let mut args = reconstruct_args(scene7(), &plain);
    args.extend(["--views-per-chunk".into(), PER_CHUNK.into()]);
    run_ok(&strs(&args));
    let (a, b) = (run_files(&plain), run_files(distributed()));
    assert_eq!(a.iter().map(|f| &f.0).collect::<Vec<_>>(), b.iter().map(|f| &f.0).collect::<Vec<_>>());
    let differ: Vec<&PathBuf> = a.iter().zip(&b).filter(|(x, y)| x.1 != y.1).map(|(x, _)| &x.0).collect();
    assert!(differ.is_empty(), "plain and distributed runs differ in {differ:?}");
    for expected in
        ["points.ply", "report.json", "chunks/0.json", "fusion/view_000.npy", "depth/view_006.npy"]
    {
        assert!(a.iter().any(|(p, _)| p == Path::new(expected)), "{expected} missing");
    }
    // The report says fusion read each view back once.
    let report: Value = serde_json::from_slice(&fs::read(plain.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["fusion_loads"], 7);
    assert!(report["fused_points"].as_u64().unwrap() > 10_000, "{}", report["fused_points"]);
}

#[test]
fn a_complete_chunk_is_left_as_it_is_and_a_broken_one_is_run_again() {
    let out = fresh_dir(TABLE, "rerun").join("out");
    copy_dir(distributed(), &out);
    let before = snapshot(&out);
    assert!(run_chunk(&out, 1).starts_with("Already complete: chunk 1"));
    assert_eq!(snapshot(&out), before, "rerunning a complete chunk changed the folder");

    // As a crash half way through chunk 1 leaves it: some of its files written, no marker
    // (and so no valid report), a temp file of the dead writer.
    let marker: Value = serde_json::from_slice(&fs::read(out.join("chunks/1.json")).unwrap()).unwrap();
    let stem = marker["views"][0]["stem"].as_str().unwrap().to_string();
    fs::remove_file(out.join("chunks/1.json")).unwrap();
    fs::remove_file(out.join(format!("fusion/{stem}.npy"))).unwrap();
    let stale = out.join(format!("depth/{stem}.npy.tmp-{}", u32::MAX));
    fs::write(&stale, b"half").unwrap();
    assert!(run_chunk(&out, 1).starts_with("Reconstructed chunk 1"));
    run_ok(&["fuse", s(&out)]);
    assert!(!stale.exists(), "fuse leaves the dead chunk run's temp file");
    assert_eq!(run_files(&out), run_files(distributed()));
}

#[test]
fn fuse_refuses_missing_and_incomplete_chunks_by_name() {
    let out = fresh_dir(TABLE, "incomplete").join("out");
    copy_dir(planned(), &out);
    let refusal =
        assert_refused(&["fuse", s(&out)], Some(&out), &["chunk 0 (anchor view_000.png): no chunks/0.json"]);
    assert!(refusal.stderr.contains(&format!(
        "{} of {} chunks are not complete",
        chunk_count(&out),
        chunk_count(&out)
    )));

    // Every chunk done but one view's fusion input gone, and one marker of another plan.
    copy_dir(distributed(), &out);
    fs::remove_file(out.join("report.json")).unwrap();
    fs::remove_file(out.join("fusion/view_000.npy")).unwrap();
    let mut marker: Value = serde_json::from_slice(&fs::read(out.join("chunks/1.json")).unwrap()).unwrap();
    marker["plan_sha256"] = "0".repeat(64).into();
    fs::write(out.join("chunks/1.json"), serde_json::to_vec(&marker).unwrap()).unwrap();
    let refusal = assert_refused(
        &["fuse", s(&out)],
        Some(&out),
        &[
            "chunk 0 (anchor view_000.png): fusion/view_000.npy is missing",
            "chunks/1.json belongs to another plan",
        ],
    );
    assert!(refusal.stderr.contains("2 of"), "{}", refusal.stderr);
    assert_refused(&["fuse", s(&out.join("nowhere"))], None, &["plan.json", "cannot read the plan"]);
}

#[test]
fn plan_checks_every_input_before_it_writes() {
    // A spoiled image is refused by name, and the folder (an earlier run) stays as it was.
    let scene = scene_copy(TABLE, "bad-image");
    fs::write(scene.join("images/view_002.png"), b"not a png").unwrap();
    let out = fresh_dir(TABLE, "bad-image-out").join("out");
    copy_dir(planned(), &out);
    let mut args = plan_args(&scene, &out);
    args.push("--overwrite".into());
    assert_refused(&strs(&args), Some(&out), &["view_002.png"]);
    // Without --overwrite, a folder that holds anything is refused.
    assert_refused(&strs(&plan_args(scene7(), &out)), Some(&out), &["--overwrite"]);
    let fresh = fresh_dir(TABLE, "bad-image-fresh").join("out");
    assert_refused(&strs(&plan_args(&scene, &fresh)), None, &["view_002.png"]);
    assert!(!fresh.exists());
}

/// A copy of the planned folder whose plan.json `edit` changed.
fn edited_plan(label: &str, edit: impl FnOnce(&mut Value)) -> PathBuf {
    let out = fresh_dir(TABLE, label).join("out");
    copy_dir(planned(), &out);
    let mut plan: Value = serde_json::from_slice(&fs::read(out.join("plan.json")).unwrap()).unwrap();
    edit(&mut plan);
    fs::write(out.join("plan.json"), serde_json::to_vec_pretty(&plan).unwrap()).unwrap();
    out
}

#[test]
fn a_chunk_refuses_a_bad_plan_or_index_before_it_writes() {
    let plan_of = |dir: &Path| dir.join("plan.json").display().to_string();
    let chunk = |dir: &Path, k: &str| {
        ["reconstruct".to_string(), "--plan".into(), plan_of(dir), "--chunk".into(), k.into()]
    };
    let out = fresh_dir(TABLE, "index").join("out");
    copy_dir(planned(), &out);
    let refusal = assert_refused(&strs(&chunk(&out, "99")), Some(&out), &["--chunk 99", "has chunks 0 to"]);
    assert_eq!(refusal.code, 2);
    assert_refused(&strs(&chunk(&out.join("elsewhere"), "0")), None, &["plan.json", "cannot read the plan"]);
    fs::write(out.join("plan.json"), b"{\"format\": ").unwrap();
    assert_refused(&strs(&chunk(&out, "0")), Some(&out), &["plan.json", "not a plan written by s2smvs plan"]);

    let rows: [(&str, Box<dyn FnOnce(&mut Value)>, &[&str]); 7] = [
        (
            "version",
            Box::new(|p| p["tool"] = "s2smvs 0.0.1".into()),
            &["written by s2smvs 0.0.1", "plan again"],
        ),
        ("format", Box::new(|p| p["format"] = "s2smvs-plan/0".into()), &["format \"s2smvs-plan/0\""]),
        ("view-index", Box::new(|p| p["chunks"][0]["views"][1] = 70.into()), &["chunks[0]: views"]),
        (
            "outputs",
            Box::new(|p| p["chunks"][1]["outputs"] = p["chunks"][0]["outputs"].clone()),
            &["chunks[1]: outputs"],
        ),
        (
            "stem",
            Box::new(|p| p["views"][3]["stem"] = "../../evil".into()),
            &["views[3] (view_003.png): stem"],
        ),
        (
            "camera",
            Box::new(|p| p["views"][2]["camera"]["fx"] = (-1.0).into()),
            &["views[2] (view_002.png): camera"],
        ),
        (
            "weights",
            Box::new(|p| {
                p["mode"] = "network".into();
                p["weights"] = serde_json::json!({ "path": "/nonexistent/w.safetensors", "sha256": "0" });
            }),
            &["--weights /nonexistent/w.safetensors"],
        ),
    ];
    for (label, edit, culprits) in rows {
        let out = edited_plan(label, edit);
        assert_refused(&strs(&chunk(&out, "0")), Some(&out), culprits);
    }
    // Weights whose SHA-256 is not the plan's: refused before they are loaded.
    let out = edited_plan("weights-digest", |p| p["mode"] = "network".into());
    let weights = out.parent().unwrap().join("w.safetensors");
    fs::write(&weights, b"not the planned weights").unwrap();
    let mut plan: Value = serde_json::from_slice(&fs::read(out.join("plan.json")).unwrap()).unwrap();
    plan["weights"] = serde_json::json!({ "path": s(&weights), "sha256": "0".repeat(64) });
    fs::write(out.join("plan.json"), serde_json::to_vec_pretty(&plan).unwrap()).unwrap();
    assert_refused(
        &strs(&chunk(&out, "0")),
        Some(&out),
        &["w.safetensors: SHA-256", "the plan was made with 0000"],
    );
}

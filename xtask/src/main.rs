//! `cargo xtask <task>`: benchmarks (figures printed, never asserted) and tools.

mod bench_classical;
mod bench_kernels;
mod bench_network;
mod bench_scale;
mod bench_spatial;
mod eval_suite;
mod eval_table;
mod slurm_check;
mod training_scenes;

use std::process::ExitCode;

const USAGE: &str = "usage: cargo xtask <task>

tasks:
  bench [--views N] [--size HxW] [--hypotheses T]
        global cost volume vs sequence-to-one volumes (default 8 views, 476x644, T = 128)
  bench-spatial [--views N] [--both-variants]
        the network's convolution and pooling kernels at base-config shapes (GFLOP/s)
  bench-kernels [--views N] [--global-tokens N] [--repeats N] [--both-variants] [--only matmul|attention]
        matmul and fused attention at ViT-B shapes next to the adapter's FMA peak (GFLOP/s)
  bench-network [--config base|tiny] [--size HxW] [--views 2,4,8,16] [--kernel-profile]
        the network forward with random weights: a table of seconds, GFLOP/s and peak
        memory per stage and per view for each view count, next to the FMA peak
        measured before and after each forward
  eval-suite [--split tune|heldout] [--size HxW] [--views V] [--per-family N] [--families a,b]
             [--sparse both|with|without] [--monstree DIR] [--monstree-size HxW] [--no-monstree]
             [--keep] [--out DIR]
        the classical mode on one split's generated scenes (every family, with and without
        sparse points) and on ../shared/data/monstree: MODEL.md §7 metrics per scene, medians
        per family, AUSE (default tune, 476x644, 8 views, 1 scene per family, target/eval-suite)
  training-scenes --count N [--views V] [--size HxW] [--seed S] --out DIR
        N generated scenes of the tune split (seeds S.., every family in turn; default
        8 views at 476x644, seed 0): COLMAP text model, PNGs, ground-truth depth .npy and
        scene.json each, and DIR/scenes.json; held-out seeds are refused
  bench-scale [--views 16,64,256,1024] [--size 84x112] [--views-per-chunk 8]
        the whole tool on scenes along a long camera path (classical mode): seconds per
        view and peak RSS for the run and for fusion alone, one process per view count
  slurm-check [--keep]
        starts a single-node Slurm here (slurm-wlm and munge on loopback), runs a 24-view
        scene through deploy/slurm in chunks of 8 and compares it byte for byte with a
        single-process run; stops what it started
  k8s-check [--kubernetes-version 1.29.0,1.33.0]
        validates deploy/k8s/*.yaml against the Kubernetes schema of each version, strictly
        (python3 with kubernetes-validate: pip install kubernetes-validate)
  eval-table --scenes DIR [--split tune|heldout [--per-family N] [--views V] [--size HxW]]
             [--weights FILE] [--pred NAME=DIR ...] [--monstree DIR [--monstree-size HxW]] [--json FILE]
        MODEL.md §7 metrics on generated scenes: the classical first stage, the full
        classical mode, the network (engine) and depth maps written elsewhere (the
        trainer's ablations, xtask/python/evaluate.py); means over the scenes; --split
        first renders that split's suite into DIR (default 1 per family, 4 views, 84x112);
        --monstree adds the sparse-point agreement of the classical mode and the network
  init-weights --config tiny|base --seed N --out FILE
        deterministic random S2S-MVS weights (safetensors, MODEL.md §6)
  check-ply FILE
        reads a points.ply with a standard reader (python3 + trimesh: pip install trimesh)";

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let result = match args.first().map(String::as_str) {
        Some("bench") => bench_classical::run(&args[1..]),
        Some("bench-spatial") => bench_spatial::run(&args[1..]),
        Some("bench-network") => bench_network::run(&args[1..]),
        Some("bench-kernels") => bench_kernels::run(&args[1..]),
        Some("bench-scale") => bench_scale::run(&args[1..]),
        Some("bench-scale-one") => bench_scale::run_one(&args[1..]),
        Some("bench-scale-fuse") => bench_scale::run_fuse(&args[1..]),
        Some("slurm-check") => slurm_check::run(&args[1..]),
        Some("k8s-check") => k8s_check(&args[1..]),
        Some("eval-table") => eval_table::run(&args[1..]),
        Some("init-weights") => init_weights(&args[1..]),
        Some("training-scenes") => training_scenes::run(&args[1..]),
        Some("eval-suite") => eval_suite::run(&args[1..]),
        Some("check-ply") => check_ply(&args[1..]),
        Some("-h" | "--help") => {
            println!("{USAGE}");
            Ok(())
        }
        _ => Err(USAGE.to_string()),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(message) => {
            eprintln!("{message}");
            ExitCode::FAILURE
        }
    }
}

/// Value of `--name` in `args`, if given.
pub fn flag<'a>(args: &'a [String], name: &str) -> Result<Option<&'a str>, String> {
    match args.iter().position(|a| a == name) {
        None => Ok(None),
        Some(i) => args.get(i + 1).map(|v| Some(v.as_str())).ok_or_else(|| format!("{name} needs a value")),
    }
}

/// `HxW` as (height, width).
pub fn size(text: &str) -> Result<(u32, u32), String> {
    let (h, w) = text.split_once('x').ok_or_else(|| format!("size `{text}` is not HxW"))?;
    let parse = |v: &str| v.parse::<u32>().map_err(|_| format!("size `{text}` is not HxW"));
    Ok((parse(h)?, parse(w)?))
}

/// The manifests against each Kubernetes version's schema; unknown fields are errors.
fn k8s_check(args: &[String]) -> Result<(), String> {
    let versions = flag(args, "--kubernetes-version")?.unwrap_or("1.29.0,1.33.0");
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/k8s");
    let mut manifests: Vec<std::path::PathBuf> = std::fs::read_dir(&dir)
        .map_err(|e| format!("{}: {e}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "yaml"))
        .collect();
    manifests.sort();
    for version in versions.split(',') {
        let status = std::process::Command::new("python3")
            .args(["-m", "kubernetes_validate", "--strict", "--kubernetes-version", version])
            .args(&manifests)
            .status()
            .map_err(|e| format!("python3: {e}"))?;
        if !status.success() {
            return Err(format!(
                "k8s-check: the manifests do not validate against Kubernetes {version} \
                 (or kubernetes-validate is missing: pip install kubernetes-validate)"
            ));
        }
    }
    println!("k8s-check: {} manifests valid against Kubernetes {versions}", manifests.len());
    Ok(())
}

fn init_weights(args: &[String]) -> Result<(), String> {
    let config = match flag(args, "--config")? {
        Some("tiny") => s2smvs_network::Config::tiny(),
        Some("base") => s2smvs_network::Config::base(),
        other => return Err(format!("--config must be tiny or base, got {other:?}")),
    };
    let seed = flag(args, "--seed")?.unwrap_or("0").parse::<u64>().map_err(|e| format!("--seed: {e}"))?;
    let out = flag(args, "--out")?.ok_or("--out FILE is required")?;
    let tensors = s2smvs_network::init_weights(&config, seed);
    s2smvs_network::save_safetensors(std::path::Path::new(out), &config, &tensors)
        .map_err(|e| e.to_string())?;
    println!("wrote {} tensors to {out}", tensors.len());
    Ok(())
}

/// The output contract seen from outside: a standard PLY reader must load the cloud.
fn check_ply(args: &[String]) -> Result<(), String> {
    let file = args.first().ok_or("check-ply needs the PLY file")?;
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/python/check_ply.py");
    let status = std::process::Command::new("python3")
        .arg(script)
        .arg(file)
        .status()
        .map_err(|e| format!("could not run python3: {e}"))?;
    status.success().then_some(()).ok_or_else(|| format!("{file} failed the check (see above)"))
}

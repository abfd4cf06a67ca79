//! `cargo xtask bench-scale`: the whole tool on scenes of more and more views along a long
//! camera path (`s2smvs_scene::render_along_path`), classical mode at a small size: time
//! per view and peak resident memory (`VmHWM`) for the whole run (plain `reconstruct`:
//! plan, chunks, fusion) and for fusion alone (`s2smvs fuse` on the same folder). Each
//! run and each fusion alone runs in a child process of its own, so that none inherits
//! another's peak (nor the GPU driver's memory, in fusion's case); the peak is reset
//! (`/proc/self/clear_refs`) once the scene is on disk.

use crate::{flag, size};
use s2smvs::tool::fuse::{self, FuseArgs};
use s2smvs::tool::processing_size::ProcessingSize;
use s2smvs::tool::reconstruct::{self, Input, ReconstructArgs};
use s2smvs_scene::{render_along_path, write_scene, SceneSpec};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

const DEFAULT_VIEWS: &str = "16,64,256,1024";
const DEFAULT_SIZE: &str = "84x112";

pub fn run(args: &[String]) -> Result<(), String> {
    let views: Vec<usize> = flag(args, "--views")?
        .unwrap_or(DEFAULT_VIEWS)
        .split(',')
        .map(|v| v.trim().parse().map_err(|_| format!("--views: {v:?} is not a number")))
        .collect::<Result<_, _>>()?;
    let size_text = flag(args, "--size")?.unwrap_or(DEFAULT_SIZE);
    size(size_text)?;
    let per_chunk = flag(args, "--views-per-chunk")?.unwrap_or("8");
    let root = std::env::temp_dir().join(format!("s2smvs-bench-scale-{}", std::process::id()));
    let exe = std::env::current_exe().map_err(|e| e.to_string())?;
    println!(
        "bench-scale: classical mode at {size_text} (H x W), chunks of {per_chunk}, scenes along a path; \
         peak RSS is VmHWM of a process of its own per row"
    );
    println!(
        "{:>6} {:>7} {:>9} {:>8} {:>10} {:>9} {:>10} {:>9} {:>11} {:>7}",
        "views",
        "chunks",
        "run s",
        "s/view",
        "peak MiB",
        "points",
        "fusion s",
        "ms/view",
        "fusion MiB",
        "loads"
    );
    for n in views {
        let dir = root.join(n.to_string());
        let child = |args: &[&str]| -> Result<String, String> {
            let out = Command::new(&exe)
                .args(args)
                .arg("--dir")
                .arg(&dir)
                .output()
                .map_err(|e| format!("starting {}: {e}", exe.display()))?;
            if !out.status.success() {
                return Err(format!("{n} views: {}", String::from_utf8_lossy(&out.stderr)));
            }
            Ok(String::from_utf8_lossy(&out.stdout).trim_end().to_string())
        };
        let views = n.to_string();
        let run = child(&[
            "bench-scale-one",
            "--views",
            &views,
            "--size",
            size_text,
            "--views-per-chunk",
            per_chunk,
        ]);
        let fusion =
            run.as_ref().map_err(Clone::clone).and_then(|_| child(&["bench-scale-fuse", "--views", &views]));
        let _ = std::fs::remove_dir_all(&dir);
        println!("{} {}", run?, fusion?);
    }
    let _ = std::fs::remove_dir_all(&root);
    Ok(())
}

/// One row, in this process: render, reconstruct, fuse again alone.
pub fn run_one(args: &[String]) -> Result<(), String> {
    let n: usize = flag(args, "--views")?.ok_or("--views N")?.parse().map_err(|_| "--views N")?;
    let (height, width) = size(flag(args, "--size")?.ok_or("--size HxW")?)?;
    let per_chunk: usize =
        flag(args, "--views-per-chunk")?.unwrap_or("8").parse().map_err(|_| "--views-per-chunk")?;
    let dir = PathBuf::from(flag(args, "--dir")?.ok_or("--dir DIR")?);
    let scene = dir.join("scene");
    write_scene(&render_along_path(&SceneSpec::demo(n, width, height, 3)), &scene)
        .map_err(|e| e.to_string())?;

    reset_peak()?;
    let start = Instant::now();
    let input = Input::Colmap { sparse: scene.join("sparse"), images: scene.join("images") };
    let args = ReconstructArgs {
        size: Some(ProcessingSize { height, width }),
        views_per_chunk: per_chunk,
        colmap: false,
        ..ReconstructArgs::new(input, dir.join("out"))
    };
    let report = reconstruct::run(&args).map_err(|e| e.to_string())?.report;
    let run_seconds = start.elapsed().as_secs_f64();
    let mib = peak()? as f64 / (1024.0 * 1024.0);
    print!(
        "{n:>6} {:>7} {run_seconds:>9.1} {:>8.3} {mib:>10.1} {:>9}",
        report.chunks.len(),
        run_seconds / n as f64,
        report.fused_points
    );
    Ok(())
}

/// Fusion alone of a row's folder, in this process.
pub fn run_fuse(args: &[String]) -> Result<(), String> {
    let n: usize = flag(args, "--views")?.ok_or("--views N")?.parse().map_err(|_| "--views N")?;
    let dir = PathBuf::from(flag(args, "--dir")?.ok_or("--dir DIR")?);
    reset_peak()?;
    let start = Instant::now();
    let fused = fuse::run(&FuseArgs { dir: dir.join("out") }).map_err(|e| e.to_string())?.report;
    let seconds = start.elapsed().as_secs_f64();
    let mib = peak()? as f64 / (1024.0 * 1024.0);
    print!("{seconds:>10.2} {:>9.1} {mib:>11.1} {:>7}", 1000.0 * seconds / n as f64, fused.fusion_loads);
    Ok(())
}

/// Resets this process's peak RSS to its current RSS (Linux 4.0+).
fn reset_peak() -> Result<(), String> {
    std::fs::write(Path::new("/proc/self/clear_refs"), b"5")
        .map_err(|e| format!("/proc/self/clear_refs: {e}"))
}

fn peak() -> Result<u64, String> {
    s2smvs::tool::report::peak_rss_bytes().ok_or_else(|| "no VmHWM in /proc/self/status".to_string())
}

//! The network forward at a configuration's full size, stage by stage: seconds, the
//! FLOP each stage does by the architecture's count, GFLOP/s, and peak GPU memory, for
//! several view counts (memory must grow linearly: no (V·N)² buffers). With
//! `--kernel-profile`, also the time per kernel entry point from GPU timestamps.

use crate::{flag, size};
use s2smvs::network::{stage_totals, NetworkGpu};
use s2smvs::Gpu;
use s2smvs_geometry::{rebase_to_first_view, Camera, DepthRange};
use s2smvs_kernels::network::elementwise::Elementwise;
use s2smvs_network::{init_weights, stage_multiply_adds, Config, Model};
use s2smvs_scene::{render, SceneSpec};

/// FLOP (2 per multiply-add) per stage of one forward, by the architecture's count.
fn flops(c: &Config, views: usize, h: usize, w: usize) -> Vec<(&'static str, f64)> {
    stage_multiply_adds(c, views, h, w).into_iter().map(|(stage, n)| (stage, 2.0 * n as f64)).collect()
}

/// One forward's figures.
struct Run {
    views: usize,
    total: f64,
    stages: Vec<(String, f64)>,
    flops: Vec<(&'static str, f64)>,
    peak: u64,
    /// The fma peak (GFLOP/s) measured just before and just after this forward: on a
    /// shared host the CPUs' speed drifts over a forward of minutes, so the ratio to the
    /// peak is given against both ends.
    fma_peak: [f64; 2],
}

impl Run {
    fn stage(&self, name: &str) -> Option<f64> {
        self.stages.iter().find(|(n, _)| n == name).map(|(_, s)| *s)
    }

    fn work(&self, name: &str) -> Option<f64> {
        self.flops.iter().find(|(n, _)| *n == name).map(|(_, f)| *f)
    }
}

const MIB: f64 = (1 << 20) as f64;

pub fn run(args: &[String]) -> Result<(), String> {
    let config = match flag(args, "--config")?.unwrap_or("base") {
        "tiny" => Config::tiny(),
        "base" => Config::base(),
        other => return Err(format!("--config must be tiny or base, got {other}")),
    };
    let (height, width) = size(flag(args, "--size")?.unwrap_or("476x644"))?;
    let views: Vec<usize> = flag(args, "--views")?
        .unwrap_or("2,4")
        .split(',')
        .map(|v| v.parse().map_err(|e| format!("--views: {e}")))
        .collect::<Result<_, _>>()?;
    let kernel_profile = args.iter().any(|a| a == "--kernel-profile");
    let gpu = Gpu::new().map_err(|e| e.to_string())?;
    println!("adapter: {}", gpu.report);
    // The adapter's own ceiling, measured in this process (the CPUs may be shared), and
    // again after every forward.
    let elementwise = Elementwise::new(&gpu).map_err(|e| e.to_string())?;
    let fma_peak = || elementwise.fma_peak(&gpu, 1 << 16, 3).map_err(|e| e.to_string());
    let mut peak = fma_peak()?;
    println!("fma peak: {peak:.1} GFLOP/s");
    let model = Model::from_tensors(config.clone(), init_weights(&config, 1)).map_err(|e| e.to_string())?;
    let network = NetworkGpu::new(&gpu, &model).map_err(|e| e.to_string())?;
    drop(model);
    let weights = gpu.memory().current;
    println!("resident weights: {:.0} MiB", weights as f64 / MIB);
    if kernel_profile {
        gpu.start_kernel_profile().map_err(|e| e.to_string())?;
    }
    let mut runs = Vec::new();
    for v in views {
        let scene = render(&SceneSpec::demo(v, width, height, 1));
        let mut images = Vec::new();
        for view in &scene.views {
            for c in 0..3 {
                images.extend(view.image.pixels().map(|p| p.0[c] as f32 / 255.0));
            }
        }
        let cameras: Vec<Camera> =
            rebase_to_first_view(&scene.views.iter().map(|s| s.camera).collect::<Vec<_>>());
        let range = DepthRange::from_baselines(&cameras).map_err(|e| e.to_string())?;
        gpu.reset_peak_memory();
        let start = std::time::Instant::now();
        let maps =
            network.forward(&gpu, &images, &cameras, &range, true).map_err(|e| format!("{v} views: {e}"))?;
        let total = start.elapsed().as_secs_f64();
        let stages = stage_totals(&maps.stages);
        let memory_peak = gpu.memory().peak;
        drop(maps);
        println!(
            "{v} views at {height}x{width}: {total:.2} s, peak GPU memory {:.0} MiB",
            memory_peak as f64 / MIB
        );
        if kernel_profile {
            print_kernel_profile(&gpu, total);
        }
        let before = peak;
        peak = fma_peak()?;
        if kernel_profile {
            // Drop the peak kernel's own dispatches from the next forward's profile.
            gpu.take_kernel_profile();
        }
        runs.push(Run {
            views: v,
            total,
            stages,
            flops: flops(&config, v, height as usize, width as usize),
            peak: memory_peak,
            fma_peak: [before, peak],
        });
        // After every run, so that a long series stopped early still leaves its table.
        print_tables(&runs, weights);
    }
    Ok(())
}

/// Time per kernel entry point over one forward, longest first, and its share of the
/// forward's wall time (the rest passes outside dispatches: recording, submission and
/// the waits between stages).
fn print_kernel_profile(gpu: &Gpu, total: f64) {
    let (kernels, untimed) = gpu.take_kernel_profile();
    let timed: f64 = kernels.iter().map(|k| k.seconds).sum();
    println!("\nseconds per kernel ({timed:.2} s of {total:.2} s in timed dispatches)");
    println!("{:<28} {:<32} {:>10} {:>10} {:>7}", "file", "pipeline", "dispatches", "seconds", "share");
    for k in &kernels {
        let share = 100.0 * k.seconds / total;
        println!("{:<28} {:<32} {:>10} {:>10.3} {share:>6.1}%", k.file, k.pipeline, k.dispatches, k.seconds);
    }
    if untimed > 0 {
        println!("{untimed} dispatches untimed (past the timestamps one stage holds)");
    }
}

/// Seconds and GFLOP/s per stage (GFLOP by the architecture's count; stages without
/// arithmetic to speak of show only seconds), peak memory, and the memory above the
/// resident weights per view: constant across rows when memory grows linearly.
fn print_tables(runs: &[Run], weights: u64) {
    let Some(first) = runs.first() else { return };
    let names: Vec<&str> = first.stages.iter().map(|(n, _)| n.as_str()).collect();
    let header = |unit: &str| {
        let stages: String = names.iter().map(|n| format!(" {n:>12}")).collect();
        format!("{:>5} {:>9}{stages}  ({unit})", "views", "total")
    };
    println!("\nseconds per stage");
    println!("{}  {:>9} {:>9}", header("s"), "peak MiB", "MiB/view");
    for r in runs {
        let stages: String = names
            .iter()
            .map(|n| r.stage(n).map_or(format!(" {:>12}", "-"), |s| format!(" {s:>12.3}")))
            .collect();
        let above = r.peak.saturating_sub(weights) as f64 / MIB;
        println!(
            "{:>5} {:>9.2}{stages}  {:>9.0} {:>9.1}",
            r.views,
            r.total,
            r.peak as f64 / MIB,
            above / r.views as f64
        );
    }
    println!(
        "\nGFLOP/s per stage; the fma peak before and after each forward, and the total's share of each"
    );
    println!("{}  {:>14} {:>14}", header("GFLOP/s"), "peak before", "peak after");
    for r in runs {
        let rate = |n: &str| match (r.work(n), r.stage(n)) {
            (Some(f), Some(s)) => format!(" {:>12.1}", f / 1e9 / s),
            _ => format!(" {:>12}", "-"),
        };
        let stages: String = names.iter().map(|n| rate(n)).collect();
        let all = r.flops.iter().map(|(_, f)| f).sum::<f64>() / 1e9 / r.total;
        let [before, after] = r.fma_peak;
        println!(
            "{:>5} {all:>9.1}{stages}  {before:>6.1} ({:>4.1}%) {after:>6.1} ({:>4.1}%)",
            r.views,
            100.0 * all / before,
            100.0 * all / after
        );
    }
    println!(
        "\npeak MiB includes {:.0} MiB of resident weights; MiB/view is the rest divided by the views",
        weights as f64 / MIB
    );
}

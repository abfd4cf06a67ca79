//! The network forward at a configuration's full size, stage by stage: seconds, the
//! FLOP each stage does by the architecture's count, GFLOP/s, and peak GPU memory, for
//! several view counts (memory must grow linearly: no (V·N)² buffers).

use crate::{flag, size};
use s2smvs::network::{stage_totals, NetworkGpu};
use s2smvs::Gpu;
use s2smvs_geometry::{rebase_to_first_view, Camera, DepthRange};
use s2smvs_network::{init_weights, Config, Model};
use s2smvs_scene::{render, SceneSpec};

/// Multiply-adds ×2 per stage of one forward (matmuls, convolutions, attention).
fn flops(c: &Config, views: usize, h: usize, w: usize) -> Vec<(&'static str, f64)> {
    let (d, n) = (c.dim as f64, ((h / c.patch) * (w / c.patch)) as f64);
    let v = views as f64;
    let mlp = c.mlp_ratio as f64;
    // Per token per block: qkv 3d², proj d², MLP 2·mlp·d²; attention 2·N·d per token.
    let block =
        |tokens: f64, sequence: f64| tokens * 2.0 * (4.0 + 2.0 * mlp) * d * d + tokens * 4.0 * sequence * d;
    let encoder = c.encoder_depth as f64 * v * block(n + 1.0, n + 1.0)
        + v * n * 2.0 * d * 3.0 * (c.patch * c.patch) as f64;
    let trunk = c.steps as f64 * (block(v * n, n) + block(v * n, v * n));
    // Each merge MLP: 2d→d then d→d, plus its 14/14 (ray, 6 channels) or 2/2 (cost, T
    // channels) patch embedding.
    let merge = v * n * 2.0 * (2.0 * d * d + d * d);
    let ray = merge + v * n * 2.0 * d * 6.0 * (c.patch * c.patch) as f64;
    let cost = merge + v * 4.0 * n * 2.0 * d * c.hypotheses as f64 * 4.0;
    let (h4, w4) = ((h / 4) as f64, (w / 4) as f64);
    // Stem 7x7 3→64 at H/2, four 3x3 64→64 at H/4.
    let matcher =
        v * (2.0 * 49.0 * 3.0 * 64.0 * (h / 2 * w / 2) as f64 + 4.0 * 2.0 * 9.0 * 64.0 * 64.0 * h4 * w4);
    let f = c.head_features as f64;
    let head = v * 2.0 * 9.0 * f * f * h4 * w4 * 8.0; // dominated by the finest refinenet's 3x3 convs
    vec![
        ("encoder", encoder),
        ("matcher", matcher),
        ("ray tokens", ray),
        ("cost tokens", cost),
        ("trunk", trunk),
        ("head", head),
    ]
}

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
    let gpu = Gpu::new().map_err(|e| e.to_string())?;
    println!("adapter: {}", gpu.report);
    let model = Model::from_tensors(config.clone(), init_weights(&config, 1)).map_err(|e| e.to_string())?;
    let network = NetworkGpu::new(&gpu, &model).map_err(|e| e.to_string())?;
    drop(model);
    for v in views {
        let scene = render(&SceneSpec { views: v, width, height, seed: 1 });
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
        println!(
            "{v} views at {height}x{width}: {total:.2} s, peak GPU memory {:.0} MiB",
            gpu.memory().peak as f64 / (1 << 20) as f64
        );
        let counted = flops(&config, v, height as usize, width as usize);
        for (name, seconds) in &stages {
            let work = counted.iter().find(|(n, _)| n == name).map(|(_, f)| *f);
            match work {
                Some(f) => println!(
                    "  {name:>14}: {seconds:8.3} s  {:8.1} GFLOP  {:6.1} GFLOP/s",
                    f / 1e9,
                    f / 1e9 / seconds
                ),
                None => println!("  {name:>14}: {seconds:8.3} s"),
            }
        }
        let all: f64 = counted.iter().map(|(_, f)| f).sum();
        println!(
            "  {:>14}: {total:8.3} s  {:8.1} GFLOP  {:6.1} GFLOP/s",
            "forward",
            all / 1e9,
            all / 1e9 / total
        );
    }
    Ok(())
}

//! The paper's claim in numbers: one global cost volume for all views against the
//! conventional sequence-to-one volume of every view, same features and cost.

use crate::{flag, size};
use s2smvs::classical::{Classical, ClassicalSettings, Views, VolumeSource};
use s2smvs::Gpu;
use s2smvs_geometry::{rebase_to_first_view, Camera, DepthRange};
use s2smvs_scene::{render, SceneSpec};

pub fn run(args: &[String]) -> Result<(), String> {
    let views =
        flag(args, "--views")?.unwrap_or("8").parse::<usize>().map_err(|e| format!("--views: {e}"))?;
    let (height, width) = size(flag(args, "--size")?.unwrap_or("476x644"))?;
    let hypotheses = flag(args, "--hypotheses")?
        .unwrap_or("128")
        .parse::<usize>()
        .map_err(|e| format!("--hypotheses: {e}"))?;
    let gpu = Gpu::new().map_err(|e| e.to_string())?;
    println!("adapter: {}", gpu.report);
    let scene = render(&SceneSpec::demo(views, width, height, 1));
    let mut images = Vec::new();
    for view in &scene.views {
        for c in 0..3 {
            images.extend(view.image.pixels().map(|p| p.0[c] as f32 / 255.0));
        }
    }
    let cameras: Vec<Camera> =
        rebase_to_first_view(&scene.views.iter().map(|v| v.camera).collect::<Vec<_>>());
    let range = DepthRange::from_baselines(&cameras).map_err(|e| e.to_string())?;
    let classical = Classical::new(&gpu).map_err(|e| e.to_string())?;
    let settings = ClassicalSettings { hypotheses, ..ClassicalSettings::first_stage_only() };
    let input = Views { images: &images, cameras: &cameras };
    println!(
        "{views} views at {height}x{width}, T = {hypotheses}, depth range [{:.3}, {:.3}]",
        range.min, range.max
    );
    // Warm-up: pipeline compilation and first-touch allocation are not what is measured.
    classical
        .first_stage_cells(&gpu, &input, range, &settings, VolumeSource::Global)
        .map_err(|e| e.to_string())?;
    let mut measured = Vec::new();
    for (name, source, stage) in [
        ("global", VolumeSource::Global, "global cost volume"),
        ("sequence-to-one", VolumeSource::SequenceToOne, "sequence-to-one volumes"),
    ] {
        let (_, report) =
            classical.first_stage_cells(&gpu, &input, range, &settings, source).map_err(|e| e.to_string())?;
        let volume: f64 =
            report.stages.iter().filter(|(n, _)| n == stage || n == "view volumes").map(|(_, t)| t).sum();
        let total: f64 = report.stages.iter().map(|(_, t)| t).sum();
        println!(
            "{name:>16}: cost volumes {volume:8.3} s (stage 1 total {total:.3} s), peak GPU memory {:.1} MiB{}",
            report.peak_memory as f64 / (1 << 20) as f64,
            report.grids.first().map(|g| format!(", grid {} x {} x {} cells", g[0], g[1], g[2])).unwrap_or_default()
        );
        measured.push(volume);
    }
    println!("ratio sequence-to-one / global: {:.2}x", measured[1] / measured[0]);
    Ok(())
}

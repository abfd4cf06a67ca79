//! The classical mode end to end on scenes with known answers.

use s2smvs::classical::{Classical, ClassicalSettings, Consistency, Views, VolumeSource};
use s2smvs::Gpu;
use s2smvs_geometry::DepthRange;
use s2smvs_tests::{fronto_parallel_rig, render_plane};

const PLANE_DEPTH: f64 = 4.0;

/// Share of `depth` values within `tolerance` (in log depth) of the plane.
fn share_near_plane(depth: &[f32], tolerance: f64) -> f64 {
    let near =
        depth.iter().filter(|d| **d > 0.0 && ((**d as f64) / PLANE_DEPTH).ln().abs() <= tolerance).count();
    near as f64 / depth.len() as f64
}

/// A fronto-parallel textured plane seen by 4 cameras (baselines 8-11% of its depth).
///
/// Stage 1 alone (MODEL.md §3-§4, 64 bins of 7.5%) is biased by its stride-4 features:
/// a source view's feature is interpolated between 8x8 blocks 4 px apart, and the
/// interpolated vector correlates best where the projection falls on a block, up to
/// 2 px of disparity (about 15% of depth at this small size) from the truth. Measured:
/// 75% of cells within one bin, 89% within two. The default stages (two sweeps with
/// exact blocks around the median-filtered stage-1 depth) put 95% of pixels within
/// one bin of the default 128 (3.7%) and 88% within 1%; the misses are image borders
/// that fewer views see.
#[test]
fn fronto_parallel_plane_comes_out_at_its_depth() {
    let gpu = Gpu::new().expect("GPU adapter");
    let classical = Classical::new(&gpu).unwrap();
    let (w, h) = (160, 120);
    let cams = fronto_parallel_rig(4, w, h);
    let images = render_plane(&cams, PLANE_DEPTH);
    let views = Views { images: &images, cameras: &cams };
    let range = DepthRange::from_baselines(&cams).unwrap();

    let settings = ClassicalSettings { hypotheses: 64, ..ClassicalSettings::first_stage_only() };
    let (cells, _) =
        classical.first_stage_cells(&gpu, &views, range, &settings, VolumeSource::Global).unwrap();
    let depth: Vec<f32> = gpu.read(&cells.depth).unwrap();
    let bin = range.log_span() / 63.0;
    let (one, two) = (share_near_plane(&depth, bin), share_near_plane(&depth, 2.0 * bin));
    println!(
        "stage 1: {:.1}% of cells within one bin ({:.1}%), {:.1}% within two",
        100.0 * one,
        100.0 * bin,
        100.0 * two
    );
    assert!(one >= 0.65 && two >= 0.8, "stage 1: {one:.3} within one bin, {two:.3} within two");

    let settings = ClassicalSettings::default();
    let full = classical.reconstruct(&gpu, &views, range, &settings).unwrap();
    let maps = full.read(&gpu).unwrap();
    let bin = range.log_span() / (settings.hypotheses - 1) as f64;
    let (in_bin, in_percent) = (share_near_plane(&maps.depth, bin), share_near_plane(&maps.depth, 0.01));
    println!(
        "all stages: {:.1}% of pixels within one bin ({:.1}%), {:.1}% within 1%",
        100.0 * in_bin,
        100.0 * bin,
        100.0 * in_percent
    );
    println!("{:?}", full.report);
    assert!(in_bin >= 0.92, "all stages: {in_bin:.3} within one bin");
    assert!(in_percent >= 0.85, "all stages: {in_percent:.3} within 1%");
    // Point maps: the z of view 0's points is its depth.
    let i = 60 * 160 + 80;
    assert!(maps.depth[i] > 0.0 && (maps.points[3 * i + 2] - maps.depth[i]).abs() < 1e-4 * maps.depth[i]);
}

/// Inputs larger than one storage binding are split, never truncated: with bindings
/// capped at the size of the point maps (one tensor, like the global grid, that must
/// fit), the features go into two pages and the fine sweep's volumes into one chunk per
/// view, and the depth maps are bit-identical to the unsplit run.
#[test]
fn splitting_tensors_over_bindings_changes_nothing() {
    let cams = fronto_parallel_rig(4, 96, 72);
    let images = render_plane(&cams, PLANE_DEPTH);
    let views = Views { images: &images, cameras: &cams };
    let range = DepthRange::from_baselines(&cams).unwrap();
    let mut settings = ClassicalSettings { hypotheses: 32, ..ClassicalSettings::default() };
    settings.sweeps[1].hypotheses = 48;
    let run = |gpu: &Gpu| {
        let classical = Classical::new(gpu).unwrap();
        classical.reconstruct(gpu, &views, range, &settings).unwrap().read(gpu).unwrap().depth
    };
    let whole = run(&Gpu::new().unwrap());
    let mut small = Gpu::new().unwrap();
    // Point maps: 4 views x 96 x 72 x 3 floats. Features are 108 KiB per view (three
    // views a page), fine-sweep volumes 48 x 48 x 36 floats, exactly one view a chunk.
    small.limit_storage_binding(4 * 4 * 96 * 72 * 3);
    let split = run(&small);
    assert!(whole.iter().filter(|d| **d > 0.0).count() > whole.len() / 2);
    assert_eq!(whole, split);
}

/// Six views whose tensors exceed the binding limit (the features need more than four
/// pages of one view each; the point maps, a single tensor, do not fit either) are refused
/// before any work with an error that names the first tensor the preflight
/// (`Classical::check_fits`) finds too large, the point maps, never truncated.
#[test]
fn tensors_beyond_the_binding_limit_are_refused_by_name() {
    let cams = fronto_parallel_rig(6, 64, 48);
    let images = render_plane(&cams, PLANE_DEPTH);
    let mut gpu = Gpu::new().unwrap();
    gpu.limit_storage_binding(4 * 64 * 16 * 12);
    let classical = Classical::new(&gpu).unwrap();
    let views = Views { images: &images, cameras: &cams };
    let range = DepthRange::from_baselines(&cams).unwrap();
    match classical.reconstruct(&gpu, &views, range, &ClassicalSettings::default()) {
        Err(s2smvs::EngineError::Gpu(s2smvs::GpuError::TensorTooLarge { name, .. })) => {
            assert_eq!(name, "points")
        }
        Err(e) => panic!("unexpected error {e}"),
        Ok(_) => panic!("six views cannot fit four pages of one view each"),
    }
}

/// The optional stages run and stay on the plane: range refinement (a second global pass
/// over the stage-1 depths' percentiles; measured 7x narrower than the §1 range here,
/// its width set by stage-1 outliers) and the consistency filter (which only removes
/// pixels, here a few at the borders, never moves them).
#[test]
fn optional_stages_keep_the_plane() {
    let gpu = Gpu::new().unwrap();
    let classical = Classical::new(&gpu).unwrap();
    let cams = fronto_parallel_rig(4, 96, 72);
    let images = render_plane(&cams, PLANE_DEPTH);
    let views = Views { images: &images, cameras: &cams };
    let range = DepthRange::from_baselines(&cams).unwrap();
    let plain = ClassicalSettings::default();
    let consistency = Consistency { min_views: 1, max_reprojection_px: 1.0, max_relative_depth: 0.01 };
    let optional =
        ClassicalSettings { range_refinement: true, consistency: Some(consistency), ..plain.clone() };
    let run = |s: &ClassicalSettings| classical.reconstruct(&gpu, &views, range, s).unwrap();
    let (base, extra) = (run(&plain), run(&optional));
    assert_eq!(extra.report.ranges.len(), 2, "a second global pass ran");
    let (lo, hi) = extra.report.ranges[1];
    assert!(lo < PLANE_DEPTH && PLANE_DEPTH < hi && hi / lo < range.max / range.min / 4.0, "[{lo}, {hi}]");
    let (base, extra) = (base.read(&gpu).unwrap().depth, extra.read(&gpu).unwrap().depth);
    let valid = |d: &[f32]| d.iter().filter(|x| **x > 0.0).count();
    assert!(
        valid(&extra) < valid(&base) && valid(&extra) * 2 > base.len(),
        "{} of {}",
        valid(&extra),
        base.len()
    );
    let kept_on_plane = share_near_plane(&extra, 0.01) * base.len() as f64 / valid(&extra) as f64;
    println!(
        "optional stages: {} of {} pixels kept, {kept_on_plane:.3} of them within 1%",
        valid(&extra),
        base.len()
    );
    assert!(kept_on_plane >= 0.9, "{kept_on_plane:.3} of the kept pixels within 1%");
}

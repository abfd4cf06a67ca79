//! The global cost volume against the conventional per-view volumes it replaces.

use s2smvs::classical::{Classical, ClassicalSettings, Views, VolumeSource};
use s2smvs::Gpu;
use s2smvs_geometry::DepthRange;
use s2smvs_scene::{render, SceneSpec};
use s2smvs_tests::scene_views;

/// On the textured synthetic scene, stage-1 depth from the one shared global volume and
/// from eight sequence-to-one volumes (same features, same cost, every view as the
/// reference) agree within one hypothesis bin on most cells where both are valid.
/// They are not identical by construction: the global volume is sampled trilinearly
/// from a grid of about 4-pixel cells, the per-view volumes at their own rays.
#[test]
fn global_and_sequence_to_one_depths_agree_within_a_bin() {
    let gpu = Gpu::new().expect("GPU adapter");
    let classical = Classical::new(&gpu).unwrap();
    let scene = render(&SceneSpec::demo(8, 168, 112, 3));
    let (images, cameras) = scene_views(&scene);
    let views = Views { images: &images, cameras: &cameras };
    let range = DepthRange::from_baselines(&cameras).unwrap();
    let settings = ClassicalSettings { hypotheses: 64, ..ClassicalSettings::first_stage_only() };
    let depth = |source| {
        let (cells, report) = classical.first_stage_cells(&gpu, &views, range, &settings, source).unwrap();
        (gpu.read::<f32>(&cells.depth).unwrap(), report)
    };
    let (global, global_report) = depth(VolumeSource::Global);
    let (per_view, per_view_report) = depth(VolumeSource::SequenceToOne);
    let bin = range.log_span() / 63.0;
    let both: Vec<(f32, f32)> =
        global.iter().zip(&per_view).filter(|(a, b)| **a > 0.0 && **b > 0.0).map(|(a, b)| (*a, *b)).collect();
    let share_within = |bins: f64| {
        let agree = both.iter().filter(|(a, b)| ((*a as f64) / (*b as f64)).ln().abs() <= bins * bin).count();
        agree as f64 / both.len() as f64
    };
    let (share, share_two) = (share_within(1.0), share_within(2.0));
    let valid = both.len() as f64 / global.len() as f64;
    println!(
        "global vs sequence-to-one: {:.1}% of {} cells valid in both agree within one bin ({:.1}%), {:.1}% within two; grid {:?}",
        100.0 * share,
        both.len(),
        100.0 * bin,
        100.0 * share_two,
        global_report.grids
    );
    println!("global stages {:?}\nsequence-to-one stages {:?}", global_report.stages, per_view_report.stages);
    assert!(valid >= 0.8, "only {:.1}% of cells valid in both", 100.0 * valid);
    // Measured: 55% within one bin, see the print for two. Both volumes carry stage
    // 1's interpolation bias (tests/classical_depth.rs), in different places.
    assert!(
        share >= 0.5 && share_two >= 0.6,
        "only {share:.3} agree within one bin, {share_two:.3} within two"
    );
}

//! The committed checkpoint (`weights/s2smvs-synthetic-small.safetensors`, made by the
//! trainer in `xtask/python/`, see `weights/README.md`) still reconstructs: it loads with
//! the strict §6 loader, records its training size and views, and on a generated scene
//! of the held-out split at that size the engine's depth keeps the inlier ratio the
//! checkpoint was measured at. Random tiny weights score 0.017 and 0.032 there (seeds 0
//! and 7, measured with the PyTorch model), a quarter of the checkpoint's 0.120, so a
//! change that breaks trained weights (a kernel, the loader, a convention of the
//! geometry) fails this test.

use s2smvs::network::NetworkGpu;
use s2smvs::Gpu;
use s2smvs_geometry::DepthRange;
use s2smvs_network::{Model, Weights};
use s2smvs_outputs::{evaluate, EvalView};
use s2smvs_scene::render;
use s2smvs_scene::split::{suite, Split};
use s2smvs_tests::scene_views;

const WEIGHTS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../weights/s2smvs-synthetic-small.safetensors");
/// The held-out scene: the `forward` one of the held-out suite (`split::suite`, one
/// scene per family; seed 1e9 + 1), one of the 12 the checkpoint was evaluated on and
/// the one where it is furthest from random weights (weights/README.md).
const SCENE: usize = 1;
/// Its pooled inlier ratio (max(D/D̂, D̂/D) < 1.03, MODEL.md §7) measured with the
/// engine on lavapipe when the checkpoint was committed (weights/README.md).
const RECORDED_INLIER: f64 = 0.1198;
/// The scene and the weights are fixed, so only the GPU's f32 rounding moves the figure:
/// depth agrees with PyTorch to 1e-3 relative (tests/torch_gpu.rs), which can flip only
/// pixels whose error lies within 0.1% of the 3% threshold. On lavapipe the engine's
/// inlier ratio equalled PyTorch's on all 12 held-out scenes (AbsRel within 5e-7); 0.005
/// (0.5% of the pixels, 4% of the figure) leaves room for other adapters' rounding and is
/// still far above random weights.
const MARGIN: f64 = 0.005;

#[test]
fn the_committed_checkpoint_keeps_its_inlier_ratio_on_a_held_out_scene() {
    let weights = Weights::open(WEIGHTS).unwrap_or_else(|e| panic!("{e}"));
    let training = weights.training().expect("the checkpoint records its training").clone();
    let (height, width) = training.size.expect("training.size");
    let views = training.views.expect("training.views") as usize;
    let model = Model::new(weights).unwrap();
    let gpu = Gpu::new().expect("a GPU adapter (lavapipe on CI)");
    let net = NetworkGpu::new(&gpu, &model).unwrap_or_else(|e| panic!("{e}"));

    let spec = suite(Split::HeldOut, 1, views, width, height)[SCENE];
    let scene = render(&spec);
    let (images, cameras) = scene_views(&scene);
    let range = DepthRange::from_baselines(&cameras).unwrap();
    let maps = net.forward(&gpu, &images, &cameras, &range, false).unwrap().read(&gpu).unwrap();
    let plane = (width * height) as usize;
    let eval: Vec<EvalView> = cameras
        .iter()
        .zip(&scene.views)
        .enumerate()
        .map(|(i, (c, v))| EvalView::new(i, *c, &maps.depth[i * plane..(i + 1) * plane], &v.depth).unwrap())
        .collect();
    let (_, all) = evaluate(&eval);
    println!(
        "{:?} seed {} at {height}x{width}, {views} views: AbsRel {:.4}, inlier {:.4} (recorded {RECORDED_INLIER}), \
         AUC@0.05 {:.4}",
        spec.family, spec.seed, all.abs_rel, all.inlier_103, all.auc_05
    );
    assert!(
        all.inlier_103 >= RECORDED_INLIER - MARGIN,
        "inlier {} < {RECORDED_INLIER} - {MARGIN}",
        all.inlier_103
    );
}

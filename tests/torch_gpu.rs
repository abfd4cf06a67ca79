//! The GPU network (`s2smvs::network::NetworkGpu`) directly against the independent
//! PyTorch implementation (fixtures: `s2smvs_tests::torch_fixture`), with the weights
//! files opened by the strict §6 loader: one step from a PyTorch checkpoint to our GPU
//! output, with no CPU reference in between.
//!
//! Chained: the GPU's own forward from the fixture's images, each stage read back and
//! compared with PyTorch's. Isolated: the trunk fed PyTorch's merged tokens and the head
//! fed PyTorch's trunk steps, so an error is attributed to its stage.
//!
//! Tolerances are those of the reference-vs-PyTorch test (`torch_reference.rs`, whose
//! header derives them) with the GPU's f32 accumulation on top, which
//! `crates/s2smvs/tests/network_forward.rs` bounds at 1e-4 of scale per stage (measured
//! ~2e-6): network stages 1e-4 of the tensor's scale; depth and points end to end 1e-3
//! (depth is exp of a sigmoid of the head output: d(log D)/dx ≤ log(d_max/d_min)/4 ≈ 1.3);
//! Σ = 1 + e^u as a ratio within 1e-3; the cost volumes 1e-4 (the f32 frustum box and
//! cell positions move trilinear taps by ~1e-6 cells; costs are bounded by 1).

use s2smvs::network::{NetworkGpu, Step, Tokens};
use s2smvs::Gpu;
use s2smvs_runtime::Schedule;
use s2smvs_tests::torch_fixture::{
    compare, compare_ratio, open_model, scene, TorchData, BF16_IO, BF16_WEIGHTS, F32_IO, F32_WEIGHTS,
};

const NET: f64 = 1e-4;
const END_TO_END: f64 = 1e-3;

fn gpu() -> Gpu {
    Gpu::new().expect("a GPU adapter (lavapipe on CI)")
}

#[test]
fn gpu_forward_matches_pytorch_stage_by_stage() {
    let gpu = gpu();
    let f = TorchData::read(F32_IO);
    let model = open_model(F32_WEIGHTS);
    let net = NetworkGpu::new(&gpu, &model).unwrap_or_else(|e| panic!("{e}"));
    let sc = scene(&f);
    let read = |t: &s2smvs_runtime::Tensor| -> Vec<f32> { gpu.read(t).unwrap() };

    let mut s = Schedule::new(&gpu, false);
    let inputs = net.inputs(&mut s, &sc.images.data, &sc.cameras).unwrap();
    let encoder_tokens = net.encoder(&mut s, &inputs).unwrap();
    compare(
        "encoder_tokens (GPU)",
        &read(&encoder_tokens.tensor),
        f.tensor("output.encoder_tokens"),
        NET,
        None,
    );
    let features = net.matcher(&mut s, &inputs).unwrap();
    let volumes = net.cost_volumes(&mut s, &inputs, &features, &sc.range).unwrap();
    compare("view_volumes (GPU)", &read(&volumes.tensor), f.tensor("output.view_volumes"), NET, None);
    let rays = net.ray_map(&mut s, &inputs).unwrap();
    compare("ray_map (GPU)", &read(&rays.tensor), f.tensor("output.ray_map"), NET, None);
    let ray_tokens = net.ray_tokens(&mut s, &encoder_tokens, &rays).unwrap();
    let cost_tokens = net.cost_tokens(&mut s, &ray_tokens, &volumes).unwrap();
    compare("merged_tokens (GPU)", &read(&cost_tokens.tensor), f.tensor("output.merged_tokens"), NET, None);
    let steps = net.trunk(&mut s, &inputs, &cost_tokens).unwrap();
    assert_eq!(steps.len(), model.config.steps);
    for (k, step) in steps.iter().enumerate() {
        let name = format!("output.trunk_step{}", k + 1);
        compare(&format!("trunk_step{} (GPU)", k + 1), &step.read(&gpu).unwrap(), f.tensor(&name), NET, None);
    }
    let head = net.head(&mut s, &inputs, &steps).unwrap();
    compare("head_raw (GPU)", &read(&head.tensor), f.tensor("output.head_raw"), NET, None);

    // The whole forward as the tool runs it.
    let maps = net.forward(&gpu, &sc.images.data, &sc.cameras, &sc.range, false).unwrap();
    let host = maps.read(&gpu).unwrap();
    compare("depth (GPU forward)", &host.depth, f.tensor("output.depth"), END_TO_END, None);
    compare("points (GPU forward)", &host.points, f.tensor("output.points"), END_TO_END, None);
    compare("points_head (GPU forward)", &host.points_head, f.tensor("output.points_head"), NET, None);
    compare_ratio(
        "confidence/torch (GPU forward)",
        &host.confidence,
        f.tensor("output.confidence"),
        END_TO_END,
    );
}

#[test]
fn gpu_trunk_and_head_match_pytorch_from_pytorch_inputs() {
    let gpu = gpu();
    let f = TorchData::read(F32_IO);
    let model = open_model(F32_WEIGHTS);
    let net = NetworkGpu::new(&gpu, &model).unwrap_or_else(|e| panic!("{e}"));
    let sc = scene(&f);
    let mut s = Schedule::new(&gpu, false);
    let inputs = net.inputs(&mut s, &sc.images.data, &sc.cameras).unwrap();

    let merged = Tokens::upload(&gpu, "torch merged tokens", f.tensor("output.merged_tokens")).unwrap();
    let steps = net.trunk(&mut s, &inputs, &merged).unwrap();
    for (k, step) in steps.iter().enumerate() {
        let name = format!("output.trunk_step{}", k + 1);
        compare(
            &format!("trunk_step{} (GPU, isolated)", k + 1),
            &step.read(&gpu).unwrap(),
            f.tensor(&name),
            NET,
            None,
        );
    }

    let torch_steps: Vec<Step> = (1..=model.config.steps)
        .map(|k| Step::upload(&gpu, "torch trunk step", f.tensor(&format!("output.trunk_step{k}"))).unwrap())
        .collect();
    let head = net.head(&mut s, &inputs, &torch_steps).unwrap();
    let got: Vec<f32> = gpu.read(&head.tensor).unwrap();
    compare("head_raw (GPU, isolated)", &got, f.tensor("output.head_raw"), NET, None);
}

/// DA2-prefixed BF16 weights, widened by the loader, through the GPU forward: PyTorch's
/// depth for the same BF16 weights.
#[test]
fn gpu_forward_with_bf16_da2_weights_matches_pytorch() {
    let gpu = gpu();
    let model = open_model(BF16_WEIGHTS);
    let net = NetworkGpu::new(&gpu, &model).unwrap_or_else(|e| panic!("{e}"));
    let sc = scene(&TorchData::read(F32_IO));
    let maps = net.forward(&gpu, &sc.images.data, &sc.cameras, &sc.range, false).unwrap();
    let depth: Vec<f32> = gpu.read(&maps.depth).unwrap();
    compare(
        "bf16 depth (GPU forward)",
        &depth,
        TorchData::read(BF16_IO).tensor("output.depth"),
        END_TO_END,
        None,
    );
}

//! The GPU network forward (`s2smvs::network`) stage by stage against the CPU reference
//! (`s2smvs_reference::network::forward_with_intermediates`) on the tiny config
//! (Config::tiny(), init_weights seed 1), 3 views of 84x56 of a synthetic rig.
//!
//! Each stage is fed the reference's own input where the stage before it is not the
//! one under test, so an error is attributed to one stage. Tolerances are relative to
//! the largest magnitude of the reference tensor: the GPU runs f32 with f32
//! accumulation, the reference f32 storage with f64 accumulation, so each reduction of
//! length K contributes ~K^0.5 · 6e-8 relative; through a few convolutions and a
//! GELU MLP that stays below 1e-5, and 1e-4 leaves room for the exp of the outputs and
//! the transcendental approximations on the GPU (erf, exp).

use s2smvs::network::{stage_totals, Attend, Context, Maps, NetworkGpu, Step, Tokens};
use s2smvs::Gpu;
use s2smvs_geometry::{rebase_to_first_view, Camera, DepthRange};
use s2smvs_network::{init_weights, Config, HostTensor, Model};
use s2smvs_reference::network::{
    embed, forward_with_intermediates, layer_norm, linear, mlp, normalise_images, resize_bicubic_pos_embed,
    rope_2d, Intermediates, NetworkOutputs,
};
use s2smvs_runtime::{GpuError, Schedule};
use s2smvs_scene::{render, SceneSpec};
use std::sync::OnceLock;

struct Fixture {
    gpu: Gpu,
    model: Model,
    net: NetworkGpu,
    images: Vec<f32>,
    cameras: Vec<Camera>,
    range: DepthRange,
    out: NetworkOutputs,
    inter: Intermediates,
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| Fixture::new(Config::tiny()))
}

impl Fixture {
    fn new(config: Config) -> Fixture {
        let gpu = Gpu::new().expect("a GPU adapter (lavapipe on CI)");
        let model = Model::from_tensors(config.clone(), init_weights(&config, 1)).unwrap();
        let scene = render(&SceneSpec::demo(3, 84, 56, 2));
        let cams: Vec<Camera> = scene.views.iter().map(|v| v.camera).collect();
        let cameras = rebase_to_first_view(&cams);
        let (w, h) = (84usize, 56usize);
        let mut images = Vec::with_capacity(3 * 3 * w * h);
        for v in &scene.views {
            for c in 0..3 {
                images.extend(v.image.pixels().map(|p| p.0[c] as f32 / 255.0));
            }
        }
        let range = DepthRange::from_baselines(&cameras).unwrap();
        let (out, inter) = forward_with_intermediates(&model, &images, &cameras, &range).unwrap();
        let net = NetworkGpu::new(&gpu, &model).unwrap();
        Fixture { gpu, model, net, images, cameras, range, out, inter }
    }
}

/// Max |got − want| / max |want|, asserted below `tolerance`; printed for the record.
fn compare(name: &str, got: &[f32], want: &[f32], tolerance: f64) -> f64 {
    assert_eq!(got.len(), want.len(), "{name}: length");
    let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs() as f64)).max(1e-30);
    let mut worst = (0.0f64, 0usize);
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(g.is_finite(), "{name}[{i}] = {g}");
        let e = (*g as f64 - *w as f64).abs();
        if e > worst.0 {
            worst = (e, i);
        }
    }
    let rel = worst.0 / scale;
    eprintln!(
        "{name}: max abs error {:.3e} (at {}: got {}, want {}), scale {scale:.3e}, relative {rel:.3e}",
        worst.0, worst.1, got[worst.1], want[worst.1]
    );
    assert!(rel <= tolerance, "{name}: relative error {rel:.3e} above {tolerance:.0e}");
    rel
}

fn upload_maps(gpu: &Gpu, t: &HostTensor) -> Maps {
    let [b, c, h, w] = t.dims();
    Maps {
        tensor: gpu.upload("host maps", &t.data).unwrap(),
        batch: b as u32,
        channels: c as u32,
        height: h as u32,
        width: w as u32,
    }
}

#[test]
fn matcher_features_match_the_reference() {
    let f = fixture();
    let mut s = Schedule::new(&f.gpu, false);
    let inputs = f.net.inputs(&mut s, &f.images, &f.cameras).unwrap();
    let features = f.net.matcher(&mut s, &inputs).unwrap();
    let got: Vec<f32> = f.gpu.read(&features.tensor).unwrap();
    compare("matcher features", &got, &f.inter.matcher_features.data, 1e-4);
}

#[test]
fn cost_volumes_match_the_reference() {
    let f = fixture();
    let mut s = Schedule::new(&f.gpu, true);
    let inputs = f.net.inputs(&mut s, &f.images, &f.cameras).unwrap();
    // From the reference's features, so only the cost-volume path is under test.
    let features = upload_maps(&f.gpu, &f.inter.matcher_features);
    let volumes = f.net.cost_volumes(&mut s, &inputs, &features, &f.range).unwrap();
    assert_eq!((volumes.channels, volumes.height, volumes.width), (16, 8, 12));
    let got: Vec<f32> = f.gpu.read(&volumes.tensor).unwrap();
    // Costs are means of products of unit vectors (|c| ≤ 1), accumulated in f32 as the
    // classical kernels' 2e-5 absolute tolerance; the f32 frustum box and cell positions
    // move trilinear taps by ~1e-6 cells on top of that.
    compare("cost volumes", &got, &f.inter.cost_volumes.data, 1e-4);
    // And chained from the GPU matcher.
    let gpu_features = f.net.matcher(&mut s, &inputs).unwrap();
    let chained = f.net.cost_volumes(&mut s, &inputs, &gpu_features, &f.range).unwrap();
    let got: Vec<f32> = f.gpu.read(&chained.tensor).unwrap();
    compare("cost volumes (from GPU matcher)", &got, &f.inter.cost_volumes.data, 1e-4);
    for (name, t) in stage_totals(&s.stages) {
        eprintln!("stage {name}: {t:.4} s (both passes)");
    }
}

#[test]
fn encoder_embedding_matches_the_reference() {
    let f = fixture();
    let mut s = Schedule::new(&f.gpu, false);
    let inputs = f.net.inputs(&mut s, &f.images, &f.cameras).unwrap();
    let embedded = f.net.encoder_embedding(&mut s, &inputs).unwrap();
    // The reference encoder's embedding, step by step (its blocks follow).
    let enc = &f.model.encoder;
    let normalised = normalise_images(&HostTensor::new([3, 3, 56, 84], f.images.clone()));
    let patches = embed(&normalised, &enc.patch_embed);
    let [v, n, c] = patches.dims();
    let pos = resize_bicubic_pos_embed(&enc.pos_embed, 4, 6);
    let mut want = Vec::new();
    for view in 0..v {
        want.extend(enc.cls_token.data.iter().zip(&pos.data[..c]).map(|(a, b)| a + b));
        want.extend(
            patches.data[view * n * c..(view + 1) * n * c].iter().zip(&pos.data[c..]).map(|(a, b)| a + b),
        );
    }
    let got: Vec<f32> = f.gpu.read(&embedded.tensor).unwrap();
    compare("encoder embedding", &got, &want, 1e-4);
}

#[test]
fn ray_and_cost_tokens_match_the_reference() {
    let f = fixture();
    let mut s = Schedule::new(&f.gpu, false);
    let inputs = f.net.inputs(&mut s, &f.images, &f.cameras).unwrap();
    let encoder_tokens = Tokens::upload(&f.gpu, "reference encoder tokens", &f.inter.encoder_tokens).unwrap();
    let rays = f.net.ray_map(&mut s, &inputs).unwrap();
    let ray_tokens = f.net.ray_tokens(&mut s, &encoder_tokens, &rays).unwrap();
    let got: Vec<f32> = f.gpu.read(&ray_tokens.tensor).unwrap();
    compare("ray tokens", &got, &f.inter.ray_tokens.data, 1e-4);

    let ref_ray_tokens = Tokens::upload(&f.gpu, "reference ray tokens", &f.inter.ray_tokens).unwrap();
    let volumes = upload_maps(&f.gpu, &f.inter.cost_volumes);
    let cost_tokens = f.net.cost_tokens(&mut s, &ref_ray_tokens, &volumes).unwrap();
    let got: Vec<f32> = f.gpu.read(&cost_tokens.tensor).unwrap();
    compare("cost tokens", &got, &f.inter.cost_tokens.data, 1e-4);

    // Chained: GPU ray tokens, GPU matcher and cost volumes.
    let features = f.net.matcher(&mut s, &inputs).unwrap();
    let volumes = f.net.cost_volumes(&mut s, &inputs, &features, &f.range).unwrap();
    let cost_tokens = f.net.cost_tokens(&mut s, &ray_tokens, &volumes).unwrap();
    let got: Vec<f32> = f.gpu.read(&cost_tokens.tensor).unwrap();
    compare("cost tokens (chained)", &got, &f.inter.cost_tokens.data, 1e-4);
}

#[test]
fn head_matches_the_reference_from_normed_trunk_outputs() {
    let f = fixture();
    let mut s = Schedule::new(&f.gpu, true);
    let inputs = f.net.inputs(&mut s, &f.images, &f.cameras).unwrap();
    let head = &f.model.head;
    // The head's LayerNorm on the CPU (its GPU kernel is not in this build yet).
    let normed: Vec<Tokens> = (0..4)
        .map(|i| {
            let x = layer_norm(
                &f.inter.trunk_steps[head.steps[i] - 1],
                &head.norm.weight,
                &head.norm.bias,
                head.norm.eps,
            );
            Tokens::upload(&f.gpu, "normed trunk step", &x).unwrap()
        })
        .collect();
    let out = f.net.head_normed(&mut s, &inputs, [&normed[0], &normed[1], &normed[2], &normed[3]]).unwrap();
    let got: Vec<f32> = f.gpu.read(&out.tensor).unwrap();
    compare("head output", &got, &f.inter.head_output.data, 1e-4);
    for st in &s.stages {
        eprintln!("stage {}: {:.4} s", st.name, st.seconds);
    }
}

#[test]
fn outputs_match_the_reference() {
    let f = fixture();
    let mut s = Schedule::new(&f.gpu, false);
    let inputs = f.net.inputs(&mut s, &f.images, &f.cameras).unwrap();
    let head = upload_maps(&f.gpu, &f.inter.head_output);
    let maps = f.net.outputs(&mut s, &inputs, &head, &f.range).unwrap();
    let host = maps.read(&f.gpu).unwrap();
    compare("depth", &host.depth, &f.out.depth, 1e-5);
    compare("points", &host.points, &f.out.points, 1e-5);
    compare("points_head", &host.points_head, &f.out.points_head, 0.0);
    compare("confidence", &host.confidence, &f.out.confidence, 1e-5);
}

#[test]
fn head_with_its_layer_norm_matches_the_reference() {
    let f = fixture();
    let mut s = Schedule::new(&f.gpu, false);
    let inputs = f.net.inputs(&mut s, &f.images, &f.cameras).unwrap();
    let steps: Vec<Step> = f
        .inter
        .trunk_steps
        .iter()
        .map(|t| Step::upload(&f.gpu, "reference trunk step", t).unwrap())
        .collect();
    let out = f.net.head(&mut s, &inputs, &steps).unwrap();
    let got: Vec<f32> = f.gpu.read(&out.tensor).unwrap();
    compare("head output (GPU LayerNorm)", &got, &f.inter.head_output.data, 1e-4);
}

/// The frame block's q/k path: `qkv(norm1 x)` (as three Linears q, k, v), per-head
/// LayerNorm of q and k, 2D RoPE (rows + 1, columns + 1), against the reference's ops
/// composed on the CPU.
#[test]
fn frame_block_qkv_norm_and_rope_match_the_reference() {
    let f = fixture();
    let x = &f.inter.cost_tokens;
    let b = &f.model.trunk.frame;
    let [v, n, c] = x.dims();
    let heads = b.attn.heads;
    let hd = c / heads;
    // CPU: qkv [V·N, 3, heads, hd], norms and RoPE on q and k.
    let h = layer_norm(x, &b.norm1.weight, &b.norm1.bias, b.norm1.eps);
    let mut qkv = linear(&h, &b.attn.qkv.weight, b.attn.qkv.bias.as_ref());
    let (qn, kn) = (b.attn.q_norm.as_ref().unwrap(), b.attn.k_norm.as_ref().unwrap());
    for row in 0..v * n {
        let (py, px) = ((row % n) / 6, (row % n) % 6);
        for (part, norm) in [(0usize, qn), (1, kn)] {
            for head in 0..heads {
                let at = row * 3 * c + part * c + head * hd;
                let slice = HostTensor::new([1, hd], qkv.data[at..at + hd].to_vec());
                let mut normed = layer_norm(&slice, &norm.weight, &norm.bias, norm.eps).data;
                rope_2d(&mut normed, py + 1, px + 1);
                qkv.data[at..at + hd].copy_from_slice(&normed);
            }
        }
    }
    let gx = Tokens::upload(&f.gpu, "cost tokens", x).unwrap();
    let mut s = Schedule::new(&f.gpu, false);
    let kernels = &f.net.kernels;
    let got = s
        .stage("qkv", |pass| {
            let cx = &mut Context { gpu: &f.gpu, kernels, pass };
            let h = f.net.trunk.frame.norm1.forward(cx, &gx).unwrap();
            let rope = Attend::WithinViewsRope { grid: (4, 6) };
            Ok::<_, GpuError>(f.net.trunk.frame.attn.qkv_normed(cx, &h, rope).unwrap())
        })
        .unwrap();
    for (part, (name, t)) in ["q", "k", "v"].iter().zip(&got).enumerate() {
        let want: Vec<f32> =
            qkv.data.chunks(3 * c).flat_map(|row| row[part * c..(part + 1) * c].to_vec()).collect();
        let got: Vec<f32> = f.gpu.read(&t.tensor).unwrap();
        compare(&format!("frame block {name} (norm1, qkv, q/k norm, RoPE)"), &got, &want, 1e-4);
    }
}

/// A block's second half `x + ls2·mlp(norm2 x)` (LayerNorm, GELU matmul, LayerScale
/// residual epilogue) against the reference ops.
#[test]
fn block_mlp_residual_matches_the_reference() {
    let f = fixture();
    let x = &f.inter.cost_tokens;
    let b = &f.model.trunk.global;
    let m = mlp(&layer_norm(x, &b.norm2.weight, &b.norm2.bias, b.norm2.eps), &b.mlp);
    let want: Vec<f32> =
        x.data.iter().enumerate().map(|(i, v)| v + b.ls2.gamma.data[i % 64] * m.data[i]).collect();
    let gx = Tokens::upload(&f.gpu, "cost tokens", x).unwrap();
    let mut s = Schedule::new(&f.gpu, false);
    let kernels = &f.net.kernels;
    s.stage("mlp", |pass| {
        f.net.trunk.global.mlp_residual(&mut Context { gpu: &f.gpu, kernels, pass }, &gx).unwrap();
        Ok::<_, GpuError>(())
    })
    .unwrap();
    let got: Vec<f32> = f.gpu.read(&gx.tensor).unwrap();
    compare("global block mlp residual", &got, &want, 1e-4);
}

/// The whole forward on the GPU against the CPU reference: depth, both point maps and
/// Σ, through 2 encoder blocks, 2 trunk steps of frame and global attention and the head.
#[test]
fn forward_matches_the_reference() {
    let f = fixture();
    let maps = f.net.forward(&f.gpu, &f.images, &f.cameras, &f.range, true).unwrap();
    let host = maps.read(&f.gpu).unwrap();
    for (name, t) in stage_totals(&maps.stages) {
        eprintln!("stage {name}: {t:.4} s");
    }
    compare("forward depth", &host.depth, &f.out.depth, 1e-4);
    compare("forward points", &host.points, &f.out.points, 1e-4);
    compare("forward points_head", &host.points_head, &f.out.points_head, 1e-4);
    compare("forward confidence", &host.confidence, &f.out.confidence, 1e-4);
}

/// The whole forward with every per-view convolution stage split into one-view chunks:
/// the storage-binding limit is lowered (after the weights are uploaded) to 350 kB, above
/// the largest tensor kept whole (the ray map `[3, 6, 56, 84]`, 339 kB) but below two
/// views of the matcher's stem (301 kB each) and of the head's finest maps. The tiny
/// model's own head is too narrow for that (its largest map is its output, which is kept
/// whole), so this model widens the head to 128 features (196 kB per view at refinenet 1).
/// Same tolerance as the unchunked forward.
#[test]
fn forward_in_chunks_of_views_matches_the_reference() {
    let mut f = Fixture::new(Config { head_features: 128, ..Config::tiny() });
    f.gpu.limit_storage_binding(350_000);
    let maps = f.net.forward(&f.gpu, &f.images, &f.cameras, &f.range, false).unwrap();
    for stage in ["matcher", "head"] {
        let chunks = maps.stages.iter().filter(|s| s.name == stage).count();
        assert_eq!(chunks, 3, "{stage}: one submission per view");
    }
    let host = maps.read(&f.gpu).unwrap();
    compare("chunked forward depth", &host.depth, &f.out.depth, 1e-4);
    compare("chunked forward points", &host.points, &f.out.points, 1e-4);
    compare("chunked forward points_head", &host.points_head, &f.out.points_head, 1e-4);
    compare("chunked forward confidence", &host.confidence, &f.out.confidence, 1e-4);
}

/// The token stages (encoder, both merges, trunk) with a 20 KiB storage-binding limit: the
/// token tensors `[3·25, 64]` (19.2 kB) and each of q, k, v fit, the fused qkv and the
/// MLP hidden `[75, 256]` (77 kB) do not, so the MLPs run in 4 chunks of rows and the
/// merges in 2. Inputs the stages do not compute (images, ray map, the reference's
/// tokens and volumes) are uploaded before the limit is lowered. Same tolerance as the
/// unchunked stages.
#[test]
fn token_stages_in_chunks_of_rows_match_the_reference() {
    let f = fixture();
    let mut gpu = Gpu::new().unwrap();
    let net = NetworkGpu::new(&gpu, &f.model).unwrap();
    let mut s = Schedule::new(&gpu, false);
    let inputs = net.inputs(&mut s, &f.images, &f.cameras).unwrap();
    let rays = net.ray_map(&mut s, &inputs).unwrap();
    drop(s);
    let ray_tokens = Tokens::upload(&gpu, "reference ray tokens", &f.inter.ray_tokens).unwrap();
    let cost_tokens = Tokens::upload(&gpu, "reference cost tokens", &f.inter.cost_tokens).unwrap();
    let volumes = upload_maps(&gpu, &f.inter.cost_volumes);
    let limit = 20 << 10;
    gpu.limit_storage_binding(limit);
    for (name, elements) in [("whole mlp hidden", 75 * 256), ("fused qkv", 75 * 3 * 64)] {
        let refused = gpu.zeros(name, 4 * elements);
        assert!(matches!(refused, Err(GpuError::TensorTooLarge { .. })), "{name} must not fit {limit} bytes");
    }
    let mut s = Schedule::new(&gpu, false);
    let encoder = net.encoder(&mut s, &inputs).unwrap();
    compare(
        "chunked encoder tokens",
        &gpu.read::<f32>(&encoder.tensor).unwrap(),
        &f.inter.encoder_tokens.data,
        1e-4,
    );
    let rays_merged = net.ray_tokens(&mut s, &encoder, &rays).unwrap();
    compare(
        "chunked ray tokens",
        &gpu.read::<f32>(&rays_merged.tensor).unwrap(),
        &f.inter.ray_tokens.data,
        1e-4,
    );
    let costs_merged = net.cost_tokens(&mut s, &ray_tokens, &volumes).unwrap();
    compare(
        "chunked cost tokens",
        &gpu.read::<f32>(&costs_merged.tensor).unwrap(),
        &f.inter.cost_tokens.data,
        1e-4,
    );
    let steps = net.trunk(&mut s, &inputs, &cost_tokens).unwrap();
    for (i, (step, want)) in steps.iter().zip(&f.inter.trunk_steps).enumerate() {
        compare(&format!("chunked trunk step {}", i + 1), &step.read(&gpu).unwrap(), &want.data, 1e-4);
    }
}

/// Chunks cover every item once, in order, each within the binding limit, the last one
/// shorter; an item larger than the limit is refused by the name it was given.
#[test]
fn chunks_cover_the_items_within_the_limit_or_refuse_by_name() {
    let gpu = &fixture().gpu;
    let limit = gpu.binding_limit();
    let ranges = gpu.chunks("rows", 10, limit / 3).unwrap();
    assert_eq!(ranges, vec![0..3, 3..6, 6..9, 9..10]);
    assert_eq!(gpu.chunks("rows", 2, limit / 3).unwrap(), vec![0..2]);
    match gpu.chunks("one huge row", 10, limit + 4) {
        Err(GpuError::TensorTooLarge { name, .. }) => assert_eq!(name, "one huge row"),
        other => panic!("expected a refusal by name, got {other:?}"),
    }
}

//! The CPU reference against an independent PyTorch implementation of MODEL.md
//! (`xtask/python/s2smvs_torch.py`; fixtures written by `xtask/python/make_fixtures.py`).
//!
//! The fixtures (see `s2smvs_tests::torch_fixture`): tiny-config weights, a 3-view
//! 56 x 84 scene and PyTorch's intermediates and outputs. Every stage is compared twice:
//! - isolated: the Rust stage is fed PyTorch's input of that stage, so an error
//!   points at the stage itself;
//! - end to end: the Rust forward from the images, so accumulated error is bounded too.
//!
//! The BF16 weights under DA2's `pretrained.` prefix (with `mask_token` and I64
//! `num_batches_tracked`) and PyTorch's depth for them check the loader's widening end
//! to end. The GPU against the same fixtures: `torch_gpu.rs`.
//!
//! Tolerances. Both sides compute the geometry in f64; PyTorch's network is f32 with
//! f32 (blocked) accumulation, the reference f32 with f64 accumulation. A length-K f32 dot
//! product has a typical relative error ~sqrt(K)·6e-8 (K ≤ 1536 here: ~2e-6); ten or so
//! such layers, LayerNorms (which rescale by 1/std), softmax and GELU compound that to
//! ~1e-5 of the tensor's scale. The network stages are held to 1e-4 of the tensor's scale
//! (max |value|, at least 1); measured agreement is ~1e-6. Deliberate deviations in the
//! PyTorch side were all caught at the stage they were made in: RoPE base 10000 or its
//! halves swapped (trunk, 4e-2..8e-2), frame/global concat order (trunk, 0.7), ray-merge
//! concat order (merge, 0.6), cls position embedding dropped (encoder, 6e-2), tanh GELU
//! (encoder, 1.3e-4), align_corners=False in the DPT fusion (head, 0.2), pixel centres
//! without +0.5 (ray map, 7e-3), no L2 normalisation (matcher), u/v clamp 2.5 or z floor
//! 0.5 d_min (frustum box). Not observable here, by construction: the RoPE position
//! offset (+1; RoPE scores depend on position differences only, and the trunk has no
//! special tokens) and the head LayerNorm eps 1e-5 vs 1e-6 (token variances are O(1):
//! a ~5e-6 effect). Geometry stages compare f64 results stored as f32, so 1 f32 ulp (plus the
//! rounding of the f32 input cameras, identical on both sides) bounds them: 2e-6 relative.
//! Cost-volume cells whose value hangs on a discrete decision within rounding (a
//! projection within 1e-3 px of the image border, a point within 1e-3 cells of a box
//! face: the reference's `Sample::near_decision`) are excluded and counted; the cost
//! itself is f64 from the f32 features on both sides (1e-6 isolated; end to end the
//! features differ by the matcher's f32 rounding, 1e-5).

use s2smvs_geometry::scene_scale;
use s2smvs_network::HostTensor;
use s2smvs_reference::cost_volume::{global_cost_volume, view_volumes, GlobalVolume, Sample};
use s2smvs_reference::features::FeatureMaps;
use s2smvs_reference::network::{
    dpt_head, embed, encoder, forward_with_intermediates, matcher, matching_features, merge,
    normalise_images, outputs, trunk, PatchGrid,
};
use s2smvs_reference::ray_map::ray_map;
use s2smvs_tests::torch_fixture::{
    compare, compare_ratio, open_model, open_weights, scene, tensor_dtypes, TorchData, BF16_IO, BF16_WEIGHTS,
    F32_IO, F32_WEIGHTS,
};
use safetensors::Dtype;

/// Channel-first `[V, C, h, w]` features as the reference's pixel-major maps.
fn feature_maps(t: &HostTensor) -> FeatureMaps {
    let [views, c, h, w] = t.dims();
    let mut data = Vec::with_capacity(t.numel());
    for v in 0..views {
        for p in 0..h * w {
            for ch in 0..c {
                data.push(t.data[(v * c + ch) * h * w + p]);
            }
        }
    }
    FeatureMaps { views, width: w as u32, height: h as u32, channels: c, data }
}

fn channel_first(m: &FeatureMaps) -> Vec<f32> {
    let (h, w, c) = (m.height as usize, m.width as usize, m.channels);
    let mut out = vec![0.0f32; m.data.len()];
    for v in 0..m.views {
        for p in 0..h * w {
            for ch in 0..c {
                out[(v * c + ch) * h * w + p] = m.data[(v * h * w + p) * c + ch];
            }
        }
    }
    out
}

fn values(samples: &[Sample]) -> (Vec<f32>, Vec<bool>) {
    (samples.iter().map(|s| s.value as f32).collect(), samples.iter().map(|s| !s.near_decision).collect())
}

fn excluded(mask: &[bool]) -> usize {
    mask.iter().filter(|m| !**m).count()
}

const NET: f64 = 1e-4; // network stages, relative to the tensor's scale (see the header)
const GEOM: f64 = 2e-6; // f64 geometry stored as f32
const COST_ISOLATED: f64 = 1e-6;
const COST_END_TO_END: f64 = 1e-5;

// ------------------------------------------------------------------------------------
// Tests
// ------------------------------------------------------------------------------------

#[test]
fn reference_matches_pytorch_stage_by_stage() {
    let f = TorchData::read(F32_IO);
    let model = open_model(F32_WEIGHTS);
    let cfg = model.config.clone();
    let sc = scene(&f);
    let (h, w, t) = (sc.height, sc.width, cfg.hypotheses);
    let grid = PatchGrid { height: h / cfg.patch, width: w / cfg.patch };
    let cams = &sc.cameras;

    // §1 depth range (and, through the ray origins, the scene scale).
    let range = sc.range;
    compare("depth_range", &[range.min as f32, range.max as f32], f.tensor("output.depth_range"), GEOM, None);

    // §2 ray map.
    let scale = scene_scale(cams).unwrap();
    let rays = ray_map(cams, scale);
    compare("ray_map", &rays, f.tensor("output.ray_map"), GEOM, None);

    // §3 matcher features (L2-normalised), isolated = from the images.
    let normalised = normalise_images(&sc.images);
    let raw_features = matcher(&model.matcher, &normalised);
    let maps = matching_features(&raw_features);
    compare("matcher_features", &channel_first(&maps), f.tensor("output.matcher_features"), NET, None);

    // §3 frustum box and grid, then the global volume from PyTorch's features (isolated)
    // and from the reference's own (end to end).
    let torch_maps = feature_maps(f.tensor("output.matcher_features"));
    let global = global_cost_volume(&torch_maps, cams, &range, t).unwrap();
    let g = &global.grid;
    let lo = g.frustum.lo;
    let hi = g.frustum.hi;
    compare(
        "frustum_lo",
        &[lo.x as f32, lo.y as f32, lo.z as f32],
        f.tensor("output.frustum_lo"),
        GEOM,
        None,
    );
    compare(
        "frustum_hi",
        &[hi.x as f32, hi.y as f32, hi.z as f32],
        f.tensor("output.frustum_hi"),
        GEOM,
        None,
    );
    let cells = f.tensor("output.grid_cells");
    assert_eq!(g.cells.map(|c| c as f32).to_vec(), cells.data, "grid cells (G_u, G_v, G_z)");
    let (gv, gmask) = values(&global.values);
    eprintln!(
        "global volume: {} of {} cells near a visibility decision, excluded",
        excluded(&gmask),
        gmask.len()
    );
    compare("global_volume (isolated)", &gv, f.tensor("output.global_volume"), COST_ISOLATED, Some(&gmask));
    let global_e2e = global_cost_volume(&maps, cams, &range, t).unwrap();
    assert_eq!(global_e2e.grid, global.grid);
    let (ge, emask) = values(&global_e2e.values);
    compare(
        "global_volume (end to end)",
        &ge,
        f.tensor("output.global_volume"),
        COST_END_TO_END,
        Some(&emask),
    );

    // §3 per-view volumes: sampled from PyTorch's global volume (isolated) and from the
    // reference's own (end to end).
    let (hc, wc) = (2 * h / cfg.patch, 2 * w / cfg.patch);
    let torch_global = GlobalVolume {
        grid: global.grid,
        values: f
            .tensor("output.global_volume")
            .data
            .iter()
            .map(|v| Sample { value: *v as f64, near_decision: false })
            .collect(),
    };
    let (vv, vmask) = values(&view_volumes(&torch_global, cams, &range, t, wc as u32, hc as u32));
    eprintln!("view volumes: {} of {} samples near a box face, excluded", excluded(&vmask), vmask.len());
    compare("view_volumes (isolated)", &vv, f.tensor("output.view_volumes"), COST_ISOLATED, Some(&vmask));

    // §5.1 encoder.
    let enc = encoder(&model.encoder, &normalised);
    compare("encoder_tokens", &enc.data, f.tensor("output.encoder_tokens"), NET, None);

    // §5.2-5.3 ray and cost merges from PyTorch's encoder tokens, ray map and volumes.
    let ray_in = HostTensor::new([cams.len(), 6, h, w], f.tensor("output.ray_map").data.clone());
    let x = merge(&model.ray_merge, f.tensor("output.encoder_tokens"), &embed(&ray_in, &model.ray_embed));
    let merged = merge(&model.cost_merge, &x, &embed(f.tensor("output.view_volumes"), &model.cost_embed));
    compare("merged_tokens (isolated)", &merged.data, f.tensor("output.merged_tokens"), NET, None);

    // §5.4 trunk from PyTorch's merged tokens.
    let steps = trunk(&model.trunk, f.tensor("output.merged_tokens"), grid);
    assert_eq!(steps.len(), cfg.steps);
    for (k, s) in steps.iter().enumerate() {
        let name = format!("output.trunk_step{}", k + 1);
        compare(&format!("trunk_step{} (isolated)", k + 1), &s.data, f.tensor(&name), NET, None);
    }

    // §5.5 head from PyTorch's trunk steps.
    let torch_steps: Vec<HostTensor> =
        (1..=cfg.steps).map(|k| f.tensor(&format!("output.trunk_step{k}")).clone()).collect();
    let head = dpt_head(&model.head, &torch_steps, grid, h, w);
    compare("head_raw (isolated)", &head.data, f.tensor("output.head_raw"), NET, None);

    // §5.6 outputs from PyTorch's head output.
    let out = outputs(f.tensor("output.head_raw"), cams, &range);
    compare("depth (isolated)", &out.depth, f.tensor("output.depth"), GEOM, None);
    compare("points (isolated)", &out.points, f.tensor("output.points"), GEOM, None);
    compare("points_head (isolated)", &out.points_head, f.tensor("output.points_head"), GEOM, None);
    compare("confidence (isolated)", &out.confidence, f.tensor("output.confidence"), GEOM, None);

    // End to end: the reference's own forward from the images.
    let (out, inter) = forward_with_intermediates(&model, &sc.images.data, cams, &range).unwrap();
    assert!((inter.scene_scale - scale).abs() <= 1e-12 * scale);
    compare(
        "encoder_tokens (end to end)",
        &inter.encoder_tokens.data,
        f.tensor("output.encoder_tokens"),
        NET,
        None,
    );
    let (_, vmask_e2e) = values(&view_volumes(&global_e2e, cams, &range, t, wc as u32, hc as u32));
    compare(
        "view_volumes (end to end)",
        &inter.cost_volumes.data,
        f.tensor("output.view_volumes"),
        COST_END_TO_END,
        Some(&vmask_e2e),
    );
    compare(
        "merged_tokens (end to end)",
        &inter.cost_tokens.data,
        f.tensor("output.merged_tokens"),
        NET,
        None,
    );
    for (k, s) in inter.trunk_steps.iter().enumerate() {
        let name = format!("output.trunk_step{}", k + 1);
        compare(&format!("trunk_step{} (end to end)", k + 1), &s.data, f.tensor(&name), NET, None);
    }
    compare("head_raw (end to end)", &inter.head_output.data, f.tensor("output.head_raw"), NET, None);
    // depth = exp(log d_min + log(d_max/d_min) σ(x)): d(log D)/dx ≤ log(d_max/d_min)/4 ≈ 1.3,
    // so a 1e-4-of-scale head error (scale ~7) moves depth by ≤ ~1e-3 relative, i.e.
    // ≤ 1e-3 of depth's scale; points likewise; confidence = 1 + e^u is compared relative.
    compare("depth (end to end)", &out.depth, f.tensor("output.depth"), 1e-3, None);
    compare("points (end to end)", &out.points, f.tensor("output.points"), 1e-3, None);
    compare("points_head (end to end)", &out.points_head, f.tensor("output.points_head"), NET, None);
    compare_ratio("confidence/torch (end to end)", &out.confidence, f.tensor("output.confidence"), 1e-3);
}

fn bf16_round(x: f32) -> f32 {
    // Round to nearest even, as torch's `.to(torch.bfloat16)` (no NaNs in the fixture).
    let b = x.to_bits();
    let r = b.wrapping_add(0x7fff + ((b >> 16) & 1)) & 0xffff_0000;
    f32::from_bits(r)
}

#[test]
fn bf16_da2_weights_widen_to_the_rounded_f32_weights_and_give_pytorch_depth() {
    let stored = tensor_dtypes(BF16_WEIGHTS);
    assert!(stored.keys().any(|k| k.starts_with("pretrained.")), "DA2 prefix expected");
    assert!(stored.contains_key("pretrained.mask_token"));
    assert!(stored.contains_key("matcher.bn1.num_batches_tracked"));
    assert!(stored.iter().all(|(k, (dtype, _))| *dtype == Dtype::BF16 || k.ends_with("num_batches_tracked")));

    // The loader widens BF16 exactly: every weight equals the BF16 rounding of the F32 one.
    let f32_weights = open_weights(F32_WEIGHTS);
    let weights = open_weights(BF16_WEIGHTS);
    let mut checked = 0;
    for name in weights.names() {
        let got = weights.get(name).unwrap();
        let want = f32_weights.get(name).unwrap_or_else(|| panic!("{F32_WEIGHTS} lacks `{name}`"));
        assert_eq!(got.shape, want.shape, "{name}");
        for (g, w) in got.data.iter().zip(&want.data) {
            assert_eq!(g.to_bits(), bf16_round(*w).to_bits(), "{name}: widened {g} vs bf16({w})");
        }
        checked += 1;
    }
    eprintln!("{checked} BF16 tensors widened bit-exactly");

    let model = open_model(BF16_WEIGHTS);
    let sc = scene(&TorchData::read(F32_IO));
    let out = forward_with_intermediates(&model, &sc.images.data, &sc.cameras, &sc.range).unwrap().0;
    // End to end, as the F32 model's depth (see above).
    compare(
        "bf16 model depth (end to end)",
        &out.depth,
        TorchData::read(BF16_IO).tensor("output.depth"),
        1e-3,
        None,
    );
}

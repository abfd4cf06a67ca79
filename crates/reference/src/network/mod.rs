//! CPU reference of the S2S-MVS network (MODEL.md §5-§6): plain f32 with f64
//! accumulation, each stage a separate function so that the GPU kernels and an
//! independent PyTorch implementation can be compared against every one of them.
//!
//! Data flow of [`forward`] (V views of H x W, patch grid h x w = H/14 x W/14, N = h·w):
//! images → normalise → encoder tokens `[V, N, C]`; ray map → `ray_embed` → ray merge;
//! normalised images → matcher `[V, 64, H/4, W/4]` → L2-normalised pixel-major features →
//! global cost volume → per-view volumes `[V, T, 2h, 2w]` → `cost_embed` → cost merge;
//! trunk (K steps, each `[V, N, 2C]`) → DPT head `[V, 5, H, W]` → outputs.

mod attention;
mod ops;

pub use attention::{attention, block, mlp, rope_2d, scaled_dot_product_attention, PatchGrid};
pub use ops::{
    add, concat_last, conv2d, conv_transpose2d, cubic_weights, dot, erf, erfc, gelu, gelu_erf,
    image_to_tokens, layer_norm, linear, max_pool2d, multiply_adds, patchify, pixel_shuffle, relu,
    resize_bicubic, resize_bicubic_pos_embed, resize_bilinear, softmax, tokens_to_image,
};

use crate::cost_volume::{global_cost_volume, values_f32, view_volumes};
use crate::features::FeatureMaps;
use crate::ray_map::ray_map;
use glam::{DMat3, DVec2};
use s2smvs_geometry::{scene_scale, Camera, DepthRange, GeometryError};
use s2smvs_network::{
    Conv2d, DptHead, Encoder, FeatureFusionBlock, HostTensor, LayerNorm, Matcher, Mlp, Model,
    ResidualConvUnit, Resize, Trunk, HEAD_SHUFFLE, IMAGE_MEAN, IMAGE_STD,
};

/// Why a forward pass cannot run.
#[derive(Debug, Clone, PartialEq)]
pub enum ForwardError {
    /// Images, cameras or sizes that do not fit the network (MODEL.md §0).
    Input(String),
    /// The cost volume's geometry failed (e.g. an empty frustum).
    Geometry(GeometryError),
}

impl std::fmt::Display for ForwardError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ForwardError::Input(m) => write!(f, "network input: {m}"),
            ForwardError::Geometry(e) => write!(f, "network cost volume: {e}"),
        }
    }
}

impl std::error::Error for ForwardError {}

impl From<GeometryError> for ForwardError {
    fn from(e: GeometryError) -> Self {
        ForwardError::Geometry(e)
    }
}

/// Per-pixel outputs (MODEL.md §5.6), row-major per view.
#[derive(Debug, Clone, PartialEq)]
pub struct NetworkOutputs {
    pub views: usize,
    pub height: usize,
    pub width: usize,
    /// `[V, H, W]`, metric, inside `[d_min, d_max]`.
    pub depth: Vec<f32>,
    /// `[V, H, W, 3]` world (view-0 frame) points `c_i + D·d`.
    pub points: Vec<f32>,
    /// `[V, H, W, 3]` the head's own point map (units of the scene's mean point distance).
    pub points_head: Vec<f32>,
    /// `[V, H, W]` `1 + exp(u)`.
    pub confidence: Vec<f32>,
}

/// Every stage's output of one forward pass, for layer-by-layer comparison.
#[derive(Debug, Clone, PartialEq)]
pub struct Intermediates {
    /// Ray-origin scale `s` used for the ray map (MODEL.md §1).
    pub scene_scale: f64,
    /// Encoder output after the final norm, cls token dropped: `[V, N, C]`.
    pub encoder_tokens: HostTensor,
    /// Matcher output before L2 normalisation: `[V, 64, H/4, W/4]`.
    pub matcher_features: HostTensor,
    /// Per-view cost volumes `[V, T, 2H/14, 2W/14]`.
    pub cost_volumes: HostTensor,
    /// Tokens after the ray merge: `[V, N, C]`.
    pub ray_tokens: HostTensor,
    /// Tokens after the cost merge, the trunk's input: `[V, N, C]`.
    pub cost_tokens: HostTensor,
    /// Output of each trunk step, `concat(frame out, global out)`: K x `[V, N, 2C]`.
    pub trunk_steps: Vec<HostTensor>,
    /// Head output after pixel shuffle, channels (x, p1, p2, p3, u): `[V, 5, H, W]`.
    pub head_output: HostTensor,
}

/// `conv2d` with a module's own weights, stride and padding.
pub fn conv(x: &HostTensor, c: &Conv2d) -> HostTensor {
    conv2d(x, &c.weight, c.bias.as_ref(), c.stride, c.padding)
}

fn norm(x: &HostTensor, n: &LayerNorm) -> HostTensor {
    layer_norm(x, &n.weight, &n.bias, n.eps)
}

/// ImageNet normalisation of RGB in [0, 1]: `images [V, 3, H, W]`.
pub fn normalise_images(images: &HostTensor) -> HostTensor {
    let [_, c, h, w] = images.dims();
    assert_eq!(c, 3);
    let data = images
        .data
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let ch = (i / (h * w)) % 3;
            ((*v as f64 - IMAGE_MEAN[ch] as f64) / IMAGE_STD[ch] as f64) as f32
        })
        .collect();
    HostTensor::new(images.shape.clone(), data)
}

/// Patch embedding: a conv with stride = kernel, then `[V, C, h, w]` → `[V, h·w, C]`.
pub fn embed(x: &HostTensor, c: &Conv2d) -> HostTensor {
    image_to_tokens(&conv(x, c))
}

/// The DINOv2 encoder (MODEL.md §5.1) on normalised images `[V, 3, H, W]`: patch
/// embedding, cls token prepended, position embedding (bicubically resized), blocks,
/// final norm, cls token dropped → `[V, N, C]`.
pub fn encoder(enc: &Encoder, images: &HostTensor) -> HostTensor {
    let [views, _, h, w] = images.dims();
    let p = enc.patch_embed.kernel();
    let (gh, gw) = (h / p, w / p);
    let patches = embed(images, &enc.patch_embed);
    let c = patches.last_dim();
    let n = gh * gw;
    let pos = resize_bicubic_pos_embed(&enc.pos_embed, gh, gw);
    let mut data = Vec::with_capacity(views * (n + 1) * c);
    for v in 0..views {
        data.extend(enc.cls_token.data.iter().zip(&pos.data[..c]).map(|(a, b)| a + b));
        let tokens = &patches.data[v * n * c..(v + 1) * n * c];
        data.extend(tokens.iter().zip(&pos.data[c..]).map(|(a, b)| a + b));
    }
    let mut x = HostTensor::new([views, n + 1, c], data);
    for b in &enc.blocks {
        x = block(&x, b, None);
    }
    let x = norm(&x, &enc.norm);
    let mut out = Vec::with_capacity(views * n * c);
    for v in 0..views {
        out.extend_from_slice(&x.data[(v * (n + 1) + 1) * c..(v + 1) * (n + 1) * c]);
    }
    HostTensor::new([views, n, c], out)
}

/// ResNet18 stem + layer1 (MODEL.md §3) on normalised images, BatchNorm folded:
/// `[V, 64, H/4, W/4]`.
pub fn matcher(m: &Matcher, images: &HostTensor) -> HostTensor {
    let mut x = max_pool2d(&relu(&conv(images, &m.conv1)), 3, 2, 1);
    for b in &m.layer1 {
        let y = conv(&relu(&conv(&x, &b.conv1)), &b.conv2);
        x = relu(&add(&y, &x));
    }
    x
}

/// Channel-first features `[V, C, h, w]`, each vector L2-normalised over channels (a
/// zero vector stays zero), as the pixel-major maps the cost volume reads.
pub fn matching_features(features: &HostTensor) -> FeatureMaps {
    let [views, c, h, w] = features.dims();
    let mut data = Vec::with_capacity(features.numel());
    let mut v = vec![0.0f64; c];
    for view in 0..views {
        for p in 0..h * w {
            for (ci, x) in v.iter_mut().enumerate() {
                *x = features.data[(view * c + ci) * h * w + p] as f64;
            }
            let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
            let inv = if n > 0.0 { 1.0 / n } else { 0.0 };
            data.extend(v.iter().map(|x| (x * inv) as f32));
        }
    }
    FeatureMaps { views, width: w as u32, height: h as u32, channels: c, data }
}

/// Per-view cost volumes `[V, T, 2H/patch, 2W/patch]` (MODEL.md §3, network mode) from
/// the matcher's raw features.
pub fn cost_volumes(
    features: &HostTensor,
    cameras: &[Camera],
    range: &DepthRange,
    hypotheses: usize,
    patch: usize,
) -> Result<HostTensor, GeometryError> {
    let maps = matching_features(features);
    let (h, w) = (cameras[0].height as usize, cameras[0].width as usize);
    let (hc, wc) = (2 * h / patch, 2 * w / patch);
    let global = global_cost_volume(&maps, cameras, range, hypotheses)?;
    let values = values_f32(&view_volumes(&global, cameras, range, hypotheses, wc as u32, hc as u32));
    Ok(HostTensor::new([cameras.len(), hypotheses, hc, wc], values))
}

/// `t = merge(concat(t, other))` (ray and cost merges, MODEL.md §5.2-§5.3).
pub fn merge(m: &Mlp, tokens: &HostTensor, other: &HostTensor) -> HostTensor {
    mlp(&concat_last(tokens, other), m)
}

/// The looped trunk (MODEL.md §5.4) on `[V, N, C]`: each step runs the frame block
/// (within each view, 2D RoPE) and then the global block (over all V·N tokens); the
/// step's output is `concat(frame out, global out)` `[V, N, 2C]` and the global block's
/// output feeds the next step.
pub fn trunk(t: &Trunk, tokens: &HostTensor, grid: PatchGrid) -> Vec<HostTensor> {
    let [views, n, c] = tokens.dims();
    let mut x = tokens.clone();
    let mut steps = Vec::with_capacity(t.steps);
    for _ in 0..t.steps {
        let frame = block(&x, &t.frame, Some(grid));
        let global = block(&frame.clone().reshape([1, views * n, c]), &t.global, None).reshape([views, n, c]);
        steps.push(concat_last(&frame, &global));
        x = global;
    }
    steps
}

/// DPT residual conv unit: `x + conv2(ReLU(conv1(ReLU(x))))`.
pub fn residual_conv_unit(x: &HostTensor, u: &ResidualConvUnit) -> HostTensor {
    add(&conv(&relu(&conv(&relu(x), &u.conv1)), &u.conv2), x)
}

/// DPT fusion: `[x + unit1(skip)]`, unit2, bilinear resize (align_corners=true) to
/// `size`, 1x1 `out_conv`.
pub fn fusion_block(
    f: &FeatureFusionBlock,
    x: &HostTensor,
    skip: Option<&HostTensor>,
    size: (usize, usize),
) -> HostTensor {
    let mut out = x.clone();
    if let Some(s) = skip {
        let unit1 = f.res_conf_unit1.as_ref().expect("a fusion block with a skip input has resConfUnit1");
        out = add(&out, &residual_conv_unit(s, unit1));
    }
    out = residual_conv_unit(&out, &f.res_conf_unit2);
    out = resize_bilinear(&out, size.0, size.1, true);
    conv(&out, &f.out_conv)
}

fn spatial(t: &HostTensor) -> (usize, usize) {
    let [_, _, h, w] = t.dims();
    (h, w)
}

/// The DPT head (MODEL.md §5.5) on the trunk's step outputs (all K of them; the head
/// picks `head.steps`), for images of `height x width`: `[V, 5, H, W]`.
pub fn dpt_head(
    head: &DptHead,
    steps: &[HostTensor],
    grid: PatchGrid,
    height: usize,
    width: usize,
) -> HostTensor {
    let mut levels = Vec::with_capacity(4);
    for i in 0..4 {
        let x = norm(&steps[head.steps[i] - 1], &head.norm);
        let x = conv(&tokens_to_image(&x, grid.height, grid.width), &head.projects[i]);
        let x = match &head.resize_layers[i] {
            Resize::Up(t) => conv_transpose2d(&x, &t.weight, t.bias.as_ref(), t.stride),
            Resize::Identity => x,
            Resize::Down(c) => conv(&x, c),
        };
        levels.push(conv(&x, &head.layer_rn[i]));
    }
    let r = &head.refinenets;
    let path4 = fusion_block(&r[3], &levels[3], None, spatial(&levels[2]));
    let path3 = fusion_block(&r[2], &path4, Some(&levels[2]), spatial(&levels[1]));
    let path2 = fusion_block(&r[1], &path3, Some(&levels[1]), spatial(&levels[0]));
    let path1 = fusion_block(&r[0], &path2, Some(&levels[0]), (height / HEAD_SHUFFLE, width / HEAD_SHUFFLE));
    pixel_shuffle(&conv(&path1, &head.proj), HEAD_SHUFFLE)
}

/// Per-pixel outputs from the head's channels (x, p1, p2, p3, u) (MODEL.md §5.6):
/// `D = exp(log d_min + log(d_max/d_min)·σ(x))`, `points = c_i + D·d`,
/// `points_head = (p1, p2, p3)`, `confidence = 1 + exp(u)`.
pub fn outputs(head_output: &HostTensor, cameras: &[Camera], range: &DepthRange) -> NetworkOutputs {
    let [views, ch, h, w] = head_output.dims();
    assert_eq!(ch, 5);
    let plane = h * w;
    let mut out = NetworkOutputs {
        views,
        height: h,
        width: w,
        depth: Vec::with_capacity(views * plane),
        points: Vec::with_capacity(3 * views * plane),
        points_head: Vec::with_capacity(3 * views * plane),
        confidence: Vec::with_capacity(views * plane),
    };
    let (log_min, span) = (range.min.ln(), range.log_span());
    for (v, cam) in cameras.iter().enumerate() {
        let at = |c: usize, p: usize| head_output.data[(v * 5 + c) * plane + p] as f64;
        let centre = cam.centre();
        for p in 0..plane {
            let sigma = 1.0 / (1.0 + (-at(0, p)).exp());
            let depth = (log_min + span * sigma).exp();
            let point = centre + depth * cam.ray(DVec2::new((p % w) as f64 + 0.5, (p / w) as f64 + 0.5));
            out.depth.push(depth as f32);
            out.points.extend([point.x as f32, point.y as f32, point.z as f32]);
            out.points_head.extend([at(1, p) as f32, at(2, p) as f32, at(3, p) as f32]);
            out.confidence.push((1.0 + at(4, p).exp()) as f32);
        }
    }
    out
}

fn check_inputs(model: &Model, images: &[f32], cameras: &[Camera]) -> Result<(usize, usize), ForwardError> {
    let bad = |m: String| Err(ForwardError::Input(m));
    let Some(first) = cameras.first() else {
        return bad("no views".into());
    };
    let (w, h) = (first.width as usize, first.height as usize);
    if let Some(v) = cameras.iter().position(|c| c.width != first.width || c.height != first.height) {
        return bad(format!(
            "view {v} is {}x{}, view 0 is {w}x{h}; all views share the processing size",
            cameras[v].width, cameras[v].height
        ));
    }
    // MODEL.md ambiguity: §0 asks for multiples of 28 = 2·14; for a config with another
    // `patch` the same rule is read as multiples of 2·patch (cost grid 2H/patch, cost_embed
    // 2/2) and of 4 (matcher stride, pixel shuffle).
    let multiple = 2 * model.config.patch;
    if h % multiple != 0 || w % multiple != 0 || h % HEAD_SHUFFLE != 0 || w % HEAD_SHUFFLE != 0 {
        return bad(format!(
            "processing size {w}x{h} is not a multiple of {multiple} (and of 4) in both sides"
        ));
    }
    if images.len() != cameras.len() * 3 * h * w {
        return bad(format!("{} image values for {} views of 3x{h}x{w}", images.len(), cameras.len()));
    }
    let r0 = first.rotation - DMat3::IDENTITY;
    if r0.to_cols_array().iter().any(|v| v.abs() > 1e-9) || first.translation.length() > 1e-9 {
        return bad("cameras must be rebased on view 0 (R_0 = I, t_0 = 0)".into());
    }
    for (v, c) in cameras.iter().enumerate() {
        c.validate(v)?;
    }
    Ok((h, w))
}

/// The whole network (MODEL.md §5) on `images [V, 3, H, W]` (RGB in [0, 1], not yet
/// normalised) with `cameras` rebased on view 0 at processing size and the depth range
/// of the hypotheses; also returns every intermediate.
pub fn forward_with_intermediates(
    model: &Model,
    images: &[f32],
    cameras: &[Camera],
    range: &DepthRange,
) -> Result<(NetworkOutputs, Intermediates), ForwardError> {
    let (h, w) = check_inputs(model, images, cameras)?;
    let cfg = &model.config;
    let views = cameras.len();
    let grid = PatchGrid { height: h / cfg.patch, width: w / cfg.patch };
    let normalised = normalise_images(&HostTensor::new([views, 3, h, w], images.to_vec()));

    let encoder_tokens = encoder(&model.encoder, &normalised);

    // MODEL.md ambiguity: §1 defines s = mean b_i but with a user-given depth range and
    // all camera centres at view 0's (pure rotation) it does not exist; every ray origin
    // c_i/s is then 0 for any s, so s = 1 is used.
    let scale = match scene_scale(cameras) {
        Ok(s) => s,
        Err(GeometryError::NoBaseline { .. }) => 1.0,
        Err(e) => return Err(e.into()),
    };
    let rays = HostTensor::new([views, 6, h, w], ray_map(cameras, scale));
    let ray_tokens = merge(&model.ray_merge, &encoder_tokens, &embed(&rays, &model.ray_embed));

    let matcher_features = matcher(&model.matcher, &normalised);
    let cost = cost_volumes(&matcher_features, cameras, range, cfg.hypotheses, cfg.patch)?;
    let cost_tokens = merge(&model.cost_merge, &ray_tokens, &embed(&cost, &model.cost_embed));

    let trunk_steps = trunk(&model.trunk, &cost_tokens, grid);
    let head_output = dpt_head(&model.head, &trunk_steps, grid, h, w);
    let out = outputs(&head_output, cameras, range);
    let inter = Intermediates {
        scene_scale: scale,
        encoder_tokens,
        matcher_features,
        cost_volumes: cost,
        ray_tokens,
        cost_tokens,
        trunk_steps,
        head_output,
    };
    Ok((out, inter))
}

/// [`forward_with_intermediates`] without the intermediates.
pub fn forward(
    model: &Model,
    images: &[f32],
    cameras: &[Camera],
    range: &DepthRange,
) -> Result<NetworkOutputs, ForwardError> {
    forward_with_intermediates(model, images, cameras, range).map(|(o, _)| o)
}

#[cfg(test)]
mod tests;

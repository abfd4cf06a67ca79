//! The network's modules, candle style: each struct's constructor fetches its own
//! weights by name from a [`VarBuilder`] whose prefix is the module's path. The forward
//! passes live elsewhere (the CPU reference in `s2smvs-reference`, the GPU runtime); the
//! structs only hold validated f32 weights in PyTorch layout.

use crate::config::Config;
use crate::weights::{Weights, WeightsError, WeightsErrorKind};
use crate::{Tensor, BN_EPS, HEAD_LN_EPS, HEAD_OUT_CHANNELS, HEAD_SHUFFLE, LN_EPS, MATCHER_CHANNELS};
use std::cell::RefCell;
use std::collections::BTreeMap;

/// Hands out the tensors of a validated [`Weights`] by dotted name under a prefix.
/// Each tensor is moved out on first use (no copy of a 100M-parameter model); fetching
/// one twice is an error.
pub struct VarBuilder<'a> {
    tensors: &'a RefCell<BTreeMap<String, Tensor>>,
    prefix: String,
    source: &'a str,
}

impl<'a> VarBuilder<'a> {
    /// A root builder over `tensors`; `source` names the file in errors.
    pub fn new(tensors: &'a RefCell<BTreeMap<String, Tensor>>, source: &'a str) -> Self {
        VarBuilder { tensors, prefix: String::new(), source }
    }

    /// The builder one level down: `vb.pp("blocks").pp(3)` fetches `blocks.3.*`.
    pub fn pp(&self, name: impl std::fmt::Display) -> VarBuilder<'a> {
        let prefix =
            if self.prefix.is_empty() { name.to_string() } else { format!("{}.{name}", self.prefix) };
        VarBuilder { tensors: self.tensors, prefix, source: self.source }
    }

    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// Takes tensor `prefix.name`, checking its shape.
    pub fn get(&self, shape: &[usize], name: &str) -> Result<Tensor, WeightsError> {
        let full = self.pp(name).prefix;
        let fail = |kind| WeightsError { file: self.source.to_string(), kind };
        let t = self
            .tensors
            .borrow_mut()
            .remove(&full)
            .ok_or_else(|| fail(WeightsErrorKind::MissingTensor { name: full.clone() }))?;
        if t.shape != shape {
            return Err(fail(WeightsErrorKind::Shape {
                name: full,
                expected: shape.to_vec(),
                found: t.shape,
            }));
        }
        Ok(t)
    }
}

/// `y = x Wᵀ + b`, weight `[out, in]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Linear {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
}

impl Linear {
    pub fn new(vb: &VarBuilder, in_features: usize, out_features: usize) -> Result<Self, WeightsError> {
        Ok(Linear {
            weight: vb.get(&[out_features, in_features], "weight")?,
            bias: Some(vb.get(&[out_features], "bias")?),
        })
    }
    pub fn in_features(&self) -> usize {
        self.weight.shape[1]
    }
    pub fn out_features(&self) -> usize {
        self.weight.shape[0]
    }
}

/// LayerNorm over the last dimension with a learned affine.
#[derive(Debug, Clone, PartialEq)]
pub struct LayerNorm {
    pub weight: Tensor,
    pub bias: Tensor,
    pub eps: f32,
}

impl LayerNorm {
    pub fn new(vb: &VarBuilder, dim: usize, eps: f32) -> Result<Self, WeightsError> {
        Ok(LayerNorm { weight: vb.get(&[dim], "weight")?, bias: vb.get(&[dim], "bias")?, eps })
    }
}

/// 2D convolution, weight `[out, in, k, k]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Conv2d {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
    pub stride: usize,
    pub padding: usize,
}

impl Conv2d {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        vb: &VarBuilder,
        in_channels: usize,
        out_channels: usize,
        kernel: usize,
        stride: usize,
        padding: usize,
        bias: bool,
    ) -> Result<Self, WeightsError> {
        let weight = vb.get(&[out_channels, in_channels, kernel, kernel], "weight")?;
        let bias = if bias { Some(vb.get(&[out_channels], "bias")?) } else { None };
        Ok(Conv2d { weight, bias, stride, padding })
    }

    /// A bias-free convolution followed by eval-mode BatchNorm (`vb_bn` holds `weight`,
    /// `bias`, `running_mean`, `running_var`), folded into one convolution:
    /// `w' = w·γ/√(var+eps)`, `b' = β − mean·γ/√(var+eps)`, eps 1e-5.
    pub fn with_batch_norm(
        vb_conv: &VarBuilder,
        vb_bn: &VarBuilder,
        in_channels: usize,
        out_channels: usize,
        kernel: usize,
        stride: usize,
        padding: usize,
    ) -> Result<Self, WeightsError> {
        let mut conv = Conv2d::new(vb_conv, in_channels, out_channels, kernel, stride, padding, false)?;
        let gamma = vb_bn.get(&[out_channels], "weight")?;
        let beta = vb_bn.get(&[out_channels], "bias")?;
        let mean = vb_bn.get(&[out_channels], "running_mean")?;
        let var = vb_bn.get(&[out_channels], "running_var")?;
        let per_out = in_channels * kernel * kernel;
        let mut bias = Vec::with_capacity(out_channels);
        for o in 0..out_channels {
            let scale = gamma.data[o] as f64 / (var.data[o] as f64 + BN_EPS).sqrt();
            for w in &mut conv.weight.data[o * per_out..(o + 1) * per_out] {
                *w = (*w as f64 * scale) as f32;
            }
            bias.push((beta.data[o] as f64 - mean.data[o] as f64 * scale) as f32);
        }
        conv.bias = Some(Tensor::new([out_channels], bias));
        Ok(conv)
    }

    pub fn out_channels(&self) -> usize {
        self.weight.shape[0]
    }
    pub fn kernel(&self) -> usize {
        self.weight.shape[2]
    }
}

/// Transposed convolution with kernel = stride, no padding; weight `[in, out, k, k]`.
#[derive(Debug, Clone, PartialEq)]
pub struct ConvTranspose2d {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
    pub stride: usize,
}

impl ConvTranspose2d {
    pub fn new(
        vb: &VarBuilder,
        in_channels: usize,
        out_channels: usize,
        kernel: usize,
    ) -> Result<Self, WeightsError> {
        Ok(ConvTranspose2d {
            weight: vb.get(&[in_channels, out_channels, kernel, kernel], "weight")?,
            bias: Some(vb.get(&[out_channels], "bias")?),
            stride: kernel,
        })
    }
}

/// Per-channel residual scale `gamma`.
#[derive(Debug, Clone, PartialEq)]
pub struct LayerScale {
    pub gamma: Tensor,
}

impl LayerScale {
    pub fn new(vb: &VarBuilder, dim: usize) -> Result<Self, WeightsError> {
        Ok(LayerScale { gamma: vb.get(&[dim], "gamma")? })
    }
}

/// `fc2(GELU(fc1 x))`: the blocks' MLP and the ray/cost merges.
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp {
    pub fc1: Linear,
    pub fc2: Linear,
}

impl Mlp {
    pub fn new(vb: &VarBuilder, inp: usize, hidden: usize, out: usize) -> Result<Self, WeightsError> {
        Ok(Mlp {
            fc1: Linear::new(&vb.pp("fc1"), inp, hidden)?,
            fc2: Linear::new(&vb.pp("fc2"), hidden, out)?,
        })
    }
}

/// Multi-head self-attention: fused `qkv` (rows q, k, v), optional per-head q/k
/// LayerNorm, output `proj`. Whether 2D RoPE is applied is the caller's choice (the
/// trunk's frame block does, nothing else does).
#[derive(Debug, Clone, PartialEq)]
pub struct Attention {
    pub qkv: Linear,
    pub q_norm: Option<LayerNorm>,
    pub k_norm: Option<LayerNorm>,
    pub proj: Linear,
    pub heads: usize,
}

impl Attention {
    pub fn new(vb: &VarBuilder, dim: usize, heads: usize, qk_norm: bool) -> Result<Self, WeightsError> {
        let head_dim = dim / heads;
        let qkv = Linear::new(&vb.pp("qkv"), dim, 3 * dim)?;
        let (q_norm, k_norm) = if qk_norm {
            (
                Some(LayerNorm::new(&vb.pp("q_norm"), head_dim, LN_EPS)?),
                Some(LayerNorm::new(&vb.pp("k_norm"), head_dim, LN_EPS)?),
            )
        } else {
            (None, None)
        };
        Ok(Attention { qkv, q_norm, k_norm, proj: Linear::new(&vb.pp("proj"), dim, dim)?, heads })
    }

    pub fn dim(&self) -> usize {
        self.proj.out_features()
    }
    pub fn head_dim(&self) -> usize {
        self.dim() / self.heads
    }
}

/// Pre-norm transformer block with LayerScale:
/// `x += ls1·attn(norm1 x)`, `x += ls2·mlp(norm2 x)`.
#[derive(Debug, Clone, PartialEq)]
pub struct Block {
    pub norm1: LayerNorm,
    pub attn: Attention,
    pub ls1: LayerScale,
    pub norm2: LayerNorm,
    pub mlp: Mlp,
    pub ls2: LayerScale,
}

impl Block {
    pub fn new(vb: &VarBuilder, config: &Config, qk_norm: bool) -> Result<Self, WeightsError> {
        let d = config.dim;
        Ok(Block {
            norm1: LayerNorm::new(&vb.pp("norm1"), d, LN_EPS)?,
            attn: Attention::new(&vb.pp("attn"), d, config.heads, qk_norm)?,
            ls1: LayerScale::new(&vb.pp("ls1"), d)?,
            norm2: LayerNorm::new(&vb.pp("norm2"), d, LN_EPS)?,
            mlp: Mlp::new(&vb.pp("mlp"), d, config.mlp_hidden(), d)?,
            ls2: LayerScale::new(&vb.pp("ls2"), d)?,
        })
    }
}

/// The DINOv2 / Depth-Anything-V2 ViT (MODEL.md §5.1).
#[derive(Debug, Clone, PartialEq)]
pub struct Encoder {
    /// `patch_embed.proj`: conv patch/patch, 3 → dim.
    pub patch_embed: Conv2d,
    /// `[1, 1, dim]`.
    pub cls_token: Tensor,
    /// `[1, 1 + P², dim]`.
    pub pos_embed: Tensor,
    pub blocks: Vec<Block>,
    pub norm: LayerNorm,
    pub pos_grid: usize,
}

impl Encoder {
    pub fn new(vb: &VarBuilder, c: &Config) -> Result<Self, WeightsError> {
        let d = c.dim;
        let vb_blocks = vb.pp("blocks");
        Ok(Encoder {
            patch_embed: Conv2d::new(&vb.pp("patch_embed").pp("proj"), 3, d, c.patch, c.patch, 0, true)?,
            cls_token: vb.get(&[1, 1, d], "cls_token")?,
            pos_embed: vb.get(&[1, 1 + c.pos_grid * c.pos_grid, d], "pos_embed")?,
            blocks: (0..c.encoder_depth)
                .map(|i| Block::new(&vb_blocks.pp(i), c, false))
                .collect::<Result<_, _>>()?,
            norm: LayerNorm::new(&vb.pp("norm"), d, LN_EPS)?,
            pos_grid: c.pos_grid,
        })
    }
}

/// torchvision BasicBlock 64→64, stride 1, BatchNorm folded:
/// `ReLU(conv2(ReLU(conv1 x)) + x)`.
#[derive(Debug, Clone, PartialEq)]
pub struct BasicBlock {
    pub conv1: Conv2d,
    pub conv2: Conv2d,
}

impl BasicBlock {
    pub fn new(vb: &VarBuilder, channels: usize) -> Result<Self, WeightsError> {
        Ok(BasicBlock {
            conv1: Conv2d::with_batch_norm(&vb.pp("conv1"), &vb.pp("bn1"), channels, channels, 3, 1, 1)?,
            conv2: Conv2d::with_batch_norm(&vb.pp("conv2"), &vb.pp("bn2"), channels, channels, 3, 1, 1)?,
        })
    }
}

/// ResNet18 stem + layer1 (MODEL.md §3): conv1 7x7/2 pad 3 (+bn1 folded), ReLU,
/// max-pool 3x3/2 pad 1, two BasicBlocks.
#[derive(Debug, Clone, PartialEq)]
pub struct Matcher {
    pub conv1: Conv2d,
    pub layer1: Vec<BasicBlock>,
}

impl Matcher {
    pub fn new(vb: &VarBuilder) -> Result<Self, WeightsError> {
        let m = MATCHER_CHANNELS;
        let vb_layer = vb.pp("layer1");
        Ok(Matcher {
            conv1: Conv2d::with_batch_norm(&vb.pp("conv1"), &vb.pp("bn1"), 3, m, 7, 2, 3)?,
            layer1: (0..2).map(|i| BasicBlock::new(&vb_layer.pp(i), m)).collect::<Result<_, _>>()?,
        })
    }
}

/// The looped alternating-attention trunk (MODEL.md §5.4): one frame block (with q/k
/// norm and 2D RoPE) and one global block (q/k norm), shared across `steps`.
#[derive(Debug, Clone, PartialEq)]
pub struct Trunk {
    pub frame: Block,
    pub global: Block,
    pub steps: usize,
}

impl Trunk {
    pub fn new(vb: &VarBuilder, c: &Config) -> Result<Self, WeightsError> {
        Ok(Trunk {
            frame: Block::new(&vb.pp("frame"), c, true)?,
            global: Block::new(&vb.pp("global"), c, true)?,
            steps: c.steps,
        })
    }
}

/// DPT residual conv unit: `x + conv2(ReLU(conv1(ReLU(x))))`, 3x3 convs with bias.
#[derive(Debug, Clone, PartialEq)]
pub struct ResidualConvUnit {
    pub conv1: Conv2d,
    pub conv2: Conv2d,
}

impl ResidualConvUnit {
    pub fn new(vb: &VarBuilder, features: usize) -> Result<Self, WeightsError> {
        Ok(ResidualConvUnit {
            conv1: Conv2d::new(&vb.pp("conv1"), features, features, 3, 1, 1, true)?,
            conv2: Conv2d::new(&vb.pp("conv2"), features, features, 3, 1, 1, true)?,
        })
    }
}

/// DPT fusion block: `[x + unit1(skip)]`, unit2, bilinear resize (align_corners), 1x1
/// `out_conv`. `refinenet4` has no skip and so no `res_conf_unit1`.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureFusionBlock {
    pub res_conf_unit1: Option<ResidualConvUnit>,
    pub res_conf_unit2: ResidualConvUnit,
    pub out_conv: Conv2d,
}

impl FeatureFusionBlock {
    pub fn new(vb: &VarBuilder, features: usize, has_skip: bool) -> Result<Self, WeightsError> {
        Ok(FeatureFusionBlock {
            res_conf_unit1: if has_skip {
                Some(ResidualConvUnit::new(&vb.pp("resConfUnit1"), features)?)
            } else {
                None
            },
            res_conf_unit2: ResidualConvUnit::new(&vb.pp("resConfUnit2"), features)?,
            out_conv: Conv2d::new(&vb.pp("out_conv"), features, features, 1, 1, 0, true)?,
        })
    }
}

/// One of the head's `resize_layers`.
#[derive(Debug, Clone, PartialEq)]
pub enum Resize {
    /// ConvTranspose kernel = stride (levels 1 and 2: x4 and x2).
    Up(ConvTranspose2d),
    /// Level 3 stays at patch resolution.
    Identity,
    /// Level 4: conv 3x3 stride 2 pad 1.
    Down(Conv2d),
}

/// The DA2-style DPT head (MODEL.md §5.5).
#[derive(Debug, Clone, PartialEq)]
pub struct DptHead {
    /// LayerNorm(2·dim), eps 1e-5, applied to each of the four inputs.
    pub norm: LayerNorm,
    /// 1x1 convs 2·dim → head_channels[i].
    pub projects: Vec<Conv2d>,
    pub resize_layers: Vec<Resize>,
    /// `scratch.layer{1..4}_rn`: 3x3 no bias → head_features.
    pub layer_rn: Vec<Conv2d>,
    /// `scratch.refinenet{1..4}`, index 0 = refinenet1.
    pub refinenets: Vec<FeatureFusionBlock>,
    /// 1x1 head_features → 5·4·4, then pixel_shuffle(4).
    pub proj: Conv2d,
    /// 1-based trunk steps feeding the four levels.
    pub steps: [usize; 4],
}

impl DptHead {
    pub fn new(vb: &VarBuilder, c: &Config) -> Result<Self, WeightsError> {
        let (oc, f, d2) = (c.head_channels, c.head_features, 2 * c.dim);
        let vb_p = vb.pp("projects");
        let vb_r = vb.pp("resize_layers");
        let vb_s = vb.pp("scratch");
        Ok(DptHead {
            norm: LayerNorm::new(&vb.pp("norm"), d2, HEAD_LN_EPS)?,
            projects: (0..4)
                .map(|i| Conv2d::new(&vb_p.pp(i), d2, oc[i], 1, 1, 0, true))
                .collect::<Result<_, _>>()?,
            resize_layers: vec![
                Resize::Up(ConvTranspose2d::new(&vb_r.pp(0), oc[0], oc[0], 4)?),
                Resize::Up(ConvTranspose2d::new(&vb_r.pp(1), oc[1], oc[1], 2)?),
                Resize::Identity,
                Resize::Down(Conv2d::new(&vb_r.pp(3), oc[3], oc[3], 3, 2, 1, true)?),
            ],
            layer_rn: (0..4)
                .map(|i| Conv2d::new(&vb_s.pp(format!("layer{}_rn", i + 1)), oc[i], f, 3, 1, 1, false))
                .collect::<Result<_, _>>()?,
            refinenets: (1..=4)
                .map(|r| FeatureFusionBlock::new(&vb_s.pp(format!("refinenet{r}")), f, r != 4))
                .collect::<Result<_, _>>()?,
            proj: Conv2d::new(
                &vb.pp("proj"),
                f,
                HEAD_OUT_CHANNELS * HEAD_SHUFFLE * HEAD_SHUFFLE,
                1,
                1,
                0,
                true,
            )?,
            steps: c.head_steps,
        })
    }
}

/// The whole network, weights only.
#[derive(Debug, Clone, PartialEq)]
pub struct Model {
    pub config: Config,
    pub encoder: Encoder,
    pub matcher: Matcher,
    /// `ray_embed.proj`: conv patch/patch, 6 → dim.
    pub ray_embed: Conv2d,
    /// Linear 2·dim → dim, GELU, Linear dim → dim.
    pub ray_merge: Mlp,
    /// `cost_embed.proj`: conv 2/2, T → dim.
    pub cost_embed: Conv2d,
    pub cost_merge: Mlp,
    pub trunk: Trunk,
    pub head: DptHead,
}

impl Model {
    /// Builds every module from validated weights (which it consumes).
    pub fn new(weights: Weights) -> Result<Model, WeightsError> {
        let config = weights.config().clone();
        let source = weights.source().to_string();
        let tensors = RefCell::new(weights.into_tensors());
        let vb = VarBuilder { tensors: &tensors, prefix: String::new(), source: &source };
        let c = &config;
        let d = c.dim;
        let model = Model {
            encoder: Encoder::new(&vb.pp("encoder"), c)?,
            matcher: Matcher::new(&vb.pp("matcher"))?,
            ray_embed: Conv2d::new(&vb.pp("ray_embed").pp("proj"), 6, d, c.patch, c.patch, 0, true)?,
            ray_merge: Mlp::new(&vb.pp("ray_merge"), 2 * d, d, d)?,
            cost_embed: Conv2d::new(&vb.pp("cost_embed").pp("proj"), c.hypotheses, d, 2, 2, 0, true)?,
            cost_merge: Mlp::new(&vb.pp("cost_merge"), 2 * d, d, d)?,
            trunk: Trunk::new(&vb.pp("trunk"), c)?,
            head: DptHead::new(&vb.pp("head"), c)?,
            config,
        };
        if let Some(left) = tensors.borrow().keys().next() {
            return Err(WeightsError {
                file: source,
                kind: WeightsErrorKind::ExtraTensor { name: left.clone() },
            });
        }
        Ok(model)
    }

    /// Opens, validates and builds from a weights file.
    pub fn open(path: impl AsRef<std::path::Path>) -> Result<Model, WeightsError> {
        Model::new(Weights::open(path)?)
    }

    /// Validates and builds from in-memory tensors (e.g. [`crate::init_weights`]).
    pub fn from_tensors(config: Config, tensors: Vec<(String, Tensor)>) -> Result<Model, WeightsError> {
        Model::new(Weights::from_tensors(config, tensors)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::init_weights;

    #[test]
    fn every_expected_tensor_is_used_by_exactly_one_module() {
        for c in [Config::tiny(), Config { head_steps: [2, 2, 1, 2], steps: 2, ..Config::tiny() }] {
            let m = Model::from_tensors(c.clone(), init_weights(&c, 5)).unwrap();
            assert_eq!(m.encoder.blocks.len(), 2);
            assert!(m.head.refinenets[3].res_conf_unit1.is_none());
            assert!(m.head.refinenets[0].res_conf_unit1.is_some());
            assert!(m.trunk.frame.attn.q_norm.is_some() && m.encoder.blocks[0].attn.q_norm.is_none());
        }
    }

    #[test]
    fn batch_norm_is_folded_into_the_convolution() {
        let c = Config::tiny();
        let tensors = init_weights(&c, 9);
        let get = |n: &str| tensors.iter().find(|t| t.0 == n).unwrap().1.clone();
        let m = Model::from_tensors(c.clone(), tensors.clone()).unwrap();
        let (w, g, b, mean, var) = (
            get("matcher.layer1.1.conv2.weight"),
            get("matcher.layer1.1.bn2.weight"),
            get("matcher.layer1.1.bn2.bias"),
            get("matcher.layer1.1.bn2.running_mean"),
            get("matcher.layer1.1.bn2.running_var"),
        );
        let conv = &m.matcher.layer1[1].conv2;
        for o in [0usize, 17, 63] {
            let s = g.data[o] as f64 / (var.data[o] as f64 + 1e-5).sqrt();
            let i = o * 64 * 9 + 5;
            assert!((conv.weight.data[i] as f64 - w.data[i] as f64 * s).abs() < 1e-7);
            let want = b.data[o] as f64 - mean.data[o] as f64 * s;
            assert!((conv.bias.as_ref().unwrap().data[o] as f64 - want).abs() < 1e-6);
        }
    }
}

//! The network's modules, candle style: each struct's constructor fetches its own
//! weights by name from a [`VarBuilder`] whose prefix is the module's path, and keeps
//! that path as its `name` (the GPU runtime labels its buffers with it). These
//! constructors are the one place the weight names are written: the builder's backend
//! decides what they get, as candle-nn's `VarBuilder` backends do. [`Model::new`] builds
//! from a validated weights file; a recording backend notes every tensor's name, shape
//! and initialisation and hands out shapes without values, which gives the exact tensor
//! list a config implies ([`expected_tensors`]) and its random initialisation
//! ([`crate::init_weights`]). The forward passes live elsewhere (the CPU reference in
//! `s2smvs-reference`, the GPU runtime); the structs only hold validated f32 weights in
//! PyTorch layout.

use crate::config::Config;
use crate::weights::{Weights, WeightsError, WeightsErrorKind};
use crate::{HostTensor, BN_EPS, HEAD_LN_EPS, HEAD_OUT_CHANNELS, HEAD_SHUFFLE, LN_EPS, MATCHER_CHANNELS};
use std::cell::RefCell;
use std::collections::BTreeMap;

/// How a tensor is drawn for random weights (candle-nn's `Init`): not a trained model,
/// but scaled so that activations stay O(1) through every layer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Init {
    /// `mean + std · N(0, 1)`.
    Normal { mean: f64, std: f64 },
    /// `exp(std · N(0, 1))`: positive and around 1 (BatchNorm variances).
    LogNormal { std: f64 },
}

impl Init {
    /// N(0, 1/fan_in): Linear and convolution weights.
    pub fn fan_in(fan_in: usize) -> Init {
        Init::Normal { mean: 0.0, std: 1.0 / (fan_in as f64).sqrt() }
    }

    /// Biases: N(0, 0.02²).
    pub const BIAS: Init = Init::Normal { mean: 0.0, std: 0.02 };
}

/// Where a [`VarBuilder`]'s tensors come from (candle-nn's `SimpleBackend`).
trait Backend {
    /// Tensor `name` of `shape`; `init` says how random weights would draw it.
    fn get(&self, name: &str, shape: &[usize], init: Init) -> Result<HostTensor, WeightsError>;
}

/// The tensors of a validated [`Weights`], each moved out on first use (no copy of a
/// 100M-parameter model); fetching one twice is an error.
struct Loaded {
    tensors: RefCell<BTreeMap<String, HostTensor>>,
    source: String,
}

impl Backend for Loaded {
    fn get(&self, name: &str, shape: &[usize], _init: Init) -> Result<HostTensor, WeightsError> {
        let fail = |kind| WeightsError { file: self.source.clone(), kind };
        let t = self
            .tensors
            .borrow_mut()
            .remove(name)
            .ok_or_else(|| fail(WeightsErrorKind::MissingTensor { name: name.to_string() }))?;
        if t.shape != shape {
            return Err(fail(WeightsErrorKind::Shape {
                name: name.to_string(),
                expected: shape.to_vec(),
                found: t.shape,
            }));
        }
        Ok(t)
    }
}

/// Every tensor the constructors ask for, in the order they ask, with its shape and
/// initialisation. Each is handed out as its shape without values (an empty `data`):
/// nothing is allocated for the weights, however large the config, and the one
/// constructor that computes with values (the BatchNorm fold) computes nothing.
#[derive(Default)]
struct Recorder {
    asked: RefCell<Vec<(String, Vec<usize>, Init)>>,
}

impl Backend for Recorder {
    fn get(&self, name: &str, shape: &[usize], init: Init) -> Result<HostTensor, WeightsError> {
        self.asked.borrow_mut().push((name.to_string(), shape.to_vec(), init));
        Ok(HostTensor { shape: shape.to_vec(), data: Vec::new() })
    }
}

/// Hands out tensors by dotted name under a prefix, from its backend.
pub struct VarBuilder<'a> {
    backend: &'a dyn Backend,
    prefix: String,
}

impl<'a> VarBuilder<'a> {
    fn root(backend: &'a dyn Backend) -> Self {
        VarBuilder { backend, prefix: String::new() }
    }

    /// The builder one level down: `vb.pp("blocks").pp(3)` fetches `blocks.3.*`.
    pub fn pp(&self, name: impl std::fmt::Display) -> VarBuilder<'a> {
        let prefix =
            if self.prefix.is_empty() { name.to_string() } else { format!("{}.{name}", self.prefix) };
        VarBuilder { backend: self.backend, prefix }
    }

    /// The module path this builder fetches under.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// Tensor `prefix.name` of `shape`, drawn from `init` where the weights are random.
    pub fn get(&self, shape: &[usize], name: &str, init: Init) -> Result<HostTensor, WeightsError> {
        self.backend.get(&self.pp(name).prefix, shape, init)
    }
}

/// Every tensor the network needs for `config`, with its PyTorch shape and random
/// initialisation, in the order the modules' constructors fetch them (encoder, matcher,
/// ray and cost embeddings, trunk, head). Ignored extras (`crate::is_ignored`) are not
/// listed.
pub(crate) fn recorded_tensors(config: &Config) -> Vec<(String, Vec<usize>, Init)> {
    let recorder = Recorder::default();
    // The recorder hands out every tensor asked for: building cannot fail.
    if let Err(e) = Model::build(&VarBuilder::root(&recorder), config) {
        unreachable!("a recorded build fetched nothing: {e}");
    }
    recorder.asked.into_inner()
}

/// Every tensor the network needs for `config`, with its PyTorch shape, in the order the
/// modules' constructors fetch them. Ignored extras (`crate::is_ignored`) are not listed.
pub fn expected_tensors(config: &Config) -> Vec<(String, Vec<usize>)> {
    recorded_tensors(config).into_iter().map(|(name, shape, _)| (name, shape)).collect()
}

/// `y = x Wᵀ + b`, weight `[out, in]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Linear {
    /// The module's path (`encoder.blocks.0.attn.qkv`).
    pub name: String,
    pub weight: HostTensor,
    pub bias: Option<HostTensor>,
}

impl Linear {
    pub fn new(vb: &VarBuilder, in_features: usize, out_features: usize) -> Result<Self, WeightsError> {
        Ok(Linear {
            name: vb.prefix().to_string(),
            weight: vb.get(&[out_features, in_features], "weight", Init::fan_in(in_features))?,
            bias: Some(vb.get(&[out_features], "bias", Init::BIAS)?),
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
    /// The module's path.
    pub name: String,
    pub weight: HostTensor,
    pub bias: HostTensor,
    pub eps: f32,
}

impl LayerNorm {
    pub fn new(vb: &VarBuilder, dim: usize, eps: f32) -> Result<Self, WeightsError> {
        Ok(LayerNorm {
            name: vb.prefix().to_string(),
            weight: vb.get(&[dim], "weight", Init::Normal { mean: 1.0, std: 0.05 })?,
            bias: vb.get(&[dim], "bias", Init::BIAS)?,
            eps,
        })
    }
}

/// 2D convolution, weight `[out, in, k, k]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Conv2d {
    /// The module's path (the convolution's, where a BatchNorm is folded into it).
    pub name: String,
    pub weight: HostTensor,
    pub bias: Option<HostTensor>,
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
        let fan_in = Init::fan_in(in_channels * kernel * kernel);
        let weight = vb.get(&[out_channels, in_channels, kernel, kernel], "weight", fan_in)?;
        let bias = if bias { Some(vb.get(&[out_channels], "bias", Init::BIAS)?) } else { None };
        Ok(Conv2d { name: vb.prefix().to_string(), weight, bias, stride, padding })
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
        let c = [out_channels];
        let gamma = vb_bn.get(&c, "weight", Init::Normal { mean: 1.0, std: 0.1 })?;
        let beta = vb_bn.get(&c, "bias", Init::Normal { mean: 0.0, std: 0.05 })?;
        let mean = vb_bn.get(&c, "running_mean", Init::Normal { mean: 0.0, std: 0.1 })?;
        let var = vb_bn.get(&c, "running_var", Init::LogNormal { std: 0.3 })?;
        // Over the values there are: a recorded build (no values) folds nothing.
        let scales: Vec<f64> =
            gamma.data.iter().zip(&var.data).map(|(g, v)| *g as f64 / (*v as f64 + BN_EPS).sqrt()).collect();
        let per_out = in_channels * kernel * kernel;
        for (weights, scale) in conv.weight.data.chunks_mut(per_out).zip(&scales) {
            for w in weights {
                *w = (*w as f64 * scale) as f32;
            }
        }
        let bias = beta.data.iter().zip(&mean.data).zip(&scales);
        let bias = bias.map(|((b, m), scale)| (*b as f64 - *m as f64 * scale) as f32).collect();
        conv.bias = Some(HostTensor { shape: c.to_vec(), data: bias });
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
    /// The module's path.
    pub name: String,
    pub weight: HostTensor,
    pub bias: Option<HostTensor>,
    pub stride: usize,
}

impl ConvTranspose2d {
    pub fn new(
        vb: &VarBuilder,
        in_channels: usize,
        out_channels: usize,
        kernel: usize,
    ) -> Result<Self, WeightsError> {
        // Kernel = stride: every output pixel sees one input pixel of each input channel.
        let fan_in = Init::fan_in(in_channels);
        Ok(ConvTranspose2d {
            name: vb.prefix().to_string(),
            weight: vb.get(&[in_channels, out_channels, kernel, kernel], "weight", fan_in)?,
            bias: Some(vb.get(&[out_channels], "bias", Init::BIAS)?),
            stride: kernel,
        })
    }
}

/// Per-channel residual scale `gamma`.
#[derive(Debug, Clone, PartialEq)]
pub struct LayerScale {
    /// The module's path (`trunk.frame.ls1`).
    pub name: String,
    pub gamma: HostTensor,
}

impl LayerScale {
    pub fn new(vb: &VarBuilder, dim: usize) -> Result<Self, WeightsError> {
        let gamma = vb.get(&[dim], "gamma", Init::Normal { mean: 0.1, std: 0.02 })?;
        Ok(LayerScale { name: vb.prefix().to_string(), gamma })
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
    /// The module's path (`encoder`): its own tensors are `{name}.cls_token` and
    /// `{name}.pos_embed`.
    pub name: String,
    /// `patch_embed.proj`: conv patch/patch, 3 → dim.
    pub patch_embed: Conv2d,
    /// `[1, 1, dim]`.
    pub cls_token: HostTensor,
    /// `[1, 1 + P², dim]`.
    pub pos_embed: HostTensor,
    pub blocks: Vec<Block>,
    pub norm: LayerNorm,
    pub pos_grid: usize,
}

impl Encoder {
    pub fn new(vb: &VarBuilder, c: &Config) -> Result<Self, WeightsError> {
        let d = c.dim;
        let vb_blocks = vb.pp("blocks");
        let tokens = Init::Normal { mean: 0.0, std: 0.1 };
        Ok(Encoder {
            name: vb.prefix().to_string(),
            cls_token: vb.get(&[1, 1, d], "cls_token", tokens)?,
            pos_embed: vb.get(&[1, 1 + c.pos_grid * c.pos_grid, d], "pos_embed", tokens)?,
            patch_embed: Conv2d::new(&vb.pp("patch_embed").pp("proj"), 3, d, c.patch, c.patch, 0, true)?,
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
        let loaded = Loaded { tensors: RefCell::new(weights.into_tensors()), source };
        let model = Model::build(&VarBuilder::root(&loaded), &config)?;
        if let Some(left) = loaded.tensors.borrow().keys().next() {
            return Err(WeightsError {
                file: loaded.source.clone(),
                kind: WeightsErrorKind::ExtraTensor { name: left.clone() },
            });
        }
        Ok(model)
    }

    /// Every module of `c`'s network, each fetching its tensors from `vb`.
    fn build(vb: &VarBuilder, c: &Config) -> Result<Model, WeightsError> {
        let d = c.dim;
        Ok(Model {
            encoder: Encoder::new(&vb.pp("encoder"), c)?,
            matcher: Matcher::new(&vb.pp("matcher"))?,
            ray_embed: Conv2d::new(&vb.pp("ray_embed").pp("proj"), 6, d, c.patch, c.patch, 0, true)?,
            ray_merge: Mlp::new(&vb.pp("ray_merge"), 2 * d, d, d)?,
            cost_embed: Conv2d::new(&vb.pp("cost_embed").pp("proj"), c.hypotheses, d, 2, 2, 0, true)?,
            cost_merge: Mlp::new(&vb.pp("cost_merge"), 2 * d, d, d)?,
            trunk: Trunk::new(&vb.pp("trunk"), c)?,
            head: DptHead::new(&vb.pp("head"), c)?,
            config: c.clone(),
        })
    }

    /// Opens, validates and builds from a weights file.
    pub fn open(path: impl AsRef<std::path::Path>) -> Result<Model, WeightsError> {
        Model::new(Weights::open(path)?)
    }

    /// Validates and builds from in-memory tensors (e.g. [`crate::init_weights`]).
    pub fn from_tensors(config: Config, tensors: Vec<(String, HostTensor)>) -> Result<Model, WeightsError> {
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

    /// Each module keeps its builder's path, which the GPU runtime labels its buffers
    /// with: the names are written once, in the constructors.
    #[test]
    fn modules_keep_their_paths_as_names() {
        let c = Config::tiny();
        let m = Model::from_tensors(c.clone(), init_weights(&c, 5)).unwrap();
        assert_eq!(m.encoder.name, "encoder");
        assert_eq!(m.encoder.patch_embed.name, "encoder.patch_embed.proj");
        assert_eq!(m.encoder.blocks[1].attn.qkv.name, "encoder.blocks.1.attn.qkv");
        assert_eq!(m.matcher.layer1[0].conv2.name, "matcher.layer1.0.conv2");
        assert_eq!(m.cost_merge.fc2.name, "cost_merge.fc2");
        assert_eq!(m.trunk.global.ls2.name, "trunk.global.ls2");
        assert_eq!(m.trunk.frame.attn.k_norm.as_ref().unwrap().name, "trunk.frame.attn.k_norm");
        let unit = m.head.refinenets[0].res_conf_unit1.as_ref().unwrap();
        assert_eq!(unit.conv1.name, "head.scratch.refinenet1.resConfUnit1.conv1");
        assert!(matches!(&m.head.resize_layers[1], Resize::Up(t) if t.name == "head.resize_layers.1"));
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

//! The S2S-MVS network (MODEL.md §5) on the GPU, composed from the kernels of
//! `s2smvs_kernels::network` and the classical cost-volume kernels.
//!
//! Weights are uploaded (and convolution weights packed) once, one struct per block of
//! the host model (`s2smvs_network`), each with forward methods that read like the math.
//! Data flow of [`NetworkGpu::forward`] (V views of H x W, patch grid h x w, N = h·w):
//! images → normalise → encoder tokens `[V, N, C]`; ray map → `ray_embed` → ray merge;
//! normalised images → matcher `[V, 64, H/4, W/4]` → L2-normalised pixel-major features
//! → global cost volume → per-view volumes `[V, T, 2h, 2w]` → `cost_embed` → cost merge;
//! trunk (K steps of frame and global outputs `[V, N, C]` each) → DPT head (on their
//! concatenations) `[V, 5, H, W]` → per-pixel outputs.
//!
//! **Storage-binding limits.** Every tensor must fit one storage binding (128 MiB on
//! lavapipe); memory grows linearly with the views (no `(V·N)²` buffer: attention never
//! stores its scores). Where a whole activation would not fit, the layer runs over
//! chunks ([`chunks`]): per-token layers over chunks of rows whose intermediates fit
//! (the MLP's hidden `[V·N, 4C]`, the merges' concatenation `[V·N, 2C]`), reading and
//! writing row ranges of their whole input and output; attention over q, k and v kept
//! as three tensors (the fused qkv `[V·N, 3C]` does not fit at 16 base-size views, each
//! third does); the per-view convolution stages (matcher, head) over chunks of views,
//! one submission each so that a chunk's activations are freed once it has run (the
//! head one view at a time, [`HEAD_CHUNK_VIEWS`]). What
//! still does not fit (a whole per-view input, or one view's largest activation) is
//! refused by name with [`GpuError::TensorTooLarge`].

use crate::EngineError;
use s2smvs_geometry::{
    scene_scale, Camera, DepthRange, GeometryError, GlobalGrid, UV_CLAMP, Z_FLOOR_FRACTION,
};
use s2smvs_kernels::frustum_bounds::{FrustumBounds, FrustumParams};
use s2smvs_kernels::global_cost_volume::{GpuFeatures, MultiViewCost, FEATURE_PAGES};
use s2smvs_kernels::network::attention::{Attention as FusedAttention, AttentionShape};
use s2smvs_kernels::network::convolution::{
    conv_output_size, Convolution, Fusion, ImageShape, PackedWeights,
};
use s2smvs_kernels::network::elementwise::{Elementwise, OutputMaps};
use s2smvs_kernels::network::layout::{Layout, Strides, TokenShape};
use s2smvs_kernels::network::matmul::{Epilogue, Matmul, MatmulShape, MatmulWeight, Product, RowOffsets};
use s2smvs_kernels::network::normalization::{HeadShape, NormAffine, Normalization, Rope};
use s2smvs_kernels::network::pooling::Pooling;
use s2smvs_kernels::network::resample::Resample;
use s2smvs_kernels::ray_map::{upload_cameras, RayMap, RayMapParams};
use s2smvs_kernels::view_volumes::{ViewVolumeParams, ViewVolumes};
use s2smvs_network as host;
use s2smvs_network::{
    Config, Model, HEAD_OUT_CHANNELS, HEAD_SHUFFLE, MATCHER_CHANNELS, POS_EMBED_OFFSET, ROPE_BASE,
    ROPE_OFFSET,
};
use s2smvs_runtime::{Gpu, GpuError, PagedTensor, Schedule, StageTiming, Tensor};
use std::ops::Range;

use s2smvs_runtime::wgpu;

type Pass<'p> = wgpu::ComputePass<'p>;

/// Views per submission of the head. Its chunks then repeat the same tensor sizes, so
/// after the first each runs on the scratch buffers of the one before instead of fresh
/// ones (whose zeroing and page faults were a sixth of a 4-view head on lavapipe), and
/// its working set stays one view's: the forward's peak memory was the head's (4 views:
/// 1232 MiB with all views at once, 1007 with two per chunk, 942 with one, all at the
/// same speed).
const HEAD_CHUNK_VIEWS: u64 = 1;

/// Channel-first feature maps `[B, C, H, W]` on the GPU.
pub struct Maps {
    pub tensor: Tensor,
    pub batch: u32,
    pub channels: u32,
    pub height: u32,
    pub width: u32,
}

impl Maps {
    /// Maps for a kernel to write in full (scratch: contents unspecified until then).
    fn output(
        gpu: &Gpu,
        name: &str,
        batch: u32,
        channels: u32,
        height: u32,
        width: u32,
    ) -> Result<Maps, GpuError> {
        let count = batch as u64 * channels as u64 * height as u64 * width as u64;
        Ok(Maps { tensor: gpu.scratch(name, 4 * count)?, batch, channels, height, width })
    }

    pub fn shape(&self) -> ImageShape {
        ImageShape { batch: self.batch, height: self.height, width: self.width }
    }

    pub fn count(&self) -> u64 {
        self.batch as u64 * self.channels as u64 * self.height as u64 * self.width as u64
    }

    fn view_elements(&self) -> u32 {
        self.channels * self.height * self.width
    }

    /// A copy of views `views`: the input of one chunk of a per-view stage.
    fn views(
        &self,
        gpu: &Gpu,
        k: &Kernels,
        pass: &mut Pass<'_>,
        views: Range<u32>,
    ) -> Result<Maps, GpuError> {
        let n = views.end - views.start;
        let part = Maps::output(gpu, "views of a chunk", n, self.channels, self.height, self.width)?;
        let per_view = self.view_elements();
        k.layout.copy(gpu, pass, &self.tensor, views.start * per_view, &part.tensor, 0, n * per_view);
        Ok(part)
    }

    /// Writes `part` (the output of a chunk of views from `first`) into these maps.
    fn set_views(&self, gpu: &Gpu, k: &Kernels, pass: &mut Pass<'_>, first: u32, part: &Maps) {
        let per_view = self.view_elements();
        k.layout.copy(gpu, pass, &part.tensor, 0, &self.tensor, first * per_view, part.batch * per_view);
    }
}

/// Token sequences `[B, N, C]` on the GPU.
pub struct Tokens {
    pub tensor: Tensor,
    pub shape: TokenShape,
}

impl Tokens {
    /// Tokens for a kernel to write in full (scratch: contents unspecified until then).
    fn output(gpu: &Gpu, name: &str, batch: u32, tokens: u32, channels: u32) -> Result<Tokens, GpuError> {
        let shape = TokenShape { batch, tokens, channels };
        Ok(Tokens { tensor: gpu.scratch(name, 4 * shape.count())?, shape })
    }

    /// Uploads host tokens `[B, N, C]`.
    pub fn upload(gpu: &Gpu, name: &str, t: &host::Tensor) -> Result<Tokens, GpuError> {
        let [b, n, c] = t.dims();
        Ok(Tokens {
            tensor: gpu.upload(name, &t.data)?,
            shape: TokenShape { batch: b as u32, tokens: n as u32, channels: c as u32 },
        })
    }

    fn rows(&self) -> u32 {
        self.shape.batch * self.shape.tokens
    }
}

/// Every kernel family the network uses, compiled once per device.
pub struct Kernels {
    pub conv: Convolution,
    pub pool: Pooling,
    pub resample: Resample,
    pub layout: Layout,
    pub matmul: Matmul,
    rays: RayMap,
    frustum: FrustumBounds,
    cost: MultiViewCost,
    sampling: ViewVolumes,
    pub norm: Normalization,
    pub elementwise: Elementwise,
    /// Fused attention specialised for the model's head size.
    pub attention: FusedAttention,
}

impl Kernels {
    pub fn new(gpu: &Gpu, head_dim: u32) -> Result<Kernels, GpuError> {
        Ok(Kernels {
            attention: FusedAttention::new(gpu, head_dim)?,
            conv: Convolution::new(gpu)?,
            pool: Pooling::new(gpu)?,
            resample: Resample::new(gpu)?,
            layout: Layout::new(gpu)?,
            matmul: Matmul::new(gpu)?,
            rays: RayMap::new(gpu)?,
            frustum: FrustumBounds::new(gpu)?,
            cost: MultiViewCost::new(gpu)?,
            sampling: ViewVolumes::new(gpu)?,
            norm: Normalization::new(gpu)?,
            elementwise: Elementwise::new(gpu)?,
        })
    }
}

fn upload(gpu: &Gpu, name: &str, t: &host::Tensor) -> Result<Tensor, GpuError> {
    gpu.upload(name, &t.data)
}

fn shape_error(kernel: &str, e: impl std::fmt::Display) -> EngineError {
    EngineError::Input(format!("{kernel}: {e}"))
}

/// Consecutive ranges of `items` (views or token rows), each as long as fits one storage
/// binding for a tensor of `item_bytes` per item: the chunks of a layer whose
/// intermediate `name` would not fit whole. Refuses `name` when one item alone does not.
pub fn chunks(gpu: &Gpu, name: &str, items: u32, item_bytes: u64) -> Result<Vec<Range<u32>>, GpuError> {
    let per_chunk = gpu.items_per_binding(item_bytes).min(items.max(1) as usize) as u32;
    if per_chunk == 0 {
        return Err(GpuError::TensorTooLarge {
            name: name.to_string(),
            bytes: item_bytes,
            limit: gpu.binding_limit(),
        });
    }
    Ok((0..items).step_by(per_chunk as usize).map(|first| first..(first + per_chunk).min(items)).collect())
}

/// Rows of the longest chunk (the first): what chunk-sized tensors are allocated for.
fn longest(chunks: &[Range<u32>]) -> u64 {
    chunks.first().map_or(0, |r| (r.end - r.start) as u64)
}

// ---------------------------------------------------------------------------------------
// Blocks.

/// A convolution with its packed weights, bias, stride and padding.
pub struct Conv {
    pub weights: PackedWeights,
    pub bias: Option<Tensor>,
    pub stride: u32,
    pub padding: u32,
}

impl Conv {
    pub fn new(
        gpu: &Gpu,
        k: &Kernels,
        pass: &mut Pass<'_>,
        name: &str,
        c: &host::Conv2d,
    ) -> Result<Conv, GpuError> {
        let [cout, cin, kh, _]: [usize; 4] = c.weight.dims();
        let weights =
            k.conv.conv2d_weights(gpu, pass, name, &c.weight.data, cout as u32, cin as u32, kh as u32)?;
        let bias = c.bias.as_ref().map(|b| upload(gpu, &format!("{name}.bias"), b)).transpose()?;
        Ok(Conv { weights, bias, stride: c.stride as u32, padding: c.padding as u32 })
    }

    pub fn out_size(&self, h: u32, w: u32) -> (u32, u32) {
        (
            conv_output_size(h, self.weights.kernel, self.stride, self.padding),
            conv_output_size(w, self.weights.kernel, self.stride, self.padding),
        )
    }

    /// `relu_out(conv(relu_in(x)) + b + residual)`, channel-first.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        gpu: &Gpu,
        k: &Kernels,
        pass: &mut Pass<'_>,
        x: &Maps,
        relu_input: bool,
        relu_output: bool,
        residual: Option<&Maps>,
    ) -> Result<Maps, GpuError> {
        let (h, w) = self.out_size(x.height, x.width);
        let out = Maps::output(gpu, "conv out", x.batch, self.weights.out_channels, h, w)?;
        let fusion = Fusion {
            bias: self.bias.as_ref(),
            relu_input,
            relu_output,
            residual: residual.map(|r| &r.tensor),
        };
        k.conv.conv2d(
            gpu,
            pass,
            &self.weights,
            &x.tensor,
            x.shape(),
            self.stride,
            self.padding,
            &fusion,
            &out.tensor,
        )?;
        Ok(out)
    }
}

/// A patch embed (a stride-p `p x p` convolution, no padding) as what it is on
/// non-overlapping patches: [`Layout::patchify`], then the matmul by the convolution's
/// weight. The matmul reads each patch as one contiguous row, where the convolution
/// kernels gather its 3 or 6 channels a tap at a time: on lavapipe the 3-channel embed at
/// 8 views ran at 54.6 GFLOP/s so, against 22.7 as conv2d_subgroups (`cargo xtask
/// bench-spatial`).
pub struct PatchEmbed {
    pub linear: Linear,
    pub channels: u32,
    pub patch: u32,
}

impl PatchEmbed {
    pub fn new(gpu: &Gpu, k: &Kernels, name: &str, c: &host::Conv2d) -> Result<PatchEmbed, GpuError> {
        let [_, channels, patch, _]: [usize; 4] = c.weight.dims();
        Ok(PatchEmbed {
            linear: Linear::patchwise(gpu, k, name, c)?,
            channels: channels as u32,
            patch: patch as u32,
        })
    }

    /// The patch grid over an `h x w` input: sides past the last whole patch drop.
    pub fn out_size(&self, h: u32, w: u32) -> (u32, u32) {
        (h / self.patch, w / self.patch)
    }

    /// `[B, C, H, W]` → tokens `[B, (H/p)·(W/p), Cout]`, a chunk of patch rows at a time
    /// (the rows hold as many values as the input, which may fill a binding).
    pub fn forward(
        &self,
        gpu: &Gpu,
        k: &Kernels,
        pass: &mut Pass<'_>,
        x: &Maps,
    ) -> Result<Tokens, EngineError> {
        assert_eq!(x.channels, self.channels, "patch embed input channels");
        let (gh, gw) = self.out_size(x.height, x.width);
        let out = Tokens::output(gpu, "embedded tokens", x.batch, gh * gw, self.linear.out_features)?;
        let ranges = chunks(gpu, "patch row", x.batch * gh * gw, 4 * self.linear.in_features as u64)?;
        let patches = gpu.scratch("patch rows", 4 * longest(&ranges) * self.linear.in_features as u64)?;
        for r in ranges {
            let (first, n) = (r.start, r.len() as u32);
            k.layout.patchify(gpu, pass, &x.tensor, x.shape(), self.channels, self.patch, r, &patches);
            let at = RowOffsets { x: 0, y: first };
            self.linear.encode(gpu, k, pass, n, at, &patches, Epilogue::Store, &out.tensor)?;
        }
        Ok(out)
    }
}

/// A transposed convolution, kernel = stride.
pub struct ConvTranspose {
    pub weights: PackedWeights,
    pub bias: Option<Tensor>,
    pub stride: u32,
}

impl ConvTranspose {
    pub fn new(
        gpu: &Gpu,
        k: &Kernels,
        pass: &mut Pass<'_>,
        name: &str,
        c: &host::ConvTranspose2d,
    ) -> Result<ConvTranspose, GpuError> {
        let [cin, cout, kh, _]: [usize; 4] = c.weight.dims();
        // As Conv::new: only the packed weights stay resident.
        let source = upload(gpu, name, &c.weight)?;
        let weights = k.conv.pack_conv_transpose2d(gpu, pass, &source, cin as u32, cout as u32, kh as u32)?;
        let bias = c.bias.as_ref().map(|b| upload(gpu, &format!("{name}.bias"), b)).transpose()?;
        Ok(ConvTranspose { weights, bias, stride: c.stride as u32 })
    }

    pub fn forward(&self, gpu: &Gpu, k: &Kernels, pass: &mut Pass<'_>, x: &Maps) -> Result<Maps, GpuError> {
        let s = self.stride;
        let out = Maps::output(
            gpu,
            "conv_transpose out",
            x.batch,
            self.weights.out_channels,
            x.height * s,
            x.width * s,
        )?;
        k.conv.conv_transpose2d(
            gpu,
            pass,
            &self.weights,
            &x.tensor,
            x.shape(),
            self.bias.as_ref(),
            &out.tensor,
        );
        Ok(out)
    }
}

/// `y = x Wᵀ + b`.
pub struct Linear {
    /// `[out, in]`, in the form the matmul variant reads.
    pub weight: MatmulWeight,
    pub bias: Option<Tensor>,
    pub in_features: u32,
    pub out_features: u32,
}

impl Linear {
    pub fn new(gpu: &Gpu, k: &Kernels, name: &str, l: &host::Linear) -> Result<Linear, GpuError> {
        Self::part(gpu, k, name, l, 0, 1)
    }

    /// Output rows `part` of `parts` equal parts of `l`: the q, k or v of a fused qkv.
    pub fn part(
        gpu: &Gpu,
        k: &Kernels,
        name: &str,
        l: &host::Linear,
        part: usize,
        parts: usize,
    ) -> Result<Linear, GpuError> {
        let (outputs, inputs) = (l.out_features() / parts, l.in_features());
        let rows = part * outputs..(part + 1) * outputs;
        let data = &l.weight.data[rows.start * inputs..rows.end * inputs];
        Ok(Linear {
            weight: k.matmul.upload_weight(gpu, name, data, outputs as u32, inputs as u32)?,
            bias: l
                .bias
                .as_ref()
                .map(|b| gpu.upload(&format!("{name}.bias"), &b.data[rows.clone()]))
                .transpose()?,
            in_features: inputs as u32,
            out_features: outputs as u32,
        })
    }

    /// A 1x1 convolution as the Linear layer it is on token-major input: its weight
    /// `[Cout, Cin, 1, 1]` is a Linear weight `[Cout, Cin]` as it lies in memory.
    pub fn pointwise(gpu: &Gpu, k: &Kernels, name: &str, c: &host::Conv2d) -> Result<Linear, GpuError> {
        let [outputs, inputs, kh, kw]: [usize; 4] = c.weight.dims();
        assert!(kh == 1 && kw == 1 && c.stride == 1 && c.padding == 0, "{name}: not a 1x1 convolution");
        Ok(Linear {
            weight: k.matmul.upload_weight(gpu, name, &c.weight.data, outputs as u32, inputs as u32)?,
            bias: c.bias.as_ref().map(|b| gpu.upload(&format!("{name}.bias"), &b.data)).transpose()?,
            in_features: inputs as u32,
            out_features: outputs as u32,
        })
    }

    /// A stride-p `p x p` convolution as the Linear layer it is on [`Layout::patchify`]'s
    /// rows: its weight `[Cout, Cin, p, p]` is a Linear weight `[Cout, Cin·p²]` as it lies
    /// in memory, here with zero columns up to the rows' whole vec4.
    pub fn patchwise(gpu: &Gpu, k: &Kernels, name: &str, c: &host::Conv2d) -> Result<Linear, GpuError> {
        let [outputs, channels, kh, kw]: [usize; 4] = c.weight.dims();
        assert!(kh == kw && c.stride == kh && c.padding == 0, "{name}: not a patch embed");
        let inputs = channels * kh * kw;
        let row = Layout::patch_row(channels as u32, kh as u32) as usize;
        let padding = std::iter::repeat_n(0.0, row - inputs);
        let weight: Vec<f32> =
            c.weight.data.chunks(inputs).flat_map(|r| r.iter().copied().chain(padding.clone())).collect();
        Ok(Linear {
            weight: k.matmul.upload_weight(gpu, name, &weight, outputs as u32, row as u32)?,
            bias: c.bias.as_ref().map(|b| gpu.upload(&format!("{name}.bias"), &b.data)).transpose()?,
            in_features: row as u32,
            out_features: outputs as u32,
        })
    }

    /// `y[offsets.y ..] = epilogue(x[offsets.x ..] Wᵀ + b)` over `rows` rows of existing
    /// tensors.
    #[allow(clippy::too_many_arguments)]
    pub fn encode(
        &self,
        gpu: &Gpu,
        k: &Kernels,
        pass: &mut Pass<'_>,
        rows: u32,
        offsets: RowOffsets,
        x: &Tensor,
        epilogue: Epilogue<'_>,
        y: &Tensor,
    ) -> Result<(), EngineError> {
        let shape = MatmulShape { rows, inner: self.in_features, cols: self.out_features };
        k.matmul
            .encode_at(gpu, pass, shape, offsets, x, &self.weight, self.bias.as_ref(), epilogue, y)
            .map_err(|e| shape_error("linear", e))
    }

    /// This layer as one of the products [`Matmul::encode_products`] runs on a shared x.
    pub fn product<'a>(&'a self, epilogue: Epilogue<'a>, y: &'a Tensor) -> Product<'a> {
        Product { cols: self.out_features, weight: &self.weight, bias: self.bias.as_ref(), epilogue, y }
    }

    /// A new tensor for this layer's output on `x`.
    fn output(&self, gpu: &Gpu, x: &Tokens) -> Result<Tokens, GpuError> {
        assert_eq!(x.shape.channels, self.in_features, "linear input width");
        Tokens::output(gpu, "linear out", x.shape.batch, x.shape.tokens, self.out_features)
    }

    /// `epilogue(x Wᵀ + b)` into a new tensor (`Store` or `Gelu`).
    pub fn forward(
        &self,
        gpu: &Gpu,
        k: &Kernels,
        pass: &mut Pass<'_>,
        x: &Tokens,
        epilogue: Epilogue<'_>,
    ) -> Result<Tokens, EngineError> {
        let y = self.output(gpu, x)?;
        self.encode(gpu, k, pass, x.rows(), RowOffsets::default(), &x.tensor, epilogue, &y.tensor)?;
        Ok(y)
    }
}

/// `fc2(GELU(fc1 x))`.
pub struct Mlp {
    pub fc1: Linear,
    pub fc2: Linear,
}

impl Mlp {
    pub fn new(gpu: &Gpu, k: &Kernels, name: &str, m: &host::Mlp) -> Result<Mlp, GpuError> {
        Ok(Mlp {
            fc1: Linear::new(gpu, k, &format!("{name}.fc1"), &m.fc1)?,
            fc2: Linear::new(gpu, k, &format!("{name}.fc2"), &m.fc2)?,
        })
    }

    /// The ray and cost merges: `t = mlp(concat(t, other))`, a chunk of rows at a time:
    /// the concatenation `[V·N, 2C]` exceeds a binding at 16 base-size views.
    pub fn merge(
        &self,
        gpu: &Gpu,
        k: &Kernels,
        pass: &mut Pass<'_>,
        t: &Tokens,
        other: &Tokens,
    ) -> Result<Tokens, EngineError> {
        let (a, b) = (t.shape, other.shape);
        assert!(a.batch == b.batch && a.tokens == b.tokens, "merge: {a:?} vs {b:?}");
        let width = a.channels + b.channels;
        let hidden = self.fc1.out_features;
        let out = Tokens::output(gpu, "merge out", a.batch, a.tokens, self.fc2.out_features)?;
        let ranges = chunks(gpu, "merge input", t.rows(), 4 * width.max(hidden) as u64)?;
        let rows = longest(&ranges);
        let both = gpu.scratch("merge input rows", 4 * rows * width as u64)?;
        let h = gpu.scratch("merge hidden rows", 4 * rows * hidden as u64)?;
        for r in ranges {
            let n = r.end - r.start;
            let first = r.start;
            k.layout.concat_channels(gpu, pass, &t.tensor, a.channels, &other.tensor, b.channels, r, &both);
            self.fc1.encode(gpu, k, pass, n, RowOffsets::default(), &both, Epilogue::Gelu, &h)?;
            let into = RowOffsets { x: 0, y: first };
            self.fc2.encode(gpu, k, pass, n, into, &h, Epilogue::Store, &out.tensor)?;
        }
        Ok(out)
    }
}

/// LayerNorm over the last dimension.
pub struct LayerNorm {
    pub weight: Tensor,
    pub bias: Tensor,
    pub eps: f32,
}

impl LayerNorm {
    pub fn new(gpu: &Gpu, name: &str, n: &host::LayerNorm) -> Result<LayerNorm, GpuError> {
        Ok(LayerNorm {
            weight: upload(gpu, &format!("{name}.weight"), &n.weight)?,
            bias: upload(gpu, &format!("{name}.bias"), &n.bias)?,
            eps: n.eps,
        })
    }

    pub fn affine(&self) -> NormAffine<'_> {
        NormAffine { weight: &self.weight, bias: &self.bias, eps: self.eps }
    }

    /// `y[offsets.y ..] = LayerNorm(x[offsets.x ..])` over `rows` rows of `dim`.
    #[allow(clippy::too_many_arguments)]
    pub fn encode(
        &self,
        gpu: &Gpu,
        k: &Kernels,
        pass: &mut Pass<'_>,
        rows: u32,
        dim: u32,
        offsets: RowOffsets,
        x: &Tensor,
        y: &Tensor,
    ) -> Result<(), EngineError> {
        k.norm
            .layer_norm_at(gpu, pass, rows, dim, offsets, self.affine(), x, y)
            .map_err(|e| shape_error("layer_norm", e))
    }

    pub fn forward(
        &self,
        gpu: &Gpu,
        k: &Kernels,
        pass: &mut Pass<'_>,
        x: &Tokens,
    ) -> Result<Tokens, EngineError> {
        let s = x.shape;
        let y = Tokens::output(gpu, "layer norm out", s.batch, s.tokens, s.channels)?;
        self.encode(gpu, k, pass, x.rows(), s.channels, RowOffsets::default(), &x.tensor, &y.tensor)?;
        Ok(y)
    }
}

/// Multi-head self-attention: the fused `qkv` Linear split at upload into `q`, `k`, `v`
/// (three outputs that each fit a binding where the fused one may not), optional
/// per-head q/k LayerNorm, optional 2D RoPE, attention, `proj`.
pub struct Attention {
    pub q: Linear,
    pub k: Linear,
    pub v: Linear,
    pub q_norm: Option<LayerNorm>,
    pub k_norm: Option<LayerNorm>,
    pub proj: Linear,
    pub heads: u32,
}

impl Attention {
    pub fn new(gpu: &Gpu, k: &Kernels, name: &str, a: &host::Attention) -> Result<Attention, GpuError> {
        let norm = |n: &Option<host::LayerNorm>, what: &str| {
            n.as_ref().map(|n| LayerNorm::new(gpu, &format!("{name}.{what}"), n)).transpose()
        };
        let part = |i: usize, what: &str| Linear::part(gpu, k, &format!("{name}.qkv ({what})"), &a.qkv, i, 3);
        Ok(Attention {
            q: part(0, "q")?,
            k: part(1, "k")?,
            v: part(2, "v")?,
            q_norm: norm(&a.q_norm, "q_norm")?,
            k_norm: norm(&a.k_norm, "k_norm")?,
            proj: Linear::new(gpu, k, &format!("{name}.proj"), &a.proj)?,
            heads: a.heads as u32,
        })
    }

    /// `[q, k, v]` of `x`, each `[tokens, heads, head_dim]`, q and k with their per-head
    /// LayerNorm and, for a frame block, 2D RoPE (patch grid `(h, w)`, positions row + 1
    /// and column + 1) applied in place: the attention kernel's inputs.
    pub fn qkv_normed(
        &self,
        gpu: &Gpu,
        k: &Kernels,
        pass: &mut Pass<'_>,
        x: &Tokens,
        rope: Option<(u32, u32)>,
    ) -> Result<[Tokens; 3], EngineError> {
        let c = x.shape.channels;
        let (query, key, value) = (self.q.output(gpu, x)?, self.k.output(gpu, x)?, self.v.output(gpu, x)?);
        // One copy of x into texels for the three (Matmul::encode_products).
        let products = [
            self.q.product(Epilogue::Store, &query.tensor),
            self.k.product(Epilogue::Store, &key.tensor),
            self.v.product(Epilogue::Store, &value.tensor),
        ];
        k.matmul
            .encode_products(gpu, pass, x.rows(), c, RowOffsets::default(), &x.tensor, &products)
            .map_err(|e| shape_error("linear", e))?;
        let shape = HeadShape { tokens: x.rows(), heads: self.heads, head_dim: c / self.heads };
        let rope = rope.map(|(h, w)| Rope {
            tokens_per_frame: h * w,
            grid_width: w,
            offset: ROPE_OFFSET as f32,
            base: ROPE_BASE as f32,
        });
        for (t, norm) in [(&query, &self.q_norm), (&key, &self.k_norm)] {
            k.norm
                .head_norm_rope(gpu, pass, shape, norm.as_ref().map(LayerNorm::affine), rope, &t.tensor)
                .map_err(|e| shape_error("head_norm_rope", e))?;
        }
        Ok([query, key, value])
    }
}

/// Pre-norm transformer block with LayerScale: `x += ls1·attn(norm1 x)`,
/// `x += ls2·mlp(norm2 x)`.
pub struct Block {
    pub norm1: LayerNorm,
    pub attn: Attention,
    pub ls1: Tensor,
    pub norm2: LayerNorm,
    pub mlp: Mlp,
    pub ls2: Tensor,
}

impl Block {
    pub fn new(gpu: &Gpu, k: &Kernels, name: &str, b: &host::Block) -> Result<Block, GpuError> {
        Ok(Block {
            norm1: LayerNorm::new(gpu, &format!("{name}.norm1"), &b.norm1)?,
            attn: Attention::new(gpu, k, &format!("{name}.attn"), &b.attn)?,
            ls1: upload(gpu, &format!("{name}.ls1.gamma"), &b.ls1.gamma)?,
            norm2: LayerNorm::new(gpu, &format!("{name}.norm2"), &b.norm2)?,
            mlp: Mlp::new(gpu, k, &format!("{name}.mlp"), &b.mlp)?,
            ls2: upload(gpu, &format!("{name}.ls2.gamma"), &b.ls2.gamma)?,
        })
    }

    /// `x += ls2·mlp(norm2 x)` in place (the block's second half), a chunk of rows at a
    /// time: the hidden activation `[rows, 4C]` exceeds a binding at 8 base-size views.
    /// Each chunk is normalised from its rows of `x`, goes through fc1 (GELU) into a
    /// chunk-sized hidden tensor, and fc2 adds it back into the same rows.
    pub fn mlp_residual(
        &self,
        gpu: &Gpu,
        k: &Kernels,
        pass: &mut Pass<'_>,
        x: &Tokens,
    ) -> Result<(), EngineError> {
        let c = x.shape.channels;
        let (fc1, fc2) = (&self.mlp.fc1, &self.mlp.fc2);
        let ranges = chunks(gpu, "mlp hidden", x.rows(), 4 * fc1.out_features as u64)?;
        let rows = longest(&ranges);
        let normed = gpu.scratch("mlp normed rows", 4 * rows * c as u64)?;
        let hidden = gpu.scratch("mlp hidden rows", 4 * rows * fc1.out_features as u64)?;
        let residual = Epilogue::Residual { gamma: Some(&self.ls2) };
        for r in ranges {
            let n = r.end - r.start;
            let from = RowOffsets { x: r.start, y: 0 };
            self.norm2.encode(gpu, k, pass, n, c, from, &x.tensor, &normed)?;
            fc1.encode(gpu, k, pass, n, RowOffsets::default(), &normed, Epilogue::Gelu, &hidden)?;
            let into = RowOffsets { x: 0, y: r.start };
            fc2.encode(gpu, k, pass, n, into, &hidden, residual, &x.tensor)?;
        }
        Ok(())
    }

    /// The whole block on `x` (left unchanged) into `out`, a tensor of `x`'s shape:
    /// attention within `groups` equal sequences (the views for the frame block, 1 for
    /// the global block), RoPE over the patch grid when given.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_into(
        &self,
        gpu: &Gpu,
        k: &Kernels,
        pass: &mut Pass<'_>,
        x: &Tokens,
        out: &Tokens,
        groups: u32,
        rope: Option<(u32, u32)>,
    ) -> Result<(), EngineError> {
        k.layout.copy(gpu, pass, &x.tensor, 0, &out.tensor, 0, x.shape.count() as u32);
        self.forward_in_place(gpu, k, pass, out, groups, rope)
    }

    /// [`Block::forward_into`] with `x` as its residual stream: `x` becomes the block's output
    /// (the encoder's blocks, whose inputs nothing reads again: a copy of the stream per
    /// block saved).
    pub fn forward_in_place(
        &self,
        gpu: &Gpu,
        k: &Kernels,
        pass: &mut Pass<'_>,
        x: &Tokens,
        groups: u32,
        rope: Option<(u32, u32)>,
    ) -> Result<(), EngineError> {
        let s = x.shape;
        let h = self.norm1.forward(gpu, k, pass, x)?;
        let [q, key, value] = self.attn.qkv_normed(gpu, k, pass, &h, rope)?;
        let attended = Tokens::output(gpu, "attention out", s.batch, s.tokens, s.channels)?;
        let rows = s.batch * s.tokens;
        let shape = AttentionShape { batches: groups, tokens: rows / groups, heads: self.attn.heads };
        k.attention
            .encode(gpu, pass, shape, &q.tensor, &key.tensor, &value.tensor, &attended.tensor)
            .map_err(|e| shape_error("attention", e))?;
        let residual = Epilogue::Residual { gamma: Some(&self.ls1) };
        let whole = RowOffsets::default();
        self.attn.proj.encode(gpu, k, pass, rows, whole, &attended.tensor, residual, &x.tensor)?;
        self.mlp_residual(gpu, k, pass, x)
    }
}

/// The DINOv2 encoder (MODEL.md §5.1).
pub struct Encoder {
    pub patch_embed: PatchEmbed,
    pub cls_token: Tensor,
    pub pos_embed: Tensor,
    pub pos_grid: u32,
    pub dim: u32,
    pub blocks: Vec<Block>,
    pub norm: LayerNorm,
}

impl Encoder {
    pub fn new(gpu: &Gpu, k: &Kernels, e: &host::Encoder) -> Result<Encoder, GpuError> {
        Ok(Encoder {
            patch_embed: PatchEmbed::new(gpu, k, "encoder.patch_embed.proj", &e.patch_embed)?,
            cls_token: upload(gpu, "encoder.cls_token", &e.cls_token)?,
            pos_embed: upload(gpu, "encoder.pos_embed", &e.pos_embed)?,
            pos_grid: e.pos_grid as u32,
            dim: e.cls_token.last_dim() as u32,
            blocks: e
                .blocks
                .iter()
                .enumerate()
                .map(|(i, b)| Block::new(gpu, k, &format!("encoder.blocks.{i}"), b))
                .collect::<Result<_, _>>()?,
            norm: LayerNorm::new(gpu, "encoder.norm", &e.norm)?,
        })
    }

    /// Patch embedding, cls token prepended, position embedding (bicubically resized)
    /// added: `[V, 1 + N, C]`, the first block's input.
    pub fn embed(
        &self,
        gpu: &Gpu,
        k: &Kernels,
        pass: &mut Pass<'_>,
        images: &Maps,
    ) -> Result<Tokens, GpuError> {
        let patches = self.patch_embed.forward(gpu, k, pass, images).map_err(gpu_error)?;
        let (gh, gw) = self.patch_embed.out_size(images.height, images.width);
        let c = self.dim;
        let pos = gpu.scratch("resized pos_embed", 4 * (1 + (gh * gw) as u64) * c as u64)?;
        k.resample.resize_bicubic_pos_embed(
            gpu,
            pass,
            &self.pos_embed,
            self.pos_grid,
            c,
            gh,
            gw,
            POS_EMBED_OFFSET,
            &pos,
        );
        let out = Tokens::output(gpu, "encoder tokens (with cls)", images.batch, 1 + gh * gw, c)?;
        k.layout.prepend_cls(
            gpu,
            pass,
            &patches.tensor,
            &self.cls_token,
            Some(&pos),
            patches.shape,
            &out.tensor,
        );
        Ok(out)
    }

    /// After the blocks (attention within each view): the final norm, cls dropped:
    /// `[V, N, C]`.
    pub fn finish(
        &self,
        gpu: &Gpu,
        k: &Kernels,
        pass: &mut Pass<'_>,
        x: &Tokens,
    ) -> Result<Tokens, EngineError> {
        let x = self.norm.forward(gpu, k, pass, x)?;
        let s = x.shape;
        let out = Tokens::output(gpu, "encoder tokens", s.batch, s.tokens - 1, s.channels)?;
        k.layout.drop_cls(gpu, pass, &x.tensor, out.shape, &out.tensor);
        Ok(out)
    }
}

/// One trunk step's outputs, `[V, N, C]` each: the frame block's and the global block's
/// (which feeds the next step). The head reads their channel concatenation `[V, N, 2C]`
/// a chunk of views at a time; whole it exceeds a binding at 16 base-size views.
pub struct Step {
    pub frame: Tokens,
    pub global: Tokens,
}

impl Step {
    /// A step given as `concat(frame, global)` `[V, N, 2C]` (the reference's and
    /// PyTorch's layout), uploaded as its two halves.
    pub fn upload(gpu: &Gpu, name: &str, t: &host::Tensor) -> Result<Step, GpuError> {
        let [v, n, c2] = t.dims();
        let half = |part: usize, what: &str| {
            let data =
                t.data.chunks(c2).flat_map(|row| row[part * c2 / 2..(part + 1) * c2 / 2].to_vec()).collect();
            Tokens::upload(gpu, &format!("{name} ({what})"), &host::Tensor::new([v, n, c2 / 2], data))
        };
        Ok(Step { frame: half(0, "frame")?, global: half(1, "global")? })
    }

    /// Both halves read back and concatenated per token: `[V, N, 2C]`.
    pub fn read(&self, gpu: &Gpu) -> Result<Vec<f32>, GpuError> {
        let frame: Vec<f32> = gpu.read(&self.frame.tensor)?;
        let global: Vec<f32> = gpu.read(&self.global.tensor)?;
        let c = self.frame.shape.channels as usize;
        Ok(frame.chunks(c).zip(global.chunks(c)).flat_map(|(a, b)| a.iter().chain(b).copied()).collect())
    }
}

/// The looped trunk (MODEL.md §5.4): one frame block and one global block shared
/// across `steps`.
pub struct Trunk {
    pub frame: Block,
    pub global: Block,
    pub steps: usize,
}

impl Trunk {
    pub fn new(gpu: &Gpu, k: &Kernels, t: &host::Trunk) -> Result<Trunk, GpuError> {
        Ok(Trunk {
            frame: Block::new(gpu, k, "trunk.frame", &t.frame)?,
            global: Block::new(gpu, k, "trunk.global", &t.global)?,
            steps: t.steps,
        })
    }

    /// One step on `x` (the cost tokens, or the previous step's global output) into
    /// `out`'s two tensors, each of `x`'s shape.
    pub fn step(
        &self,
        gpu: &Gpu,
        k: &Kernels,
        pass: &mut Pass<'_>,
        x: &Tokens,
        grid: (u32, u32),
        out: &Step,
    ) -> Result<(), EngineError> {
        self.frame.forward_into(gpu, k, pass, x, &out.frame, x.shape.batch, Some(grid))?;
        // The global block sees all V·N tokens as one sequence: same memory.
        self.global.forward_into(gpu, k, pass, &out.frame, &out.global, 1, None)
    }
}

/// torchvision BasicBlock: `ReLU(conv2(ReLU(conv1 x)) + x)`.
pub struct BasicBlock {
    pub conv1: Conv,
    pub conv2: Conv,
}

/// ResNet18 stem + layer1, BatchNorm folded at load.
pub struct Matcher {
    pub conv1: Conv,
    pub layer1: Vec<BasicBlock>,
}

impl Matcher {
    pub fn new(gpu: &Gpu, k: &Kernels, pass: &mut Pass<'_>, m: &host::Matcher) -> Result<Matcher, GpuError> {
        let layer1 = m
            .layer1
            .iter()
            .enumerate()
            .map(|(i, b)| {
                Ok(BasicBlock {
                    conv1: Conv::new(gpu, k, pass, &format!("matcher.layer1.{i}.conv1"), &b.conv1)?,
                    conv2: Conv::new(gpu, k, pass, &format!("matcher.layer1.{i}.conv2"), &b.conv2)?,
                })
            })
            .collect::<Result<_, GpuError>>()?;
        Ok(Matcher { conv1: Conv::new(gpu, k, pass, "matcher.conv1", &m.conv1)?, layer1 })
    }

    /// Elements of one view's largest activation for `height x width` images (what bounds
    /// the views per chunk): the input or the stem's output at half resolution.
    fn view_elements(&self, height: u32, width: u32) -> u64 {
        let (h, w) = self.conv1.out_size(height, width);
        (3 * height as u64 * width as u64).max(self.conv1.weights.out_channels as u64 * h as u64 * w as u64)
    }

    /// The features' `(height, width)` for `height x width` images: the stem, then the
    /// 3x3 stride-2 max pool (layer1 keeps the size).
    pub fn out_size(&self, height: u32, width: u32) -> (u32, u32) {
        let (h, w) = self.conv1.out_size(height, width);
        (conv_output_size(h, 3, 2, 1), conv_output_size(w, 3, 2, 1))
    }

    /// Normalised images `[V, 3, H, W]` → features `[V, 64, H/4, W/4]` (not yet L2-normalised).
    pub fn forward(
        &self,
        gpu: &Gpu,
        k: &Kernels,
        pass: &mut Pass<'_>,
        images: &Maps,
    ) -> Result<Maps, GpuError> {
        let stem = self.conv1.forward(gpu, k, pass, images, false, true, None)?;
        let (h, w) = self.out_size(images.height, images.width);
        let mut x = Maps::output(gpu, "matcher pooled", stem.batch, stem.channels, h, w)?;
        k.pool.max_pool2d(gpu, pass, &stem.tensor, stem.shape(), stem.channels, 3, 2, 1, &x.tensor);
        for b in &self.layer1 {
            let y = b.conv1.forward(gpu, k, pass, &x, false, true, None)?;
            x = b.conv2.forward(gpu, k, pass, &y, false, true, Some(&x))?;
        }
        Ok(x)
    }
}

/// DPT residual conv unit: `x + conv2(ReLU(conv1(ReLU(x))))`.
pub struct ResidualConvUnit {
    pub conv1: Conv,
    pub conv2: Conv,
}

impl ResidualConvUnit {
    fn new(
        gpu: &Gpu,
        k: &Kernels,
        pass: &mut Pass<'_>,
        name: &str,
        u: &host::ResidualConvUnit,
    ) -> Result<Self, GpuError> {
        Ok(ResidualConvUnit {
            conv1: Conv::new(gpu, k, pass, &format!("{name}.conv1"), &u.conv1)?,
            conv2: Conv::new(gpu, k, pass, &format!("{name}.conv2"), &u.conv2)?,
        })
    }

    pub fn forward(&self, gpu: &Gpu, k: &Kernels, pass: &mut Pass<'_>, x: &Maps) -> Result<Maps, GpuError> {
        let y = self.conv1.forward(gpu, k, pass, x, true, true, None)?;
        self.conv2.forward(gpu, k, pass, &y, false, false, Some(x))
    }
}

/// DPT fusion: `[x + unit1(skip)]`, unit2, bilinear resize (align_corners), 1x1 `out_conv`.
pub struct FusionBlock {
    pub unit1: Option<ResidualConvUnit>,
    pub unit2: ResidualConvUnit,
    pub out_conv: Conv,
}

impl FusionBlock {
    fn new(
        gpu: &Gpu,
        k: &Kernels,
        pass: &mut Pass<'_>,
        name: &str,
        f: &host::FeatureFusionBlock,
    ) -> Result<Self, GpuError> {
        Ok(FusionBlock {
            unit1: f
                .res_conf_unit1
                .as_ref()
                .map(|u| ResidualConvUnit::new(gpu, k, pass, &format!("{name}.resConfUnit1"), u))
                .transpose()?,
            unit2: ResidualConvUnit::new(gpu, k, pass, &format!("{name}.resConfUnit2"), &f.res_conf_unit2)?,
            out_conv: Conv::new(gpu, k, pass, &format!("{name}.out_conv"), &f.out_conv)?,
        })
    }

    pub fn forward(
        &self,
        gpu: &Gpu,
        k: &Kernels,
        pass: &mut Pass<'_>,
        x: &Maps,
        skip: Option<&Maps>,
        size: (u32, u32),
    ) -> Result<Maps, GpuError> {
        let summed;
        let input = match skip {
            Some(s) => {
                let unit1 = self.unit1.as_ref().expect("a fusion block with a skip input has resConfUnit1");
                let u = unit1.forward(gpu, k, pass, s)?;
                let out = Maps::output(gpu, "fusion sum", x.batch, x.channels, x.height, x.width)?;
                add(gpu, k, pass, &u, x, &out);
                summed = out;
                &summed
            }
            None => x,
        };
        let y = self.unit2.forward(gpu, k, pass, input)?;
        let r = Maps::output(gpu, "fusion resized", y.batch, y.channels, size.0, size.1)?;
        k.resample.resize_bilinear(
            gpu,
            pass,
            &y.tensor,
            y.shape(),
            y.channels,
            size.0,
            size.1,
            true,
            &r.tensor,
        );
        self.out_conv.forward(gpu, k, pass, &r, false, false, None)
    }
}

/// `out = a + b`, all of one shape (a strided copy with an addend).
fn add(gpu: &Gpu, k: &Kernels, pass: &mut Pass<'_>, a: &Maps, b: &Maps, out: &Maps) {
    let n = a.count() as u32;
    let dense = Strides::dense(1, n, 0);
    k.layout.strided_copy(
        gpu,
        pass,
        [1, 1, n],
        &a.tensor,
        dense,
        Some((&b.tensor, dense)),
        &out.tensor,
        dense,
    );
}

/// One of the head's resize layers.
pub enum Resize {
    Up(ConvTranspose),
    Identity,
    Down(Conv),
}

/// The DA2-style DPT head.
pub struct Head {
    /// LayerNorm(2·dim), eps 1e-5, applied to each of the four inputs.
    pub norm: LayerNorm,
    /// The 1x1 `projects` convolutions, run as matmuls on the normed tokens (the matmul
    /// kernels are faster than the convolution's on these 2C-deep reductions).
    pub projects: Vec<Linear>,
    pub resize_layers: Vec<Resize>,
    pub layer_rn: Vec<Conv>,
    /// Index 0 = refinenet1.
    pub refinenets: Vec<FusionBlock>,
    pub proj: Conv,
    /// 1-based trunk steps feeding the four levels.
    pub steps: [usize; 4],
}

impl Head {
    pub fn new(gpu: &Gpu, k: &Kernels, pass: &mut Pass<'_>, h: &host::DptHead) -> Result<Head, GpuError> {
        let mut projects = Vec::new();
        let mut resize_layers = Vec::new();
        let mut layer_rn = Vec::new();
        for i in 0..4 {
            projects.push(Linear::pointwise(gpu, k, &format!("head.projects.{i}"), &h.projects[i])?);
            resize_layers.push(match &h.resize_layers[i] {
                host::Resize::Up(t) => {
                    Resize::Up(ConvTranspose::new(gpu, k, pass, &format!("head.resize_layers.{i}"), t)?)
                }
                host::Resize::Identity => Resize::Identity,
                host::Resize::Down(c) => {
                    Resize::Down(Conv::new(gpu, k, pass, &format!("head.resize_layers.{i}"), c)?)
                }
            });
            layer_rn.push(Conv::new(
                gpu,
                k,
                pass,
                &format!("head.scratch.layer{}_rn", i + 1),
                &h.layer_rn[i],
            )?);
        }
        let refinenets = h
            .refinenets
            .iter()
            .enumerate()
            .map(|(i, f)| FusionBlock::new(gpu, k, pass, &format!("head.scratch.refinenet{}", i + 1), f))
            .collect::<Result<_, _>>()?;
        Ok(Head {
            norm: LayerNorm::new(gpu, "head.norm", &h.norm)?,
            projects,
            resize_layers,
            layer_rn,
            refinenets,
            proj: Conv::new(gpu, k, pass, "head.proj", &h.proj)?,
            steps: h.steps,
        })
    }

    /// Elements of one view's largest activation in the head for `height x width` images
    /// (patch grid `grid`): what bounds the views per chunk.
    fn view_elements(&self, grid: (u32, u32), height: u32, width: u32) -> u64 {
        let area = |(h, w): (u32, u32)| h as u64 * w as u64;
        let widest = |c: &Conv| c.weights.in_channels.max(c.weights.out_channels) as u64;
        let quarter = (height / HEAD_SHUFFLE as u32, width / HEAD_SHUFFLE as u32);
        let mut largest = (HEAD_OUT_CHANNELS as u64 * area((height, width)))
            .max(self.proj.weights.out_channels as u64 * area(quarter));
        let mut sizes = Vec::with_capacity(4);
        for i in 0..4 {
            // The normed tokens, their projection and its image, and (after the resize) the
            // level's layer_rn, its input being the resize's output.
            let project = &self.projects[i];
            largest = largest.max(project.in_features.max(project.out_features) as u64 * area(grid));
            let size = match &self.resize_layers[i] {
                Resize::Up(t) => (grid.0 * t.stride, grid.1 * t.stride),
                Resize::Identity => grid,
                Resize::Down(c) => c.out_size(grid.0, grid.1),
            };
            largest = largest.max(widest(&self.layer_rn[i]) * area(size));
            sizes.push(size);
        }
        // Refinenet i works at level i's size and resizes to level i − 1's (refinenet 1 to
        // a quarter of the image) before its out_conv.
        for (i, r) in self.refinenets.iter().enumerate() {
            let target = if i == 0 { quarter } else { sizes[i - 1] };
            largest = largest.max(widest(&r.out_conv) * area(sizes[i]).max(area(target)));
        }
        largest
    }

    /// The head's LayerNorm on views `views` of a step's `concat(frame, global)`:
    /// `[views, N, 2C]`, one level's input for a chunk of views.
    fn normed_views(
        &self,
        gpu: &Gpu,
        k: &Kernels,
        pass: &mut Pass<'_>,
        step: &Step,
        views: Range<u32>,
    ) -> Result<Tokens, EngineError> {
        let (f, g) = (step.frame.shape, step.global.shape);
        let rows = views.start * f.tokens..views.end * f.tokens;
        let both =
            Tokens::output(gpu, "head input", views.end - views.start, f.tokens, f.channels + g.channels)?;
        let (frame, global) = (&step.frame.tensor, &step.global.tensor);
        k.layout.concat_channels(gpu, pass, frame, f.channels, global, g.channels, rows, &both.tensor);
        self.norm.forward(gpu, k, pass, &both)
    }

    /// The head on views `views` of the trunk's steps (all K; it picks `steps`):
    /// `[views, 5, H, W]`.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        gpu: &Gpu,
        k: &Kernels,
        pass: &mut Pass<'_>,
        steps: &[Step],
        views: Range<u32>,
        grid: (u32, u32),
        height: u32,
        width: u32,
    ) -> Result<Maps, EngineError> {
        let normed = self
            .steps
            .iter()
            .map(|&i| self.normed_views(gpu, k, pass, &steps[i - 1], views.clone()))
            .collect::<Result<Vec<_>, _>>()?;
        let normed = [&normed[0], &normed[1], &normed[2], &normed[3]];
        Ok(self.forward_normed(gpu, k, pass, normed, grid, height, width)?)
    }

    /// The head on its four inputs *after* the head's LayerNorm (`[V, N, 2C]` each, in
    /// level order): `[V, 5, H, W]`.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_normed(
        &self,
        gpu: &Gpu,
        k: &Kernels,
        pass: &mut Pass<'_>,
        normed: [&Tokens; 4],
        grid: (u32, u32),
        height: u32,
        width: u32,
    ) -> Result<Maps, GpuError> {
        let mut levels = Vec::with_capacity(4);
        for (i, t) in normed.iter().enumerate() {
            let projected = self.projects[i].forward(gpu, k, pass, t, Epilogue::Store).map_err(gpu_error)?;
            let s = projected.shape;
            let x = Maps {
                tensor: gpu.scratch("head level", 4 * s.count())?,
                batch: s.batch,
                channels: s.channels,
                height: grid.0,
                width: grid.1,
            };
            k.layout.tokens_to_image(gpu, pass, &projected.tensor, s, &x.tensor);
            let x = match &self.resize_layers[i] {
                Resize::Up(t) => t.forward(gpu, k, pass, &x)?,
                Resize::Identity => x,
                Resize::Down(c) => c.forward(gpu, k, pass, &x, false, false, None)?,
            };
            levels.push(self.layer_rn[i].forward(gpu, k, pass, &x, false, false, None)?);
        }
        let size = |m: &Maps| (m.height, m.width);
        let r = &self.refinenets;
        let path4 = r[3].forward(gpu, k, pass, &levels[3], None, size(&levels[2]))?;
        let path3 = r[2].forward(gpu, k, pass, &path4, Some(&levels[2]), size(&levels[1]))?;
        let path2 = r[1].forward(gpu, k, pass, &path3, Some(&levels[1]), size(&levels[0]))?;
        let quarter = (height / HEAD_SHUFFLE as u32, width / HEAD_SHUFFLE as u32);
        let path1 = r[0].forward(gpu, k, pass, &path2, Some(&levels[0]), quarter)?;
        let p = self.proj.forward(gpu, k, pass, &path1, false, false, None)?;
        let f = HEAD_SHUFFLE as u32;
        let out = Maps::output(gpu, "head output", p.batch, HEAD_OUT_CHANNELS as u32, height, width)?;
        k.resample.pixel_shuffle(gpu, pass, &p.tensor, p.shape(), HEAD_OUT_CHANNELS as u32, f, &out.tensor);
        Ok(out)
    }
}

// ---------------------------------------------------------------------------------------
// The network.

/// The whole network's weights on the GPU.
pub struct NetworkGpu {
    pub kernels: Kernels,
    pub config: Config,
    pub encoder: Encoder,
    pub matcher: Matcher,
    pub ray_embed: PatchEmbed,
    pub ray_merge: Mlp,
    pub cost_embed: PatchEmbed,
    pub cost_merge: Mlp,
    pub trunk: Trunk,
    pub head: Head,
}

/// Per-pixel outputs on the GPU (MODEL.md §5.6).
pub struct NetworkMaps {
    pub views: u32,
    pub height: u32,
    pub width: u32,
    /// `[V, H, W]`.
    pub depth: Tensor,
    /// `[V, H, W, 3]` world points `c + D·d`.
    pub points: Tensor,
    /// `[V, H, W, 3]` the head's own point map.
    pub points_head: Tensor,
    /// `[V, H, W]` `Σ = 1 + exp(u)`.
    pub confidence: Tensor,
    pub stages: Vec<StageTiming>,
}

/// The same on the host.
pub struct HostNetworkMaps {
    pub depth: Vec<f32>,
    pub points: Vec<f32>,
    pub points_head: Vec<f32>,
    pub confidence: Vec<f32>,
}

impl NetworkMaps {
    pub fn read(&self, gpu: &Gpu) -> Result<HostNetworkMaps, GpuError> {
        Ok(HostNetworkMaps {
            depth: gpu.read(&self.depth)?,
            points: gpu.read(&self.points)?,
            points_head: gpu.read(&self.points_head)?,
            confidence: gpu.read(&self.confidence)?,
        })
    }
}

/// Images and cameras of one forward pass, uploaded.
pub struct Inputs {
    pub views: u32,
    pub height: u32,
    pub width: u32,
    /// Normalised images `[V, 3, H, W]`.
    pub normalised: Maps,
    pub cameras: Tensor,
    pub host_cameras: Vec<Camera>,
}

impl NetworkGpu {
    /// Uploads (and packs) every weight of `model` once.
    pub fn new(gpu: &Gpu, model: &Model) -> Result<NetworkGpu, EngineError> {
        let kernels = Kernels::new(gpu, model.config.head_dim() as u32)?;
        let mut schedule = Schedule::new(gpu, false);
        let k = &kernels;
        let (encoder, matcher, ray_embed, ray_merge, cost_embed, cost_merge, trunk, head) =
            schedule.stage("upload weights", |pass| {
                Ok((
                    Encoder::new(gpu, k, &model.encoder)?,
                    Matcher::new(gpu, k, pass, &model.matcher)?,
                    PatchEmbed::new(gpu, k, "ray_embed.proj", &model.ray_embed)?,
                    Mlp::new(gpu, k, "ray_merge", &model.ray_merge)?,
                    PatchEmbed::new(gpu, k, "cost_embed.proj", &model.cost_embed)?,
                    Mlp::new(gpu, k, "cost_merge", &model.cost_merge)?,
                    Trunk::new(gpu, k, &model.trunk)?,
                    Head::new(gpu, k, pass, &model.head)?,
                ))
            })?;
        gpu.wait()?;
        Ok(NetworkGpu {
            config: model.config.clone(),
            encoder,
            matcher,
            ray_embed,
            ray_merge,
            cost_embed,
            cost_merge,
            trunk,
            head,
            kernels,
        })
    }

    /// Checks sizes (MODEL.md §0) and uploads images `[V, 3, H, W]` in [0, 1] (normalised on
    /// the GPU) and cameras (rebased on view 0, at processing size).
    pub fn inputs(
        &self,
        schedule: &mut Schedule<'_>,
        images: &[f32],
        cameras: &[Camera],
    ) -> Result<Inputs, EngineError> {
        let gpu = schedule.gpu();
        let first = cameras.first().ok_or_else(|| EngineError::Input("no views".into()))?;
        let (w, h) = (first.width, first.height);
        for (i, c) in cameras.iter().enumerate() {
            c.validate(i)?;
            if (c.width, c.height) != (w, h) {
                return Err(EngineError::Input(format!(
                    "view {i} is {}x{}, view 0 is {w}x{h}",
                    c.width, c.height
                )));
            }
        }
        let multiple = 2 * self.config.patch as u32;
        if h % multiple != 0 || w % multiple != 0 || h % 4 != 0 || w % 4 != 0 {
            return Err(EngineError::Input(format!(
                "processing size {w}x{h}: the network needs multiples of {multiple} in both sides"
            )));
        }
        let v = cameras.len() as u32;
        if images.len() != 3 * (v * w * h) as usize {
            return Err(EngineError::Input(format!(
                "{} image values for {v} views of 3x{h}x{w}",
                images.len()
            )));
        }
        let raw = gpu.upload("images", images)?;
        let normalised = Maps::output(gpu, "normalised images", v, 3, h, w)?;
        let k = &self.kernels;
        schedule.stage("inputs", |pass| {
            k.layout.normalise_images(gpu, pass, &raw, normalised.shape(), &normalised.tensor);
            Ok(())
        })?;
        Ok(Inputs {
            views: v,
            height: h,
            width: w,
            normalised,
            cameras: upload_cameras(gpu, cameras)?,
            host_cameras: cameras.to_vec(),
        })
    }

    /// Patch grid `(h, w)` = `(H/14, W/14)`.
    pub fn grid(&self, inputs: &Inputs) -> (u32, u32) {
        let p = self.config.patch as u32;
        (inputs.height / p, inputs.width / p)
    }

    /// Encoder embedding (before the blocks): `[V, 1 + N, C]`.
    pub fn encoder_embedding(
        &self,
        schedule: &mut Schedule<'_>,
        inputs: &Inputs,
    ) -> Result<Tokens, EngineError> {
        let gpu = schedule.gpu();
        let k = &self.kernels;
        Ok(schedule.stage("encoder", |pass| self.encoder.embed(gpu, k, pass, &inputs.normalised))?)
    }

    /// Matcher features `[V, 64, H/4, W/4]`, a chunk of views per submission (the stem's
    /// `[V, 64, H/2, W/2]` exceeds a binding from 7 base-size views).
    pub fn matcher(&self, schedule: &mut Schedule<'_>, inputs: &Inputs) -> Result<Maps, EngineError> {
        let gpu = schedule.gpu();
        let k = &self.kernels;
        let (v, h, w) = (inputs.views, inputs.height, inputs.width);
        let (fh, fw) = self.matcher.out_size(h, w);
        let features = Maps::output(gpu, "matcher features", v, MATCHER_CHANNELS as u32, fh, fw)?;
        let view_bytes = 4 * self.matcher.view_elements(h, w);
        for views in chunks(gpu, "matcher activation of one view", v, view_bytes)? {
            schedule.stage("matcher", |pass| {
                let first = views.start;
                let images = inputs.normalised.views(gpu, k, pass, views)?;
                let part = self.matcher.forward(gpu, k, pass, &images)?;
                features.set_views(gpu, k, pass, first, &part);
                Ok(())
            })?;
        }
        Ok(features)
    }

    /// Per-view cost volumes `[V, T, 2H/14, 2W/14]` from the matcher's raw features
    /// (MODEL.md §3, network mode) through the classical kernels: L2-normalised
    /// pixel-major features, frustum box, global volume, per-view sampling.
    pub fn cost_volumes(
        &self,
        schedule: &mut Schedule<'_>,
        inputs: &Inputs,
        features: &Maps,
        range: &DepthRange,
    ) -> Result<Maps, EngineError> {
        let gpu = schedule.gpu();
        let k = &self.kernels;
        let t = self.config.hypotheses as u32;
        let (v, fw, fh) = (inputs.views, features.width, features.height);
        let c = features.channels;
        assert_eq!(c as usize, MATCHER_CHANNELS);
        let view_bytes = 4 * (c * fw * fh) as u64;
        let per_page = gpu.items_per_binding(view_bytes).min(v as usize);
        if per_page == 0 || (v as usize).div_ceil(per_page) > FEATURE_PAGES {
            return Err(GpuError::TensorTooLarge {
                name: "matching features".into(),
                bytes: view_bytes * v as u64,
                limit: gpu.report.max_storage_binding * FEATURE_PAGES as u64,
            }
            .into());
        }
        let mut pages = Vec::new();
        for first in (0..v).step_by(per_page) {
            let n = (v - first).min(per_page as u32);
            pages.push((
                first,
                n,
                gpu.zeros(&format!("matching features[page {}]", pages.len()), view_bytes * n as u64)?,
            ));
        }
        let depths: Vec<f32> = range.hypotheses(t as usize).iter().map(|d| *d as f32).collect();
        let depths = gpu.upload("depths", &depths)?;
        let bounds = FrustumBounds::accumulator(gpu)?;
        let fp = FrustumParams {
            views: v,
            feature_width: fw,
            feature_height: fh,
            hypotheses: t,
            z_floor: (Z_FLOOR_FRACTION * range.min) as f32,
            uv_clamp: UV_CLAMP as f32,
            _pad: [0; 2],
        };
        schedule.stage("cost volume", |pass| {
            for (first, n, page) in &pages {
                let shape = ImageShape { batch: *n, height: fh, width: fw };
                k.layout.normalise_features(gpu, pass, &features.tensor, *first, shape, c, page);
            }
            k.frustum.encode(gpu, pass, &fp, &inputs.cameras, &depths, &bounds);
            Ok(())
        })?;
        let frustum = FrustumBounds::decode(&gpu.read::<u32>(&bounds)?)?;
        let grid = GlobalGrid::new(frustum, &inputs.host_cameras[0], t as usize);
        let pages =
            PagedTensor { pages: pages.into_iter().map(|(_, _, p)| p).collect(), items_per_page: per_page };
        let gpu_features = GpuFeatures::paged(pages, v, fw, fh).for_adapter(gpu)?;
        let p = self.config.patch as u32;
        let (hc, wc) = (2 * inputs.height / p, 2 * inputs.width / p);
        let costs = gpu.zeros("global cost volume", 4 * grid.cell_count() as u64)?;
        let volumes = Maps::output(gpu, "per-view cost volumes", v, t, hc, wc)?;
        schedule.stage("cost volume", |pass| {
            k.cost.global(gpu, pass, &grid, &gpu_features, &inputs.cameras, &costs);
            let vp = ViewVolumeParams::new(&grid, 0, v, wc, hc, t);
            k.sampling.encode(gpu, pass, &vp, &inputs.cameras, &depths, &costs, &volumes.tensor);
            Ok(())
        })?;
        Ok(volumes)
    }

    /// Ray map `[V, 6, H, W]` (origins divided by the scene scale, MODEL.md §2).
    pub fn ray_map(&self, schedule: &mut Schedule<'_>, inputs: &Inputs) -> Result<Maps, EngineError> {
        let gpu = schedule.gpu();
        // As the reference: no baseline (pure rotation with a user range) gives s = 1.
        let scale = match scene_scale(&inputs.host_cameras) {
            Ok(s) => s,
            Err(GeometryError::NoBaseline { .. }) => 1.0,
            Err(e) => return Err(e.into()),
        };
        let rays = Maps::output(gpu, "ray map", inputs.views, 6, inputs.height, inputs.width)?;
        let p = RayMapParams {
            width: inputs.width,
            height: inputs.height,
            views: inputs.views,
            inverse_scale: (1.0 / scale) as f32,
        };
        let k = &self.kernels;
        schedule.stage("ray map", |pass| {
            k.rays.rays(gpu, pass, &p, &inputs.cameras, &rays.tensor);
            Ok(())
        })?;
        Ok(rays)
    }

    /// `ray_merge(concat(encoder tokens, ray_embed(rays)))`: `[V, N, C]`.
    pub fn ray_tokens(
        &self,
        schedule: &mut Schedule<'_>,
        encoder_tokens: &Tokens,
        rays: &Maps,
    ) -> Result<Tokens, EngineError> {
        self.embed_and_merge(schedule, "ray tokens", (&self.ray_embed, &self.ray_merge), encoder_tokens, rays)
    }

    /// `cost_merge(concat(ray tokens, cost_embed(volumes)))`: `[V, N, C]`, the trunk's input.
    pub fn cost_tokens(
        &self,
        schedule: &mut Schedule<'_>,
        ray_tokens: &Tokens,
        volumes: &Maps,
    ) -> Result<Tokens, EngineError> {
        self.embed_and_merge(
            schedule,
            "cost tokens",
            (&self.cost_embed, &self.cost_merge),
            ray_tokens,
            volumes,
        )
    }

    /// `merge(concat(tokens, embed(maps)))` as stage `stage` (§5.2, §5.3).
    fn embed_and_merge(
        &self,
        schedule: &mut Schedule<'_>,
        stage: &str,
        (embed, merge): (&PatchEmbed, &Mlp),
        tokens: &Tokens,
        maps: &Maps,
    ) -> Result<Tokens, EngineError> {
        let gpu = schedule.gpu();
        let k = &self.kernels;
        Ok(schedule.stage(stage, |pass| {
            let embedded = embed.forward(gpu, k, pass, maps).map_err(gpu_error)?;
            merge.merge(gpu, k, pass, tokens, &embedded).map_err(gpu_error)
        })?)
    }

    /// The head from its four inputs after the head's LayerNorm: `[V, 5, H, W]`.
    pub fn head_normed(
        &self,
        schedule: &mut Schedule<'_>,
        inputs: &Inputs,
        normed: [&Tokens; 4],
    ) -> Result<Maps, EngineError> {
        let gpu = schedule.gpu();
        let k = &self.kernels;
        let grid = self.grid(inputs);
        Ok(schedule.stage("head", |pass| {
            self.head.forward_normed(gpu, k, pass, normed, grid, inputs.height, inputs.width)
        })?)
    }

    /// The head on the trunk's steps: `[V, 5, H, W]`, a chunk of views per submission
    /// (its finest maps, `[V, 128, H/3.5, W/3.5]` at base, exceed a binding from 11 views).
    pub fn head(
        &self,
        schedule: &mut Schedule<'_>,
        inputs: &Inputs,
        steps: &[Step],
    ) -> Result<Maps, EngineError> {
        let gpu = schedule.gpu();
        let k = &self.kernels;
        let grid = self.grid(inputs);
        let (v, h, w) = (inputs.views, inputs.height, inputs.width);
        let out = Maps::output(gpu, "head output", v, HEAD_OUT_CHANNELS as u32, h, w)?;
        let view_bytes = 4 * self.head.view_elements(grid, h, w);
        let per_binding = chunks(gpu, "head activation of one view", v, view_bytes)?;
        let chunk = longest(&per_binding).min(HEAD_CHUNK_VIEWS) as usize;
        for first in (0..v).step_by(chunk) {
            let views = first..(first + chunk as u32).min(v);
            schedule.stage("head", |pass| {
                let first = views.start;
                let part = self.head.forward(gpu, k, pass, steps, views, grid, h, w).map_err(gpu_error)?;
                out.set_views(gpu, k, pass, first, &part);
                Ok(())
            })?;
        }
        Ok(out)
    }

    /// The encoder `[V, N, C]`: the embedding, then one submission per block (a stage's
    /// intermediates stay allocated until it has run), then the final norm.
    pub fn encoder(&self, schedule: &mut Schedule<'_>, inputs: &Inputs) -> Result<Tokens, EngineError> {
        let gpu = schedule.gpu();
        let k = &self.kernels;
        let x = self.encoder_embedding(schedule, inputs)?;
        for b in &self.encoder.blocks {
            schedule.stage("encoder", |pass| {
                b.forward_in_place(gpu, k, pass, &x, inputs.views, None).map_err(gpu_error)
            })?;
        }
        Ok(schedule.stage("encoder", |pass| self.encoder.finish(gpu, k, pass, &x).map_err(gpu_error))?)
    }

    /// The trunk's K steps from the cost tokens, one submission per step.
    pub fn trunk(
        &self,
        schedule: &mut Schedule<'_>,
        inputs: &Inputs,
        tokens: &Tokens,
    ) -> Result<Vec<Step>, EngineError> {
        let gpu = schedule.gpu();
        let k = &self.kernels;
        let grid = self.grid(inputs);
        // Every step's outputs stay live until the head, so they are made before the
        // first step. Made step by step, each pushed the live set past the peak while
        // the blocks' intermediates were kept, and the scratch pool, which frees what
        // it keeps rather than raise the peak, gave up the MLP's buffers for them: every
        // block allocated (and wgpu zeroed) its MLP buffers afresh.
        let s = tokens.shape;
        let output = |name| Tokens::output(gpu, name, s.batch, s.tokens, s.channels);
        let steps = (0..self.trunk.steps)
            .map(|_| Ok(Step { frame: output("trunk frame out")?, global: output("trunk global out")? }))
            .collect::<Result<Vec<Step>, GpuError>>()?;
        for (i, step) in steps.iter().enumerate() {
            let x = if i == 0 { tokens } else { &steps[i - 1].global };
            schedule
                .stage("trunk", |pass| self.trunk.step(gpu, k, pass, x, grid, step).map_err(gpu_error))?;
        }
        Ok(steps)
    }

    /// Per-pixel outputs from the head's channels (MODEL.md §5.6).
    pub fn outputs(
        &self,
        schedule: &mut Schedule<'_>,
        inputs: &Inputs,
        head_output: &Maps,
        range: &DepthRange,
    ) -> Result<NetworkMaps, EngineError> {
        let gpu = schedule.gpu();
        let (v, h, w) = (inputs.views, inputs.height, inputs.width);
        let plane = 4 * (v * h * w) as u64;
        let depth = gpu.zeros("network depth", plane)?;
        let points = gpu.zeros("network points", 3 * plane)?;
        let points_head = gpu.zeros("network points_head", 3 * plane)?;
        let confidence = gpu.zeros("network confidence", plane)?;
        let k = &self.kernels;
        schedule.stage("outputs", |pass| {
            let maps = OutputMaps {
                depth: &depth,
                points: &points,
                points_head: &points_head,
                confidence: &confidence,
            };
            k.elementwise
                .outputs(gpu, pass, v, h, w, range, &head_output.tensor, &inputs.cameras, maps)
                .map_err(|e| gpu_error(shape_error("outputs", e)))
        })?;
        Ok(NetworkMaps {
            views: v,
            height: h,
            width: w,
            depth,
            points,
            points_head,
            confidence,
            stages: vec![],
        })
    }

    /// The whole forward pass: images `[V, 3, H, W]` in [0, 1], cameras rebased on view 0
    /// at processing size, the hypotheses' depth range. Stages (timed when `timed`):
    /// inputs, encoder, matcher, cost volume, ray map, ray tokens, cost tokens, trunk,
    /// head, outputs (several submissions share a name where a stage is split).
    pub fn forward(
        &self,
        gpu: &Gpu,
        images: &[f32],
        cameras: &[Camera],
        range: &DepthRange,
        timed: bool,
    ) -> Result<NetworkMaps, EngineError> {
        let mut schedule = Schedule::new(gpu, timed);
        let inputs = self.inputs(&mut schedule, images, cameras)?;
        let encoder_tokens = self.encoder(&mut schedule, &inputs)?;
        let features = self.matcher(&mut schedule, &inputs)?;
        let volumes = self.cost_volumes(&mut schedule, &inputs, &features, range)?;
        let rays = self.ray_map(&mut schedule, &inputs)?;
        let ray_tokens = self.ray_tokens(&mut schedule, &encoder_tokens, &rays)?;
        let cost_tokens = self.cost_tokens(&mut schedule, &ray_tokens, &volumes)?;
        let steps = self.trunk(&mut schedule, &inputs, &cost_tokens)?;
        let head = self.head(&mut schedule, &inputs, &steps)?;
        let mut maps = self.outputs(&mut schedule, &inputs, &head, range)?;
        gpu.wait()?;
        maps.stages = std::mem::take(&mut schedule.stages);
        Ok(maps)
    }
}

/// Seconds per stage name, summed, in order of first appearance.
pub fn stage_totals(stages: &[StageTiming]) -> Vec<(String, f64)> {
    let mut out: Vec<(String, f64)> = Vec::new();
    for s in stages {
        match out.iter_mut().find(|(n, _)| *n == s.name) {
            Some((_, t)) => *t += s.seconds,
            None => out.push((s.name.clone(), s.seconds)),
        }
    }
    out
}

fn gpu_error(e: EngineError) -> GpuError {
    match e {
        EngineError::Gpu(g) => g,
        other => GpuError::Validation { stage: "network".into(), message: other.to_string() },
    }
}

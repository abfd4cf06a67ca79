//! The network's layers on the GPU (linear, convolution, LayerNorm, MLP, patch embed),
//! the activations they pass (channel-first [`Maps`], token-major [`Tokens`]) and the
//! [`Context`] every forward records into.

use super::Kernels;
use crate::EngineError;
use s2smvs_kernels::network::convolution::{conv_output_size, Fusion, ImageShape, PackedWeights};
use s2smvs_kernels::network::layout::{Layout, Strides, TokenShape};
use s2smvs_kernels::network::matmul::{Epilogue, MatmulShape, MatmulWeight, Product, RowOffsets};
use s2smvs_kernels::network::normalization::NormAffine;
use s2smvs_network as host;
use s2smvs_runtime::{wgpu, Gpu, GpuError, Tensor};
use std::ops::Range;

/// A stage being recorded: the device, the network's kernels and the stage's compute
/// pass. Every layer's constructor and forward records into one.
pub struct Context<'c, 'p> {
    pub gpu: &'c Gpu,
    pub kernels: &'c Kernels,
    pub pass: &'c mut wgpu::ComputePass<'p>,
}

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
    pub(crate) fn output(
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
    pub(crate) fn views(&self, cx: &mut Context<'_, '_>, views: Range<u32>) -> Result<Maps, GpuError> {
        let n = views.end - views.start;
        let part = Maps::output(cx.gpu, "views of a chunk", n, self.channels, self.height, self.width)?;
        let per_view = self.view_elements();
        cx.kernels.layout.copy(
            cx.gpu,
            cx.pass,
            &self.tensor,
            views.start * per_view,
            &part.tensor,
            0,
            n * per_view,
        );
        Ok(part)
    }

    /// Writes `part` (the output of a chunk of views from `first`) into these maps.
    pub(crate) fn set_views(&self, cx: &mut Context<'_, '_>, first: u32, part: &Maps) {
        let per_view = self.view_elements();
        let count = part.batch * per_view;
        cx.kernels.layout.copy(cx.gpu, cx.pass, &part.tensor, 0, &self.tensor, first * per_view, count);
    }
}

/// Token sequences `[B, N, C]` on the GPU.
pub struct Tokens {
    pub tensor: Tensor,
    pub shape: TokenShape,
}

impl Tokens {
    /// Tokens for a kernel to write in full (scratch: contents unspecified until then).
    pub(crate) fn output(
        gpu: &Gpu,
        name: &str,
        batch: u32,
        tokens: u32,
        channels: u32,
    ) -> Result<Tokens, GpuError> {
        let shape = TokenShape { batch, tokens, channels };
        Ok(Tokens { tensor: gpu.scratch(name, 4 * shape.count())?, shape })
    }

    /// Uploads host tokens `[B, N, C]`.
    pub fn upload(gpu: &Gpu, name: &str, t: &host::HostTensor) -> Result<Tokens, GpuError> {
        let [b, n, c] = t.dims();
        Ok(Tokens {
            tensor: gpu.upload(name, &t.data)?,
            shape: TokenShape { batch: b as u32, tokens: n as u32, channels: c as u32 },
        })
    }

    pub(crate) fn rows(&self) -> u32 {
        self.shape.batch * self.shape.tokens
    }
}

/// Rows of the longest of `chunks` (the first): what chunk-sized tensors are allocated for.
pub(crate) fn longest(chunks: &[Range<u32>]) -> u64 {
    chunks.first().map_or(0, |r| (r.end - r.start) as u64)
}

fn upload(gpu: &Gpu, name: &str, t: &host::HostTensor) -> Result<Tensor, GpuError> {
    gpu.upload(name, &t.data)
}

pub(crate) fn shape_error(kernel: &str, e: impl std::fmt::Display) -> EngineError {
    EngineError::Input(format!("{kernel}: {e}"))
}

/// What a convolution fuses around `conv(x) + b`:
/// `relu_output(conv(relu_input(x)) + b + residual)`.
#[derive(Clone, Copy)]
pub struct ConvFusion<'a> {
    pub relu_input: bool,
    pub relu_output: bool,
    /// In the output's shape.
    pub residual: Option<&'a Maps>,
}

impl<'a> ConvFusion<'a> {
    /// `conv(x) + b`.
    pub const NONE: ConvFusion<'static> =
        ConvFusion { relu_input: false, relu_output: false, residual: None };
    /// `ReLU(conv(x) + b)`.
    pub const RELU: ConvFusion<'static> = ConvFusion { relu_output: true, ..ConvFusion::NONE };
    /// `ReLU(conv(ReLU(x)) + b)`.
    pub const RELU_BOTH: ConvFusion<'static> = ConvFusion { relu_input: true, ..ConvFusion::RELU };

    /// The same with `residual` added before the output ReLU.
    pub fn plus(self, residual: &'a Maps) -> ConvFusion<'a> {
        ConvFusion { residual: Some(residual), ..self }
    }
}

/// A convolution with its packed weights, bias, stride and padding.
pub struct Conv {
    pub weights: PackedWeights,
    pub bias: Option<Tensor>,
    pub stride: u32,
    pub padding: u32,
}

impl Conv {
    pub fn new(cx: &mut Context<'_, '_>, c: &host::Conv2d) -> Result<Conv, GpuError> {
        let [cout, cin, kh, _]: [usize; 4] = c.weight.dims();
        let (gpu, conv, name) = (cx.gpu, &cx.kernels.conv, &c.name);
        let weights =
            conv.conv2d_weights(gpu, cx.pass, name, &c.weight.data, cout as u32, cin as u32, kh as u32)?;
        let bias = c.bias.as_ref().map(|b| upload(gpu, &format!("{name}.bias"), b)).transpose()?;
        Ok(Conv { weights, bias, stride: c.stride as u32, padding: c.padding as u32 })
    }

    pub fn out_size(&self, h: u32, w: u32) -> (u32, u32) {
        (
            conv_output_size(h, self.weights.kernel, self.stride, self.padding),
            conv_output_size(w, self.weights.kernel, self.stride, self.padding),
        )
    }

    /// `conv(x) + b` with `fusion`, channel-first.
    pub fn forward(
        &self,
        cx: &mut Context<'_, '_>,
        x: &Maps,
        fusion: ConvFusion<'_>,
    ) -> Result<Maps, GpuError> {
        let (h, w) = self.out_size(x.height, x.width);
        let out = Maps::output(cx.gpu, "conv out", x.batch, self.weights.out_channels, h, w)?;
        let fusion = Fusion {
            bias: self.bias.as_ref(),
            relu_input: fusion.relu_input,
            relu_output: fusion.relu_output,
            residual: fusion.residual.map(|r| &r.tensor),
        };
        let (weights, stride, padding) = (&self.weights, self.stride, self.padding);
        let input = (&x.tensor, x.shape());
        cx.kernels.conv.conv2d(
            cx.gpu,
            cx.pass,
            weights,
            input.0,
            input.1,
            stride,
            padding,
            &fusion,
            &out.tensor,
        )?;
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
    pub fn new(cx: &mut Context<'_, '_>, c: &host::ConvTranspose2d) -> Result<ConvTranspose, GpuError> {
        let [cin, cout, kh, _]: [usize; 4] = c.weight.dims();
        let name = &c.name;
        // As Conv::new: only the packed weights stay resident.
        let source = upload(cx.gpu, name, &c.weight)?;
        let conv = &cx.kernels.conv;
        let weights =
            conv.pack_conv_transpose2d(cx.gpu, cx.pass, &source, cin as u32, cout as u32, kh as u32)?;
        let bias = c.bias.as_ref().map(|b| upload(cx.gpu, &format!("{name}.bias"), b)).transpose()?;
        Ok(ConvTranspose { weights, bias, stride: c.stride as u32 })
    }

    pub fn forward(&self, cx: &mut Context<'_, '_>, x: &Maps) -> Result<Maps, GpuError> {
        let s = self.stride;
        let channels = self.weights.out_channels;
        let out = Maps::output(cx.gpu, "conv_transpose out", x.batch, channels, x.height * s, x.width * s)?;
        let bias = self.bias.as_ref();
        cx.kernels.conv.conv_transpose2d(
            cx.gpu,
            cx.pass,
            &self.weights,
            &x.tensor,
            x.shape(),
            bias,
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
    pub fn new(cx: &mut Context<'_, '_>, l: &host::Linear) -> Result<Linear, GpuError> {
        let bias = l.bias.as_ref().map(|b| b.data.as_slice());
        Self::upload(cx, &l.name, &l.weight.data, bias, l.out_features(), l.in_features())
    }

    /// Part `part` (named `what`) of `l`'s output rows in `parts` equal parts: the q, k
    /// or v of a fused qkv.
    pub fn part(
        cx: &mut Context<'_, '_>,
        l: &host::Linear,
        (what, part, parts): (&str, usize, usize),
    ) -> Result<Linear, GpuError> {
        let (outputs, inputs) = (l.out_features() / parts, l.in_features());
        let rows = part * outputs..(part + 1) * outputs;
        let data = &l.weight.data[rows.start * inputs..rows.end * inputs];
        let bias = l.bias.as_ref().map(|b| &b.data[rows]);
        Self::upload(cx, &format!("{} ({what})", l.name), data, bias, outputs, inputs)
    }

    /// `weight` `[outputs, inputs]` (row-major) and its `bias`.
    fn upload(
        cx: &mut Context<'_, '_>,
        name: &str,
        weight: &[f32],
        bias: Option<&[f32]>,
        outputs: usize,
        inputs: usize,
    ) -> Result<Linear, GpuError> {
        let gpu = cx.gpu;
        Ok(Linear {
            weight: cx.kernels.matmul.upload_weight(gpu, name, weight, outputs as u32, inputs as u32)?,
            bias: bias.map(|b| gpu.upload(&format!("{name}.bias"), b)).transpose()?,
            in_features: inputs as u32,
            out_features: outputs as u32,
        })
    }

    /// A 1x1 convolution as the Linear layer it is on token-major input: its weight
    /// `[Cout, Cin, 1, 1]` is a Linear weight `[Cout, Cin]` as it lies in memory.
    pub fn pointwise(cx: &mut Context<'_, '_>, c: &host::Conv2d) -> Result<Linear, GpuError> {
        let [outputs, inputs, kh, kw]: [usize; 4] = c.weight.dims();
        let name = &c.name;
        assert!(kh == 1 && kw == 1 && c.stride == 1 && c.padding == 0, "{name}: not a 1x1 convolution");
        let bias = c.bias.as_ref().map(|b| b.data.as_slice());
        Self::upload(cx, name, &c.weight.data, bias, outputs, inputs)
    }

    /// A stride-p `p x p` convolution as the Linear layer it is on [`Layout::patchify`]'s
    /// rows: its weight `[Cout, Cin, p, p]` is a Linear weight `[Cout, Cin·p²]` as it lies
    /// in memory, here with zero columns up to the rows' whole vec4.
    pub fn patchwise(cx: &mut Context<'_, '_>, c: &host::Conv2d) -> Result<Linear, GpuError> {
        let [outputs, channels, kh, kw]: [usize; 4] = c.weight.dims();
        let name = &c.name;
        assert!(kh == kw && c.stride == kh && c.padding == 0, "{name}: not a patch embed");
        let inputs = channels * kh * kw;
        let row = Layout::patch_row(channels as u32, kh as u32) as usize;
        let padding = std::iter::repeat_n(0.0, row - inputs);
        let weight: Vec<f32> =
            c.weight.data.chunks(inputs).flat_map(|r| r.iter().copied().chain(padding.clone())).collect();
        let bias = c.bias.as_ref().map(|b| b.data.as_slice());
        Self::upload(cx, name, &weight, bias, outputs, row)
    }

    /// `y[offsets.y ..] = epilogue(x[offsets.x ..] Wᵀ + b)` over `rows` rows of existing
    /// tensors.
    pub fn encode(
        &self,
        cx: &mut Context<'_, '_>,
        rows: u32,
        offsets: RowOffsets,
        x: &Tensor,
        epilogue: Epilogue<'_>,
        y: &Tensor,
    ) -> Result<(), EngineError> {
        let shape = MatmulShape { rows, inner: self.in_features, cols: self.out_features };
        let (weight, bias) = (&self.weight, self.bias.as_ref());
        cx.kernels
            .matmul
            .encode_at(cx.gpu, cx.pass, shape, offsets, x, weight, bias, epilogue, y)
            .map_err(|e| shape_error("linear", e))
    }

    /// This layer as one of the products `Matmul::encode_products` runs on a shared x.
    pub fn product<'a>(&'a self, epilogue: Epilogue<'a>, y: &'a Tensor) -> Product<'a> {
        Product { cols: self.out_features, weight: &self.weight, bias: self.bias.as_ref(), epilogue, y }
    }

    /// A new tensor for this layer's output on `x`.
    pub(crate) fn output(&self, gpu: &Gpu, x: &Tokens) -> Result<Tokens, GpuError> {
        assert_eq!(x.shape.channels, self.in_features, "linear input width");
        Tokens::output(gpu, "linear out", x.shape.batch, x.shape.tokens, self.out_features)
    }

    /// `epilogue(x Wᵀ + b)` into a new tensor (`Store` or `Gelu`).
    pub fn forward(
        &self,
        cx: &mut Context<'_, '_>,
        x: &Tokens,
        epilogue: Epilogue<'_>,
    ) -> Result<Tokens, EngineError> {
        let y = self.output(cx.gpu, x)?;
        self.encode(cx, x.rows(), RowOffsets::default(), &x.tensor, epilogue, &y.tensor)?;
        Ok(y)
    }
}

/// `fc2(GELU(fc1 x))`.
pub struct Mlp {
    pub fc1: Linear,
    pub fc2: Linear,
}

impl Mlp {
    pub fn new(cx: &mut Context<'_, '_>, m: &host::Mlp) -> Result<Mlp, GpuError> {
        Ok(Mlp { fc1: Linear::new(cx, &m.fc1)?, fc2: Linear::new(cx, &m.fc2)? })
    }
}

/// LayerNorm over the last dimension.
pub struct LayerNorm {
    pub weight: Tensor,
    pub bias: Tensor,
    pub eps: f32,
}

impl LayerNorm {
    pub fn new(gpu: &Gpu, n: &host::LayerNorm) -> Result<LayerNorm, GpuError> {
        Ok(LayerNorm {
            weight: upload(gpu, &format!("{}.weight", n.name), &n.weight)?,
            bias: upload(gpu, &format!("{}.bias", n.name), &n.bias)?,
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
        cx: &mut Context<'_, '_>,
        rows: u32,
        dim: u32,
        offsets: RowOffsets,
        x: &Tensor,
        y: &Tensor,
    ) -> Result<(), EngineError> {
        cx.kernels
            .norm
            .layer_norm_at(cx.gpu, cx.pass, rows, dim, offsets, self.affine(), x, y)
            .map_err(|e| shape_error("layer_norm", e))
    }

    pub fn forward(&self, cx: &mut Context<'_, '_>, x: &Tokens) -> Result<Tokens, EngineError> {
        let s = x.shape;
        let y = Tokens::output(cx.gpu, "layer norm out", s.batch, s.tokens, s.channels)?;
        self.encode(cx, x.rows(), s.channels, RowOffsets::default(), &x.tensor, &y.tensor)?;
        Ok(y)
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
    pub fn new(cx: &mut Context<'_, '_>, c: &host::Conv2d) -> Result<PatchEmbed, GpuError> {
        let [_, channels, patch, _]: [usize; 4] = c.weight.dims();
        Ok(PatchEmbed { linear: Linear::patchwise(cx, c)?, channels: channels as u32, patch: patch as u32 })
    }

    /// The patch grid over an `h x w` input: sides past the last whole patch drop.
    pub fn out_size(&self, h: u32, w: u32) -> (u32, u32) {
        (h / self.patch, w / self.patch)
    }

    /// `[B, C, H, W]` → tokens `[B, (H/p)·(W/p), Cout]`, a chunk of patch rows at a time
    /// (the rows hold as many values as the input, which may fill a binding).
    pub fn forward(&self, cx: &mut Context<'_, '_>, x: &Maps) -> Result<Tokens, EngineError> {
        assert_eq!(x.channels, self.channels, "patch embed input channels");
        let (gh, gw) = self.out_size(x.height, x.width);
        let gpu = cx.gpu;
        let out = Tokens::output(gpu, "embedded tokens", x.batch, gh * gw, self.linear.out_features)?;
        let ranges = gpu.chunks("patch row", x.batch * gh * gw, 4 * self.linear.in_features as u64)?;
        let patches = gpu.scratch("patch rows", 4 * longest(&ranges) * self.linear.in_features as u64)?;
        for r in ranges {
            let (first, n) = (r.start, r.len() as u32);
            cx.kernels.layout.patchify(
                gpu,
                cx.pass,
                &x.tensor,
                x.shape(),
                self.channels,
                self.patch,
                r,
                &patches,
            );
            let at = RowOffsets { x: 0, y: first };
            self.linear.encode(cx, n, at, &patches, Epilogue::Store, &out.tensor)?;
        }
        Ok(out)
    }
}

/// `out = a + b`, all of one shape (a strided copy with an addend).
pub(crate) fn add(cx: &mut Context<'_, '_>, a: &Maps, b: &Maps, out: &Maps) {
    let n = a.count() as u32;
    let dense = Strides::dense(1, n, 0);
    let addend = Some((&b.tensor, dense));
    cx.kernels.layout.strided_copy(cx.gpu, cx.pass, [1, 1, n], &a.tensor, dense, addend, &out.tensor, dense);
}

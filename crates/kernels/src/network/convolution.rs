//! Convolutions of the network (`shaders/convolution.wgsl`): k x k conv2d with stride,
//! zero padding and fused bias / input ReLU / residual / output ReLU over channel-first
//! tensors, and the kernel = stride transposed convolutions of the DPT head.
//!
//! Weights are packed once at load ([`Convolution::conv2d_weights`],
//! [`Convolution::pack_conv_transpose2d`] from PyTorch layouts) into the GEMM layout
//! the variant reads. The variant follows the adapter ([`ConvVariant::for_gpu`]).

use super::matmul::{upload_padded_texels, TEXEL_ROW_PAD};
use crate::{KernelVariants, Shader};
use bytemuck::{Pod, Zeroable};
use s2smvs_runtime::{Gpu, GpuError, Tensor, Texels};
use std::sync::Mutex;

const WORKGROUP: u64 = crate::shader::WORKGROUP;
// Mirrors of the WGSL constants that shape the dispatch.
const BLOCK_VECS: u64 = 4;
const SUBGROUP_VECS: u64 = 16;
const BLOCK_PIXELS: u64 = 8;
const TILE: u64 = 64;
/// conv2d_gemm_subgroups' block: matmul_subgroups' 16 pixels x 64 channels per subgroup
/// of SUBGROUP_LANES.
const GEMM_BLOCK_PIXELS: u64 = 16;
const GEMM_BLOCK_CHANNELS: u64 = 64;
const SUBGROUP_LANES: u64 = 8;
/// The implicit GEMM on matmul_subgroups' blocks (Subgroups variant, Cin a multiple of 4).
const GEMM_FILE: &str = "convolution_gemm_subgroups.wgsl";
const GEMM_ENTRY: &str = "conv2d_gemm_subgroups";
/// Its copy of a chunk of the input into texels.
const INPUT_TEXELS_ENTRY: &str = "conv2d_input_texels";
/// vec4 after the packed weights: the widest channel block (conv2d_subgroups') reads
/// up to this far past the last row.
const SLACK_VECS: u64 = SUBGROUP_VECS;

const HAS_BIAS: u32 = 1;
const RELU_INPUT: u32 = 2;
const RELU_OUTPUT: u32 = 4;
const HAS_RESIDUAL: u32 = 8;

/// The WGSL `Params` of the convolution entry points.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
struct ConvParams {
    batch: u32,
    in_channels: u32,
    in_height: u32,
    in_width: u32,
    out_channels: u32,
    grid_height: u32,
    grid_width: u32,
    kernel: u32,
    stride: u32,
    padding: u32,
    step: u32,
    slices: u32,
    out_height: u32,
    out_width: u32,
    flags: u32,
    channel_vecs: u32,
    first_image: u32,
    texel_shift: u32,
    _pad: [u32; 2],
}

/// The WGSL `PackParams`: where packed element (slice, tap, ci, co) is in the source.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
struct PackParams {
    out_channels: u32,
    in_channels: u32,
    taps: u32,
    slices: u32,
    out_stride: u32,
    in_stride: u32,
    tap_stride: u32,
    slice_stride: u32,
    channel_vecs: u32,
    _pad: [u32; 3],
}

/// Which formulation of the GEMM runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConvVariant {
    /// Per-invocation register blocks with vec4 weight loads, no workgroup memory: CPU
    /// rasterisers such as lavapipe.
    RegisterBlocked,
    /// 64 x 64 output tiles staged through workgroup memory: real GPUs.
    WorkgroupTiled,
    /// RegisterBlocked with 64-channel blocks whose weights the lanes of an 8-lane
    /// subgroup load two vec4 each of and broadcast: CPU rasterisers with subgroups.
    /// Where Cin is a multiple of 4 (and the weights fit a texture) the convolution runs
    /// instead as an implicit GEMM on the subgroup matmul's blocks with texel weights and
    /// its input copied into texels (convolution_gemm_subgroups.wgsl). With 3 channels (the stem) quads padded with
    /// zero channels were no faster than conv2d_subgroups. (The patch embeds run as
    /// patchify + matmul, not here.)
    Subgroups,
}

impl KernelVariants for ConvVariant {
    const ALL: [ConvVariant; 3] =
        [ConvVariant::RegisterBlocked, ConvVariant::WorkgroupTiled, ConvVariant::Subgroups];
    const CPU: Self = ConvVariant::RegisterBlocked;
    const GPU: Self = ConvVariant::WorkgroupTiled;
    const SUBGROUPS: Self = ConvVariant::Subgroups;

    fn file(self) -> &'static str {
        match self {
            ConvVariant::RegisterBlocked | ConvVariant::WorkgroupTiled => "convolution.wgsl",
            ConvVariant::Subgroups => "convolution_subgroups.wgsl",
        }
    }

    fn entry(self) -> &'static str {
        match self {
            ConvVariant::RegisterBlocked => "conv2d_blocked",
            ConvVariant::WorkgroupTiled => "conv2d_tiled",
            ConvVariant::Subgroups => "conv2d_subgroups",
        }
    }
}

impl ConvVariant {
    /// Workgroups covering `p`, in the order the entry point decomposes its index.
    fn workgroups(self, p: &ConvParams) -> u64 {
        let pixels = p.batch as u64 * p.grid_height as u64 * p.grid_width as u64;
        let (pixel_tiles, channel_tiles) = match self {
            ConvVariant::RegisterBlocked => {
                (pixels.div_ceil(WORKGROUP * BLOCK_PIXELS), (p.channel_vecs as u64).div_ceil(BLOCK_VECS))
            }
            ConvVariant::Subgroups => {
                (pixels.div_ceil(WORKGROUP * BLOCK_PIXELS), (p.channel_vecs as u64).div_ceil(SUBGROUP_VECS))
            }
            ConvVariant::WorkgroupTiled => (pixels.div_ceil(TILE), (p.out_channels as u64).div_ceil(TILE)),
        };
        p.slices as u64 * pixel_tiles * channel_tiles
    }
}

/// A batch of images (or feature maps) of one size.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageShape {
    pub batch: u32,
    pub height: u32,
    pub width: u32,
}

impl ImageShape {
    pub fn pixels(&self) -> u64 {
        self.batch as u64 * self.height as u64 * self.width as u64
    }
}

/// PyTorch's output size of a convolution along one side: `(n + 2p − k)/s + 1`.
pub fn conv_output_size(n: u32, kernel: u32, stride: u32, padding: u32) -> u32 {
    assert!(n + 2 * padding >= kernel, "kernel {kernel} larger than the padded side {n} + 2·{padding}");
    (n + 2 * padding - kernel) / stride + 1
}

/// What a convolution fuses around its sum: `relu_output(sum(relu_input(x)) + bias + residual)`.
#[derive(Clone, Copy, Default)]
pub struct Fusion<'a> {
    /// `[Cout]`.
    pub bias: Option<&'a Tensor>,
    pub relu_input: bool,
    pub relu_output: bool,
    /// In the output's shape; added before `relu_output`. Not the output itself.
    pub residual: Option<&'a Tensor>,
}

impl Fusion<'_> {
    /// The kernels' `flags`.
    fn flags(&self) -> u32 {
        let flag = |on: bool, bit: u32| if on { bit } else { 0 };
        flag(self.bias.is_some(), HAS_BIAS)
            | flag(self.relu_input, RELU_INPUT)
            | flag(self.relu_output, RELU_OUTPUT)
            | flag(self.residual.is_some(), HAS_RESIDUAL)
    }
}

/// Where a convolution's packed weights live.
pub enum ConvWeights {
    /// convolution.wgsl's layout: `slices` matrices of `kernel²·Cin` rows of
    /// `ceil(Cout/4)` vec4.
    Packed(Tensor),
    /// convolution_gemm_subgroups.wgsl's: Cout rows of `kernel²·Cin/4` texels and
    /// [`TEXEL_ROW_PAD`] of padding.
    Texels(Texels),
}

/// One convolution's weights in the layout its kernel reads.
pub struct PackedWeights {
    pub weights: ConvWeights,
    pub out_channels: u32,
    pub in_channels: u32,
    /// k of a k x k kernel (1 for a transposed convolution, whose k x k taps are slices).
    pub kernel: u32,
    /// 1 for a convolution; `stride²` for a transposed convolution.
    pub slices: u32,
}

impl PackedWeights {
    fn channel_vecs(&self) -> u32 {
        self.out_channels.div_ceil(4)
    }
}

/// The convolution kernels, compiled once per device.
pub struct Convolution {
    shader: Shader,
    /// Subgroups only: the implicit GEMM for weights packed as texels.
    gemm: Option<Shader>,
    variant: ConvVariant,
    /// Bound where an optional input (bias, residual) is absent; never read.
    unbound: Tensor,
    /// Subgroups only: the implicit GEMM's input as texels, kept for the next
    /// convolution (replaced by a taller one where it needs more rows). Every use is
    /// a copy and then the GEMMs that read it, which the device runs in order.
    input_texels: Mutex<Option<Texels>>,
}

impl Convolution {
    /// The variant suited to the adapter.
    pub fn new(gpu: &Gpu) -> Result<Self, GpuError> {
        Self::with_variant(gpu, ConvVariant::for_gpu(gpu))
    }

    /// A given variant whatever the adapter's profile (tests run each on lavapipe);
    /// Subgroups is refused (`GpuError::Unsupported`) where [`ConvVariant::runs_on`] says no.
    pub fn with_variant(gpu: &Gpu, variant: ConvVariant) -> Result<Self, GpuError> {
        let gemm = match variant {
            ConvVariant::Subgroups => Some(Shader::new(gpu, GEMM_FILE, &[INPUT_TEXELS_ENTRY, GEMM_ENTRY])?),
            _ => None,
        };
        Ok(Convolution {
            shader: Shader::new(gpu, variant.file(), &["pack_weights", variant.entry()])?,
            gemm,
            variant,
            unbound: gpu.zeros("convolution: unbound", 4)?,
            input_texels: Mutex::new(None),
        })
    }

    pub fn variant(&self) -> ConvVariant {
        self.variant
    }

    fn pack(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        source: &Tensor,
        p: PackParams,
        kernel: u32,
    ) -> Result<PackedWeights, GpuError> {
        let count = p.out_channels as u64 * p.in_channels as u64 * p.taps as u64 * p.slices as u64;
        assert!(
            source.bytes >= count * 4,
            "{}: {} bytes hold fewer than {count} weights",
            source.name,
            source.bytes
        );
        let rows = p.slices as u64 * p.taps as u64 * p.in_channels as u64;
        let vecs = rows * p.channel_vecs as u64;
        let tensor = gpu.zeros(&format!("{} (packed)", source.name), (vecs + SLACK_VECS) * 16)?;
        let params = gpu.uniform("pack_weights", &p);
        let bindings = [(6, params.as_entire_binding()), (7, source.binding()), (8, tensor.binding())];
        self.shader.dispatch(gpu, pass, "pack_weights", &bindings, vecs);
        Ok(PackedWeights {
            weights: ConvWeights::Packed(tensor),
            out_channels: p.out_channels,
            in_channels: p.in_channels,
            kernel,
            slices: p.slices,
        })
    }

    /// Conv2d weights `[Cout, Cin, k, k]` (PyTorch layout, `data` on the host) in the
    /// layout this variant's kernel reads: texels for the implicit GEMM where the
    /// variant has it, Cin is a multiple of 4 and the texture fits the device; packed on
    /// the GPU ([`Convolution::pack_conv2d`]) otherwise.
    #[allow(clippy::too_many_arguments)]
    pub fn conv2d_weights(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        name: &str,
        data: &[f32],
        out_channels: u32,
        in_channels: u32,
        kernel: u32,
    ) -> Result<PackedWeights, GpuError> {
        let taps = (kernel * kernel) as usize;
        let (cout, cin) = (out_channels as usize, in_channels as usize);
        assert_eq!(data.len(), cout * cin * taps, "{name}: weight [{cout}, {cin}, {kernel}, {kernel}]");
        let texel_row = kernel * kernel * in_channels / 4;
        let fits = gpu.texels_fit(texel_row + TEXEL_ROW_PAD, out_channels);
        if self.gemm.is_some() && in_channels.is_multiple_of(4) && fits {
            // [Cout, Cin, k, k] → [Cout, k, k, Cin]: K ordered (tap, channel).
            let mut gemm = Vec::with_capacity(data.len());
            for co in 0..cout {
                for tap in 0..taps {
                    gemm.extend((0..cin).map(|ci| data[(co * cin + ci) * taps + tap]));
                }
            }
            return Ok(PackedWeights {
                weights: ConvWeights::Texels(upload_padded_texels(
                    gpu,
                    name,
                    &gemm,
                    texel_row,
                    out_channels,
                )?),
                out_channels,
                in_channels,
                kernel,
                slices: 1,
            });
        }
        // The raw weights are dropped once the packing is recorded: the pass keeps their
        // buffer alive until it has run, and only the packed copy stays resident.
        let source = gpu.upload(name, data)?;
        self.pack_conv2d(gpu, pass, &source, out_channels, in_channels, kernel)
    }

    /// Packs Conv2d weights `[Cout, Cin, k, k]` (PyTorch layout, on the GPU) in
    /// convolution.wgsl's layout.
    pub fn pack_conv2d(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        weight: &Tensor,
        out_channels: u32,
        in_channels: u32,
        kernel: u32,
    ) -> Result<PackedWeights, GpuError> {
        let taps = kernel * kernel;
        let p = PackParams {
            out_channels,
            in_channels,
            taps,
            slices: 1,
            out_stride: in_channels * taps,
            in_stride: taps,
            tap_stride: 1,
            slice_stride: 0,
            channel_vecs: out_channels.div_ceil(4),
            _pad: [0; 3],
        };
        self.pack(gpu, pass, weight, p, kernel)
    }

    /// Packs ConvTranspose2d weights `[Cin, Cout, k, k]` (PyTorch layout) of a transposed
    /// convolution whose stride is its kernel size `k`.
    pub fn pack_conv_transpose2d(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        weight: &Tensor,
        in_channels: u32,
        out_channels: u32,
        kernel: u32,
    ) -> Result<PackedWeights, GpuError> {
        let taps = kernel * kernel;
        let p = PackParams {
            out_channels,
            in_channels,
            taps: 1,
            slices: taps,
            out_stride: taps,
            in_stride: out_channels * taps,
            tap_stride: 0,
            slice_stride: 1,
            channel_vecs: out_channels.div_ceil(4),
            _pad: [0; 3],
        };
        self.pack(gpu, pass, weight, p, 1)
    }

    /// `output = conv2d(input)` with `fusion`: `input [B, Cin, H, W]`, output
    /// `[B, Cout, Ho, Wo]` with `Ho = (H + 2p − k)/s + 1`. Fails only where texel
    /// weights need the input as texels and that texture cannot be made (an image larger
    /// than a texture holds, or out of memory).
    #[allow(clippy::too_many_arguments)]
    pub fn conv2d(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        weights: &PackedWeights,
        input: &Tensor,
        shape: ImageShape,
        stride: u32,
        padding: u32,
        fusion: &Fusion<'_>,
        output: &Tensor,
    ) -> Result<(), GpuError> {
        assert_eq!(weights.slices, 1, "transposed-convolution weights go to conv_transpose2d");
        let out_h = conv_output_size(shape.height, weights.kernel, stride, padding);
        let out_w = conv_output_size(shape.width, weights.kernel, stride, padding);
        let p = ConvParams {
            batch: shape.batch,
            in_channels: weights.in_channels,
            in_height: shape.height,
            in_width: shape.width,
            out_channels: weights.out_channels,
            grid_height: out_h,
            grid_width: out_w,
            kernel: weights.kernel,
            stride,
            padding,
            step: 1,
            slices: 1,
            out_height: out_h,
            out_width: out_w,
            flags: 0,
            channel_vecs: weights.channel_vecs(),
            first_image: 0,
            texel_shift: 0,
            _pad: [0; 2],
        };
        match &weights.weights {
            ConvWeights::Packed(w) => {
                self.encode(gpu, pass, p, w, input, fusion, output);
                Ok(())
            }
            ConvWeights::Texels(w) => self.encode_gemm(gpu, pass, p, w, input, fusion, output),
        }
    }

    /// `output = conv_transpose2d(input) + bias` with stride = the packed kernel size:
    /// `input [B, Cin, h, w]` → `[B, Cout, h·k, w·k]`.
    #[allow(clippy::too_many_arguments)]
    pub fn conv_transpose2d(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        weights: &PackedWeights,
        input: &Tensor,
        shape: ImageShape,
        bias: Option<&Tensor>,
        output: &Tensor,
    ) {
        let step = (weights.slices as f64).sqrt().round() as u32;
        assert_eq!(
            step * step,
            weights.slices,
            "transposed-convolution weights come from pack_conv_transpose2d"
        );
        let p = ConvParams {
            batch: shape.batch,
            in_channels: weights.in_channels,
            in_height: shape.height,
            in_width: shape.width,
            out_channels: weights.out_channels,
            grid_height: shape.height,
            grid_width: shape.width,
            kernel: 1,
            stride: 1,
            padding: 0,
            step,
            slices: weights.slices,
            out_height: shape.height * step,
            out_width: shape.width * step,
            flags: 0,
            channel_vecs: weights.channel_vecs(),
            first_image: 0,
            texel_shift: 0,
            _pad: [0; 2],
        };
        let ConvWeights::Packed(w) = &weights.weights else {
            panic!("texel weights are a convolution's (conv2d_weights), not a transposed one's");
        };
        self.encode(gpu, pass, p, w, input, &Fusion { bias, ..Fusion::default() }, output);
    }

    /// convolution.wgsl's kernels (or conv2d_subgroups) on packed weights.
    #[allow(clippy::too_many_arguments)]
    fn encode(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        mut p: ConvParams,
        weights: &Tensor,
        input: &Tensor,
        fusion: &Fusion<'_>,
        output: &Tensor,
    ) {
        check_sizes(&p, input, output);
        p.flags = fusion.flags();
        let params = gpu.uniform("conv2d", &p);
        let [bias, residual, out] = self.epilogue_bindings(fusion, output);
        let bindings = [
            (0, params.as_entire_binding()),
            (1, input.binding()),
            (2, weights.binding()),
            bias,
            residual,
            out,
        ];
        let entry = self.variant.entry();
        self.shader.dispatch(gpu, pass, entry, &bindings, self.variant.workgroups(&p) * WORKGROUP);
    }

    /// The implicit GEMM on texel weights, a chunk of images at a time: as many as the
    /// input texture holds (all of them at the network's sizes), each chunk copied into
    /// it and then multiplied.
    #[allow(clippy::too_many_arguments)]
    fn encode_gemm(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        mut p: ConvParams,
        weights: &Texels,
        input: &Tensor,
        fusion: &Fusion<'_>,
        output: &Tensor,
    ) -> Result<(), GpuError> {
        check_sizes(&p, input, output);
        p.flags = fusion.flags();
        let gemm = self.gemm.as_ref().expect("texel weights come from a variant with the GEMM");
        // The widest power of two a texture allows, so that the kernels find a texel's
        // row and column with a shift and a mask.
        let side = gpu.report.max_texture_side;
        p.texel_shift = side.ilog2();
        let width = 1u32 << p.texel_shift;
        let image_texels = (p.in_channels / 4) as u64 * p.in_height as u64 * p.in_width as u64;
        let capacity = width as u64 * side as u64;
        let images = (capacity / image_texels).min(p.batch as u64) as u32;
        if images == 0 {
            return Err(GpuError::TensorTooLarge {
                name: format!("{} (one image as texels)", input.name),
                bytes: 16 * image_texels,
                limit: 16 * capacity,
            });
        }
        let rows = (images as u64 * image_texels).div_ceil(width as u64) as u32;
        let mut kept = self.input_texels.lock().unwrap_or_else(|e| e.into_inner());
        if kept.as_ref().is_none_or(|t| t.width != width || t.height < rows) {
            *kept = None; // the old texture goes before the new one is made
            *kept = Some(gpu.storage_texels("conv2d input texels", width, rows)?);
        }
        let texels = kept.as_ref().expect("made above");
        let [bias, residual, out] = self.epilogue_bindings(fusion, output);
        for first in (0..p.batch).step_by(images as usize) {
            let chunk = ConvParams { batch: images.min(p.batch - first), first_image: first, ..p };
            let params = gpu.uniform("conv2d chunk", &chunk);
            let copy = [(0, params.as_entire_binding()), (1, input.binding()), (8, texels.binding())];
            gemm.dispatch(gpu, pass, INPUT_TEXELS_ENTRY, &copy, chunk.batch as u64 * image_texels);
            let outputs = chunk.batch as u64 * p.out_height as u64 * p.out_width as u64;
            let blocks =
                outputs.div_ceil(GEMM_BLOCK_PIXELS) * (p.out_channels as u64).div_ceil(GEMM_BLOCK_CHANNELS);
            let bindings = [
                (0, params.as_entire_binding()),
                (7, texels.binding()),
                (6, weights.binding()),
                bias.clone(),
                residual.clone(),
                out.clone(),
            ];
            gemm.dispatch(gpu, pass, GEMM_ENTRY, &bindings, blocks * SUBGROUP_LANES);
        }
        Ok(())
    }

    /// Bindings 3 (bias), 4 (residual) and 5 (output) of every convolution kernel.
    fn epilogue_bindings<'a>(
        &'a self,
        fusion: &Fusion<'a>,
        output: &'a Tensor,
    ) -> [(u32, wgpu::BindingResource<'a>); 3] {
        [
            (3, fusion.bias.unwrap_or(&self.unbound).binding()),
            (4, fusion.residual.unwrap_or(&self.unbound).binding()),
            (5, output.binding()),
        ]
    }
}

/// Panics unless `input` and `output` hold `p`'s tensors (a program error: the network
/// sizes them).
fn check_sizes(p: &ConvParams, input: &Tensor, output: &Tensor) {
    let in_count = p.batch as u64 * p.in_channels as u64 * p.in_height as u64 * p.in_width as u64;
    let out_count = p.batch as u64 * p.out_channels as u64 * p.out_height as u64 * p.out_width as u64;
    assert!(input.bytes >= in_count * 4, "{}: {} bytes, {in_count} values needed", input.name, input.bytes);
    assert!(
        output.bytes >= out_count * 4,
        "{}: {} bytes, {out_count} values needed",
        output.name,
        output.bytes
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::network::layout::tests::random_tensor;
    use crate::test_scenes::{self, assert_close, run};
    use s2smvs_network::HostTensor;
    use s2smvs_reference::network::{add, conv2d, conv_transpose2d, relu};

    /// Every variant this device runs (Subgroups on lavapipe, where CI runs).
    fn variants() -> Vec<ConvVariant> {
        let gpu = test_scenes::gpu();
        let runs = ConvVariant::running(gpu);
        eprintln!("convolution variants tested on {}: {runs:?}", gpu.report.name);
        runs
    }

    struct Case {
        batch: usize,
        cin: usize,
        cout: usize,
        height: usize,
        width: usize,
        kernel: usize,
        stride: usize,
        padding: usize,
        bias: bool,
        relu_input: bool,
        relu_output: bool,
        residual: bool,
    }

    const PLAIN: Case = Case {
        batch: 1,
        cin: 1,
        cout: 1,
        height: 1,
        width: 1,
        kernel: 1,
        stride: 1,
        padding: 0,
        bias: false,
        relu_input: false,
        relu_output: false,
        residual: false,
    };

    /// The shapes the network uses, shrunk to sizes that cross every block boundary:
    /// pixel counts past one 512-pixel register tile and several 16-pixel GEMM blocks,
    /// channel counts that are not multiples of 4, 16 or 64, reductions that are not
    /// multiples of the 16-row K step, odd sides, and B = 3.
    fn cases() -> Vec<Case> {
        vec![
            // DPT residual unit's second conv: 3x3 over ReLU(x), plus the residual.
            Case {
                batch: 3,
                cin: 5,
                cout: 13,
                height: 11,
                width: 9,
                kernel: 3,
                padding: 1,
                bias: true,
                relu_input: true,
                residual: true,
                ..PLAIN
            },
            // ResNet stem: 7x7 / 2, pad 3, ReLU out.
            Case {
                batch: 2,
                cin: 3,
                cout: 70,
                height: 23,
                width: 17,
                kernel: 7,
                stride: 2,
                padding: 3,
                relu_output: true,
                ..PLAIN
            },
            // BasicBlock conv2: relu(conv + identity).
            Case {
                batch: 3,
                cin: 6,
                cout: 6,
                height: 13,
                width: 15,
                kernel: 3,
                padding: 1,
                residual: true,
                relu_output: true,
                ..PLAIN
            },
            // 1x1 projections.
            Case { batch: 3, cin: 19, cout: 7, height: 7, width: 13, bias: true, ..PLAIN },
            // DPT resize_layers[3]: 3x3 / 2, pad 1, even and odd sides.
            Case {
                batch: 1,
                cin: 9,
                cout: 66,
                height: 10,
                width: 7,
                kernel: 3,
                stride: 2,
                padding: 1,
                bias: true,
                ..PLAIN
            },
            // Stride = kernel, 14/14 and 2/2 (the shapes of the patch embeds).
            Case {
                batch: 2,
                cin: 3,
                cout: 21,
                height: 28,
                width: 42,
                kernel: 14,
                stride: 14,
                bias: true,
                ..PLAIN
            },
            Case {
                batch: 3,
                cin: 5,
                cout: 67,
                height: 10,
                width: 14,
                kernel: 2,
                stride: 2,
                bias: true,
                residual: true,
                ..PLAIN
            },
            // Cin a multiple of 4: the implicit GEMM where the variant has it. 297 pixels
            // (5 blocks of 64, planes of 99 that straddle blocks), 70 channels (two column
            // blocks, the second 6 wide, a lane's 8 split across the end).
            Case {
                batch: 3,
                cin: 12,
                cout: 70,
                height: 11,
                width: 9,
                kernel: 3,
                padding: 1,
                bias: true,
                relu_input: true,
                residual: true,
                ..PLAIN
            },
            // ResNet layer1's conv2 (relu(conv + identity)) and the DPT resize conv's 3x3/2.
            Case {
                batch: 2,
                cin: 8,
                cout: 8,
                height: 13,
                width: 15,
                kernel: 3,
                padding: 1,
                residual: true,
                relu_output: true,
                ..PLAIN
            },
            Case {
                batch: 2,
                cin: 16,
                cout: 13,
                height: 10,
                width: 7,
                kernel: 3,
                stride: 2,
                padding: 1,
                bias: true,
                ..PLAIN
            },
            // The head's proj (1x1, 80 outputs) and a 2/2 over 16 channels (the implicit GEMM).
            Case { batch: 3, cin: 20, cout: 80, height: 7, width: 13, bias: true, ..PLAIN },
            Case {
                batch: 3,
                cin: 16,
                cout: 67,
                height: 10,
                width: 14,
                kernel: 2,
                stride: 2,
                bias: true,
                residual: true,
                ..PLAIN
            },
        ]
    }

    /// A case's random tensors (seeded), the reference's output and the tensors on the GPU.
    struct CaseData {
        w: HostTensor,
        want: HostTensor,
        input: Tensor,
        bias: Option<Tensor>,
        residual: Option<Tensor>,
    }

    impl Case {
        fn shape(&self) -> ImageShape {
            ImageShape { batch: self.batch as u32, height: self.height as u32, width: self.width as u32 }
        }

        fn data(&self, gpu: &Gpu, seed: u64) -> CaseData {
            let x = random_tensor(&[self.batch, self.cin, self.height, self.width], seed, 1.0);
            let taps = self.cin * self.kernel * self.kernel;
            // Weights scaled by 1/√taps keep the outputs O(1) at every reduction length.
            let w = random_tensor(
                &[self.cout, self.cin, self.kernel, self.kernel],
                seed + 1,
                1.0 / (taps as f32).sqrt(),
            );
            let b = self.bias.then(|| random_tensor(&[self.cout], seed + 2, 1.0));
            let out_h = (self.height + 2 * self.padding - self.kernel) / self.stride + 1;
            let out_w = (self.width + 2 * self.padding - self.kernel) / self.stride + 1;
            let r =
                self.residual.then(|| random_tensor(&[self.batch, self.cout, out_h, out_w], seed + 3, 1.0));
            let mut want = conv2d(
                &if self.relu_input { relu(&x) } else { x.clone() },
                &w,
                b.as_ref(),
                self.stride,
                self.padding,
            );
            if let Some(r) = &r {
                want = add(&want, r);
            }
            if self.relu_output {
                want = relu(&want);
            }
            CaseData {
                input: gpu.upload("x", &x.data).unwrap(),
                bias: b.map(|b| gpu.upload("bias", &b.data).unwrap()),
                residual: r.map(|r| gpu.upload("residual", &r.data).unwrap()),
                w,
                want,
            }
        }
    }

    impl CaseData {
        fn fusion(&self, case: &Case) -> Fusion<'_> {
            Fusion {
                bias: self.bias.as_ref(),
                relu_input: case.relu_input,
                relu_output: case.relu_output,
                residual: self.residual.as_ref(),
            }
        }

        /// The case's own weights (texels for the implicit GEMM where the variant has it).
        fn weights(
            &self,
            gpu: &Gpu,
            kernel: &Convolution,
            pass: &mut wgpu::ComputePass<'_>,
            case: &Case,
        ) -> PackedWeights {
            let (cout, cin, k) = (case.cout as u32, case.cin as u32, case.kernel as u32);
            kernel.conv2d_weights(gpu, pass, "w", &self.w.data, cout, cin, k).unwrap()
        }
    }

    // f32 sums of up to 588 products (weights O(1/√taps), inputs O(1), so partial sums
    // O(1)) against f64 sums: rounding grows like √taps·ulp ≈ 1.5e-6 (5e-7 observed).
    // 5e-6 leaves a margin and still catches a misplaced tap (≳ 1e-2).
    const CONV_TOLERANCE: f32 = 5e-6;

    #[test]
    fn conv2d_matches_the_reference_in_every_variant() {
        let gpu = test_scenes::gpu();
        for variant in variants() {
            let kernel = Convolution::with_variant(gpu, variant).unwrap();
            for (i, case) in cases().iter().enumerate() {
                let data = case.data(gpu, 100 * i as u64);
                let fusion = data.fusion(case);
                // Both weight forms: the variant's own (the implicit GEMM's texels for
                // Subgroups) and convolution.wgsl's packed one (which Subgroups runs with
                // conv2d_subgroups, its kernel where the texels would not fit).
                for own in [true, false] {
                    let output = gpu.zeros("y", data.want.numel() as u64 * 4).unwrap();
                    let weight = gpu.upload("w", &data.w.data).unwrap();
                    run(gpu, |pass| {
                        let (cout, cin, k) = (case.cout as u32, case.cin as u32, case.kernel as u32);
                        let packed = match own {
                            true => data.weights(gpu, &kernel, pass, case),
                            false => kernel.pack_conv2d(gpu, pass, &weight, cout, cin, k).unwrap(),
                        };
                        let gemm = own && variant == ConvVariant::Subgroups && case.cin % 4 == 0;
                        assert_eq!(matches!(packed.weights, ConvWeights::Texels(_)), gemm, "case {i}");
                        let (stride, padding) = (case.stride as u32, case.padding as u32);
                        kernel
                            .conv2d(
                                gpu,
                                pass,
                                &packed,
                                &data.input,
                                case.shape(),
                                stride,
                                padding,
                                &fusion,
                                &output,
                            )
                            .unwrap();
                    });
                    assert_close(
                        &format!("{variant:?} case {i}, own weights {own}"),
                        &gpu.read::<f32>(&output).unwrap(),
                        &data.want.data,
                        CONV_TOLERANCE,
                        CONV_TOLERANCE,
                    );
                }
            }
        }
    }

    /// The implicit GEMM copies its input into texels as many images at a time as the
    /// texture holds, into one texture that later convolutions reuse or replace. With a
    /// texture side of 24 (rows of 16 texels, the widest power of two; 384 texels; at
    /// most 24 output channels, the weights' texture height, and weight rows of 18
    /// texels and the padding), in one pass: a 3x3 / 2 over 3 images of 2 channel quads
    /// x 11 x 9 (198 texels each) runs as three chunks of one image (13 rows), each
    /// chunk's output and residual offset right; a 1x1 over 7 images of 7 x 9 (63
    /// texels) runs as chunks of 6 and 1 and replaces the texture with one of 24 rows.
    /// An image larger than the texture (396 texels) is refused with the input's name.
    #[test]
    fn gemm_copies_its_input_into_texels_a_chunk_of_images_at_a_time() {
        let Some(gpu) = test_scenes::gpu_with_texture_side(ConvVariant::Subgroups, 24) else {
            return;
        };
        let gpu = &gpu;
        let kernel = Convolution::with_variant(gpu, ConvVariant::Subgroups).unwrap();
        let strided = Case {
            batch: 3,
            cin: 8,
            cout: 19,
            height: 11,
            width: 9,
            kernel: 3,
            stride: 2,
            padding: 1,
            bias: true,
            relu_input: true,
            residual: true,
            ..PLAIN
        };
        let pointwise = Case {
            batch: 7,
            cin: 4,
            cout: 9,
            height: 7,
            width: 9,
            residual: true,
            relu_output: true,
            ..PLAIN
        };
        let cases = [strided, pointwise];
        let data: Vec<_> =
            cases.iter().enumerate().map(|(i, case)| case.data(gpu, 900 + 10 * i as u64)).collect();
        let outputs: Vec<_> =
            data.iter().map(|d| gpu.zeros("y", d.want.numel() as u64 * 4).unwrap()).collect();
        run(gpu, |pass| {
            for ((case, data), output) in cases.iter().zip(&data).zip(&outputs) {
                let packed = data.weights(gpu, &kernel, pass, case);
                assert!(matches!(packed.weights, ConvWeights::Texels(_)));
                let (stride, padding) = (case.stride as u32, case.padding as u32);
                let fusion = data.fusion(case);
                kernel
                    .conv2d(gpu, pass, &packed, &data.input, case.shape(), stride, padding, &fusion, output)
                    .unwrap();
            }
        });
        for (i, (data, output)) in data.iter().zip(&outputs).enumerate() {
            let got = gpu.read::<f32>(output).unwrap();
            assert_close(&format!("chunked case {i}"), &got, &data.want.data, CONV_TOLERANCE, CONV_TOLERANCE);
        }
        let kept = kernel.input_texels.lock().unwrap();
        assert_eq!(kept.as_ref().map(|t| (t.width, t.height)), Some((16, 24)));
        drop(kept);

        let large = Case { batch: 1, cin: 12, cout: 4, height: 11, width: 12, ..PLAIN };
        let data = large.data(gpu, 990);
        let output = gpu.zeros("y", data.want.numel() as u64 * 4).unwrap();
        run(gpu, |pass| {
            let packed = data.weights(gpu, &kernel, pass, &large);
            let e = kernel.conv2d(
                gpu,
                pass,
                &packed,
                &data.input,
                large.shape(),
                1,
                0,
                &data.fusion(&large),
                &output,
            );
            let e = e.unwrap_err().to_string();
            assert!(e.contains("`x (one image as texels)`") && e.contains("6336 bytes"), "{e}");
        });
    }

    #[test]
    fn conv_transpose2d_matches_the_reference_in_every_variant() {
        let gpu = test_scenes::gpu();
        for variant in variants() {
            let kernel = Convolution::with_variant(gpu, variant).unwrap();
            // DPT's 4/4 and 2/2 up-samplers with B = 3, odd sides, Cout past one 64 tile.
            for (k, batch, cin, cout, h, w) in
                [(4usize, 3usize, 7usize, 9usize, 5usize, 3usize), (2, 3, 13, 70, 7, 9)]
            {
                let seed = 7 * k as u64;
                let x = random_tensor(&[batch, cin, h, w], seed, 1.0);
                let wt = random_tensor(&[cin, cout, k, k], seed + 1, 1.0 / (cin as f32).sqrt());
                let b = random_tensor(&[cout], seed + 2, 1.0);
                let want = conv_transpose2d(&x, &wt, Some(&b), k);

                let input = gpu.upload("x", &x.data).unwrap();
                let weight = gpu.upload("w", &wt.data).unwrap();
                let bias = gpu.upload("bias", &b.data).unwrap();
                let output = gpu.zeros("y", want.numel() as u64 * 4).unwrap();
                let shape = ImageShape { batch: batch as u32, height: h as u32, width: w as u32 };
                run(gpu, |pass| {
                    let packed = kernel
                        .pack_conv_transpose2d(gpu, pass, &weight, cin as u32, cout as u32, k as u32)
                        .unwrap();
                    kernel.conv_transpose2d(gpu, pass, &packed, &input, shape, Some(&bias), &output);
                });
                // Sums of ≤ 13 products and the bias: a few ulp of O(1) values (2.4e-7 observed).
                assert_close(
                    &format!("{variant:?} k = {k}"),
                    &gpu.read::<f32>(&output).unwrap(),
                    &want.data,
                    2e-6,
                    2e-6,
                );
            }
        }
    }
}

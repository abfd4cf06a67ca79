//! Timings of the network's spatial kernels at the base configuration (476 x 644,
//! 8 views; MODEL.md §3, §5): the image and ray patch embeds as the engine runs them
//! (patchify + matmul) and the image one as a convolution for comparison, the ResNet stem
//! and layer1 convolutions, the DPT head's heaviest convolutions and the stem's max pool,
//! each reported in ms and GFLOP/s (2 FLOP per multiply-add) on whatever adapter
//! `Gpu::new` picks.
//!
//! Each kernel runs once to warm up (pipeline compilation, first touch of the buffers),
//! then `REPEATS` times, each submitted alone and waited for; the best time is reported,
//! as the least disturbed by other work on the machine.

use crate::flag;
use s2smvs_kernels::network::convolution::{
    conv_output_size, ConvVariant, ConvWeights, Convolution, Fusion, ImageShape,
};
use s2smvs_kernels::network::layout::Layout;
use s2smvs_kernels::network::matmul::{Epilogue, Matmul, MatmulShape, RowOffsets};
use s2smvs_kernels::network::pooling::Pooling;
use s2smvs_kernels::KernelVariants;
use s2smvs_runtime::{Gpu, GpuError, Schedule, Tensor};
use std::time::Instant;

const REPEATS: usize = 3;

/// One convolution of the benchmark.
#[derive(Debug, Clone, Copy)]
pub struct ConvCase {
    pub name: &'static str,
    pub input: ImageShape,
    pub in_channels: u32,
    pub out_channels: u32,
    pub kernel: u32,
    pub stride: u32,
    pub padding: u32,
    pub relu_input: bool,
}

impl ConvCase {
    fn output_side(&self) -> (u32, u32) {
        let side = |n| conv_output_size(n, self.kernel, self.stride, self.padding);
        (side(self.input.height), side(self.input.width))
    }

    /// Multiply-adds x 2.
    pub fn flops(&self) -> f64 {
        let (h, w) = self.output_side();
        let outputs = self.input.batch as f64 * h as f64 * w as f64 * self.out_channels as f64;
        2.0 * outputs * (self.in_channels * self.kernel * self.kernel) as f64
    }
}

/// The base configuration's spatial convolutions for `views` views of 476 x 644.
pub fn base_cases(views: u32) -> Vec<ConvCase> {
    let image = ImageShape { batch: views, height: 476, width: 644 };
    let quarter = ImageShape { batch: views, height: 119, width: 161 };
    // The head's level sizes: the 34 x 46 patch grid, and 4x it (level 1: refinenet1's
    // units, refinenet2's out_conv).
    let grid = ImageShape { batch: views, height: 34, width: 46 };
    let level1 = ImageShape { batch: views, height: 136, width: 184 };
    let plain = ConvCase {
        name: "",
        input: image,
        in_channels: 3,
        out_channels: 768,
        kernel: 14,
        stride: 14,
        padding: 0,
        relu_input: false,
    };
    vec![
        ConvCase { name: "patch embed 14/14 3→768 as a convolution", ..plain },
        ConvCase {
            name: "ResNet stem 7x7/2 3→64",
            out_channels: 64,
            kernel: 7,
            stride: 2,
            padding: 3,
            ..plain
        },
        ConvCase {
            name: "layer1 3x3 64→64 @119x161",
            input: quarter,
            in_channels: 64,
            out_channels: 64,
            kernel: 3,
            stride: 1,
            padding: 1,
            ..plain
        },
        ConvCase {
            name: "DPT 3x3 128→128 @119x161 (ReLU in)",
            input: quarter,
            in_channels: 128,
            out_channels: 128,
            kernel: 3,
            stride: 1,
            padding: 1,
            relu_input: true,
        },
        ConvCase {
            name: "DPT refinenet1 3x3 128→128 @136x184 (ReLU in)",
            input: level1,
            in_channels: 128,
            out_channels: 128,
            kernel: 3,
            stride: 1,
            padding: 1,
            relu_input: true,
        },
        ConvCase {
            name: "DPT layer1_rn 3x3 96→128 @136x184",
            input: level1,
            in_channels: 96,
            out_channels: 128,
            kernel: 3,
            stride: 1,
            padding: 1,
            ..plain
        },
        ConvCase {
            name: "DPT refinenet2 out_conv 1x1 128→128 @136x184",
            input: level1,
            in_channels: 128,
            out_channels: 128,
            kernel: 1,
            stride: 1,
            ..plain
        },
        ConvCase {
            name: "DPT resize 3x3/2 768→768 @34x46",
            input: grid,
            in_channels: 768,
            out_channels: 768,
            kernel: 3,
            stride: 2,
            padding: 1,
            ..plain
        },
    ]
}

/// One measured kernel.
#[derive(Debug, Clone)]
pub struct Measurement {
    pub name: String,
    pub seconds: f64,
    pub flops: f64,
}

impl std::fmt::Display for Measurement {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:<56} {:>10.2} ms", self.name, self.seconds * 1e3)?;
        if self.flops > 0.0 {
            write!(f, " {:>9.1} GFLOP/s", self.flops / self.seconds * 1e-9)?;
        }
        Ok(())
    }
}

/// Deterministic values in [−scale, scale): the timings do not depend on them, but
/// denormals or all-zero buffers could flatter a CPU adapter.
fn values(count: u64, scale: f32) -> Vec<f32> {
    (0..count).map(|i| ((i.wrapping_mul(2654435761) % 2001) as f32 / 1000.0 - 1.0) * scale).collect()
}

fn filled(gpu: &Gpu, name: &str, count: u64, scale: f32) -> Result<Tensor, GpuError> {
    gpu.upload(name, &values(count, scale))
}

/// Best of `REPEATS` timed runs of `record`, after one warm-up run.
fn best_time(
    gpu: &Gpu,
    mut record: impl FnMut(&mut wgpu::ComputePass<'_>) -> Result<(), GpuError>,
) -> Result<f64, GpuError> {
    let mut best = f64::INFINITY;
    for run in 0..=REPEATS {
        let mut schedule = Schedule::new(gpu, true);
        let start = Instant::now();
        schedule.stage("bench", |pass| record(pass))?;
        if run > 0 {
            best = best.min(start.elapsed().as_secs_f64());
        }
    }
    Ok(best)
}

/// Views per dispatch such that tensors of `bytes_per_view` each fit one binding (the
/// stem's output for 8 views exceeds lavapipe's 128 MiB), as the engine would chunk them.
fn views_per_chunk(gpu: &Gpu, views: u32, bytes_per_view: &[u64]) -> u32 {
    let fit = bytes_per_view.iter().map(|b| gpu.items_per_binding(*b)).min().unwrap_or(1);
    (fit as u32).clamp(1, views)
}

/// Times `case` with `variant`; views beyond one binding run as consecutive dispatches.
pub fn time_conv(gpu: &Gpu, variant: ConvVariant, case: &ConvCase) -> Result<Measurement, GpuError> {
    let conv = Convolution::with_variant(gpu, variant)?;
    let (oh, ow) = case.output_side();
    let taps = case.in_channels * case.kernel * case.kernel;
    let view_in = (case.input.height * case.input.width * case.in_channels) as u64;
    let view_out = (oh * ow * case.out_channels) as u64;
    let chunk = views_per_chunk(gpu, case.input.batch, &[view_in * 4, view_out * 4]);
    let input = filled(gpu, "input", chunk as u64 * view_in, 1.0)?;
    let weight = values((case.out_channels * taps) as u64, 1.0 / (taps as f32).sqrt());
    let bias = filled(gpu, "bias", case.out_channels as u64, 1.0)?;
    let output = gpu.zeros("output", chunk as u64 * view_out * 4)?;
    let mut schedule = Schedule::new(gpu, true);
    let packed = schedule.stage("pack", |pass| {
        conv.conv2d_weights(gpu, pass, "weight", &weight, case.out_channels, case.in_channels, case.kernel)
    })?;
    let kernel = match packed.weights {
        ConvWeights::Texels(_) => format!("{variant:?}, implicit GEMM"),
        ConvWeights::Packed(_) => format!("{variant:?}"),
    };
    let fusion = Fusion { bias: Some(&bias), relu_input: case.relu_input, ..Fusion::default() };
    let seconds = best_time(gpu, |pass| {
        for first in (0..case.input.batch).step_by(chunk as usize) {
            let shape = ImageShape { batch: chunk.min(case.input.batch - first), ..case.input };
            conv.conv2d(gpu, pass, &packed, &input, shape, case.stride, case.padding, &fusion, &output)?;
        }
        Ok(())
    })?;
    Ok(Measurement { name: format!("{} [{kernel}]", case.name), seconds, flops: case.flops() })
}

/// Times a patch embed of `channels` → 768 over `input` with `patch` x `patch` patches as
/// the engine runs it: patchify, then the matmul by the convolution's weight.
pub fn time_patch_embed(
    gpu: &Gpu,
    input: ImageShape,
    channels: u32,
    patch: u32,
) -> Result<Measurement, GpuError> {
    let (layout, matmul) = (Layout::new(gpu)?, Matmul::new(gpu)?);
    let dim = 768;
    let rows = input.batch * (input.height / patch) * (input.width / patch);
    let row = Layout::patch_row(channels, patch);
    let image = filled(gpu, "images", input.pixels() * channels as u64, 1.0)?;
    let patches = gpu.zeros("patch rows", rows as u64 * row as u64 * 4)?;
    let weight = matmul.upload_weight(
        gpu,
        "weight",
        &values((dim * row) as u64, 1.0 / (row as f32).sqrt()),
        dim,
        row,
    )?;
    let bias = filled(gpu, "bias", dim as u64, 1.0)?;
    let tokens = gpu.zeros("tokens", rows as u64 * dim as u64 * 4)?;
    let shape = MatmulShape { rows, inner: row, cols: dim };
    let seconds = best_time(gpu, |pass| {
        layout.patchify(gpu, pass, &image, input, channels, patch, 0..rows, &patches);
        let whole = RowOffsets::default();
        matmul
            .encode_at(gpu, pass, shape, whole, &patches, &weight, Some(&bias), Epilogue::Store, &tokens)
            .map_err(|e| GpuError::Validation { stage: "patch embed".into(), message: e.to_string() })
    })?;
    // The convolution's multiply-adds, not the padded row's.
    let flops = 2.0 * rows as f64 * (channels * patch * patch) as f64 * dim as f64;
    let name = format!(
        "patch embed {patch}/{patch} {channels}→{dim} @{}x{} as patchify + matmul",
        input.height, input.width
    );
    Ok(Measurement { name, seconds, flops })
}

/// Times the stem's 3x3 / 2 max pool over `[views, 64, 238, 322]`.
pub fn time_max_pool(gpu: &Gpu, views: u32) -> Result<Measurement, GpuError> {
    let pooling = Pooling::new(gpu)?;
    let view_in = 64 * 238 * 322;
    let chunk = views_per_chunk(gpu, views, &[view_in * 4]);
    let shape = ImageShape { batch: chunk, height: 238, width: 322 };
    let input = filled(gpu, "stem", chunk as u64 * view_in, 1.0)?;
    let output = gpu.zeros("pooled", chunk as u64 * 64 * 119 * 161 * 4)?;
    let seconds = best_time(gpu, |pass| {
        for first in (0..views).step_by(chunk as usize) {
            let shape = ImageShape { batch: chunk.min(views - first), ..shape };
            pooling.max_pool2d(gpu, pass, &input, shape, 64, 3, 2, 1, &output);
        }
        Ok(())
    })?;
    Ok(Measurement { name: "max pool 3x3/2 64 @238x322".into(), seconds, flops: 0.0 })
}

/// Every measurement at `views` views with the adapter's convolution variant (and, with
/// `both_variants`, the other one too).
pub fn measure(gpu: &Gpu, views: u32, both_variants: bool) -> Result<Vec<Measurement>, GpuError> {
    let chosen = ConvVariant::for_gpu(gpu);
    let mut variants = vec![chosen];
    if both_variants {
        variants.extend(ConvVariant::running(gpu).into_iter().filter(|v| *v != chosen));
    }
    // The image, ray and cost embeds (T = 128 hypotheses over the 2x-patch-grid volumes).
    let image = ImageShape { batch: views, height: 476, width: 644 };
    let volumes = ImageShape { batch: views, height: 68, width: 92 };
    let mut out = vec![
        time_patch_embed(gpu, image, 3, 14)?,
        time_patch_embed(gpu, image, 6, 14)?,
        time_patch_embed(gpu, volumes, 128, 2)?,
    ];
    for case in base_cases(views) {
        for variant in &variants {
            out.push(time_conv(gpu, *variant, &case)?);
        }
    }
    out.push(time_max_pool(gpu, views)?);
    Ok(out)
}

/// `cargo xtask bench-spatial [--views N] [--both-variants]`: prints the
/// base-configuration timings (default 8 views); `--both-variants` also times the
/// convolution variant the adapter would not use.
pub fn run(args: &[String]) -> Result<(), String> {
    let views = flag(args, "--views")?.unwrap_or("8").parse::<u32>().map_err(|e| format!("--views: {e}"))?;
    let both = args.iter().any(|a| a == "--both-variants");
    let gpu = Gpu::new().map_err(|e| e.to_string())?;
    println!("adapter: {}", gpu.report);
    println!("{views} views of 476 x 644, best of {REPEATS} after a warm-up");
    for m in measure(&gpu, views, both).map_err(|e| e.to_string())? {
        println!("{m}");
    }
    Ok(())
}

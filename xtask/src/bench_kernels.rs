//! Timings of the network's compute-heavy kernels at ViT-B shapes (MODEL.md §5: C = 768,
//! 12 heads of 64, MLP 3072; 1564 tokens per view at 476 x 644, 8 views): the Linear
//! layers, frame and global attention, and the adapter's fma peak for scale, each in
//! GFLOP/s (2 FLOP per multiply-add; attention counts 4·N²·head_dim per head) on
//! whatever adapter `Gpu::new` picks.
//!
//! Each kernel runs once to warm up (pipeline compilation), then `--repeats` times in one
//! pass; the mean is reported. Figures are printed, never asserted.

use crate::flag;
use s2smvs_kernels::network::attention::{Attention, AttentionShape, AttentionVariant};
use s2smvs_kernels::network::elementwise::Elementwise;
use s2smvs_kernels::network::matmul::{Epilogue, Matmul, MatmulShape, MatmulVariant};
use s2smvs_kernels::KernelVariants;
use s2smvs_runtime::{Gpu, GpuError};

/// Tokens of one 476 x 644 view (34 x 46 patches).
const VIEW_TOKENS: u32 = 1564;
const DIM: u32 = 768;
const HEADS: u32 = 12;
const HEAD_DIM: u32 = 64;
const MLP: u32 = 3072;

pub fn run(args: &[String]) -> Result<(), String> {
    let number = |name: &str, default: &str| -> Result<u32, String> {
        flag(args, name)?.unwrap_or(default).parse::<u32>().map_err(|e| format!("{name}: {e}"))
    };
    let views = number("--views", "8")?;
    let repeats = number("--repeats", "3")?;
    let global_tokens = number("--global-tokens", &(views * VIEW_TOKENS).to_string())?;
    let both = args.iter().any(|a| a == "--both-variants");
    let only = flag(args, "--only")?;
    if !matches!(only, None | Some("matmul") | Some("attention")) {
        return Err(format!("--only: {} is not matmul or attention", only.unwrap_or_default()));
    }
    let gpu = Gpu::new().map_err(|e| e.to_string())?;
    println!("adapter: {}", gpu.report);
    measure(&gpu, views, global_tokens, repeats, both, only).map_err(|e| e.to_string())
}

fn measure(
    gpu: &Gpu,
    views: u32,
    global_tokens: u32,
    repeats: u32,
    both: bool,
    only: Option<&str>,
) -> Result<(), GpuError> {
    let peak = Elementwise::new(gpu)?.fma_peak(gpu, 1 << 16, repeats)?;
    println!("fma peak: {peak:.1} GFLOP/s");

    let wants = |family: &str| only.is_none_or(|o| o == family);
    let native = MatmulVariant::for_gpu(gpu);
    let others = MatmulVariant::running(gpu).into_iter().filter(|v| both && *v != native);
    let all_rows = views * VIEW_TOKENS;
    for variant in std::iter::once(native).chain(others).filter(|_| wants("matmul")) {
        let matmul = Matmul::with_variant(gpu, variant)?;
        let gamma = gpu.zeros("bench gamma", 4 * MLP as u64)?;
        let residual = Epilogue::Residual { gamma: Some(&gamma) };
        // A ViT-B block's Linear layers as the forward runs them (q, k and v as three
        // products: attention reads them as three tensors) with the epilogues it fuses
        // into them, per view and, where the tensors fit one binding, for all views'
        // tokens at once (the MLP's 3072-wide activations of 12512 tokens exceed 128 MiB
        // on lavapipe).
        let layers = [
            ("q, k, v (each)", DIM, DIM, Epilogue::Store),
            ("proj", DIM, DIM, residual),
            ("fc1", DIM, MLP, Epilogue::Gelu),
            ("fc2", MLP, DIM, residual),
        ];
        for rows in [VIEW_TOKENS, all_rows] {
            for (layer, inner, cols, epilogue) in layers {
                let shape = MatmulShape { rows, inner, cols };
                let bytes = 4 * rows as u64 * inner.max(cols) as u64;
                if bytes > gpu.report.max_storage_binding {
                    println!(
                        "matmul {variant:?} {layer} {rows}x{inner}x{cols}: skipped ({} MiB > binding limit)",
                        bytes >> 20
                    );
                    continue;
                }
                let gflops = matmul.benchmark(gpu, shape, epilogue, repeats)?;
                println!("matmul {variant:?} {layer} M={rows} K={inner} N={cols}: {gflops:.1} GFLOP/s");
            }
        }
    }

    let native = AttentionVariant::for_gpu(gpu);
    let others = AttentionVariant::running(gpu).into_iter().filter(|v| both && *v != native);
    for variant in std::iter::once(native).chain(others).filter(|_| wants("attention")) {
        let attention = Attention::with_variant(gpu, HEAD_DIM, variant)?;
        let frame = AttentionShape { batches: views, tokens: VIEW_TOKENS, heads: HEADS };
        let gflops = attention.benchmark(gpu, frame, repeats)?;
        println!("frame attention {variant:?} {views}x{VIEW_TOKENS} tokens, {HEADS} heads of {HEAD_DIM}: {gflops:.1} GFLOP/s");
        // One run: at 12512 tokens this is ~480 GFLOP.
        let global = AttentionShape { batches: 1, tokens: global_tokens, heads: HEADS };
        let gflops = attention.benchmark(gpu, global, 1)?;
        let seconds = global.flops(HEAD_DIM) / gflops / 1e9;
        println!(
            "global attention {variant:?} {global_tokens} tokens, {HEADS} heads of {HEAD_DIM}: {gflops:.1} GFLOP/s ({seconds:.2} s)"
        );
    }
    Ok(())
}

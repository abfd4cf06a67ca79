//! Fused multi-head attention with online softmax (`shaders/attention.wgsl`).
//!
//! Layouts: `q`, `k`, `v` and `out` `[batches·tokens, heads·head_dim]` (the q, k and v
//! Linear outputs as they are; q and k already through
//! [`Normalization::head_norm_rope`](super::normalization::Normalization::head_norm_rope)
//! where the block has them). Three tensors rather than one fused qkv so that each fits a
//! storage binding on its own at 16 base-size views (77 MB each; fused 230 MB). `batches`
//! independent sequences of `tokens` tokens: frame attention is `batches = V` sequences
//! of N tokens, global attention one sequence of V·N. Memory beyond the four tensors:
//! none (the N x N scores are never stored).
//!
//! `head_dim` is a pipeline constant, one of 16, 32, 48, 64 (base 64, the test-sized
//! model 32), so an [`Attention`] is built for one head size. Variants per adapter
//! ([`AttentionVariant::for_gpu`]).

use super::matmul::{require_elements, ShapeError};
use crate::shader::Variant;
use crate::{KernelVariants, Shader};
use bytemuck::{Pod, Zeroable};
use s2smvs_runtime::{Gpu, GpuError, Tensor};

// Mirrors of the WGSL constants that shape the dispatch.
const QUERIES: u64 = 16;
const LANE_QUERIES: u64 = 28;
const TILE_THREADS: u64 = 64;
const SUBGROUP_LANES: u64 = 8;

/// The head sizes the kernel holds (as 1 to 4 mat4 of 16 values), with their pipeline
/// constants.
const HEAD_DIMS: [(u32, &[(&str, f64)]); 4] = [
    (16, &[("HEAD_DIM", 16.0)]),
    (32, &[("HEAD_DIM", 32.0)]),
    (48, &[("HEAD_DIM", 48.0)]),
    (64, &[("HEAD_DIM", 64.0)]),
];

/// Which implementation runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AttentionVariant {
    /// 16 queries per invocation, keys and values loaded once per invocation and reused
    /// by all 16 (CPU rasterisers: storage loads are scalar loops over SIMD lanes).
    Registers,
    /// 64 queries per workgroup, one per thread, keys and values staged through
    /// workgroup memory 32 at a time.
    Tiled,
    /// 28 queries per lane (Registers' groups of four), with the 8 lanes of a subgroup on
    /// one head: each lane loads one of every 8 keys and values and broadcasts it to the
    /// others (CPU rasterisers with 8-lane subgroups).
    Subgroups,
}

impl KernelVariants for AttentionVariant {
    const ALL: [AttentionVariant; 3] =
        [AttentionVariant::Registers, AttentionVariant::Tiled, AttentionVariant::Subgroups];
    const CPU: Self = AttentionVariant::Registers;
    const GPU: Self = AttentionVariant::Tiled;
    const SUBGROUPS: Self = AttentionVariant::Subgroups;

    fn file(self) -> &'static str {
        match self {
            AttentionVariant::Registers | AttentionVariant::Tiled => "attention.wgsl",
            AttentionVariant::Subgroups => "attention_subgroups.wgsl",
        }
    }

    fn entry(self) -> &'static str {
        match self {
            AttentionVariant::Registers => "attention_registers",
            AttentionVariant::Tiled => "attention_tiled",
            AttentionVariant::Subgroups => "attention_subgroups",
        }
    }
}

/// `batches` sequences of `tokens` tokens, `heads` heads of the kernel's head_dim.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AttentionShape {
    pub batches: u32,
    pub tokens: u32,
    pub heads: u32,
}

impl AttentionShape {
    /// 4·N²·head_dim per head and sequence (q·kᵀ and p·v, multiply-adds twice).
    pub fn flops(&self, head_dim: u32) -> f64 {
        4.0 * (self.tokens as f64).powi(2) * head_dim as f64 * self.heads as f64 * self.batches as f64
    }
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
struct AttentionParams {
    batches: u32,
    tokens: u32,
    heads: u32,
    scale: f32,
}

pub struct Attention {
    shader: Shader,
    variant: AttentionVariant,
    head_dim: u32,
}

impl Attention {
    /// The variant that suits the adapter, for heads of `head_dim`.
    pub fn new(gpu: &Gpu, head_dim: u32) -> Result<Self, GpuError> {
        Self::with_variant(gpu, head_dim, AttentionVariant::for_gpu(gpu))
    }

    /// A given variant (tests force each; Subgroups is refused with
    /// `GpuError::Unsupported` where [`AttentionVariant::runs_on`] says no). Panics on a head_dim
    /// the kernel does not hold: the model's config fixes it, so that is a program error.
    pub fn with_variant(gpu: &Gpu, head_dim: u32, variant: AttentionVariant) -> Result<Self, GpuError> {
        let constants = HEAD_DIMS
            .iter()
            .find(|(d, _)| *d == head_dim)
            .unwrap_or_else(|| panic!("attention: head_dim {head_dim} is not one of 16, 32, 48, 64"))
            .1;
        let entry = variant.entry();
        let shader =
            Shader::with_variants(gpu, variant.file(), &[Variant { label: entry, entry, constants }])?;
        Ok(Attention { shader, variant, head_dim })
    }

    pub fn variant(&self) -> AttentionVariant {
        self.variant
    }

    pub fn head_dim(&self) -> u32 {
        self.head_dim
    }

    /// `out = softmax(q·kᵀ·head_dim^−0.5)·v` per head within each sequence.
    #[allow(clippy::too_many_arguments)]
    pub fn encode(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        shape: AttentionShape,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        out: &Tensor,
    ) -> Result<(), ShapeError> {
        let AttentionShape { batches, tokens, heads } = shape;
        let rows = batches as u64 * tokens as u64;
        let width = heads as u64 * self.head_dim as u64;
        for (t, what) in
            [(q, "q [B·N, heads·head_dim]"), (k, "k [B·N, heads·head_dim]"), (v, "v [B·N, heads·head_dim]")]
        {
            require_elements("attention", t, rows * width, what)?;
        }
        require_elements("attention", out, rows * width, "out [B·N, heads·head_dim]")?;
        if rows == 0 || heads == 0 {
            return Ok(());
        }
        let groups = [(tokens as u64).div_ceil(TILE_THREADS), heads as u64, batches as u64];
        let limit = gpu.report.max_workgroups_per_dimension as u64;
        if self.variant == AttentionVariant::Tiled && groups.iter().any(|g| *g > limit) {
            return Err(ShapeError {
                kernel: "attention",
                message: format!("workgroups {groups:?} exceed {limit} per dimension"),
            });
        }
        let p = AttentionParams { batches, tokens, heads, scale: (self.head_dim as f32).powf(-0.5) };
        let params = gpu.uniform("attention", &p);
        let bindings = [
            (0, params.as_entire_binding()),
            (1, q.binding()),
            (2, k.binding()),
            (3, v.binding()),
            (4, out.binding()),
        ];
        let entry = self.variant.entry();
        match self.variant {
            AttentionVariant::Registers => {
                let threads = batches as u64 * heads as u64 * (tokens as u64).div_ceil(QUERIES);
                self.shader.dispatch(gpu, pass, entry, &bindings, threads);
            }
            AttentionVariant::Tiled => {
                let groups = groups.map(|g| g as u32);
                self.shader.dispatch_workgroups(gpu, pass, entry, &bindings, groups);
            }
            AttentionVariant::Subgroups => {
                let subgroups = batches as u64
                    * heads as u64
                    * (tokens as u64).div_ceil(LANE_QUERIES).div_ceil(SUBGROUP_LANES);
                self.shader.dispatch(gpu, pass, entry, &bindings, subgroups * SUBGROUP_LANES);
            }
        }
        Ok(())
    }

    /// GFLOP/s of `shape` (zero inputs: the arithmetic does not depend on the values),
    /// averaged over `repeats` runs after a warm-up on its first 64 tokens.
    pub fn benchmark(&self, gpu: &Gpu, shape: AttentionShape, repeats: u32) -> Result<f64, GpuError> {
        let rows = shape.batches as u64 * shape.tokens as u64;
        let width = shape.heads as u64 * self.head_dim as u64;
        let zeros = |name: &str| gpu.zeros(name, rows * width * 4);
        let (q, k, v, out) =
            (zeros("bench q")?, zeros("bench k")?, zeros("bench v")?, zeros("bench attention out")?);
        let small = AttentionShape { batches: 1, tokens: shape.tokens.min(64), ..shape };
        let seconds = super::matmul::seconds_per_run(
            gpu,
            repeats,
            |pass| self.encode(gpu, pass, small, &q, &k, &v, &out).expect("benchmark shape fits"),
            |pass| self.encode(gpu, pass, shape, &q, &k, &v, &out).expect("benchmark shape fits"),
        )?;
        Ok(shape.flops(self.head_dim) / seconds / 1e9)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::network::matmul::tests::values;
    use crate::test_scenes::{self, assert_close, run};
    use s2smvs_network::Tensor as HostTensor;
    use s2smvs_reference::network::scaled_dot_product_attention;

    fn check(kernel: &Attention, shape: AttentionShape, spread: f32) {
        let gpu = test_scenes::gpu();
        let hd = kernel.head_dim() as usize;
        let rows = (shape.batches * shape.tokens) as usize;
        let c = shape.heads as usize * hd;
        // Scores of spread·|q||k|·hd^-0.5: spread 4 makes them reach ±20 and more, so the
        // running max moves and rescales matter.
        let part = |seed: u32| -> Vec<f32> { values(rows * c, seed).iter().map(|v| spread * v).collect() };
        let (q, k, v) = (part(31), part(32), part(33));
        let (gq, gk, gv) =
            (gpu.upload("q", &q).unwrap(), gpu.upload("k", &k).unwrap(), gpu.upload("v", &v).unwrap());
        let out = gpu.zeros("out", (rows * c * 4) as u64).unwrap();
        run(gpu, |pass| kernel.encode(gpu, pass, shape, &gq, &gk, &gv, &out).unwrap());
        let host = |data: Vec<f32>| HostTensor::new([shape.batches as usize, shape.tokens as usize, c], data);
        let expected = scaled_dot_product_attention(&host(q), &host(k), &host(v), shape.heads as usize).data;
        // Outputs are convex mixes of values ≤ spread; f32 scores carry ~hd·ulp(|s|),
        // which moves weights by that factor relatively (|s| ≤ spread²·√hd), and the sums
        // over N keys add √N·ulp: 2e-5·spread² relative to the values' scale.
        let tol = 2e-5 * spread * spread.max(1.0) * spread.max(1.0);
        assert_close(
            &format!("{:?} d={hd} {shape:?} spread {spread}", kernel.variant()),
            &gpu.read::<f32>(&out).unwrap(),
            &expected,
            tol,
            tol,
        );
    }

    /// Every variant this device runs (Subgroups on lavapipe, where CI runs).
    fn variants() -> Vec<AttentionVariant> {
        let gpu = test_scenes::gpu();
        let runs = AttentionVariant::running(gpu);
        eprintln!("attention variants tested on {}: {runs:?}", gpu.report.name);
        runs
    }

    /// Frame attention shapes off every block edge: N = 97 (not a multiple of 16, 64, the
    /// 32-key tile or the 8 keys a subgroup loads at once; odd, so the last key pair has
    /// one key; the last 8 keys hold one real key, so a whole quad of four is past the
    /// end; 7 query blocks of 16 and 4 of 28, so subgroup lanes have none), 3 sequences,
    /// 2 heads of 32 (the test-sized model) and of 64 (base).
    #[test]
    fn frame_attention_matches_the_reference_on_awkward_sizes() {
        let gpu = test_scenes::gpu();
        for variant in variants() {
            for head_dim in [32, 64] {
                let kernel = Attention::with_variant(gpu, head_dim, variant).unwrap();
                for spread in [1.0, 4.0] {
                    check(&kernel, AttentionShape { batches: 3, tokens: 97, heads: 2 }, spread);
                }
                check(&kernel, AttentionShape { batches: 2, tokens: 1, heads: 3 }, 1.0);
            }
        }
    }

    /// Global attention: one sequence of 3 views' tokens (291 = 3·97, not a multiple of
    /// any tile), more (sequence, head) pairs than one workgroup of 8 subgroups holds
    /// (3·4 heads of 150 tokens: 12 subgroups of 224 queries; 150 = 18·8 + 6 ends on a
    /// whole pair; 291 tokens take 2 subgroups per head), and the other head sizes the
    /// kernel holds.
    #[test]
    fn global_attention_and_every_head_size_match_the_reference() {
        let gpu = test_scenes::gpu();
        for variant in variants() {
            let kernel = Attention::with_variant(gpu, 32, variant).unwrap();
            check(&kernel, AttentionShape { batches: 1, tokens: 291, heads: 2 }, 2.0);
            check(&kernel, AttentionShape { batches: 3, tokens: 150, heads: 4 }, 2.0);
            for head_dim in [16, 48] {
                let kernel = Attention::with_variant(gpu, head_dim, variant).unwrap();
                check(&kernel, AttentionShape { batches: 2, tokens: 45, heads: 3 }, 2.0);
            }
        }
    }
}

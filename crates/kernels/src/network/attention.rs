//! Fused multi-head attention with online softmax (`shaders/attention.wgsl`).
//!
//! Layouts: `q`, `k`, `v` and `out` `[batches·tokens, heads·head_dim]` (the q, k and v
//! Linear outputs as they are; q and k already through
//! [`Normalization::head_norm_rope`](super::normalization::Normalization::head_norm_rope)
//! where the block has them). Three tensors rather than one fused qkv so that each fits a
//! storage binding on its own at 16 base-size views (77 MB each; fused 230 MB). `batches`
//! independent sequences of `tokens` tokens: frame attention is `batches = V` sequences
//! of N tokens, global attention one sequence of V·N. Memory beyond the four tensors:
//! none for Registers and Tiled (the N x N scores are never stored); Subgroups keeps a
//! texel copy of K and V (as large as they are), made by the first attention and reused.
//!
//! `head_dim` is a pipeline constant, one of 16, 32, 48, 64 (base 64, the test-sized
//! model 32), so an [`Attention`] is built for one head size. Variants per adapter
//! ([`AttentionVariant::for_gpu`]).

use super::matmul::{require_elements, ShapeError};
use crate::shader::Variant;
use crate::{KernelVariants, Shader};
use bytemuck::{Pod, Zeroable};
use s2smvs_runtime::{Gpu, GpuError, Tensor, Texels};
use std::sync::Mutex;

// Mirrors of the WGSL constants that shape the dispatch.
const QUERIES: u64 = 16;
const TILE_THREADS: u64 = 64;
const SUBGROUP_LANES: u64 = 8;
/// attention_subgroups.wgsl's TEXEL_ROW: the width of the K and V texel textures.
const TEXEL_ROW: u64 = 4096;
/// The Subgroups family's copy of K and V into texels.
const KV_TEXELS: &str = "attention_kv_texels";

/// The head sizes the kernel holds (as 1 to 4 mat4 of 16 values).
const HEAD_DIMS: [u32; 4] = [16, 32, 48, 64];

/// The Subgroups kernel's pipelines: queries per lane (its LANE_GROUPS groups of four),
/// the time per query-key pair relative to 28's, and the pipeline's label. Each loaded
/// key serves more queries at 28, measured ~4% less time per pair than 20 at ViT-B
/// shapes (attention_subgroups.wgsl), but its 224-query lane block can pad a sequence by
/// more than 20's 160-query one.
const LANE_QUERIES: [(u32, f64, &str); 2] =
    [(28, 1.0, "attention_subgroups 28/lane"), (20, 1.04, "attention_subgroups 20/lane")];

/// The Subgroups pipeline (of [`LANE_QUERIES`]) that takes least time on sequences of
/// `tokens`: each sequence costs its length padded to whole 8-lane blocks, times the
/// time per pair. 28 queries per lane for the base model's 1564-token frames and their
/// global sequences, 20 where 28's block would pad much more (1369-token frames at
/// 518 x 518).
fn subgroup_pipeline(tokens: u32) -> &'static (u32, f64, &'static str) {
    let cost = |&(queries, pair_time, _): &(u32, f64, &str)| {
        let block = queries as u64 * SUBGROUP_LANES;
        (tokens as u64).div_ceil(block) as f64 * block as f64 * pair_time
    };
    LANE_QUERIES.iter().min_by(|a, b| cost(a).total_cmp(&cost(b))).expect("LANE_QUERIES is not empty")
}

/// Which implementation runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AttentionVariant {
    /// 16 queries per invocation, keys and values loaded once per invocation and reused
    /// by all 16 (CPU rasterisers: storage loads are scalar loops over SIMD lanes).
    Registers,
    /// 64 queries per workgroup, one per thread, keys and values staged through
    /// workgroup memory 32 at a time.
    Tiled,
    /// 20 or 28 queries per lane (Registers' groups of four; picked per sequence length),
    /// with the 8 lanes of a subgroup on one head: each lane loads one of every 8 keys and
    /// values and broadcasts it to the others (CPU rasterisers with 8-lane subgroups).
    /// K and V are copied into texels first and read from there.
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
    /// Subgroups: the textures K and V are copied into, kept and reused by every
    /// attention that fits them (the forward's layers all do).
    kv_texels: Mutex<Option<[Texels; 2]>>,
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
        assert!(HEAD_DIMS.contains(&head_dim), "attention: head_dim {head_dim} is not one of {HEAD_DIMS:?}");
        let entry = variant.entry();
        let head = ("HEAD_DIM", head_dim as f64);
        let variants: Vec<Variant> = match variant {
            AttentionVariant::Subgroups => LANE_QUERIES
                .iter()
                .map(|&(queries, _, label)| Variant {
                    label,
                    entry,
                    constants: vec![head, ("LANE_GROUPS", (queries / 4) as f64)],
                })
                .chain(std::iter::once(Variant { label: KV_TEXELS, entry: KV_TEXELS, constants: vec![head] }))
                .collect(),
            _ => vec![Variant { label: entry, entry, constants: vec![head] }],
        };
        // lavapipe runs its NIR passes over each pipeline here (30–40 s for each subgroup
        // pipeline at ViT-B's head size on a Zen 4 host; Shader::with_variants runs them
        // side by side) and compiles machine code at the first dispatch, so a pipeline
        // never picked costs its share of this and no more.
        let shader = Shader::with_variants(gpu, variant.file(), &variants)?;
        Ok(Attention { shader, variant, head_dim, kv_texels: Mutex::new(None) })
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
                // Every key and value is loaded once per 8-lane block of queries, and a
                // storage load on lavapipe inserts each lane's value through the stack
                // (attention_subgroups.wgsl), so K and V are read as texels, copied once.
                let vec4s = rows * width / 4;
                let mut kv_texels = self.kv_texels.lock().unwrap_or_else(|e| e.into_inner());
                let [keys, values] = kv_texel_textures(gpu, &mut kv_texels, vec4s.div_ceil(TEXEL_ROW))?;
                let copy = [
                    (0, params.as_entire_binding()),
                    (2, k.binding()),
                    (3, v.binding()),
                    (7, keys.binding()),
                    (8, values.binding()),
                ];
                self.shader.dispatch(gpu, pass, KV_TEXELS, &copy, vec4s);
                let &(queries, _, label) = subgroup_pipeline(tokens);
                let subgroups = batches as u64
                    * heads as u64
                    * (tokens as u64).div_ceil(queries as u64).div_ceil(SUBGROUP_LANES);
                // k and v stay bound: the query loads share attention.wgsl's loader,
                // which names all three tensors, though the key loop reads the texels.
                let texels = [(5, keys.binding()), (6, values.binding())];
                let bindings: Vec<_> = bindings.iter().cloned().chain(texels).collect();
                self.shader.dispatch(gpu, pass, label, &bindings, subgroups * SUBGROUP_LANES);
            }
        }
        Ok(())
    }

    /// GFLOP/s of `shape` (zero inputs: the arithmetic does not depend on the values),
    /// averaged over `repeats` runs after a warm-up on one (sequence, head) of it.
    pub fn benchmark(&self, gpu: &Gpu, shape: AttentionShape, repeats: u32) -> Result<f64, GpuError> {
        let rows = shape.batches as u64 * shape.tokens as u64;
        let width = shape.heads as u64 * self.head_dim as u64;
        let zeros = |name: &str| gpu.zeros(name, rows * width * 4);
        let (q, k, v, out) =
            (zeros("bench q")?, zeros("bench k")?, zeros("bench v")?, zeros("bench attention out")?);
        // The warm-up compiles the pipeline the shape runs: Subgroups picks it by length.
        let small = AttentionShape { batches: 1, heads: 1, ..shape };
        let seconds = super::matmul::seconds_per_run(
            gpu,
            repeats,
            |pass| self.encode(gpu, pass, small, &q, &k, &v, &out).expect("benchmark shape fits"),
            |pass| self.encode(gpu, pass, shape, &q, &k, &v, &out).expect("benchmark shape fits"),
        )?;
        Ok(shape.flops(self.head_dim) / seconds / 1e9)
    }
}

/// The key and value textures in `textures`, made (or replaced by taller ones) where
/// there are none yet of `height` rows.
fn kv_texel_textures<'t>(
    gpu: &Gpu,
    textures: &'t mut Option<[Texels; 2]>,
    height: u64,
) -> Result<&'t [Texels; 2], ShapeError> {
    if textures.as_ref().is_none_or(|t| (t[0].height as u64) < height) {
        let side = gpu.report.max_texture_side as u64;
        if TEXEL_ROW > side || height > side {
            return Err(ShapeError {
                kernel: "attention",
                message: format!(
                    "K and V as texels need {TEXEL_ROW}x{height} texels, above the adapter's {side} per side"
                ),
            });
        }
        let make = |name| {
            gpu.storage_texels(name, TEXEL_ROW as u32, height as u32)
                .map_err(|e| ShapeError { kernel: "attention", message: format!("{name}: {e}") })
        };
        // The old pair goes first, so that both are never held at once.
        *textures = None;
        *textures = Some([make("attention key texels")?, make("attention value texels")?]);
    }
    Ok(textures.as_ref().expect("made above"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::network::matmul::tests::values;
    use crate::test_scenes::{self, assert_close, run};
    use s2smvs_network::HostTensor;
    use s2smvs_reference::network::scaled_dot_product_attention;

    /// One attention's inputs on the GPU, its output tensor and the reference's output.
    struct Case {
        shape: AttentionShape,
        spread: f32,
        inputs: [Tensor; 3],
        out: Tensor,
        expected: Vec<f32>,
    }

    impl Case {
        fn new(gpu: &Gpu, head_dim: u32, shape: AttentionShape, spread: f32) -> Case {
            let rows = (shape.batches * shape.tokens) as usize;
            let c = shape.heads as usize * head_dim as usize;
            // Scores of spread·|q||k|·hd^-0.5: spread 4 makes them reach ±20 and more, so
            // the running max moves and rescales matter.
            let part =
                |seed: u32| -> Vec<f32> { values(rows * c, seed).iter().map(|v| spread * v).collect() };
            let (q, k, v) = (part(31), part(32), part(33));
            let inputs =
                [gpu.upload("q", &q).unwrap(), gpu.upload("k", &k).unwrap(), gpu.upload("v", &v).unwrap()];
            let out = gpu.zeros("out", (rows * c * 4) as u64).unwrap();
            let host =
                |data: Vec<f32>| HostTensor::new([shape.batches as usize, shape.tokens as usize, c], data);
            let expected =
                scaled_dot_product_attention(&host(q), &host(k), &host(v), shape.heads as usize).data;
            Case { shape, spread, inputs, out, expected }
        }

        fn encode(
            &self,
            kernel: &Attention,
            gpu: &Gpu,
            pass: &mut wgpu::ComputePass<'_>,
        ) -> Result<(), ShapeError> {
            let [q, k, v] = &self.inputs;
            kernel.encode(gpu, pass, self.shape, q, k, v, &self.out)
        }

        fn assert_matches(&self, kernel: &Attention, gpu: &Gpu) {
            // Outputs are convex mixes of values ≤ spread; f32 scores carry ~hd·ulp(|s|),
            // which moves weights by that factor relatively (|s| ≤ spread²·√hd), and the
            // sums over N keys add √N·ulp: 2e-5·spread² relative to the values' scale.
            let spread = self.spread;
            let tol = 2e-5 * spread * spread.max(1.0) * spread.max(1.0);
            assert_close(
                &format!("{:?} d={} {:?} spread {spread}", kernel.variant(), kernel.head_dim(), self.shape),
                &gpu.read::<f32>(&self.out).unwrap(),
                &self.expected,
                tol,
                tol,
            );
        }
    }

    fn check(kernel: &Attention, shape: AttentionShape, spread: f32) {
        let gpu = test_scenes::gpu();
        let case = Case::new(gpu, kernel.head_dim(), shape, spread);
        run(gpu, |pass| case.encode(kernel, gpu, pass).unwrap());
        case.assert_matches(kernel, gpu);
    }

    /// The queries per lane the Subgroups kernel takes on sequences of `tokens`.
    fn lane_queries(tokens: u32) -> u32 {
        subgroup_pipeline(tokens).0
    }

    /// Every variant this device runs (Subgroups on lavapipe, where CI runs).
    fn variants() -> Vec<AttentionVariant> {
        let gpu = test_scenes::gpu();
        let runs = AttentionVariant::running(gpu);
        eprintln!("attention variants tested on {}: {runs:?}", gpu.report.name);
        runs
    }

    /// Frame attention shapes off every block edge: N = 97 and 169 (not multiples of 16,
    /// 64, the 32-key tile or the 8 keys a subgroup loads at once; odd, so the last key
    /// pair has one key; the last 8 keys hold one real key, so a whole quad of four is
    /// past the end; 7 and 11 query blocks of 16, and for Subgroups 5 blocks of 20 and 7
    /// of 28, so subgroup lanes have none), 3 sequences, 2 heads of 32 (the test-sized
    /// model) and of 64 (base).
    #[test]
    fn frame_attention_matches_the_reference_on_awkward_sizes() {
        assert_eq!((lane_queries(97), lane_queries(169)), (20, 28), "both Subgroups pipelines run");
        let gpu = test_scenes::gpu();
        for variant in variants() {
            for head_dim in [32, 64] {
                let kernel = Attention::with_variant(gpu, head_dim, variant).unwrap();
                for tokens in [97, 169] {
                    for spread in [1.0, 4.0] {
                        check(&kernel, AttentionShape { batches: 3, tokens, heads: 2 }, spread);
                    }
                }
                check(&kernel, AttentionShape { batches: 2, tokens: 1, heads: 3 }, 1.0);
            }
        }
    }

    /// Global attention: one sequence of 3 views' tokens (291 = 3·97 and 445, not
    /// multiples of any tile; 2 subgroups per head at 20 and at 28 queries per lane),
    /// more (sequence, head) pairs than one workgroup of 8 subgroups holds (3·4 heads of
    /// 150 and of 169 tokens: 12 subgroups of 160 and of 224 queries; 150 = 18·8 + 6 ends
    /// on a whole pair), and the other head sizes the kernel holds.
    #[test]
    fn global_attention_and_every_head_size_match_the_reference() {
        assert_eq!((lane_queries(291), lane_queries(445)), (20, 28), "both Subgroups pipelines run");
        assert_eq!((lane_queries(150), lane_queries(169)), (20, 28));
        let gpu = test_scenes::gpu();
        for variant in variants() {
            let kernel = Attention::with_variant(gpu, 32, variant).unwrap();
            check(&kernel, AttentionShape { batches: 1, tokens: 291, heads: 2 }, 2.0);
            check(&kernel, AttentionShape { batches: 1, tokens: 445, heads: 2 }, 2.0);
            check(&kernel, AttentionShape { batches: 3, tokens: 150, heads: 4 }, 2.0);
            check(&kernel, AttentionShape { batches: 3, tokens: 169, heads: 4 }, 2.0);
            for head_dim in [16, 48] {
                let kernel = Attention::with_variant(gpu, head_dim, variant).unwrap();
                check(&kernel, AttentionShape { batches: 2, tokens: 45, heads: 3 }, 2.0);
            }
        }
    }

    /// Subgroups copies K and V into one pair of texel textures that later attentions
    /// reuse. In one pass: 45 tokens x 3 heads of 32 (540 texels, one row of 4096) make
    /// them; 3 x 169 tokens x 4 heads (16,224 texels: three whole rows and part of a
    /// fourth) replace them with four-row ones; 2 x 97 x 2 heads reuse those.
    #[test]
    fn subgroups_copy_k_and_v_into_texels_that_later_attentions_reuse() {
        let Some(gpu) = test_scenes::gpu_running(AttentionVariant::Subgroups) else {
            return;
        };
        let kernel = Attention::with_variant(gpu, 32, AttentionVariant::Subgroups).unwrap();
        let shapes = [(1, 45, 3), (3, 169, 4), (2, 97, 2)];
        let cases: Vec<Case> = shapes
            .iter()
            .map(|&(batches, tokens, heads)| {
                Case::new(gpu, 32, AttentionShape { batches, tokens, heads }, 2.0)
            })
            .collect();
        run(gpu, |pass| {
            for case in &cases {
                case.encode(&kernel, gpu, pass).unwrap();
            }
        });
        for case in &cases {
            case.assert_matches(&kernel, gpu);
        }
        let textures = kernel.kv_texels.lock().unwrap();
        let sides: Vec<_> = textures.iter().flatten().map(|t| (t.width, t.height)).collect();
        assert_eq!(sides, [(4096, 4), (4096, 4)]);
    }

    /// A device whose textures are narrower than the texel rows K and V are copied into
    /// refuses the Subgroups attention with both sides, before it dispatches anything.
    #[test]
    fn subgroups_refuse_textures_narrower_than_a_texel_row() {
        let Some(gpu) = test_scenes::gpu_with_texture_side(AttentionVariant::Subgroups, 2048) else {
            return;
        };
        let kernel = Attention::with_variant(&gpu, 32, AttentionVariant::Subgroups).unwrap();
        let case = Case::new(&gpu, 32, AttentionShape { batches: 1, tokens: 9, heads: 1 }, 1.0);
        run(&gpu, |pass| {
            let e = case.encode(&kernel, &gpu, pass).unwrap_err();
            assert!(e.message.contains("4096x1 texels") && e.message.contains("2048 per side"), "{e}");
        });
    }

    /// The base model's sequences take 28 queries per lane (frames of 1564 tokens, with
    /// the encoder's class token 1565, and the global sequences of 8 and 16 views), which
    /// 20 would pad by up to 2% (28: 0.3%); frames of 1369 (518 x 518) and 1600 tokens
    /// (560 x 560), which 28 would pad by 15% and 12%, take 20 (5% and none).
    #[test]
    fn the_subgroup_pipeline_pads_the_least_for_its_speed() {
        for tokens in [1564, 1565, 8 * 1564, 16 * 1564] {
            assert_eq!(lane_queries(tokens), 28, "{tokens} tokens");
        }
        for tokens in [1369, 1600] {
            assert_eq!(lane_queries(tokens), 20, "{tokens} tokens");
        }
    }
}

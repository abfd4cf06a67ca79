//! The Linear layer `Y = X·Wᵀ + b` with fused epilogues (`shaders/matmul.wgsl`).
//!
//! Layouts (row-major f32): `x [M, K]`, `weight [N, K]` (PyTorch `Linear.weight`),
//! `bias [N]`, `gamma [N]`, `y [M, N]`. `K` must be a multiple of 4 (rows are read as
//! vec4); every network shape is. Leading batch dimensions fold into `M`. `x` and `y` may
//! be row ranges of larger tensors ([`RowOffsets`], [`Matmul::encode_at`]): layers whose
//! intermediates would exceed a storage binding run over chunks of rows that way.
//!
//! Three variants compute the same product, picked per adapter by [`MatmulVariant::for_gpu`]:
//! on CPU rasterisers (lavapipe) [`MatmulVariant::Subgroups`] where the device has
//! subgroups of 8 lanes (16x64 blocks per subgroup, rows of X shared by broadcast, X
//! and W fetched as texels), else [`MatmulVariant::Registers`] (32x16 outputs per invocation);
//! on GPUs [`MatmulVariant::Tiled`] (64x64 workgroup tiles staged through workgroup
//! memory). Weights are uploaded in the form the variant reads ([`Matmul::upload_weight`]).
//!
//! [`ShapeError`] and [`seconds_per_run`] serve the attention, normalization and
//! elementwise bindings too.

use crate::{KernelVariants, Shader, Variant};
use bytemuck::{Pod, Zeroable};
use s2smvs_runtime::{Gpu, GpuError, Tensor, Texels};
use std::sync::{Mutex, OnceLock};

// Mirrors of the WGSL constants that shape the dispatch.
const BLOCK_ROWS: u64 = 32;
const BLOCK_COLS: u64 = 16;
const TILE: u64 = 64;
const SUBGROUP_LANES: u64 = 8;
const SUBGROUP_BLOCK_ROWS: u64 = 16;
const SUBGROUP_BLOCK_COLS: u64 = 64;
/// Texels after each row of K/4 in Subgroups' textures of X and W, never read. A lane
/// fetches 8 rows of W (and 2 of X) at each K-quad and each 64-byte line again at the
/// next three; rows of 3 or 12 KB (K = 768 or 3072) put those 8 lines in 4 sets of the
/// L1 data cache, or 1, of its 64, and they evict each other before they are reused.
/// 64 bytes more a row puts consecutive rows in consecutive sets. Measured in one
/// process on a Zen 3 host (ARCHITECTURE.md): the K = 3072 product 30 → 50 GFLOP/s,
/// the K = 768 ones 6–23% faster.
pub(crate) const TEXEL_ROW_PAD: u32 = 4;
/// The Subgroups family's copy of X into texels.
const X_TEXELS: &str = "matmul_x_texels";

const EPILOGUE_BIAS: u32 = 1;
const EPILOGUE_GELU: u32 = 2;
const EPILOGUE_RESIDUAL: u32 = 4;
const EPILOGUE_GAMMA: u32 = 8;

/// The epilogue combinations, each compiled as its own pipeline with matmul.wgsl's
/// `EPILOGUE` set to its bits: lavapipe runs both sides of every branch, so a path
/// compiled in but not taken (GELU, the residual's loads) costs every output its work.
/// Without them a bias-only matmul ran ~20% faster at ViT-B shapes.
const FUSIONS: [u32; 8] = [
    0,
    EPILOGUE_BIAS,
    EPILOGUE_GELU,
    EPILOGUE_BIAS | EPILOGUE_GELU,
    EPILOGUE_RESIDUAL,
    EPILOGUE_BIAS | EPILOGUE_RESIDUAL,
    EPILOGUE_RESIDUAL | EPILOGUE_GAMMA,
    EPILOGUE_BIAS | EPILOGUE_RESIDUAL | EPILOGUE_GAMMA,
];

/// The pipeline constants of each of [`FUSIONS`]: `EPILOGUE` set to its bits (a static,
/// since pipeline constants are borrowed for the program's life).
static FUSION_CONSTANTS: [[(&str, f64); 1]; 8] = {
    let mut constants = [[("EPILOGUE", 0.0)]; 8];
    let mut i = 0;
    while i < FUSIONS.len() {
        constants[i][0].1 = FUSIONS[i] as f64;
        i += 1;
    }
    constants
};

/// Pipeline labels of `entry` for each of [`FUSIONS`], in its order (a test checks that
/// each names its bits): the kernel profile shows them.
macro_rules! fused_labels {
    ($entry:literal) => {
        [
            $entry,
            concat!($entry, " +bias"),
            concat!($entry, " +gelu"),
            concat!($entry, " +bias +gelu"),
            concat!($entry, " +residual"),
            concat!($entry, " +bias +residual"),
            concat!($entry, " +residual ·gamma"),
            concat!($entry, " +bias +residual ·gamma"),
        ]
    };
}

/// A tensor that does not fit the shape a kernel was asked to run with, or a shape the
/// kernel does not support; says which kernel and what.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ShapeError {
    pub kernel: &'static str,
    pub message: String,
}

impl std::fmt::Display for ShapeError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.kernel, self.message)
    }
}

impl std::error::Error for ShapeError {}

/// Fails unless `tensor` holds at least `elements` f32 values.
pub(crate) fn require_elements(
    kernel: &'static str,
    tensor: &Tensor,
    elements: u64,
    what: &str,
) -> Result<(), ShapeError> {
    if tensor.bytes < elements * 4 {
        return Err(ShapeError {
            kernel,
            message: format!(
                "`{}` ({what}) holds {} bytes, the shape needs {}",
                tensor.name,
                tensor.bytes,
                elements * 4
            ),
        });
    }
    Ok(())
}

/// Mean wall seconds of one run of `encode`: `warm_up` first (pipeline compilation on
/// first use: a small instance of the same work suffices), then `repeats` runs of
/// `encode` recorded into one pass and waited for. For the benchmarks (figures printed,
/// never asserted).
pub fn seconds_per_run(
    gpu: &Gpu,
    repeats: u32,
    warm_up: impl FnOnce(&mut wgpu::ComputePass<'_>),
    mut encode: impl FnMut(&mut wgpu::ComputePass<'_>),
) -> Result<f64, GpuError> {
    let mut schedule = s2smvs_runtime::Schedule::new(gpu, true);
    schedule.stage("warm-up", |pass| {
        warm_up(pass);
        Ok::<_, GpuError>(())
    })?;
    let start = std::time::Instant::now();
    schedule.stage("timed", |pass| {
        for _ in 0..repeats {
            encode(pass);
        }
        Ok::<_, GpuError>(())
    })?;
    Ok(start.elapsed().as_secs_f64() / repeats.max(1) as f64)
}

/// Which implementation of the product runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MatmulVariant {
    /// One invocation per 32x16 block of `Y`, accumulated in registers from vec4 loads:
    /// on CPU rasterisers every storage load is a scalar loop over the SIMD lanes, so
    /// reuse per loaded value is what counts, and workgroup memory would not save loads.
    Registers,
    /// 64x64 tiles per 16x16-thread workgroup, `K` staged through workgroup memory.
    Tiled,
    /// One 16x64 block per subgroup of 8 lanes (CPU rasterisers with subgroups): each
    /// lane loads 2 of the block's rows of `X` and broadcasts them to the others, so
    /// each row is loaded once per subgroup rather than once per lane.
    Subgroups,
}

impl KernelVariants for MatmulVariant {
    const ALL: [MatmulVariant; 3] =
        [MatmulVariant::Registers, MatmulVariant::Tiled, MatmulVariant::Subgroups];
    const CPU: Self = MatmulVariant::Registers;
    const GPU: Self = MatmulVariant::Tiled;
    const SUBGROUPS: Self = MatmulVariant::Subgroups;

    fn file(self) -> &'static str {
        match self {
            MatmulVariant::Registers | MatmulVariant::Tiled => "matmul.wgsl",
            MatmulVariant::Subgroups => "matmul_subgroups.wgsl",
        }
    }

    fn entry(self) -> &'static str {
        match self {
            MatmulVariant::Registers => "matmul_registers",
            MatmulVariant::Tiled => "matmul_tiled",
            MatmulVariant::Subgroups => "matmul_subgroups",
        }
    }
}

impl MatmulVariant {
    /// The variant's pipeline labels, one per epilogue of [`FUSIONS`].
    fn labels(self) -> [&'static str; 8] {
        match self {
            MatmulVariant::Registers => fused_labels!("matmul_registers"),
            MatmulVariant::Tiled => fused_labels!("matmul_tiled"),
            MatmulVariant::Subgroups => fused_labels!("matmul_subgroups"),
        }
    }

    /// The variant's kernel compiled once per epilogue combination.
    fn compile(self, gpu: &Gpu) -> Result<Shader, GpuError> {
        let entry = self.entry();
        let variants: Vec<Variant> = self
            .labels()
            .into_iter()
            .zip(&FUSION_CONSTANTS)
            .map(|(label, constants)| Variant { label, entry, constants: constants.to_vec() })
            .chain((self == MatmulVariant::Subgroups).then_some(Variant {
                label: X_TEXELS,
                entry: X_TEXELS,
                constants: Vec::new(),
            }))
            .collect();
        Shader::with_variants(gpu, self.file(), &variants)
    }
}

/// A Linear weight `[N, K]` in the form a variant reads.
pub enum MatmulWeight {
    /// Row-major storage: what Registers and Tiled read (and Subgroups, through the
    /// Registers kernel, where the weight cannot be a texture).
    Buffer(Tensor),
    /// N rows of K/4 rgba32float texels: what Subgroups reads.
    Texels(Texels),
}

impl MatmulWeight {
    pub fn name(&self) -> &str {
        match self {
            MatmulWeight::Buffer(t) => &t.name,
            MatmulWeight::Texels(t) => &t.name,
        }
    }
}

/// `M x K` times `(N x K)ᵀ`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MatmulShape {
    pub rows: u32,
    pub inner: u32,
    pub cols: u32,
}

impl MatmulShape {
    /// Multiply-adds times two.
    pub fn flops(&self) -> f64 {
        2.0 * self.rows as f64 * self.inner as f64 * self.cols as f64
    }
}

/// The first row of `x` read and of `y` written: the product runs on `x[x.., :]` into
/// `y[y.., :]` of tensors that hold more rows than the shape's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RowOffsets {
    pub x: u32,
    pub y: u32,
}

/// What happens to each product `v = (X·Wᵀ)[m, n] + b[n]` before it is stored.
#[derive(Clone, Copy)]
pub enum Epilogue<'a> {
    /// `y = v`.
    Store,
    /// `y = gelu(v)` (exact erf form).
    Gelu,
    /// `y ← y + gamma[n]·v` in place: `y` holds the residual on entry (LayerScale when
    /// `gamma` is given, a plain residual add without it).
    Residual { gamma: Option<&'a Tensor> },
}

/// The WGSL `Params` of matmul.wgsl.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
struct MatmulParams {
    rows: u32,
    inner: u32,
    cols: u32,
    x_row: u32,
    y_row: u32,
    _pad: [u32; 3],
}

pub struct Matmul {
    shader: Shader,
    /// Subgroups only: the Registers kernel, for weights that cannot be texels, compiled
    /// by [`Matmul::upload_weight`] when it first keeps a weight in storage (never at
    /// the network's shapes; a cold lavapipe compile of a matmul kernel takes seconds).
    fallback: OnceLock<Shader>,
    variant: MatmulVariant,
    /// Bound in place of an absent bias or gamma (never read).
    unused: Tensor,
    /// Subgroups only: the textures X is copied into, one per width (K/4), as tall as
    /// the most rows a product has copied yet. Reused by every product of that width:
    /// the device runs a pass's copies and products in order.
    x_texels: Mutex<Vec<Texels>>,
}

impl Matmul {
    /// The variant that suits the adapter.
    pub fn new(gpu: &Gpu) -> Result<Self, GpuError> {
        Self::with_variant(gpu, MatmulVariant::for_gpu(gpu))
    }

    /// A given variant, whatever the adapter's profile (tests force each); Subgroups is
    /// refused (`GpuError::Unsupported`) where [`MatmulVariant::runs_on`] says no.
    pub fn with_variant(gpu: &Gpu, variant: MatmulVariant) -> Result<Self, GpuError> {
        Ok(Matmul {
            shader: variant.compile(gpu)?,
            fallback: OnceLock::new(),
            variant,
            unused: gpu.zeros("matmul unused", 16)?,
            x_texels: Mutex::new(Vec::new()),
        })
    }

    pub fn variant(&self) -> MatmulVariant {
        self.variant
    }

    /// The weight `[rows = N, inner = K]` (row-major `data`) in the form this variant
    /// reads: texels for Subgroups where K is a multiple of 4 and the texture fits the
    /// device, storage otherwise (for Subgroups, run by its Registers fallback).
    pub fn upload_weight(
        &self,
        gpu: &Gpu,
        name: &str,
        data: &[f32],
        rows: u32,
        inner: u32,
    ) -> Result<MatmulWeight, GpuError> {
        assert_eq!(data.len() as u64, rows as u64 * inner as u64, "{name}: weight [{rows}, {inner}]");
        let subgroups = self.variant == MatmulVariant::Subgroups;
        if subgroups && inner.is_multiple_of(4) && gpu.texels_fit(inner / 4 + TEXEL_ROW_PAD, rows) {
            return Ok(MatmulWeight::Texels(upload_padded_texels(gpu, name, data, inner / 4, rows)?));
        }
        if subgroups && self.fallback.get().is_none() {
            // Set at most once: `&self` may be shared, and a racing compile is only waste.
            let _ = self.fallback.set(MatmulVariant::Registers.compile(gpu)?);
        }
        Ok(MatmulWeight::Buffer(gpu.upload(name, data)?))
    }

    /// GFLOP/s of `shape` with a bias and `epilogue` (zero inputs; the arithmetic does
    /// not depend on the values), averaged over `repeats` runs.
    pub fn benchmark(
        &self,
        gpu: &Gpu,
        shape: MatmulShape,
        epilogue: Epilogue<'_>,
        repeats: u32,
    ) -> Result<f64, GpuError> {
        let (m, k, n) = (shape.rows as u64, shape.inner as u64, shape.cols as u64);
        let x = gpu.zeros("bench x", m * k * 4)?;
        let w =
            self.upload_weight(gpu, "bench weight", &vec![0.0; (n * k) as usize], shape.cols, shape.inner)?;
        let b = gpu.zeros("bench bias", n * 4)?;
        let y = gpu.zeros("bench y", m * n * 4)?;
        let run = |pass: &mut wgpu::ComputePass<'_>| {
            self.encode(gpu, pass, shape, &x, &w, Some(&b), epilogue, &y).expect("benchmark shape fits");
        };
        let seconds = seconds_per_run(gpu, repeats, run, run)?;
        Ok(shape.flops() / seconds / 1e9)
    }

    /// `y [M, N] = epilogue(x [M, K] · weight [N, K]ᵀ + bias)`.
    #[allow(clippy::too_many_arguments)]
    pub fn encode(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        shape: MatmulShape,
        x: &Tensor,
        weight: &MatmulWeight,
        bias: Option<&Tensor>,
        epilogue: Epilogue<'_>,
        y: &Tensor,
    ) -> Result<(), ShapeError> {
        self.encode_at(gpu, pass, shape, RowOffsets::default(), x, weight, bias, epilogue, y)
    }

    /// The same on rows `offsets.x ..` of `x` into rows `offsets.y ..` of `y`.
    #[allow(clippy::too_many_arguments)]
    pub fn encode_at(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        shape: MatmulShape,
        offsets: RowOffsets,
        x: &Tensor,
        weight: &MatmulWeight,
        bias: Option<&Tensor>,
        epilogue: Epilogue<'_>,
        y: &Tensor,
    ) -> Result<(), ShapeError> {
        let product = Product { cols: shape.cols, weight, bias, epilogue, y };
        self.encode_products(gpu, pass, shape.rows, shape.inner, offsets, x, &[product])
    }

    /// Several products of the same rows of `x` (`rows` of `inner` from row `offsets.x`),
    /// each into rows `offsets.y ..` of its own `y`: the q, k and v Linear layers of an
    /// attention. Subgroups copies those rows of X into texels once for all of them.
    #[allow(clippy::too_many_arguments)]
    pub fn encode_products(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        rows: u32,
        inner: u32,
        offsets: RowOffsets,
        x: &Tensor,
        products: &[Product<'_>],
    ) -> Result<(), ShapeError> {
        let shared = SharedX { x, rows, inner, offsets };
        // Every product is checked before any is dispatched.
        let plans = products.iter().map(|p| self.plan(gpu, &shared, p)).collect::<Result<Vec<_>, _>>()?;
        let plans: Vec<Plan<'_>> = plans.into_iter().flatten().collect();
        let (texel_plans, other_plans): (Vec<_>, Vec<_>) =
            plans.iter().partition(|p| p.kernel == MatmulVariant::Subgroups);
        if !texel_plans.is_empty() {
            // X goes into texels at most a texture's height of rows at a time.
            let side = gpu.report.max_texture_side;
            let mut textures = self.x_texels.lock().unwrap_or_else(|e| e.into_inner());
            for first in (0..rows).step_by(side as usize) {
                let chunk = side.min(rows - first);
                let texels = x_texels(gpu, &mut textures, inner / 4 + TEXEL_ROW_PAD, chunk)?;
                let copy = MatmulParams {
                    rows: chunk,
                    inner,
                    cols: 0,
                    x_row: offsets.x + first,
                    y_row: 0,
                    _pad: [0; 3],
                };
                let copy = gpu.uniform("matmul x texels", &copy);
                let copy_bindings = [(0, copy.as_entire_binding()), (1, x.binding()), (8, texels.binding())];
                self.shader.dispatch(gpu, pass, X_TEXELS, &copy_bindings, chunk as u64);
                for plan in &texel_plans {
                    let MatmulWeight::Texels(w) = plan.product.weight else {
                        unreachable!("Subgroups is planned for texel weights only")
                    };
                    let cols = plan.product.cols;
                    let p = MatmulParams {
                        rows: chunk,
                        inner,
                        cols,
                        x_row: 0,
                        y_row: offsets.y + first,
                        _pad: [0; 3],
                    };
                    let params = gpu.uniform("matmul", &p);
                    let bindings = [
                        (0, params.as_entire_binding()),
                        (7, texels.binding()),
                        (6, w.binding()),
                        (3, plan.bias.clone()),
                        (4, plan.gamma.clone()),
                        (5, plan.product.y.binding()),
                    ];
                    let blocks = (chunk as u64).div_ceil(SUBGROUP_BLOCK_ROWS)
                        * (cols as u64).div_ceil(SUBGROUP_BLOCK_COLS);
                    self.shader.dispatch(gpu, pass, plan.entry, &bindings, blocks * SUBGROUP_LANES);
                }
            }
        }
        for plan in other_plans {
            self.dispatch_storage(gpu, pass, &shared, plan)?;
        }
        Ok(())
    }

    /// Checks one product of [`Matmul::encode_products`] and picks its kernel and
    /// pipeline; None where it has no output.
    fn plan<'p>(
        &'p self,
        gpu: &Gpu,
        shared: &SharedX<'_>,
        product: &'p Product<'p>,
    ) -> Result<Option<Plan<'p>>, ShapeError> {
        let SharedX { x, rows, inner, offsets } = *shared;
        let cols = product.cols;
        if !inner.is_multiple_of(4) {
            return Err(ShapeError {
                kernel: "matmul",
                message: format!("inner dimension K = {inner} is not a multiple of 4"),
            });
        }
        let (m, k, n) = (rows as u64, inner as u64, cols as u64);
        let Product { cols: _, weight, bias, epilogue, y } = *product;
        require_elements("matmul", x, (offsets.x as u64 + m) * k, "x [M, K] from its row offset")?;
        // The kernel that runs: Subgroups reads texel weights, and runs its Registers
        // fallback on storage ones.
        let kernel = match (self.variant, weight) {
            (MatmulVariant::Subgroups, MatmulWeight::Texels(t)) => {
                let width = inner / 4 + TEXEL_ROW_PAD;
                if (t.width, t.height) != (width, cols) {
                    return Err(ShapeError {
                        kernel: "matmul",
                        message: format!(
                            "`{}` holds {}x{} texels, the shape needs {width}x{cols} (K/4 and {TEXEL_ROW_PAD} of padding)",
                            t.name, t.width, t.height
                        ),
                    });
                }
                MatmulVariant::Subgroups
            }
            (variant, MatmulWeight::Buffer(w)) => {
                require_elements("matmul", w, n * k, "weight [N, K]")?;
                match variant {
                    MatmulVariant::Subgroups => MatmulVariant::Registers,
                    other => other,
                }
            }
            (variant, MatmulWeight::Texels(t)) => {
                return Err(ShapeError {
                    kernel: "matmul",
                    message: format!(
                        "`{}` is texels, which only the Subgroups variant reads, not {variant:?}",
                        t.name
                    ),
                })
            }
        };
        require_elements("matmul", y, (offsets.y as u64 + m) * n, "y [M, N] from its row offset")?;
        if let Some(b) = bias {
            require_elements("matmul", b, n, "bias [N]")?;
        }
        let mut flags = if bias.is_some() { EPILOGUE_BIAS } else { 0 };
        let mut gamma = None;
        match epilogue {
            Epilogue::Store => {}
            Epilogue::Gelu => flags |= EPILOGUE_GELU,
            Epilogue::Residual { gamma: g } => {
                flags |= EPILOGUE_RESIDUAL;
                if let Some(g) = g {
                    require_elements("matmul", g, n, "gamma [N]")?;
                    flags |= EPILOGUE_GAMMA;
                    gamma = Some(g);
                }
            }
        }
        if m == 0 || n == 0 {
            return Ok(None);
        }
        let tiles = [n.div_ceil(TILE), m.div_ceil(TILE)];
        let limit = gpu.report.max_workgroups_per_dimension as u64;
        if kernel == MatmulVariant::Tiled && tiles.iter().any(|t| *t > limit) {
            return Err(ShapeError {
                kernel: "matmul",
                message: format!("tiles {tiles:?} exceed {limit} per dimension"),
            });
        }
        let bias = bias.unwrap_or(&self.unused).binding();
        let gamma = gamma.unwrap_or(&self.unused).binding();
        let fusion =
            FUSIONS.iter().position(|f| *f == flags).expect("every epilogue combination is compiled");
        Ok(Some(Plan { product, kernel, entry: kernel.labels()[fusion], bias, gamma }))
    }

    /// A planned product whose X is read from its storage buffer (Registers, Tiled).
    fn dispatch_storage(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        shared: &SharedX<'_>,
        plan: &Plan<'_>,
    ) -> Result<(), ShapeError> {
        let SharedX { x, rows, inner, offsets } = *shared;
        let cols = plan.product.cols;
        let (m, n) = (rows as u64, cols as u64);
        let p = MatmulParams { rows, inner, cols, x_row: offsets.x, y_row: offsets.y, _pad: [0; 3] };
        let params = gpu.uniform("matmul", &p);
        let weight_binding = match plan.product.weight {
            MatmulWeight::Buffer(w) => (2, w.binding()),
            MatmulWeight::Texels(t) => (6, t.binding()),
        };
        let bindings = [
            (0, params.as_entire_binding()),
            (1, x.binding()),
            weight_binding,
            (3, plan.bias.clone()),
            (4, plan.gamma.clone()),
            (5, plan.product.y.binding()),
        ];
        let entry = plan.entry;
        match plan.kernel {
            MatmulVariant::Registers => {
                let shader = match self.variant {
                    MatmulVariant::Subgroups => self.fallback.get().ok_or_else(|| ShapeError {
                        kernel: "matmul",
                        message: format!(
                            "`{}` is a storage weight for the Subgroups variant: upload it with Matmul::upload_weight",
                            plan.product.weight.name()
                        ),
                    })?,
                    _ => &self.shader,
                };
                let blocks = m.div_ceil(BLOCK_ROWS) * n.div_ceil(BLOCK_COLS);
                shader.dispatch(gpu, pass, entry, &bindings, blocks);
            }
            MatmulVariant::Tiled => {
                let groups = [n.div_ceil(TILE) as u32, m.div_ceil(TILE) as u32, 1];
                self.shader.dispatch_workgroups(gpu, pass, entry, &bindings, groups);
            }
            MatmulVariant::Subgroups => unreachable!("dispatched from texels"),
        }
        Ok(())
    }
}

/// One product of [`Matmul::encode_products`]: `y [M, cols] = epilogue(x · weightᵀ +
/// bias)`.
#[derive(Clone, Copy)]
pub struct Product<'a> {
    pub cols: u32,
    pub weight: &'a MatmulWeight,
    pub bias: Option<&'a Tensor>,
    pub epilogue: Epilogue<'a>,
    pub y: &'a Tensor,
}

/// The rows of X that the products of [`Matmul::encode_products`] share.
#[derive(Clone, Copy)]
struct SharedX<'a> {
    x: &'a Tensor,
    rows: u32,
    inner: u32,
    offsets: RowOffsets,
}

/// A checked product: the kernel and pipeline that run it and what fills its bias and
/// gamma bindings.
struct Plan<'p> {
    product: &'p Product<'p>,
    kernel: MatmulVariant,
    entry: &'static str,
    bias: wgpu::BindingResource<'p>,
    gamma: wgpu::BindingResource<'p>,
}

/// `rows` rows of `width` texels (row-major `data`, 4 f32 a texel) as a texture whose
/// rows are [`TEXEL_ROW_PAD`] texels wider, zeros there: how the subgroup kernels read
/// their weights.
pub(crate) fn upload_padded_texels(
    gpu: &Gpu,
    name: &str,
    data: &[f32],
    width: u32,
    rows: u32,
) -> Result<Texels, GpuError> {
    let padded_width = width + TEXEL_ROW_PAD;
    let mut padded = Vec::with_capacity(4 * padded_width as usize * rows as usize);
    for row in data.chunks_exact(4 * width as usize) {
        padded.extend_from_slice(row);
        padded.extend_from_slice(&[0.0; 4 * TEXEL_ROW_PAD as usize]);
    }
    gpu.upload_texels(name, &padded, padded_width, rows)
}

/// The texture of `textures` of `width` texels, made (or replaced by one of `rows` rows)
/// where there is none yet that holds `rows` rows.
fn x_texels<'t>(
    gpu: &Gpu,
    textures: &'t mut Vec<Texels>,
    width: u32,
    rows: u32,
) -> Result<&'t Texels, ShapeError> {
    let found = textures.iter().position(|t| t.width == width);
    if let Some(i) = found.filter(|&i| textures[i].height >= rows) {
        return Ok(&textures[i]);
    }
    let texels = gpu
        .storage_texels("matmul x texels", width, rows)
        .map_err(|e| ShapeError { kernel: "matmul", message: format!("X as texels: {e}") })?;
    let i = found.unwrap_or(textures.len());
    if i == textures.len() {
        textures.push(texels);
    } else {
        textures[i] = texels;
    }
    Ok(&textures[i])
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::test_scenes::{self, assert_close, run};
    use s2smvs_network::HostTensor;
    use s2smvs_reference::network::{gelu_erf, linear};

    /// Deterministic values in [-1, 1) without structure that could hide index errors.
    pub(crate) fn values(n: usize, seed: u32) -> Vec<f32> {
        (0..n as u32)
            .map(|i| {
                let h = (i.wrapping_add(seed.wrapping_mul(0x9e37_79b9))).wrapping_mul(0x85eb_ca6b) ^ (i >> 7);
                (h.wrapping_mul(0xc2b2_ae35) >> 8) as f32 / (1u32 << 23) as f32 - 1.0
            })
            .collect()
    }

    struct Case {
        shape: MatmulShape,
        x: Vec<f32>,
        weight: Vec<f32>,
        bias: Vec<f32>,
        gamma: Vec<f32>,
        residual: Vec<f32>,
    }

    impl Case {
        fn new(rows: u32, inner: u32, cols: u32) -> Case {
            let (m, k, n) = (rows as usize, inner as usize, cols as usize);
            Case {
                shape: MatmulShape { rows, inner, cols },
                x: values(m * k, 1),
                weight: values(n * k, 2),
                bias: values(n, 3),
                gamma: values(n, 4),
                residual: values(m * n, 5),
            }
        }

        /// The reference `x·Wᵀ + b` (f64 accumulation).
        fn product(&self) -> Vec<f32> {
            self.product_with(true)
        }

        /// The reference `x·Wᵀ`, plus `b` where `bias`.
        fn product_with(&self, bias: bool) -> Vec<f32> {
            let MatmulShape { rows, inner, cols } = self.shape;
            let x = HostTensor::new([rows as usize, inner as usize], self.x.clone());
            let w = HostTensor::new([cols as usize, inner as usize], self.weight.clone());
            let b = HostTensor::new([cols as usize], self.bias.clone());
            linear(&x, &w, bias.then_some(&b)).data
        }
    }

    /// The case's weight as `kernel` reads it; Subgroups must get texels (else its
    /// tests would only run the storage fallback).
    fn weight(kernel: &Matmul, case: &Case) -> MatmulWeight {
        let MatmulShape { inner, cols, .. } = case.shape;
        let w = kernel.upload_weight(test_scenes::gpu(), "weight", &case.weight, cols, inner).unwrap();
        let texels = matches!(w, MatmulWeight::Texels(_));
        assert_eq!(
            texels,
            kernel.variant() == MatmulVariant::Subgroups,
            "{:?} weight form",
            kernel.variant()
        );
        w
    }

    /// Runs `case` with `epilogue` on `kernel`, with the case's bias where `bias`; `y`
    /// starts as the case's residual.
    fn run_case(kernel: &Matmul, case: &Case, bias: bool, epilogue: &str) -> Vec<f32> {
        run_with_weight(kernel, case, bias, epilogue, &weight(kernel, case))
    }

    fn run_with_weight(
        kernel: &Matmul,
        case: &Case,
        bias: bool,
        epilogue: &str,
        w: &MatmulWeight,
    ) -> Vec<f32> {
        let gpu = test_scenes::gpu();
        let x = gpu.upload("x", &case.x).unwrap();
        let b = gpu.upload("bias", &case.bias).unwrap();
        let g = gpu.upload("gamma", &case.gamma).unwrap();
        let y = gpu.upload("y", &case.residual).unwrap();
        let epilogue = match epilogue {
            "store" => Epilogue::Store,
            "gelu" => Epilogue::Gelu,
            "residual" => Epilogue::Residual { gamma: None },
            _ => Epilogue::Residual { gamma: Some(&g) },
        };
        let b = bias.then_some(&b);
        run(gpu, |pass| kernel.encode(gpu, pass, case.shape, &x, w, b, epilogue, &y).unwrap());
        gpu.read::<f32>(&y).unwrap()
    }

    /// Every variant this device runs (Subgroups on lavapipe, where CI runs).
    fn kernels() -> Vec<Matmul> {
        let gpu = test_scenes::gpu();
        let runs = MatmulVariant::running(gpu);
        eprintln!("matmul variants tested on {}: {runs:?}", gpu.report.name);
        runs.into_iter().map(|v| Matmul::with_variant(gpu, v).unwrap()).collect()
    }

    /// Each pipeline's label names the epilogue its constants compile: the profile's
    /// rows are read by these names.
    #[test]
    fn fusion_labels_name_their_epilogue_bits() {
        let named = [
            (EPILOGUE_BIAS, "+bias"),
            (EPILOGUE_GELU, "+gelu"),
            (EPILOGUE_RESIDUAL, "+residual"),
            (EPILOGUE_GAMMA, "·gamma"),
        ];
        for variant in MatmulVariant::ALL {
            for (i, label) in variant.labels().into_iter().enumerate() {
                assert!(label.starts_with(variant.entry()), "{label}");
                assert_eq!(FUSION_CONSTANTS[i][0].1, FUSIONS[i] as f64, "{label}");
                for (bit, name) in named {
                    assert_eq!(label.contains(name), FUSIONS[i] & bit != 0, "{label}: {name}");
                }
            }
        }
    }

    /// Sizes that cross every block, tile and workgroup edge of every variant (M = 77 is
    /// not a multiple of the 32 block rows, the 64 tile rows or the 16 subgroup-block
    /// rows, N = 130 not of 16 or 64, so some subgroup lanes hold only columns past the
    /// end, K = 68 not of the 16-deep K stage), a single output, and more blocks than one
    /// workgroup covers (290x65: 100 register blocks, 38 subgroup blocks of 8 lanes).
    #[test]
    fn every_epilogue_matches_the_reference_on_awkward_sizes() {
        for kernel in kernels() {
            for (m, k, n) in [(77, 68, 130), (1, 4, 1), (290, 36, 65)] {
                let case = Case::new(m, k, n);
                // Each (bias, epilogue) pair is a pipeline of its own.
                for bias in [true, false] {
                    let product = case.product_with(bias);
                    // f32 accumulation over K terms of |x·w| ≤ 1 against an f64 reference:
                    // the error grows like √K·ulp of the partial sums (≤ K), so
                    // 2e-5·√K·max(1, |y|) covers K = 68 with a wide margin while an index
                    // error (O(1)) fails.
                    let tol = 2e-5 * (k as f32).sqrt();
                    let what = |e: &str| format!("{:?} {m}x{k}x{n} bias {bias} {e}", kernel.variant());
                    let got = |e: &str| run_case(&kernel, &case, bias, e);
                    assert_close(&what("store"), &got("store"), &product, tol, tol);
                    let gelu: Vec<f32> = product.iter().map(|v| gelu_erf(*v)).collect();
                    // GELU is 1-Lipschitz up to 1.13, and its approximation adds < 4e-7.
                    assert_close(&what("gelu"), &got("gelu"), &gelu, tol, tol);
                    let plain: Vec<f32> = case.residual.iter().zip(&product).map(|(r, v)| r + v).collect();
                    assert_close(&what("residual"), &got("residual"), &plain, tol, tol);
                    let n = n as usize;
                    let scaled: Vec<f32> =
                        (0..plain.len()).map(|i| case.residual[i] + case.gamma[i % n] * product[i]).collect();
                    assert_close(&what("layer scale"), &got("gamma"), &scaled, tol, tol);
                }
            }
        }
    }

    /// A row range of larger tensors (the chunked MLP): rows 37.. of a 3-row-longer x
    /// (not a multiple of the 32 block rows or 64 tile rows) into rows 5.. of a y whose
    /// other rows must stay as they were, with the residual epilogue reading the range.
    #[test]
    fn row_offsets_read_and_write_only_their_range() {
        let gpu = test_scenes::gpu();
        let (m, k, n, skip_x, skip_y) = (70usize, 36usize, 65usize, 37usize, 5usize);
        let case = Case::new(m as u32, k as u32, n as u32);
        let mut x = values(skip_x * k, 6);
        x.extend(&case.x);
        let before = values((skip_y + m + 3) * n, 7);
        let mut expected = before.clone();
        for (i, v) in case.product().iter().enumerate() {
            expected[skip_y * n + i] += case.gamma[i % n] * v;
        }
        for kernel in kernels() {
            let xt = gpu.upload("x", &x).unwrap();
            let w = weight(&kernel, &case);
            let b = gpu.upload("bias", &case.bias).unwrap();
            let g = gpu.upload("gamma", &case.gamma).unwrap();
            let y = gpu.upload("y", &before).unwrap();
            let offsets = RowOffsets { x: skip_x as u32, y: skip_y as u32 };
            let epilogue = Epilogue::Residual { gamma: Some(&g) };
            run(gpu, |pass| {
                kernel.encode_at(gpu, pass, case.shape, offsets, &xt, &w, Some(&b), epilogue, &y).unwrap()
            });
            // As every_epilogue_matches_the_reference_on_awkward_sizes (K = 36). Rows outside
            // the range must come back as they were: a stray write there is off by O(1).
            let tol = 2e-5 * (k as f32).sqrt();
            let what = format!("{:?} rows {skip_x}.. into {skip_y}..", kernel.variant());
            assert_close(&what, &gpu.read::<f32>(&y).unwrap(), &expected, tol, tol);
        }
    }

    /// Subgroups copies X into texels a texture's height of rows at a time, into one
    /// texture per width that later products reuse. With a texture side of 64, in one
    /// pass: a 40-row product from row 37 of a taller x makes a 40-row texture; a 150-row
    /// product replaces it with a 64-row one and copies three chunks (64, 64, 22 rows:
    /// each chunk's input and output rows offset right); a 90-row one reuses it.
    #[test]
    fn subgroups_copy_x_into_texels_a_texture_height_at_a_time() {
        let Some(gpu) = test_scenes::gpu_with_texture_side(MatmulVariant::Subgroups, 64) else {
            return;
        };
        let gpu = &gpu;
        let kernel = Matmul::with_variant(gpu, MatmulVariant::Subgroups).unwrap();
        let (k, n, skip) = (36, 20, 37);
        let cases = [Case::new(40, k, n), Case::new(150, k, n), Case::new(90, k, n)];
        let offsets = [RowOffsets { x: skip, y: 0 }, RowOffsets::default(), RowOffsets::default()];
        let tensors: Vec<_> = cases
            .iter()
            .zip(offsets)
            .map(|(case, at)| {
                let mut x = values(at.x as usize * k as usize, 8);
                x.extend(&case.x);
                let w = kernel.upload_weight(gpu, "weight", &case.weight, n, k).unwrap();
                assert!(matches!(w, MatmulWeight::Texels(_)), "{n}x{k} fits a side of 64");
                let b = gpu.upload("bias", &case.bias).unwrap();
                let y = gpu.zeros("y", 4 * case.product().len() as u64).unwrap();
                (gpu.upload("x", &x).unwrap(), w, b, y)
            })
            .collect();
        run(gpu, |pass| {
            for ((case, at), (x, w, b, y)) in cases.iter().zip(offsets).zip(&tensors) {
                kernel.encode_at(gpu, pass, case.shape, at, x, w, Some(b), Epilogue::Store, y).unwrap();
            }
        });
        // As every_epilogue_matches_the_reference_on_awkward_sizes (K = 36).
        let tol = 2e-5 * (k as f32).sqrt();
        for (case, (_, _, _, y)) in cases.iter().zip(&tensors) {
            let what = format!("{} rows", case.shape.rows);
            assert_close(&what, &gpu.read::<f32>(y).unwrap(), &case.product(), tol, tol);
        }
        let textures = kernel.x_texels.lock().unwrap();
        assert_eq!(
            textures.iter().map(|t| (t.width, t.height)).collect::<Vec<_>>(),
            [(9 + TEXEL_ROW_PAD, 64)]
        );
    }

    /// Three products of the same 150 rows of x (from row 37) with their own widths,
    /// biases and outputs, as the q, k and v layers run: on every variant, and on
    /// Subgroups with a texture side of 64, where each of the three 64-, 64- and 22-row
    /// chunks of X is copied into texels once and feeds all three products.
    #[test]
    fn products_on_a_shared_x_match_the_reference() {
        let (m, k, skip) = (150, 36, 37);
        let cases = [Case::new(m, k, 20), Case::new(m, k, 40), Case::new(m, k, 8)];
        let check = |gpu: &Gpu, kernel: &Matmul| {
            let mut x = values(skip as usize * k as usize, 8);
            x.extend(&cases[0].x);
            let x = gpu.upload("x", &x).unwrap();
            let tensors: Vec<_> = cases
                .iter()
                .map(|case| {
                    let MatmulShape { inner, cols, .. } = case.shape;
                    let w = kernel.upload_weight(gpu, "weight", &case.weight, cols, inner).unwrap();
                    let b = gpu.upload("bias", &case.bias).unwrap();
                    (w, b, gpu.zeros("y", 4 * case.product().len() as u64).unwrap())
                })
                .collect();
            let products: Vec<Product<'_>> = cases
                .iter()
                .zip(&tensors)
                .map(|(case, (w, b, y))| Product {
                    cols: case.shape.cols,
                    weight: w,
                    bias: Some(b),
                    epilogue: Epilogue::Store,
                    y,
                })
                .collect();
            let at = RowOffsets { x: skip, y: 0 };
            run(gpu, |pass| kernel.encode_products(gpu, pass, m, k, at, &x, &products).unwrap());
            // As every_epilogue_matches_the_reference_on_awkward_sizes (K = 36).
            let tol = 2e-5 * (k as f32).sqrt();
            for (case, (_, _, y)) in cases.iter().zip(&tensors) {
                let what = format!(
                    "{:?} N = {} (texture side {})",
                    kernel.variant(),
                    case.shape.cols,
                    gpu.report.max_texture_side
                );
                assert_close(&what, &gpu.read::<f32>(y).unwrap(), &case.product(), tol, tol);
            }
        };
        for kernel in kernels() {
            check(test_scenes::gpu(), &kernel);
        }
        let Some(gpu) = test_scenes::gpu_with_texture_side(MatmulVariant::Subgroups, 64) else {
            return;
        };
        let kernel = Matmul::with_variant(&gpu, MatmulVariant::Subgroups).unwrap();
        let counted = gpu.start_kernel_profile().is_ok();
        check(&gpu, &kernel);
        let textures = kernel.x_texels.lock().unwrap();
        assert_eq!(
            textures.iter().map(|t| (t.width, t.height)).collect::<Vec<_>>(),
            [(9 + TEXEL_ROW_PAD, 64)]
        );
        if !counted {
            eprintln!("no timestamps inside passes on {}: dispatches not counted", gpu.report.name);
            return;
        }
        let (profile, _) = gpu.take_kernel_profile();
        let dispatches = |pipeline: &str| {
            profile.iter().filter(|t| t.pipeline == pipeline).map(|t| t.dispatches).sum::<u64>()
        };
        assert_eq!(dispatches(X_TEXELS), 3, "one copy per chunk: {profile:?}");
        assert_eq!(dispatches("matmul_subgroups +bias"), 9, "three products per chunk: {profile:?}");
    }

    /// A weight with more rows (N) than the device's texture side stays in storage, and
    /// Subgroups runs its Registers fallback on it, with the same results.
    #[test]
    fn subgroups_on_a_weight_taller_than_a_texture_runs_the_registers_kernel() {
        let Some(gpu) = test_scenes::gpu_running(MatmulVariant::Subgroups) else {
            return;
        };
        let kernel = Matmul::with_variant(gpu, MatmulVariant::Subgroups).unwrap();
        let case = Case::new(5, 4, gpu.report.max_texture_side + 1);
        let MatmulShape { inner, cols, .. } = case.shape;
        let w = kernel.upload_weight(gpu, "tall weight", &case.weight, cols, inner).unwrap();
        assert!(matches!(w, MatmulWeight::Buffer(_)), "{cols} rows cannot be texels");
        let tol = 2e-5 * 4f32.sqrt();
        let got = run_with_weight(&kernel, &case, true, "store", &w);
        assert_close("Subgroups on storage weights", &got, &case.product(), tol, tol);
    }

    #[test]
    fn shapes_that_do_not_fit_are_refused_with_the_reason() {
        let gpu = test_scenes::gpu();
        let side = gpu.report.max_texture_side;
        let wide = gpu.upload_texels("too wide", &vec![0.0; 4 * (side as usize + 1)], side + 1, 1);
        assert!(matches!(wide, Err(GpuError::TensorTooLarge { .. })), "texels wider than {side}");
        if MatmulVariant::Subgroups.runs_on(gpu) {
            // Texels of another shape than the product's.
            let kernel = Matmul::with_variant(gpu, MatmulVariant::Subgroups).unwrap();
            let w = kernel.upload_weight(gpu, "weight", &[0.0; 6 * 8], 6, 8).unwrap();
            let x = gpu.zeros("x", 4 * 6 * 12).unwrap();
            let y = gpu.zeros("y", 4 * 6 * 6).unwrap();
            // A storage weight made around upload_weight: no fallback kernel to run it.
            let stray = MatmulWeight::Buffer(gpu.zeros("stray weight", 4 * 6 * 8).unwrap());
            run(gpu, |pass| {
                let wider = MatmulShape { rows: 6, inner: 12, cols: 6 };
                let e = kernel.encode(gpu, pass, wider, &x, &w, None, Epilogue::Store, &y).unwrap_err();
                assert!(e.message.contains("holds 6x6 texels") && e.message.contains("needs 7x6"), "{e}");
                let shape = MatmulShape { rows: 6, inner: 8, cols: 6 };
                let e = kernel.encode(gpu, pass, shape, &x, &stray, None, Epilogue::Store, &y).unwrap_err();
                assert!(e.message.contains("`stray weight`") && e.message.contains("upload_weight"), "{e}");
            });
        }
        let kernel = Matmul::with_variant(gpu, MatmulVariant::Tiled).unwrap();
        let x = gpu.zeros("x", 4 * 6 * 8).unwrap();
        let texels = MatmulWeight::Texels(gpu.upload_texels("texel weight", &[0.0; 6 * 8], 2, 6).unwrap());
        let w = MatmulWeight::Buffer(gpu.zeros("weight", 4 * 6 * 8).unwrap());
        let y = gpu.zeros("y", 4 * 6 * 6).unwrap();
        run(gpu, |pass| {
            let odd = MatmulShape { rows: 6, inner: 6, cols: 6 };
            let e = kernel.encode(gpu, pass, odd, &x, &w, None, Epilogue::Store, &y).unwrap_err();
            assert!(e.message.contains("multiple of 4"), "{e}");
            let fits = MatmulShape { rows: 6, inner: 8, cols: 6 };
            let e = kernel.encode(gpu, pass, fits, &x, &texels, None, Epilogue::Store, &y).unwrap_err();
            assert!(e.message.contains("`texel weight` is texels") && e.message.contains("Tiled"), "{e}");
            let big = MatmulShape { rows: 7, inner: 8, cols: 6 };
            let e = kernel.encode(gpu, pass, big, &x, &w, None, Epilogue::Store, &y).unwrap_err();
            assert!(e.message.contains("`x`"), "{e}");
        });
    }
}

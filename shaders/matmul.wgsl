// matmul.wgsl — the Linear layer Y[M,N] = X[M,K] · Wᵀ + b (MODEL.md §5), W in PyTorch
// layout [N,K] row-major, with an optional fused epilogue applied per output element,
// fixed per pipeline by the override EPILOGUE (the host compiles each combination):
//   bias:      v += b[n]
//   GELU:      v = gelu(v)            (exact erf form, elementwise.wgsl, compiled before this file)
//   residual:  y = y_in + gamma[n]·v   (in place: Y holds the residual on entry; gamma
//                                     optional, 1 without it: LayerScale when present)
// K must be a multiple of 4 (X and W rows are read as vec4); M and N are arbitrary.
// X and Y may be row ranges of larger tensors: the product reads X from row x_row and
// writes Y from row y_row, so that a layer can run over chunks of rows whose
// intermediates fit one storage binding while its input and output stay whole.
//
// Bindings: 0 params, 1 x [M,K/4] vec4, 2 weight [N,K/4] vec4, 3 bias [N], 4 gamma [N],
// 5 y [M,N] (rw). Unused bias / gamma bindings may be any buffer (never read).
//
// Two variants of the same product, picked per adapter by the host:
// - matmul_registers (CPU rasterisers such as lavapipe): every load from a storage buffer
//   there costs a scalar loop over the SIMD lanes, so each invocation computes a 32x16
//   block of Y in registers (32 mat4 accumulators) and uses every loaded W value 32 times
//   and every X value 16 times. No workgroup memory, no barriers. Dispatch: one thread
//   per block, ceil(ceil(M/32)·ceil(N/16) / 64) workgroups of 64, folded past 65535.
// - matmul_tiled (real GPUs): 64x64 output tiles per 16x16-thread workgroup, 4x4 outputs
//   per thread, K staged through workgroup memory 16 at a time.
//   Dispatch: (ceil(N/64), ceil(M/64), 1) workgroups.

struct MatmulParams {
    rows: u32,  // M
    inner: u32, // K, a multiple of 4
    cols: u32,  // N
    x_row: u32, // first row of X read
    y_row: u32, // first row of Y written
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

// The EPILOGUE_* bits, fixed per pipeline (the host compiles one per combination):
// lavapipe runs both sides of every branch, so a path compiled in but not taken would
// still cost every output its work.
override EPILOGUE: u32 = 0u;

const EPILOGUE_BIAS: u32 = 1u;
const EPILOGUE_GELU: u32 = 2u;
const EPILOGUE_RESIDUAL: u32 = 4u;
const EPILOGUE_GAMMA: u32 = 8u;

@group(0) @binding(0) var<uniform> matmul_params: MatmulParams;
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> weight: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> matmul_bias: array<f32>;
@group(0) @binding(4) var<storage, read> gamma: array<f32>;
@group(0) @binding(5) var<storage, read_write> y: array<f32>;

fn epilogue_has(flag: u32) -> bool {
    return (EPILOGUE & flag) != 0u;
}

// The bias and gamma of the 4 columns from `col` (clamped to Y's), 0 and 1 where the
// epilogue has none. Loaded once per column rather than per output: every storage load
// on lavapipe is a loop over the lanes.
struct ColumnTerms {
    bias: vec4<f32>,
    gamma: vec4<f32>,
}

fn column_terms(col: u32) -> ColumnTerms {
    let c = min(vec4(col) + vec4(0u, 1u, 2u, 3u), vec4(matmul_params.cols - 1u));
    var t = ColumnTerms(vec4(0.0), vec4(1.0));
    if (epilogue_has(EPILOGUE_BIAS)) {
        t.bias = vec4(matmul_bias[c.x], matmul_bias[c.y], matmul_bias[c.z], matmul_bias[c.w]);
    }
    if (epilogue_has(EPILOGUE_GAMMA)) {
        t.gamma = vec4(gamma[c.x], gamma[c.y], gamma[c.z], gamma[c.w]);
    }
    return t;
}

// Applies the epilogue to the product `v` of output (row, col), whose column has `bias`
// and `scale` (column_terms), and stores it; outputs outside Y (the padding of edge
// blocks and tiles) are dropped.
fn store_output(row: u32, col: u32, v: f32, bias: f32, scale: f32) {
    if (row >= matmul_params.rows || col >= matmul_params.cols) {
        return;
    }
    var out = v;
    if (epilogue_has(EPILOGUE_BIAS)) {
        out += bias;
    }
    if (epilogue_has(EPILOGUE_GELU)) {
        out = gelu(out);
    }
    let index = (matmul_params.y_row + row) * matmul_params.cols + col;
    if (epilogue_has(EPILOGUE_RESIDUAL)) {
        out = y[index] + scale * out;
    }
    y[index] = out;
}

// ---- matmul_registers ------------------------------------------------------------------

// acc += xt-columns times w-rows over one quad of K: acc[j][q] += Σ_k xt[k][q] · w[j][k]
// for a 4-row quad of X (transposed, so xt[k] holds the 4 rows' k-th values) and a 4-row
// quad of W. Written as explicit fma chains into the accumulator: `acc += xt * w` would
// add a separate product and sum. Written as one expression per column, not as a loop
// updating a `var`: with the loop, llvmpipe (Mesa 22.3, AVX2) spilled each new column and
// blended it into the old one later, ~25% more stores in a probe of the subgroup matmul's
// K loop, and that matmul ran slower (ARCHITECTURE.md).
fn mac_column(a: vec4<f32>, xt: mat4x4<f32>, w: vec4<f32>) -> vec4<f32> {
    return fma(xt[3], vec4(w.w), fma(xt[2], vec4(w.z), fma(xt[1], vec4(w.y), fma(xt[0], vec4(w.x), a))));
}

fn mac(acc: mat4x4<f32>, xt: mat4x4<f32>, w: mat4x4<f32>) -> mat4x4<f32> {
    return mat4x4<f32>(mac_column(acc[0], xt, w[0]), mac_column(acc[1], xt, w[1]),
                       mac_column(acc[2], xt, w[2]), mac_column(acc[3], xt, w[3]));
}

// 4 consecutive rows starting at `first` of a matrix of `rows` rows; rows past the end
// repeat the last one (their outputs are dropped at the store).
fn quad_rows(first: u32, rows: u32) -> vec4<u32> {
    return min(vec4(first) + vec4(0u, 1u, 2u, 3u), vec4(rows - 1u));
}

// The same rows' offsets (in vec4) in a [rows, K/4] matrix.
fn quad_offsets(first: u32, rows: u32, k4: u32) -> vec4<u32> {
    return quad_rows(first, rows) * k4;
}

// The 4 rows of X at offsets `o` (quad_offsets) and K-quad k, transposed: column k holds
// their k-th values.
fn x_quad(o: vec4<u32>, k: u32) -> mat4x4<f32> {
    return transpose(mat4x4<f32>(x[o.x + k], x[o.y + k], x[o.z + k], x[o.w + k]));
}

// 4 rows x 16 columns of Y (or of W's rows at one K-quad): four quads side by side.
// Passed by value: llvmpipe keeps such values in registers, whereas arrays indexed in
// loops would live in scratch memory.
struct Strip {
    q0: mat4x4<f32>,
    q1: mat4x4<f32>,
    q2: mat4x4<f32>,
    q3: mat4x4<f32>,
}

// Offsets of 16 consecutive rows of W, four quads.
struct StripOffsets {
    o0: vec4<u32>,
    o1: vec4<u32>,
    o2: vec4<u32>,
    o3: vec4<u32>,
}

fn w_quad(o: vec4<u32>, k: u32) -> mat4x4<f32> {
    return mat4x4<f32>(weight[o.x + k], weight[o.y + k], weight[o.z + k], weight[o.w + k]);
}

// The 16 rows of W at `o`, K-quad k: column j of quad i is row 4i + j.
fn w_strip(o: StripOffsets, k: u32) -> Strip {
    return Strip(w_quad(o.o0, k), w_quad(o.o1, k), w_quad(o.o2, k), w_quad(o.o3, k));
}

fn strip_step(acc: Strip, xt: mat4x4<f32>, w: Strip) -> Strip {
    return Strip(mac(acc.q0, xt, w.q0), mac(acc.q1, xt, w.q1), mac(acc.q2, xt, w.q2), mac(acc.q3, xt, w.q3));
}

// A quad of outputs at (row, col) whose 4 columns have `terms` (column_terms(col)).
fn store_quad(row: u32, col: u32, acc: mat4x4<f32>, terms: ColumnTerms) {
    for (var j = 0u; j < 4u; j++) {
        for (var q = 0u; q < 4u; q++) {
            store_output(row + q, col + j, acc[j][q], terms.bias[j], terms.gamma[j]);
        }
    }
}

// The column terms of a strip's 16 columns from `col`, one quad each.
struct StripTerms {
    t0: ColumnTerms,
    t1: ColumnTerms,
    t2: ColumnTerms,
    t3: ColumnTerms,
}

fn strip_terms(col: u32) -> StripTerms {
    return StripTerms(column_terms(col), column_terms(col + 4u), column_terms(col + 8u), column_terms(col + 12u));
}

fn store_strip(row: u32, col: u32, acc: Strip, terms: StripTerms) {
    store_quad(row, col, acc.q0, terms.t0);
    store_quad(row, col + 4u, acc.q1, terms.t1);
    store_quad(row, col + 8u, acc.q2, terms.t2);
    store_quad(row, col + 12u, acc.q3, terms.t3);
}

const BLOCK_ROWS: u32 = 32u;
const BLOCK_COLS: u32 = 16u;

@compute @workgroup_size(WORKGROUP)
fn matmul_registers(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                    @builtin(num_workgroups) groups: vec3<u32>) {
    let i = thread_index(wid, lid, groups);
    // Neighbouring lanes take neighbouring blocks of one block row: they read the same
    // rows of X. Threads past the last block compute a clamped copy of it and store
    // nothing.
    let blocks_n = (matmul_params.cols + BLOCK_COLS - 1u) / BLOCK_COLS;
    let row = (i / blocks_n) * BLOCK_ROWS;
    let col = (i % blocks_n) * BLOCK_COLS;
    let m = matmul_params.rows;
    let n = matmul_params.cols;
    let k4 = matmul_params.inner / 4u;
    let w = StripOffsets(quad_offsets(col, n, k4), quad_offsets(col + 4u, n, k4),
                         quad_offsets(col + 8u, n, k4), quad_offsets(col + 12u, n, k4));
    let xs = vec4(matmul_params.x_row * k4);
    let x0 = xs + quad_offsets(row, m, k4); let x1 = xs + quad_offsets(row + 4u, m, k4);
    let x2 = xs + quad_offsets(row + 8u, m, k4); let x3 = xs + quad_offsets(row + 12u, m, k4);
    let x4 = xs + quad_offsets(row + 16u, m, k4); let x5 = xs + quad_offsets(row + 20u, m, k4);
    let x6 = xs + quad_offsets(row + 24u, m, k4); let x7 = xs + quad_offsets(row + 28u, m, k4);
    var s0: Strip; var s1: Strip; var s2: Strip; var s3: Strip;
    var s4: Strip; var s5: Strip; var s6: Strip; var s7: Strip;
    for (var k = 0u; k < k4; k++) {
        // Each W value loaded serves 32 rows, each X value 16 columns.
        let wk = w_strip(w, k);
        s0 = strip_step(s0, x_quad(x0, k), wk);
        s1 = strip_step(s1, x_quad(x1, k), wk);
        s2 = strip_step(s2, x_quad(x2, k), wk);
        s3 = strip_step(s3, x_quad(x3, k), wk);
        s4 = strip_step(s4, x_quad(x4, k), wk);
        s5 = strip_step(s5, x_quad(x5, k), wk);
        s6 = strip_step(s6, x_quad(x6, k), wk);
        s7 = strip_step(s7, x_quad(x7, k), wk);
    }
    // Every strip has the same 16 columns: their terms are loaded once.
    let terms = strip_terms(col);
    store_strip(row, col, s0, terms);
    store_strip(row + 4u, col, s1, terms);
    store_strip(row + 8u, col, s2, terms);
    store_strip(row + 12u, col, s3, terms);
    store_strip(row + 16u, col, s4, terms);
    store_strip(row + 20u, col, s5, terms);
    store_strip(row + 24u, col, s6, terms);
    store_strip(row + 28u, col, s7, terms);
}

// ---- matmul_tiled ----------------------------------------------------------------------

const MATMUL_TILE: u32 = 64u;     // output rows and columns per workgroup
const MATMUL_TILE_K: u32 = 16u;   // K per stage
const SIDE: u32 = 16u;     // threads per side of the workgroup
const TILE_QUADS: u32 = 16u; // MATMUL_TILE / 4

// The two staged tiles, K-major: tiles[k * 16 + r] holds rows 4r..4r+3 of the X tile at
// k (W's tile follows at W_TILE), so a thread reads its 4 rows and 4 columns as one vec4
// per k.
const W_TILE: u32 = 256u; // MATMUL_TILE_K * TILE_QUADS
var<workgroup> tiles: array<vec4<f32>, 512>;

// Thread t stages the vec4 of tile row t/4 at K-quad t%4 of the MATMUL_TILE x MATMUL_TILE_K block at
// (first, k0) of a [rows, K/4] matrix that starts at row `start` of its buffer: its
// offset there (clamped) and whether it exists (rows and K past the end stage zeros).
fn stage_source(start: u32, first: u32, rows: u32, k0: u32, t: u32) -> vec2<u32> {
    let k4 = matmul_params.inner / 4u;
    let row = first + t / 4u;
    let kq = k0 / 4u + t % 4u;
    let inside = row < rows && kq < k4;
    return vec2(select(0u, (start + row) * k4 + kq, inside), u32(inside));
}

// Scatters the 4 K values of thread t's staged vec4 into the tile at `base`.
fn stage(v: vec4<f32>, base: u32, t: u32) {
    let r = t / 4u;
    let k = (t % 4u) * 4u;
    let at = base + k * TILE_QUADS + r / 4u;
    tiles[at][r % 4u] = v.x;
    tiles[at + TILE_QUADS][r % 4u] = v.y;
    tiles[at + 2u * TILE_QUADS][r % 4u] = v.z;
    tiles[at + 3u * TILE_QUADS][r % 4u] = v.w;
}

@compute @workgroup_size(16, 16)
fn matmul_tiled(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let t = lid.y * SIDE + lid.x;
    let row0 = wid.y * MATMUL_TILE;
    let col0 = wid.x * MATMUL_TILE;
    // acc[j][q] = Y[row0 + 4·lid.y + q, col0 + 4·lid.x + j]
    var acc = mat4x4<f32>();
    for (var k0 = 0u; k0 < matmul_params.inner; k0 += MATMUL_TILE_K) {
        let from_x = stage_source(matmul_params.x_row, row0, matmul_params.rows, k0, t);
        stage(select(vec4<f32>(), x[from_x.x], from_x.y != 0u), 0u, t);
        let from_w = stage_source(0u, col0, matmul_params.cols, k0, t);
        stage(select(vec4<f32>(), weight[from_w.x], from_w.y != 0u), W_TILE, t);
        workgroupBarrier();
        for (var k = 0u; k < MATMUL_TILE_K; k++) {
            let xs = tiles[k * TILE_QUADS + lid.y];
            let ws = tiles[W_TILE + k * TILE_QUADS + lid.x];
            acc[0] = fma(xs, vec4(ws.x), acc[0]);
            acc[1] = fma(xs, vec4(ws.y), acc[1]);
            acc[2] = fma(xs, vec4(ws.z), acc[2]);
            acc[3] = fma(xs, vec4(ws.w), acc[3]);
        }
        workgroupBarrier();
    }
    store_quad(row0 + 4u * lid.y, col0 + 4u * lid.x, acc, column_terms(col0 + 4u * lid.x));
}

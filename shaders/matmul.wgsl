// matmul.wgsl — the Linear layer Y[M,N] = X[M,K] · Wᵀ + b (MODEL.md §5), W in PyTorch
// layout [N,K] row-major, with an optional fused epilogue applied per output element:
//   bias:      v += b[n]
//   GELU:      v = gelu(v)            (exact erf form, elementwise.wgsl, compiled before this file)
//   residual:  y = y_in + gamma[n]·v   (in place: Y holds the residual on entry; gamma
//                                     optional, 1 without it: LayerScale when present)
// K must be a multiple of 4 (X and W rows are read as vec4); M and N are arbitrary.
//
// Bindings: 0 params, 1 x [M,K/4] vec4, 2 weight [N,K/4] vec4, 3 bias [N], 4 gamma [N],
// 5 y [M,N] (rw). Unused bias / gamma bindings may be any buffer (never read).
//
// Two variants of the same product, picked per adapter by the host:
// - matmul_registers (CPU rasterisers such as lavapipe): every load from a storage buffer
//   there costs a scalar loop over the SIMD lanes, so each invocation computes a 16x16
//   block of Y in registers (16 mat4 accumulators) and reuses every loaded vec4 sixteen
//   times. No workgroup memory, no barriers. Dispatch: a workgroup of 64 threads per
//   8x8 blocks (128x128 outputs), ceil(M/128)·ceil(N/128) workgroups, folded past 65535.
// - matmul_tiled (real GPUs): 64x64 output tiles per 16x16-thread workgroup, 4x4 outputs
//   per thread, K staged through workgroup memory 16 at a time.
//   Dispatch: (ceil(N/64), ceil(M/64), 1) workgroups.

struct Params {
    rows: u32,     // M
    inner: u32,    // K, a multiple of 4
    cols: u32,     // N
    epilogue: u32, // EPILOGUE_* bits
}

const EPILOGUE_BIAS: u32 = 1u;
const EPILOGUE_GELU: u32 = 2u;
const EPILOGUE_RESIDUAL: u32 = 4u;
const EPILOGUE_GAMMA: u32 = 8u;

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> weight: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read> gamma: array<f32>;
@group(0) @binding(5) var<storage, read_write> y: array<f32>;

fn has(flag: u32) -> bool {
    return (params.epilogue & flag) != 0u;
}

// Applies the epilogue to the product `v` of output (row, col) and stores it; outputs
// outside Y (the padding of edge blocks and tiles) are dropped.
fn store_output(row: u32, col: u32, v: f32) {
    if (row >= params.rows || col >= params.cols) {
        return;
    }
    var out = v;
    if (has(EPILOGUE_BIAS)) {
        out += bias[col];
    }
    if (has(EPILOGUE_GELU)) {
        out = gelu(out);
    }
    let index = row * params.cols + col;
    if (has(EPILOGUE_RESIDUAL)) {
        let scale = select(1.0, gamma[col], has(EPILOGUE_GAMMA));
        out = y[index] + scale * out;
    }
    y[index] = out;
}

// ---- matmul_registers ------------------------------------------------------------------

// acc += xt-columns times w-rows over one quad of K: acc[j][q] += Σ_k xt[k][q] · w[j][k]
// for a 4-row quad of X (transposed, so xt[k] holds the 4 rows' k-th values) and a 4-row
// quad of W. Written as explicit fma chains into the accumulator: `acc += xt * w` would
// add a separate product and sum.
fn mac(acc: mat4x4<f32>, xt: mat4x4<f32>, w: mat4x4<f32>) -> mat4x4<f32> {
    var r = acc;
    for (var j = 0; j < 4; j++) {
        r[j] = fma(xt[0], vec4(w[j].x), r[j]);
        r[j] = fma(xt[1], vec4(w[j].y), r[j]);
        r[j] = fma(xt[2], vec4(w[j].z), r[j]);
        r[j] = fma(xt[3], vec4(w[j].w), r[j]);
    }
    return r;
}

// Offsets (in vec4) of 4 consecutive rows starting at `first` of a [rows, K/4] matrix;
// rows past the end repeat the last one (their outputs are dropped at the store).
fn quad_offsets(first: u32, rows: u32, k4: u32) -> vec4<u32> {
    return min(vec4(first) + vec4(0u, 1u, 2u, 3u), vec4(rows - 1u)) * k4;
}

fn store_quad(row: u32, col: u32, acc: mat4x4<f32>) {
    for (var j = 0u; j < 4u; j++) {
        for (var q = 0u; q < 4u; q++) {
            store_output(row + q, col + j, acc[j][q]);
        }
    }
}

const BLOCK: u32 = 16u;
const GROUP_SIDE: u32 = 8u; // blocks per side of a workgroup's 8x8 blocks

@compute @workgroup_size(WORKGROUP)
fn matmul_registers(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                    @builtin(num_workgroups) groups: vec3<u32>) {
    // Each workgroup covers 8x8 blocks: a SIMD group of 8 lanes takes 8 blocks side by
    // side in a row, and the next group the row below with the same 128 columns of W,
    // still in cache. Threads past the last block compute a clamped copy of it and store
    // nothing.
    let group = wid.x + wid.y * groups.x;
    let groups_n = (params.cols + GROUP_SIDE * BLOCK - 1u) / (GROUP_SIDE * BLOCK);
    let row0 = ((group / groups_n) * GROUP_SIDE + lid.x / GROUP_SIDE) * BLOCK;
    let col0 = ((group % groups_n) * GROUP_SIDE + lid.x % GROUP_SIDE) * BLOCK;
    let k4 = params.inner / 4u;
    let m = params.rows;
    let n = params.cols;
    // Accumulators as named variables: llvmpipe keeps them in registers only while every
    // access has a constant index, which loops over an array do not guarantee.
    var a00 = mat4x4<f32>(); var a01 = mat4x4<f32>(); var a02 = mat4x4<f32>(); var a03 = mat4x4<f32>();
    var a10 = mat4x4<f32>(); var a11 = mat4x4<f32>(); var a12 = mat4x4<f32>(); var a13 = mat4x4<f32>();
    var a20 = mat4x4<f32>(); var a21 = mat4x4<f32>(); var a22 = mat4x4<f32>(); var a23 = mat4x4<f32>();
    var a30 = mat4x4<f32>(); var a31 = mat4x4<f32>(); var a32 = mat4x4<f32>(); var a33 = mat4x4<f32>();
    let w0 = quad_offsets(col0, n, k4);
    let w1 = quad_offsets(col0 + 4u, n, k4);
    let w2 = quad_offsets(col0 + 8u, n, k4);
    let w3 = quad_offsets(col0 + 12u, n, k4);
    let x0 = quad_offsets(row0, m, k4);
    let x1 = quad_offsets(row0 + 4u, m, k4);
    let x2 = quad_offsets(row0 + 8u, m, k4);
    let x3 = quad_offsets(row0 + 12u, m, k4);
    for (var k = 0u; k < k4; k++) {
        // Column j of a W quad is row col+j of W at this K-quad; an X quad is transposed
        // so that column k holds its 4 rows' k-th values.
        let wq0 = mat4x4<f32>(weight[w0.x + k], weight[w0.y + k], weight[w0.z + k], weight[w0.w + k]);
        let wq1 = mat4x4<f32>(weight[w1.x + k], weight[w1.y + k], weight[w1.z + k], weight[w1.w + k]);
        let wq2 = mat4x4<f32>(weight[w2.x + k], weight[w2.y + k], weight[w2.z + k], weight[w2.w + k]);
        let wq3 = mat4x4<f32>(weight[w3.x + k], weight[w3.y + k], weight[w3.z + k], weight[w3.w + k]);
        let xq0 = transpose(mat4x4<f32>(x[x0.x + k], x[x0.y + k], x[x0.z + k], x[x0.w + k]));
        a00 = mac(a00, xq0, wq0); a01 = mac(a01, xq0, wq1); a02 = mac(a02, xq0, wq2); a03 = mac(a03, xq0, wq3);
        let xq1 = transpose(mat4x4<f32>(x[x1.x + k], x[x1.y + k], x[x1.z + k], x[x1.w + k]));
        a10 = mac(a10, xq1, wq0); a11 = mac(a11, xq1, wq1); a12 = mac(a12, xq1, wq2); a13 = mac(a13, xq1, wq3);
        let xq2 = transpose(mat4x4<f32>(x[x2.x + k], x[x2.y + k], x[x2.z + k], x[x2.w + k]));
        a20 = mac(a20, xq2, wq0); a21 = mac(a21, xq2, wq1); a22 = mac(a22, xq2, wq2); a23 = mac(a23, xq2, wq3);
        let xq3 = transpose(mat4x4<f32>(x[x3.x + k], x[x3.y + k], x[x3.z + k], x[x3.w + k]));
        a30 = mac(a30, xq3, wq0); a31 = mac(a31, xq3, wq1); a32 = mac(a32, xq3, wq2); a33 = mac(a33, xq3, wq3);
    }
    store_quad(row0, col0, a00); store_quad(row0, col0 + 4u, a01);
    store_quad(row0, col0 + 8u, a02); store_quad(row0, col0 + 12u, a03);
    store_quad(row0 + 4u, col0, a10); store_quad(row0 + 4u, col0 + 4u, a11);
    store_quad(row0 + 4u, col0 + 8u, a12); store_quad(row0 + 4u, col0 + 12u, a13);
    store_quad(row0 + 8u, col0, a20); store_quad(row0 + 8u, col0 + 4u, a21);
    store_quad(row0 + 8u, col0 + 8u, a22); store_quad(row0 + 8u, col0 + 12u, a23);
    store_quad(row0 + 12u, col0, a30); store_quad(row0 + 12u, col0 + 4u, a31);
    store_quad(row0 + 12u, col0 + 8u, a32); store_quad(row0 + 12u, col0 + 12u, a33);
}

// ---- matmul_tiled ----------------------------------------------------------------------

const TILE: u32 = 64u;     // output rows and columns per workgroup
const TILE_K: u32 = 16u;   // K per stage
const SIDE: u32 = 16u;     // threads per side of the workgroup
const TILE_QUADS: u32 = 16u; // TILE / 4

// The two staged tiles, K-major: tiles[k * 16 + r] holds rows 4r..4r+3 of the X tile at
// k (W's tile follows at W_TILE), so a thread reads its 4 rows and 4 columns as one vec4
// per k.
const W_TILE: u32 = 256u; // TILE_K * TILE_QUADS
var<workgroup> tiles: array<vec4<f32>, 512>;

// Thread t stages the vec4 of tile row t/4 at K-quad t%4 of the TILE x TILE_K block at
// (first, k0) of a [rows, K/4] matrix: its offset there (clamped) and whether it exists
// (rows and K past the end stage zeros).
fn stage_source(first: u32, rows: u32, k0: u32, t: u32) -> vec2<u32> {
    let k4 = params.inner / 4u;
    let row = first + t / 4u;
    let kq = k0 / 4u + t % 4u;
    let inside = row < rows && kq < k4;
    return vec2(select(0u, row * k4 + kq, inside), u32(inside));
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
    let row0 = wid.y * TILE;
    let col0 = wid.x * TILE;
    // acc[j][q] = Y[row0 + 4·lid.y + q, col0 + 4·lid.x + j]
    var acc = mat4x4<f32>();
    for (var k0 = 0u; k0 < params.inner; k0 += TILE_K) {
        let from_x = stage_source(row0, params.rows, k0, t);
        stage(select(vec4<f32>(), x[from_x.x], from_x.y != 0u), 0u, t);
        let from_w = stage_source(col0, params.cols, k0, t);
        stage(select(vec4<f32>(), weight[from_w.x], from_w.y != 0u), W_TILE, t);
        workgroupBarrier();
        for (var k = 0u; k < TILE_K; k++) {
            let xs = tiles[k * TILE_QUADS + lid.y];
            let ws = tiles[W_TILE + k * TILE_QUADS + lid.x];
            acc[0] = fma(xs, vec4(ws.x), acc[0]);
            acc[1] = fma(xs, vec4(ws.y), acc[1]);
            acc[2] = fma(xs, vec4(ws.z), acc[2]);
            acc[3] = fma(xs, vec4(ws.w), acc[3]);
        }
        workgroupBarrier();
    }
    store_quad(row0 + 4u * lid.y, col0 + 4u * lid.x, acc);
}

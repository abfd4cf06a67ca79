// matmul_subgroups.wgsl — matmul.wgsl's Linear layer Y = X·Wᵀ + b with its epilogues, for
// CPU rasterisers whose subgroups are SUBGROUP_LANES = 8 lanes (lavapipe at 256 bits).
// matmul.wgsl is compiled in front of this file: the same MatmulParams, bindings, epilogue and
// helpers; only the division of the work differs. It is a module of its own because a
// module that uses subgroup builtins does not validate on a device without the subgroup
// feature, where matmul.wgsl's variants must still run.
//
// Why subgroups: on lavapipe a subgroup is the SIMD lanes of one CPU thread, and every
// load from a storage buffer is a scalar loop over those lanes. In matmul_registers the
// lanes that share rows of X each load them again. Here the 8 lanes of a subgroup share
// one 16-row block of X: each lane loads 2 of its rows, and subgroupBroadcast (a
// register shuffle, not a load) hands every row to every lane; each lane loads its own
// 8 rows of W. Per K-quad a subgroup loads 16 + 64 vec4 for 8·16·8·4 multiply-adds, where
// matmul_registers loads 8·48 vec4 for 8·32·16·4. X and W both come as texels: lavapipe
// fetches a texel for all lanes at once, where a storage load is a loop over the lanes
// that inserts each lane's value through the stack. The weights are uploaded as texels
// once; X is copied into texels by `matmul_x_texels` before each product, which reads
// every row of X once where the product reads it once per 64 columns of Y (measured on a
// Zen 3 host: the product ~40% faster; on an earlier AVX-512 host 5–6%, ARCHITECTURE.md).
// A 16-lane version (lavapipe at 512 bits) measured 8–16% slower (ARCHITECTURE.md).
//
// Why 16 rows: a smaller block fetches W more often per multiply-add (4x the 64-row
// block's), a larger one holds more accumulators a lane (128 here). Measured in one
// process at ViT-B shapes on a Zen 3 host (ARCHITECTURE.md), blocks of 8, 16, 32 and 64
// rows ran at ~39, ~49, ~42 and ~36 GFLOP/s. That needs the padding after each texture
// row that the host gives both textures (`TEXEL_ROW_PAD` in matmul.rs): without it the
// 16-row block lost its gain at K = 3072.
//
// Two choices shape the K loop for llvmpipe (Mesa 22.3, LLVM 15, AVX2; read from its
// JIT code, timed on a Zen 3 host, ARCHITECTURE.md):
// - X and W are bound as read-only storage textures, not sampled ones. A sampled
//   textureLoad is a call of 152 instructions that looks up the mip level's offsets per
//   lane, even at level 0; a storage texture read is ~45 instructions inlined (bounds,
//   the 8 lanes' loads, a transpose).
// - With 16 ymm registers the 16 x 8 tile lives on the stack, so what counts is how
//   often each accumulator goes through memory. mac written as one expression per
//   column (matmul.wgsl) stores least; as a loop over a `var`, or a row at a time
//   through transposes, LLVM spilled the new values and blended them into the old ones
//   later: 1.3–1.6x the stores in a probe of this loop's shape, and a slower product.
//
// Bindings: those of matmul.wgsl but 1 and 2, and both textures read-only storage: X
// is 7, x_texels [M rows of at least K/4 rgba32float texels], texel (k, r) = the
// product's row r of X at 4k … 4k + 3 (as matmul_x_texels writes it; the product's x_row
// is 0); W is 6, weight_texels [N rows of at least K/4 texels], texel (k, n) =
// W[n, 4k … 4k + 3]; texels past K/4 in a row are padding, never read. Dispatch: one
// subgroup per 16x64 block of Y (lane l takes columns 8l … 8l + 7 of the block), blocks
// folded 1D over whole workgroups: ceil(ceil(M/16)·ceil(N/64)·8 / 64) workgroups of 64.
// The host picks this variant only where the device has subgroups of exactly 8 lanes,
// consecutive in the workgroup.
//
// matmul_x_texels: rows x_row … x_row + M - 1 of X (binding 1) into rows 0 … M - 1 of
// x_texels_out (binding 8, the texture the product then reads as 7). One thread per row
// (each walks the row's K/4 vec4), ceil(M / 64) workgroups of 64, folded.

const SUBGROUP_LANES: u32 = 8u;
const SUBGROUP_ROWS: u32 = 16u;
const LANE_COLS: u32 = 8u;

@group(0) @binding(6) var weight_texels: texture_storage_2d<rgba32float, read>;
@group(0) @binding(7) var x_texels: texture_storage_2d<rgba32float, read>;
@group(0) @binding(8) var x_texels_out: texture_storage_2d<rgba32float, write>;

@compute @workgroup_size(WORKGROUP)
fn matmul_x_texels(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                   @builtin(num_workgroups) groups: vec3<u32>) {
    let row = thread_index(wid, lid, groups);
    if (row >= matmul_params.rows) {
        return;
    }
    let k4 = matmul_params.inner / 4u;
    let first = (matmul_params.x_row + row) * k4;
    for (var k = 0u; k < k4; k++) {
        textureStore(x_texels_out, vec2(k, row), x[first + k]);
    }
}

// W's rows `rows` at K-quad k: column j is row rows[j] (w_quad's layout).
fn w_texel_quad(rows: vec4<u32>, k: u32) -> mat4x4<f32> {
    return mat4x4<f32>(textureLoad(weight_texels, vec2(k, rows.x)), textureLoad(weight_texels, vec2(k, rows.y)),
                       textureLoad(weight_texels, vec2(k, rows.z)), textureLoad(weight_texels, vec2(k, rows.w)));
}

// Row r of X at K-quad k.
fn x_texel(r: u32, k: u32) -> vec4<f32> {
    return textureLoad(x_texels, vec2(k, r));
}

// 4 rows x 8 columns of Y (or W's 8 rows at one K-quad): two quads side by side.
struct Pair {
    q0: mat4x4<f32>,
    q1: mat4x4<f32>,
}

// 16 rows x 8 columns of Y.
struct Rows16 {
    p0: Pair,
    p1: Pair,
    p2: Pair,
    p3: Pair,
}

// 16 rows of X at one K-quad as four transposed quads (x_quad's layout).
struct Quads16 {
    x0: mat4x4<f32>,
    x1: mat4x4<f32>,
    x2: mat4x4<f32>,
    x3: mat4x4<f32>,
}

// subgroupBroadcast takes a constant lane, hence one function per half of the lanes.
fn lanes_0_to_3(v: vec4<f32>) -> mat4x4<f32> {
    return transpose(mat4x4<f32>(subgroupBroadcast(v, 0u), subgroupBroadcast(v, 1u),
                                 subgroupBroadcast(v, 2u), subgroupBroadcast(v, 3u)));
}

fn lanes_4_to_7(v: vec4<f32>) -> mat4x4<f32> {
    return transpose(mat4x4<f32>(subgroupBroadcast(v, 4u), subgroupBroadcast(v, 5u),
                                 subgroupBroadcast(v, 6u), subgroupBroadcast(v, 7u)));
}

// Rows 16g … 16g + 15 of the block from what the lanes loaded: lane l holds row 16g + l
// in `low` and row 16g + 8 + l in `high`.
fn shared_rows(low: vec4<f32>, high: vec4<f32>) -> Quads16 {
    return Quads16(lanes_0_to_3(low), lanes_4_to_7(low), lanes_0_to_3(high), lanes_4_to_7(high));
}

fn pair_step(acc: Pair, xt: mat4x4<f32>, w: Pair) -> Pair {
    return Pair(mac(acc.q0, xt, w.q0), mac(acc.q1, xt, w.q1));
}

fn rows16_step(acc: Rows16, x: Quads16, w: Pair) -> Rows16 {
    return Rows16(pair_step(acc.p0, x.x0, w), pair_step(acc.p1, x.x1, w), pair_step(acc.p2, x.x2, w),
                  pair_step(acc.p3, x.x3, w));
}

// A lane's 16 x 8 block of Y as 8 quads, for a store that loops over them: an epilogue
// (GELU's erf above all) stored in a loop is compiled once rather than once per
// output; the fully unrolled store made the whole matmul ~10% slower on lavapipe (with
// the 64-row block). Quad i holds rows 4·(i / 2) … and columns 4·(i % 2) … of the
// block, entry [j][q] = (row q, column j).
fn block_quads(a: Rows16) -> array<mat4x4<f32>, 8> {
    return array<mat4x4<f32>, 8>(a.p0.q0, a.p0.q1, a.p1.q0, a.p1.q1, a.p2.q0, a.p2.q1, a.p3.q0, a.p3.q1);
}

@compute @workgroup_size(WORKGROUP)
fn matmul_subgroups(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                    @builtin(num_workgroups) groups: vec3<u32>,
                    @builtin(subgroup_invocation_id) lane: u32) {
    let subgroup = thread_index(wid, lid, groups) / SUBGROUP_LANES;
    // Neighbouring subgroups take neighbouring blocks of one block row: the same rows of
    // X. Subgroups past the last block compute a clamped copy of it and store nothing;
    // every lane runs every broadcast, so no lane may leave early.
    let blocks_n = (matmul_params.cols + SUBGROUP_LANES * LANE_COLS - 1u) / (SUBGROUP_LANES * LANE_COLS);
    let row = (subgroup / blocks_n) * SUBGROUP_ROWS;
    let col = (subgroup % blocks_n) * SUBGROUP_LANES * LANE_COLS + lane * LANE_COLS;
    let m = matmul_params.rows;
    let n = matmul_params.cols;
    let k4 = matmul_params.inner / 4u;
    let w0 = quad_rows(col, n);
    let w1 = quad_rows(col + 4u, n);
    // This lane's rows of the block: row + lane and row + lane + 8 (clamped like x_quad's).
    let low = min(row + lane, m - 1u);
    let high = min(row + lane + 8u, m - 1u);
    var acc: Rows16;
    for (var k = 0u; k < k4; k++) {
        let wk = Pair(w_texel_quad(w0, k), w_texel_quad(w1, k));
        acc = rows16_step(acc, shared_rows(x_texel(low, k), x_texel(high, k)), wk);
    }
    var quads = block_quads(acc);
    let left = column_terms(col);
    let right = column_terms(col + 4u);
    for (var i = 0u; i < 8u; i++) {
        let odd = i % 2u == 1u;
        let terms = ColumnTerms(select(left.bias, right.bias, odd), select(left.gamma, right.gamma, odd));
        store_quad(row + 4u * (i / 2u), col + 4u * (i % 2u), quads[i], terms);
    }
}

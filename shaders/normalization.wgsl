// normalization.wgsl — LayerNorm (MODEL.md §0, §5) and the trunk's per-head q/k
// LayerNorm with VGGT's 2D RoPE (§5.4), both with f32 statistics over two passes: the
// mean of the values shifted by the row's first one (partial sums stay small when the
// mean is large against the spread), then the centred variance (no E[x²] − E[x]²).
//
// layer_norm: y[r, :] = (x[r, :] − mean) / √(var + eps) · weight + bias over the last
//   dimension (biased variance, eps from the params: 1e-6 encoder/trunk, 1e-5 head),
//   on rows x_row .. x_row + rows of x into rows y_row .. of y (row chunks of layers
//   whose intermediates exceed a storage binding).
//   Bindings: 0 norm_params, 1 x [rows, dim/4] vec4, 2 weight [dim/4] vec4,
//   3 bias [dim/4] vec4, 4 y [rows, dim/4] vec4 (rw). dim is a multiple of 4.
//   Dispatch: one thread per row, ceil(rows / 64) workgroups, folded.
//
// head_norm_rope: in place on the q or the k Linear output [tokens, heads, head_dim], for
//   every token and head: the LayerNorm over head_dim with the q_norm or k_norm affine
//   (when QK_NORM is set), then the 2D
//   RoPE (when QK_ROPE is set): head_dim splits in halves, the first rotated by the
//   token's patch row + offset, the second by its column + offset; within a half of
//   size h, element i < h/2 pairs with i + h/2 at frequency base^(−2i/h):
//   (a, b) → (a cos θ − b sin θ, b cos θ + a sin θ). A token's patch is its index within
//   its frame (tokens_per_frame) laid out row-major over grid_width columns.
//   Bindings: 0 qk_params, 5 heads [tokens·heads·head_dim] (rw), 6 head_weight,
//   7 head_bias (each [head_dim]). With RoPE head_dim is a multiple of 4.
//   Dispatch: one thread per (token, head): ceil(tokens·heads / 64) workgroups, folded.

struct NormParams {
    rows: u32,
    dim: u32,
    eps: f32,
    x_row: u32,
    y_row: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

struct QkParams {
    tokens: u32,
    heads: u32,
    head_dim: u32,
    flags: u32,             // QK_* bits
    tokens_per_frame: u32,
    grid_width: u32,
    position_offset: f32,   // added to patch row and column (1: VGGT keeps 0 for special tokens)
    log2_base: f32,         // log2 of the RoPE frequency base (100)
    eps: f32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

const QK_NORM: u32 = 1u;
const QK_ROPE: u32 = 2u;

@group(0) @binding(0) var<uniform> norm_params: NormParams;
@group(0) @binding(0) var<uniform> qk_params: QkParams;
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> weight: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> bias: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> y: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> heads: array<f32>;
@group(0) @binding(6) var<storage, read> head_weight: array<f32>;
@group(0) @binding(7) var<storage, read> head_bias: array<f32>;

fn sum4(v: vec4<f32>) -> f32 {
    return v.x + v.y + v.z + v.w;
}

@compute @workgroup_size(WORKGROUP)
fn layer_norm(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
              @builtin(num_workgroups) groups: vec3<u32>) {
    let row = thread_index(wid, lid, groups);
    if (row >= norm_params.rows) {
        return;
    }
    let quads = norm_params.dim / 4u;
    let start = (norm_params.x_row + row) * quads;
    let out = (norm_params.y_row + row) * quads;
    let pivot = x[start].x;
    var sum = vec4<f32>();
    for (var i = 0u; i < quads; i++) {
        sum += x[start + i] - pivot;
    }
    let mean = pivot + sum4(sum) / f32(norm_params.dim);
    var squares = vec4<f32>();
    for (var i = 0u; i < quads; i++) {
        let centred = x[start + i] - mean;
        squares = fma(centred, centred, squares);
    }
    let inverse = inverseSqrt(sum4(squares) / f32(norm_params.dim) + norm_params.eps);
    for (var i = 0u; i < quads; i++) {
        y[out + i] = (x[start + i] - mean) * inverse * weight[i] + bias[i];
    }
}

// The value at `i` of the head vector at `start`, LayerNormed with (mean, inverse) and
// the affine when QK_NORM is set.
fn normalised(start: u32, i: u32, mean: f32, inverse: f32) -> f32 {
    let v = heads[start + i];
    if ((qk_params.flags & QK_NORM) == 0u) {
        return v;
    }
    return (v - mean) * inverse * head_weight[i] + head_bias[i];
}

@compute @workgroup_size(WORKGROUP)
fn head_norm_rope(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                  @builtin(num_workgroups) groups: vec3<u32>) {
    let i = thread_index(wid, lid, groups);
    let d = qk_params.head_dim;
    let token = i / qk_params.heads;
    if (token >= qk_params.tokens) {
        return;
    }
    let start = i * d;
    var mean = 0.0;
    var inverse = 1.0;
    if ((qk_params.flags & QK_NORM) != 0u) {
        let pivot = heads[start];
        var sum = 0.0;
        for (var c = 0u; c < d; c++) {
            sum += heads[start + c] - pivot;
        }
        mean = pivot + sum / f32(d);
        var squares = 0.0;
        for (var c = 0u; c < d; c++) {
            let centred = heads[start + c] - mean;
            squares = fma(centred, centred, squares);
        }
        inverse = inverseSqrt(squares / f32(d) + qk_params.eps);
    }
    if ((qk_params.flags & QK_ROPE) == 0u) {
        for (var c = 0u; c < d; c++) {
            heads[start + c] = normalised(start, c, mean, inverse);
        }
        return;
    }
    let cell = token % qk_params.tokens_per_frame;
    let position = vec2<f32>(f32(cell / qk_params.grid_width), f32(cell % qk_params.grid_width))
        + qk_params.position_offset;
    let half = d / 2u;
    let quarter = half / 2u;
    // Each pair is read and written by this thread alone, so rotating in place is safe.
    for (var part = 0u; part < 2u; part++) {
        for (var p = 0u; p < quarter; p++) {
            let a_at = part * half + p;
            let b_at = a_at + quarter;
            let frequency = exp2(-f32(2u * p) / f32(half) * qk_params.log2_base);
            let theta = position[part] * frequency;
            let cos_t = cos(theta);
            let sin_t = sin(theta);
            let a = normalised(start, a_at, mean, inverse);
            let b = normalised(start, b_at, mean, inverse);
            heads[start + a_at] = a * cos_t - b * sin_t;
            heads[start + b_at] = b * cos_t + a * sin_t;
        }
    }
}

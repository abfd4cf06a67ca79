// convolution.wgsl — 2D convolution (k x k, stride, zero padding) and transposed
// convolution with kernel = stride over channel-first tensors (MODEL.md §0), both as
// one implicit GEMM per "slice" s of the packed weights:
//
//   out[b, co, oy·step + s / step, ox·step + s % step] = relu_out?(bias[co] + residual[same]
//       + Σ_{ky, kx, ci} W_s[ky, kx, ci][co]
//                        · relu_in?(in[b, ci, oy·stride + ky − pad, ox·stride + kx − pad]))
//
// over the grid (oy, ox) of grid_height x grid_width. A convolution is one slice with
// step 1. A transposed convolution with kernel = stride = k is k² slices of a 1x1
// convolution: kernel = stride means every output pixel receives exactly one tap per
// input channel, from slice (y % k)·k + x % k of input pixel (y / k, x / k).
// Zero padding stays zero under relu_in. The residual is added before relu_out (ResNet
// BasicBlock: relu(conv + identity); DPT residual unit: conv + x without relu_out).
// The output is channel-first [B, Cout, H, W], and so is the residual. (The patch embeds,
// whose output is tokens, run as patchify + matmul: layout.wgsl.)
//
// Packed weights: W_s as rows r = (ky·k + kx)·Cin + ci of ceil(Cout/4) vec4 (output
// channels, zero-padded to 4), slices one after another, plus 16 vec4 of slack at the end
// (the widest channel block's, conv2d_subgroups': blocked reads past the last channel
// stay inside the buffer; they only feed accumulators that are never stored). pack_weights builds them from PyTorch layouts:
// src = co·out_stride + ci·in_stride + tap·tap_stride + s·slice_stride, which covers
// Conv2d [Cout, Cin, k, k] (out_stride Cin·k², in_stride k², tap_stride 1, one slice)
// and ConvTranspose2d [Cin, Cout, k, k] (out_stride k², in_stride Cout·k², one tap,
// slice_stride 1).
//
// Entry points (every one in 64-thread workgroups, grid folded past 65535):
//   pack_weights:        one thread per packed vec4 (without the slack).
//   conv2d_blocked:      Cpu profile. One workgroup per (slice, pixel tile, channel
//                        block), channel block fastest so neighbouring workgroups share
//                        the input tile; each invocation accumulates BLOCK_PIXELS pixels x
//                        BLOCK_VECS·4 channels in registers, loading weights as vec4.
//   conv2d_tiled:        Gpu profile. One workgroup per (slice, 64-pixel tile, 64-channel
//                        tile); the K loop stages a TILE_K x 64 patch tile (im2col on the
//                        fly) and a TILE_K x 64 weight tile in workgroup memory, each
//                        invocation owning an 8 x 8 register block of the 64 x 64 outputs.
// Bindings: 0 params, 1 input [B, Cin, H, W], 2 packed weights (vec4), 3 bias [Cout],
//           4 residual [B, Cout, H, W], 5 output (rw);
//           pack_weights: 6 pack params, 7 PyTorch weights, 8 packed weights (rw, vec4).
// Absent bias / residual are bound to any buffer and not read (flags).

struct Params {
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
    step: u32,         // output pixel = grid pixel · step + slice offset
    slices: u32,       // 1, or step² for a transposed convolution
    out_height: u32,
    out_width: u32,
    flags: u32,
    channel_vecs: u32, // vec4 per packed weight row: ceil(out_channels / 4)
    // convolution_gemm_subgroups.wgsl only, which runs a batch in chunks of images: the
    // chunk's first image (`batch` counts the chunk's), and log2 of the width of the
    // texture its input is copied into.
    first_image: u32,
    texel_shift: u32,
    _pad0: u32,
    _pad1: u32,
}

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
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

const HAS_BIAS: u32 = 1u;
const RELU_INPUT: u32 = 2u;
const RELU_OUTPUT: u32 = 4u;
const HAS_RESIDUAL: u32 = 8u;

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> input: array<f32>;
@group(0) @binding(2) var<storage, read> weights: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read> residual: array<f32>;
@group(0) @binding(5) var<storage, read_write> output: array<f32>;
@group(0) @binding(6) var<uniform> pack: PackParams;
@group(0) @binding(7) var<storage, read> source_weights: array<f32>;
@group(0) @binding(8) var<storage, read_write> packed_weights: array<vec4<f32>>;

@compute @workgroup_size(WORKGROUP)
fn pack_weights(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                @builtin(num_workgroups) groups: vec3<u32>) {
    let i = thread_index(wid, lid, groups);
    let rows = pack.slices * pack.taps * pack.in_channels;
    if (i >= rows * pack.channel_vecs) {
        return;
    }
    let row = i / pack.channel_vecs;
    let co4 = (i % pack.channel_vecs) * 4u;
    let ci = row % pack.in_channels;
    let tap = (row / pack.in_channels) % pack.taps;
    let slice = row / (pack.in_channels * pack.taps);
    let base = ci * pack.in_stride + tap * pack.tap_stride + slice * pack.slice_stride;
    var packed = vec4<f32>(0.0);
    for (var e = 0u; e < 4u; e++) {
        let co = co4 + e;
        if (co < pack.out_channels) {
            packed[e] = source_weights[base + co * pack.out_stride];
        }
    }
    packed_weights[i] = packed;
}

fn has(flag: u32) -> bool {
    return (params.flags & flag) != 0u;
}

// Where grid pixel (b, oy, ox) of `slice` lands in the output, for channel `co`.
fn output_index(b: u32, oy: u32, ox: u32, slice: u32, co: u32) -> u32 {
    let y = oy * params.step + slice / params.step;
    let x = ox * params.step + slice % params.step;
    let plane = params.out_height * params.out_width;
    return (b * params.out_channels + co) * plane + y * params.out_width + x;
}

// The epilogue shared by every variant: bias, residual, relu_out, store at `index`
// (output channel `co`).
fn store_at(index: u32, co: u32, sum: f32) {
    var value = sum;
    if (has(HAS_BIAS)) {
        value += bias[co];
    }
    if (has(HAS_RESIDUAL)) {
        value += residual[index];
    }
    if (has(RELU_OUTPUT)) {
        value = max(value, 0.0);
    }
    output[index] = value;
}

fn store(b: u32, oy: u32, ox: u32, slice: u32, co: u32, sum: f32) {
    if (co >= params.out_channels) {
        return;
    }
    store_at(output_index(b, oy, ox, slice, co), co, sum);
}

struct GridPixel {
    b: u32,
    oy: u32,
    ox: u32,
    inside: bool,
}

fn grid_pixel(p: u32) -> GridPixel {
    let cells = params.grid_height * params.grid_width;
    let total = params.batch * cells;
    let q = min(p, total - 1u);
    let b = q / cells;
    let r = q - b * cells;
    return GridPixel(b, r / params.grid_width, r % params.grid_width, p < total);
}

// conv2d_blocked's register block: 8 pixels (two quads of lanes of vectors) x 16 output
// channels, one mat4x4 accumulator per pixel whose columns are 4 consecutive output
// channel vec4. lavapipe runs every storage load as a loop over the SIMD lanes, so loads,
// not multiply-adds, set the speed: per input channel and tap an invocation loads 4 weight
// vec4 and 8 input values for 128 multiply-adds. The block is written out rather than
// looped over arrays: lavapipe keeps function-scope arrays in memory, which costs more
// than the loads themselves.
const BLOCK_VECS: u32 = 4u;
const BLOCK_PIXELS: u32 = 8u;

// Four of a block's pixels, one per vector lane.
struct Quad {
    b: vec4<u32>,
    oy: vec4<u32>,
    ox: vec4<u32>,
    inside: vec4<bool>,
    image: vec4<u32>,     // offset of the pixel's image in the input
    origin_y: vec4<i32>,  // top-left tap, before padding is added back
    origin_x: vec4<i32>,
}

// Grid pixels p, p + 64, p + 128, p + 192.
fn quad(p: u32) -> Quad {
    let g0 = grid_pixel(p);
    let g1 = grid_pixel(p + WORKGROUP);
    let g2 = grid_pixel(p + 2u * WORKGROUP);
    let g3 = grid_pixel(p + 3u * WORKGROUP);
    let b = vec4<u32>(g0.b, g1.b, g2.b, g3.b);
    let oy = vec4<u32>(g0.oy, g1.oy, g2.oy, g3.oy);
    let ox = vec4<u32>(g0.ox, g1.ox, g2.ox, g3.ox);
    return Quad(b, oy, ox, vec4<bool>(g0.inside, g1.inside, g2.inside, g3.inside),
                b * (params.in_channels * params.in_height * params.in_width),
                vec4<i32>(oy * params.stride) - i32(params.padding),
                vec4<i32>(ox * params.stride) - i32(params.padding));
}

// Tap (ky, kx) of a quad: the input offsets in channel 0, and 1 inside the image or 0 in
// the padding (which reads a clamped address and keeps 0).
struct QuadTap {
    offset: vec4<u32>,
    keep: vec4<f32>,
}

fn quad_tap(q: Quad, ky: u32, kx: u32) -> QuadTap {
    let y = q.origin_y + i32(ky);
    let x = q.origin_x + i32(kx);
    let last_y = vec4<i32>(i32(params.in_height) - 1);
    let last_x = vec4<i32>(i32(params.in_width) - 1);
    let inside = vec4<i32>(y >= vec4<i32>(0)) & vec4<i32>(y <= last_y) & vec4<i32>(x >= vec4<i32>(0))
        & vec4<i32>(x <= last_x);
    let offset = q.image + vec4<u32>(clamp(y, vec4<i32>(0), last_y)) * params.in_width
        + vec4<u32>(clamp(x, vec4<i32>(0), last_x));
    return QuadTap(offset, vec4<f32>(inside));
}

fn quad_values(t: QuadTap, channel_offset: u32, relu_in: bool) -> vec4<f32> {
    let o = t.offset + channel_offset;
    let v = vec4<f32>(input[o.x], input[o.y], input[o.z], input[o.w]) * t.keep;
    return select(v, max(v, vec4<f32>(0.0)), relu_in);
}

fn quad_store(q: Quad, j: u32, slice: u32, channel0: u32, sums: mat4x4<f32>) {
    if (!q.inside[j]) {
        return;
    }
    for (var c = 0u; c < 4u; c++) {
        for (var e = 0u; e < 4u; e++) {
            store(q.b[j], q.oy[j], q.ox[j], slice, channel0 + 4u * c + e, sums[c][e]);
        }
    }
}

// The (slice, tile of WORKGROUP·BLOCK_PIXELS grid pixels, channel block of `block_vecs`
// vec4) of workgroup `group`, channel block fastest so that neighbouring workgroups share
// the input tile; slice ≥ params.slices past the last workgroup.
struct BlockedTile {
    slice: u32,
    first_pixel: u32,
    channel_block: u32,
}

fn blocked_tile(group: u32, block_vecs: u32) -> BlockedTile {
    let channel_blocks = (params.channel_vecs + block_vecs - 1u) / block_vecs;
    let tile_pixels = WORKGROUP * BLOCK_PIXELS;
    let grid_pixels = params.batch * params.grid_height * params.grid_width;
    let pixel_tiles = (grid_pixels + tile_pixels - 1u) / tile_pixels;
    let tile = (group / channel_blocks) % pixel_tiles;
    return BlockedTile(group / (channel_blocks * pixel_tiles), tile * tile_pixels, group % channel_blocks);
}

@compute @workgroup_size(WORKGROUP)
fn conv2d_blocked(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                  @builtin(num_workgroups) groups: vec3<u32>) {
    let t = blocked_tile(wid.x + wid.y * groups.x, BLOCK_VECS);
    let slice = t.slice;
    let channel_block = t.channel_block;
    if (slice >= params.slices) {
        return;
    }
    let qa = quad(t.first_pixel + lid.x);
    let qb = quad(t.first_pixel + 4u * WORKGROUP + lid.x);
    let in_plane = params.in_height * params.in_width;
    let relu_in = has(RELU_INPUT);
    var acc0 = mat4x4<f32>();
    var acc1 = mat4x4<f32>();
    var acc2 = mat4x4<f32>();
    var acc3 = mat4x4<f32>();
    var acc4 = mat4x4<f32>();
    var acc5 = mat4x4<f32>();
    var acc6 = mat4x4<f32>();
    var acc7 = mat4x4<f32>();
    for (var ky = 0u; ky < params.kernel; ky++) {
        for (var kx = 0u; kx < params.kernel; kx++) {
            let ta = quad_tap(qa, ky, kx);
            let tb = quad_tap(qb, ky, kx);
            let tap_row = ((slice * params.kernel + ky) * params.kernel + kx) * params.in_channels;
            var row = tap_row * params.channel_vecs + channel_block * BLOCK_VECS;
            for (var ci = 0u; ci < params.in_channels; ci++) {
                let a = quad_values(ta, ci * in_plane, relu_in);
                let b = quad_values(tb, ci * in_plane, relu_in);
                let w = mat4x4<f32>(weights[row], weights[row + 1u], weights[row + 2u], weights[row + 3u]);
                acc0 += w * a.x;
                acc1 += w * a.y;
                acc2 += w * a.z;
                acc3 += w * a.w;
                acc4 += w * b.x;
                acc5 += w * b.y;
                acc6 += w * b.z;
                acc7 += w * b.w;
                row += params.channel_vecs;
            }
        }
    }
    let channel0 = channel_block * BLOCK_VECS * 4u;
    quad_store(qa, 0u, slice, channel0, acc0);
    quad_store(qa, 1u, slice, channel0, acc1);
    quad_store(qa, 2u, slice, channel0, acc2);
    quad_store(qa, 3u, slice, channel0, acc3);
    quad_store(qb, 0u, slice, channel0, acc4);
    quad_store(qb, 1u, slice, channel0, acc5);
    quad_store(qb, 2u, slice, channel0, acc6);
    quad_store(qb, 3u, slice, channel0, acc7);
}

const TILE: u32 = 64u;        // output pixels and output channels per workgroup tile
const TILE_K: u32 = 16u;      // reduction rows staged per step
const THREAD_BLOCK: u32 = 8u; // each invocation: 8 pixels x 8 channels

var<workgroup> patch_tile: array<array<f32, TILE>, TILE_K>;                // [k][pixel]
var<workgroup> weight_tile: array<array<vec4<f32>, TILE / 4u>, TILE_K>;   // [k][channel vec4]

@compute @workgroup_size(WORKGROUP)
fn conv2d_tiled(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                @builtin(num_workgroups) groups: vec3<u32>) {
    let group = wid.x + wid.y * groups.x;
    let channel_tiles = (params.out_channels + TILE - 1u) / TILE;
    let pixel_tiles = (params.batch * params.grid_height * params.grid_width + TILE - 1u) / TILE;
    let channel_tile = group % channel_tiles;
    let tile = (group / channel_tiles) % pixel_tiles;
    let slice = group / (channel_tiles * pixel_tiles);
    // Uniform per workgroup, so the early exit keeps every barrier in uniform control flow.
    if (slice >= params.slices) {
        return;
    }
    let in_plane = params.in_height * params.in_width;
    let taps = params.kernel * params.kernel;
    let reduction = taps * params.in_channels;
    let relu_in = has(RELU_INPUT);

    // The pixel this invocation gathers into patch_tile (column lid.x).
    let gather = grid_pixel(tile * TILE + lid.x);
    let gather_y = i32(gather.oy * params.stride) - i32(params.padding);
    let gather_x = i32(gather.ox * params.stride) - i32(params.padding);
    let gather_image = gather.b * params.in_channels * in_plane;
    // Its share of weight_tile: channel vec4 lid.x % 16 of rows lid.x / 16 + 4i.
    let weight_vec = lid.x % (TILE / 4u);
    let weight_row = lid.x / (TILE / 4u);
    let channel_vec = channel_tile * (TILE / 4u) + weight_vec;
    let slice_rows = slice * reduction;

    // Its register block: pixels pixel_group + 8i, channel vec4s 2·channel_group + {0, 1}.
    let pixel_group = lid.x % THREAD_BLOCK;
    let channel_group = lid.x / THREAD_BLOCK;
    var acc: array<array<vec4<f32>, 2>, THREAD_BLOCK>;

    for (var k0 = 0u; k0 < reduction; k0 += TILE_K) {
        // Row k = (ky·k + kx)·Cin + ci: decoded once per step, then advanced row by row
        // (the divisions would otherwise cost as much as the step's multiply-adds).
        let tap = k0 / params.in_channels;
        var ci = k0 - tap * params.in_channels;
        var ky = tap / params.kernel;
        var kx = tap - ky * params.kernel;
        for (var kk = 0u; kk < TILE_K; kk++) {
            let y = gather_y + i32(ky);
            let x = gather_x + i32(kx);
            let inside = k0 + kk < reduction && y >= 0 && y < i32(params.in_height) && x >= 0
                && x < i32(params.in_width);
            var v = 0.0;
            if (inside) {
                v = input[gather_image + ci * in_plane + u32(y) * params.in_width + u32(x)];
            }
            if (relu_in) {
                v = max(v, 0.0);
            }
            patch_tile[kk][lid.x] = v;
            ci += 1u;
            if (ci == params.in_channels) {
                ci = 0u;
                kx += 1u;
                if (kx == params.kernel) {
                    kx = 0u;
                    ky += 1u;
                }
            }
        }
        for (var r = weight_row; r < TILE_K; r += WORKGROUP / (TILE / 4u)) {
            let k = k0 + r;
            var w = vec4<f32>(0.0);
            if (k < reduction && channel_vec < params.channel_vecs) {
                w = weights[(slice_rows + k) * params.channel_vecs + channel_vec];
            }
            weight_tile[r][weight_vec] = w;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < TILE_K; kk++) {
            let w0 = weight_tile[kk][2u * channel_group];
            let w1 = weight_tile[kk][2u * channel_group + 1u];
            for (var i = 0u; i < THREAD_BLOCK; i++) {
                let a = vec4<f32>(patch_tile[kk][pixel_group + THREAD_BLOCK * i]);
                acc[i][0] = fma(a, w0, acc[i][0]);
                acc[i][1] = fma(a, w1, acc[i][1]);
            }
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < THREAD_BLOCK; i++) {
        let px = grid_pixel(tile * TILE + pixel_group + THREAD_BLOCK * i);
        if (!px.inside) {
            continue;
        }
        for (var c = 0u; c < 2u; c++) {
            for (var e = 0u; e < 4u; e++) {
                let co = channel_tile * TILE + (2u * channel_group + c) * 4u + e;
                store(px.b, px.oy, px.ox, slice, co, acc[i][c][e]);
            }
        }
    }
}

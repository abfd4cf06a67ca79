// convolution_gemm_subgroups.wgsl — convolution.wgsl's conv2d (k x k, stride, zero
// padding, the same fusions and output layouts) as an implicit GEMM on
// matmul_subgroups.wgsl's 64 x 64 subgroup blocks, for CPU rasterisers whose subgroups
// are SUBGROUP_LANES = 8 lanes (lavapipe at 256 bits), where Cin is a multiple of 4:
//
//   Y[p, co] = Σ_{ky, kx, ci} X[p; ky, kx, ci] · W[co, ci, ky, kx],   p = (b, oy, ox),
//
// with K ordered (ky, kx, ci), so that one K-quad is four input channels at one tap.
// elementwise.wgsl, matmul.wgsl and matmul_subgroups.wgsl are compiled in front of this
// file: the blocks, broadcasts, texel weights and multiply-adds are matmul_subgroups';
// only where a row of X comes from (a pixel's receptive field in the channel-first
// image, zero outside it) and where an output goes (channel-first or token-major, with
// bias / residual / ReLU) differ.
//
// Why: conv2d_subgroups shares weights across lanes and loads 8 input values per
// channel and tap for 512 multiply-adds a lane; here a lane loads 8 quads of 4 channels
// (8 pixels) and 8 weight texels per K-quad for 2048, and W comes as texels (one vector
// fetch for all lanes). On lavapipe this ran the head's 3x3 convolutions at the
// matmul's rate instead of ~60% of it (cargo xtask bench-spatial).
//
// Weights: rgba32float texels, Cout rows of k²·Cin/4, texel (tap·Cin/4 + c, co) =
// W[co, 4c … 4c + 3, ky, kx] with tap = ky·k + kx (Convolution::conv2d_weights packs
// them on the host).
// Bindings: those of convolution.wgsl that the kernel reads, and matmul's texels:
//   0 params (convolution.wgsl's Params), 1 input [B, Cin, H, W], 3 bias [Cout],
//   4 residual (output layout), 5 output (rw), 6 weight texels.
// Dispatch: as matmul_subgroups over M = B·Ho·Wo rows and N = Cout columns: one
// subgroup per 64x64 block, ceil(ceil(M/64)·ceil(Cout/64)·8 / 64) workgroups of 64,
// folded past 65535.

struct ConvParams {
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
    step: u32,
    slices: u32,
    out_height: u32,
    out_width: u32,
    flags: u32,
    channel_vecs: u32,
}

// convolution.wgsl's flag bits.
const CONV_BIAS: u32 = 1u;
const CONV_RELU_INPUT: u32 = 2u;
const CONV_RELU_OUTPUT: u32 = 4u;
const CONV_RESIDUAL: u32 = 8u;
const CONV_TOKEN_MAJOR: u32 = 16u;

// Bindings 0, 1 and 4 are matmul.wgsl's params, x and gamma, which this entry point does
// not read; bias (3), y (5) and weight_texels (6) are matmul's own.
@group(0) @binding(0) var<uniform> conv: ConvParams;
@group(0) @binding(1) var<storage, read> image: array<f32>;
@group(0) @binding(4) var<storage, read> conv_residual: array<f32>;

fn conv_has(flag: u32) -> bool {
    return (conv.flags & flag) != 0u;
}

// Four output pixels' receptive fields: the offset of their image in the input and the
// input row and column of their top-left tap (negative in the padding).
struct Fields {
    image: vec4<u32>,
    y: vec4<i32>,
    x: vec4<i32>,
}

fn fields(pixels: vec4<u32>) -> Fields {
    let plane = vec4(conv.out_height * conv.out_width);
    let within = pixels % plane;
    let oy = within / vec4(conv.out_width);
    let ox = within % vec4(conv.out_width);
    let pad = vec4(i32(conv.padding));
    return Fields((pixels / plane) * conv.in_channels * conv.in_height * conv.in_width,
                  vec4<i32>(oy * conv.stride) - pad, vec4<i32>(ox * conv.stride) - pad);
}

// The four pixels' input at tap (ky, kx): the offset of channel 0 and whether it lies
// inside the image (the offset of a tap in the padding is its image's first value, read
// and then zeroed).
struct Taps {
    offset: vec4<u32>,
    inside: vec4<bool>,
}

fn taps(f: Fields, ky: u32, kx: u32) -> Taps {
    let iy = f.y + vec4(i32(ky));
    let ix = f.x + vec4(i32(kx));
    let inside = (iy >= vec4(0)) & (iy < vec4(i32(conv.in_height))) & (ix >= vec4(0))
        & (ix < vec4(i32(conv.in_width)));
    let within = select(vec4(0), iy * i32(conv.in_width) + ix, inside);
    return Taps(f.image + vec4<u32>(within), inside);
}

// Channels c … c + 3 of one pixel's tap: a row of X at one K-quad.
fn image_quad(offset: u32, inside: bool, c: u32) -> vec4<f32> {
    let plane = conv.in_height * conv.in_width;
    let at = offset + c * plane;
    let v = vec4(image[at], image[at + plane], image[at + 2u * plane], image[at + 3u * plane]);
    let relu = select(v, max(v, vec4(0.0)), conv_has(CONV_RELU_INPUT));
    return select(vec4(0.0), relu, inside);
}

// Rows 16g … 16g + 15 of the block at channels c …: lane l reads row 16g + l (`low`)
// and 16g + 8 + l (`high`), as matmul_subgroups' x loads.
fn shared_taps(t: Taps, low: u32, high: u32, c: u32) -> Quads16 {
    return shared_rows(image_quad(t.offset[low], t.inside[low], c), image_quad(t.offset[high], t.inside[high], c));
}

fn conv_store(pixel: u32, channel: u32, v: f32) {
    let plane = conv.out_height * conv.out_width;
    if (pixel >= conv.batch * plane || channel >= conv.out_channels) {
        return;
    }
    let b = pixel / plane;
    let p = pixel % plane;
    let index = select((b * conv.out_channels + channel) * plane + p, pixel * conv.out_channels + channel,
                       conv_has(CONV_TOKEN_MAJOR));
    var out = v;
    if (conv_has(CONV_BIAS)) {
        out += bias[channel];
    }
    if (conv_has(CONV_RESIDUAL)) {
        out += conv_residual[index];
    }
    if (conv_has(CONV_RELU_OUTPUT)) {
        out = max(out, 0.0);
    }
    y[index] = out;
}

@compute @workgroup_size(WORKGROUP)
fn conv2d_gemm_subgroups(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                         @builtin(num_workgroups) groups: vec3<u32>,
                         @builtin(subgroup_invocation_id) lane: u32) {
    // matmul_subgroups' block and lane split: rows are output pixels, columns output
    // channels. Subgroups past the last block compute a clamped copy and store nothing.
    let subgroup = thread_index(wid, lid, groups) / SUBGROUP_LANES;
    let m = conv.batch * conv.out_height * conv.out_width;
    let n = conv.out_channels;
    let blocks_n = (n + SUBGROUP_LANES * LANE_COLS - 1u) / (SUBGROUP_LANES * LANE_COLS);
    let row = (subgroup / blocks_n) * SUBGROUP_ROWS;
    let col = (subgroup % blocks_n) * SUBGROUP_LANES * LANE_COLS + lane * LANE_COLS;
    let k4 = conv.in_channels / 4u;
    let w0 = quad_rows(col, n);
    let w1 = quad_rows(col + 4u, n);
    let steps = vec4(0u, 8u, 16u, 24u);
    let last = vec4(m - 1u);
    let lo = fields(min(vec4(row + lane) + steps, last));
    let hi = fields(min(vec4(row + lane + 32u) + steps, last));
    var a0: Rows16; var a1: Rows16; var a2: Rows16; var a3: Rows16;
    for (var ky = 0u; ky < conv.kernel; ky++) {
        for (var kx = 0u; kx < conv.kernel; kx++) {
            let tl = taps(lo, ky, kx);
            let th = taps(hi, ky, kx);
            var k = (ky * conv.kernel + kx) * k4;
            for (var c = 0u; c < conv.in_channels; c += 4u) {
                let wk = Pair(w_texel_quad(w0, k), w_texel_quad(w1, k));
                a0 = rows16_step(a0, shared_taps(tl, 0u, 1u, c), wk);
                a1 = rows16_step(a1, shared_taps(tl, 2u, 3u, c), wk);
                a2 = rows16_step(a2, shared_taps(th, 0u, 1u, c), wk);
                a3 = rows16_step(a3, shared_taps(th, 2u, 3u, c), wk);
                k++;
            }
        }
    }
    // matmul_subgroups' store loop (one compiled epilogue): quad i holds pixels
    // row + 4·(i / 2) … and channels col + 4·(i % 2) …, entry [j][q] = (pixel q, channel j).
    var quads = array<mat4x4<f32>, 32>(
        a0.p0.q0, a0.p0.q1, a0.p1.q0, a0.p1.q1, a0.p2.q0, a0.p2.q1, a0.p3.q0, a0.p3.q1,
        a1.p0.q0, a1.p0.q1, a1.p1.q0, a1.p1.q1, a1.p2.q0, a1.p2.q1, a1.p3.q0, a1.p3.q1,
        a2.p0.q0, a2.p0.q1, a2.p1.q0, a2.p1.q1, a2.p2.q0, a2.p2.q1, a2.p3.q0, a2.p3.q1,
        a3.p0.q0, a3.p0.q1, a3.p1.q0, a3.p1.q1, a3.p2.q0, a3.p2.q1, a3.p3.q0, a3.p3.q1);
    for (var i = 0u; i < 32u; i++) {
        for (var j = 0u; j < 4u; j++) {
            for (var q = 0u; q < 4u; q++) {
                conv_store(row + 4u * (i / 2u) + q, col + 4u * (i % 2u) + j, quads[i][j][q]);
            }
        }
    }
}

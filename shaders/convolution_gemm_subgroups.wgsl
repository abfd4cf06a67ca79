// convolution_gemm_subgroups.wgsl — convolution.wgsl's conv2d (k x k, stride, zero
// padding, the same fusions) as an implicit GEMM on
// matmul_subgroups.wgsl's 16 x 64 subgroup blocks, for CPU rasterisers whose subgroups
// are SUBGROUP_LANES = 8 lanes (lavapipe at 256 bits), where Cin is a multiple of 4:
//
//   Y[p, co] = Σ_{ky, kx, ci} X[p; ky, kx, ci] · W[co, ci, ky, kx],   p = (b, oy, ox),
//
// with K ordered (ky, kx, ci), so that one K-quad is four input channels at one tap.
// elementwise.wgsl, matmul.wgsl, matmul_subgroups.wgsl and convolution.wgsl are compiled
// in front of this file: the blocks, broadcasts, texel weights and multiply-adds are
// matmul_subgroups'; the params, bindings and epilogue (bias, residual, ReLU) are
// convolution.wgsl's. This file has where a row of X comes from (a pixel's receptive
// field in the chunk's input texels, zero outside it) and where an output goes.
//
// Why: conv2d_subgroups shares weights across lanes and loads 8 input values per
// channel and tap for 512 multiply-adds a lane; here a lane loads 2 quads of 4 channels
// (2 pixels) and 8 weight texels per K-quad for 512, and W comes as texels (one vector
// fetch for all lanes). On lavapipe this ran the head's 3x3 convolutions at the
// matmul's rate instead of ~60% of it (cargo xtask bench-spatial). The input comes as
// texels too, for matmul_subgroups' reason: lavapipe fetches a texel for all lanes at
// once, where the four storage loads of a quad are four loops over the lanes that insert
// each lane's value through the stack.
//
// Input texels (conv2d_input_texels writes them, one chunk of images at a time): texel
// t = ((b·Cin/4 + c)·H + y)·W + x holds channels 4c … 4c + 3 of pixel (y, x) of the
// chunk's image b, input ReLU applied, at (t mod 2^texel_shift, t >> texel_shift): a
// texture of power-of-two width filled row after row, whatever the image's sides.
//
// Weights: rgba32float texels, Cout rows of k²·Cin/4 and matmul_subgroups' padding,
// texel (tap·Cin/4 + c, co) = W[co, 4c … 4c + 3, ky, kx] with tap = ky·k + kx
// (Convolution::conv2d_weights packs them on the host).
// Bindings: those of convolution.wgsl that the kernels read, and matmul_subgroups'
// texels:
//   conv2d_input_texels: 0 params, 1 input [B, Cin, H, W], 8 x_texels_out (the input
//     texels, written);
//   conv2d_gemm_subgroups: 0 params, 7 x_texels (the input texels), 6 weight_texels
//     (both read-only storage textures, for matmul_subgroups' reason),
//     3 bias [Cout], 4 residual [B, Cout, Ho, Wo], 5 output (rw). One slice, step 1:
//     the grid is the output.
// Dispatch: conv2d_input_texels one thread per texel of the chunk,
// ceil(chunk·Cin/4·H·W / 64) workgroups of 64; conv2d_gemm_subgroups as
// matmul_subgroups over M = chunk·Ho·Wo rows and N = Cout columns: one subgroup per
// 16x64 block, ceil(ceil(M/16)·ceil(Cout/64)·8 / 64) workgroups of 64. Both folded past
// 65535.

fn texel_at(t: u32) -> vec2<u32> {
    return vec2(t & ((1u << params.texel_shift) - 1u), t >> params.texel_shift);
}

@compute @workgroup_size(WORKGROUP)
fn conv2d_input_texels(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                       @builtin(num_workgroups) groups: vec3<u32>) {
    let t = thread_index(wid, lid, groups);
    let plane = params.in_height * params.in_width;
    let quads = params.in_channels / 4u;
    if (t >= params.batch * quads * plane) {
        return;
    }
    // Quad plane q = b·Cin/4 + c of the chunk starts at channel 4q of its first image.
    let q = t / plane;
    let at = (params.first_image * quads + q) * 4u * plane + (t - q * plane);
    let v = vec4(input[at], input[at + plane], input[at + 2u * plane], input[at + 3u * plane]);
    textureStore(x_texels_out, texel_at(t), select(v, max(v, vec4(0.0)), has(RELU_INPUT)));
}

// Two output pixels' receptive fields (a lane's rows of the block): the first input
// texel of their image and the input row and column of their top-left tap (negative in
// the padding).
struct Fields {
    image: vec2<u32>,
    y: vec2<i32>,
    x: vec2<i32>,
}

fn fields(pixels: vec2<u32>) -> Fields {
    let plane = vec2(params.out_height * params.out_width);
    let within = pixels % plane;
    let oy = within / vec2(params.out_width);
    let ox = within % vec2(params.out_width);
    let pad = vec2(i32(params.padding));
    return Fields((pixels / plane) * (params.in_channels / 4u) * params.in_height * params.in_width,
                  vec2<i32>(oy * params.stride) - pad, vec2<i32>(ox * params.stride) - pad);
}

// The two pixels' input at tap (ky, kx): the texel of channels 0 … 3 and whether it lies
// inside the image (the texel of a tap in the padding is its image's first, fetched and
// then zeroed).
struct Taps {
    texel: vec2<u32>,
    inside: vec2<bool>,
}

fn taps(f: Fields, ky: u32, kx: u32) -> Taps {
    let iy = f.y + vec2(i32(ky));
    let ix = f.x + vec2(i32(kx));
    let inside = (iy >= vec2(0)) & (iy < vec2(i32(params.in_height))) & (ix >= vec2(0))
        & (ix < vec2(i32(params.in_width)));
    let within = select(vec2(0), iy * i32(params.in_width) + ix, inside);
    return Taps(f.image + vec2<u32>(within), inside);
}

// Channels 4c … 4c + 3 of one pixel's tap: a row of X at one K-quad.
fn image_quad(texel: u32, inside: bool, c: u32) -> vec4<f32> {
    let v = textureLoad(x_texels, texel_at(texel + c * params.in_height * params.in_width));
    return select(vec4(0.0), v, inside);
}

// The block's 16 rows at channel quad c: lane l reads row l and row 8 + l, as
// matmul_subgroups' x loads.
fn shared_taps(t: Taps, c: u32) -> Quads16 {
    return shared_rows(image_quad(t.texel.x, t.inside.x, c), image_quad(t.texel.y, t.inside.y, c));
}

@compute @workgroup_size(WORKGROUP)
fn conv2d_gemm_subgroups(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                         @builtin(num_workgroups) groups: vec3<u32>,
                         @builtin(subgroup_invocation_id) lane: u32) {
    // matmul_subgroups' block and lane split: rows are output pixels, columns output
    // channels. Subgroups past the last block compute a clamped copy and store nothing.
    let subgroup = thread_index(wid, lid, groups) / SUBGROUP_LANES;
    let m = params.batch * params.out_height * params.out_width;
    let n = params.out_channels;
    let blocks_n = (n + SUBGROUP_LANES * LANE_COLS - 1u) / (SUBGROUP_LANES * LANE_COLS);
    let row = (subgroup / blocks_n) * SUBGROUP_ROWS;
    let col = (subgroup % blocks_n) * SUBGROUP_LANES * LANE_COLS + lane * LANE_COLS;
    let k4 = params.in_channels / 4u;
    let w0 = quad_rows(col, n);
    let w1 = quad_rows(col + 4u, n);
    let pixels = fields(min(vec2(row + lane, row + lane + 8u), vec2(m - 1u)));
    var acc: Rows16;
    for (var ky = 0u; ky < params.kernel; ky++) {
        for (var kx = 0u; kx < params.kernel; kx++) {
            let t = taps(pixels, ky, kx);
            let k = (ky * params.kernel + kx) * k4;
            for (var c = 0u; c < k4; c++) {
                let wk = Pair(w_texel_quad(w0, k + c), w_texel_quad(w1, k + c));
                acc = rows16_step(acc, shared_taps(t, c), wk);
            }
        }
    }
    // convolution.wgsl's epilogue over matmul_subgroups' quads, at indices computed here
    // rather than by its store (whose transposed-convolution slices cost two integer
    // divisions per output, scalar on lavapipe: ~15% of a 1x1 convolution). Pixels past
    // M and channels past Cout are dropped; the chunk's image b is first_image + b of the
    // output.
    let plane = params.out_height * params.out_width;
    var quads = block_quads(acc);
    for (var i = 0u; i < 8u; i++) {
        for (var q = 0u; q < 4u; q++) {
            let pixel = row + 4u * (i / 2u) + q;
            let b = pixel / plane;
            let within = pixel - b * plane;
            for (var j = 0u; j < 4u; j++) {
                let co = col + 4u * (i % 2u) + j;
                if (pixel < m && co < n) {
                    store_at(((params.first_image + b) * n + co) * plane + within, co, quads[i][j][q]);
                }
            }
        }
    }
}

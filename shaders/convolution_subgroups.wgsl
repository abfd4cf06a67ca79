// convolution_subgroups.wgsl — convolution.wgsl's conv2d (and transposed-conv slices) for
// CPU rasterisers whose subgroups are SUBGROUP_LANES = 8 lanes (lavapipe at 256 bits).
// convolution.wgsl is compiled in front of this file: the same Params, bindings, packed
// weights, pixel quads and epilogue; a module of its own because subgroup builtins do
// not validate on a device without subgroups.
//
// Why subgroups: in conv2d_blocked every invocation of a workgroup works on the same
// block of output channels and loads the same weight vec4 itself, and on lavapipe each
// storage load is a scalar loop over the SIMD lanes. Here each invocation accumulates
// BLOCK_PIXELS = 8 pixels (conv2d_blocked's two quads) x SUBGROUP_VECS·4 = 64 output
// channels; per input channel and tap each lane loads two of the block's 16 weight vec4
// and subgroupBroadcast (a register shuffle) hands all 16 to every lane: 8 input values
// and 2 vec4 loaded per lane for 512 multiply-adds, against 8 values and 4 vec4 for 128.
// (32 channels measured ~10% slower on the head's convolutions, 16 pixels slower still.)
//
// Bindings: those of convolution.wgsl. Dispatch: as conv2d_blocked, with channel blocks
// of 64: one workgroup of 64 per (slice, 512-pixel tile, channel block), channel block
// fastest, folded past 65535. The host picks this variant only where the device has
// subgroups of exactly 8 lanes.

const SUBGROUP_VECS: u32 = 16u;

// Four of the block's weight columns (channel vec4) for one input channel and tap, from
// the vec4 lanes 0-3 or 4-7 loaded; subgroupBroadcast takes constant lanes.
fn weights_of_lanes_0_to_3(v: vec4<f32>) -> mat4x4<f32> {
    return mat4x4<f32>(subgroupBroadcast(v, 0u), subgroupBroadcast(v, 1u), subgroupBroadcast(v, 2u),
                       subgroupBroadcast(v, 3u));
}

fn weights_of_lanes_4_to_7(v: vec4<f32>) -> mat4x4<f32> {
    return mat4x4<f32>(subgroupBroadcast(v, 4u), subgroupBroadcast(v, 5u), subgroupBroadcast(v, 6u),
                       subgroupBroadcast(v, 7u));
}

// The block's 64 channels of weights for one input channel and tap: lane l loaded
// channel vec4 l (`first`) and 8 + l (`second`).
struct BlockWeights {
    w0: mat4x4<f32>,
    w1: mat4x4<f32>,
    w2: mat4x4<f32>,
    w3: mat4x4<f32>,
}

fn block_weights(first: vec4<f32>, second: vec4<f32>) -> BlockWeights {
    return BlockWeights(weights_of_lanes_0_to_3(first), weights_of_lanes_4_to_7(first),
                        weights_of_lanes_0_to_3(second), weights_of_lanes_4_to_7(second));
}

// acc + w·s as fma per column (`acc += w * s` would round the product separately).
fn mad(acc: mat4x4<f32>, w: mat4x4<f32>, s: f32) -> mat4x4<f32> {
    return mat4x4<f32>(fma(w[0], vec4(s), acc[0]), fma(w[1], vec4(s), acc[1]), fma(w[2], vec4(s), acc[2]),
                       fma(w[3], vec4(s), acc[3]));
}

// 16 output channels of a quad's four pixels.
struct QuadSums {
    p0: mat4x4<f32>,
    p1: mat4x4<f32>,
    p2: mat4x4<f32>,
    p3: mat4x4<f32>,
}

fn quad_step(acc: QuadSums, w: mat4x4<f32>, v: vec4<f32>) -> QuadSums {
    return QuadSums(mad(acc.p0, w, v.x), mad(acc.p1, w, v.y), mad(acc.p2, w, v.z), mad(acc.p3, w, v.w));
}

// The block's 64 channels of a quad's four pixels.
struct BlockSums {
    c0: QuadSums,
    c1: QuadSums,
    c2: QuadSums,
    c3: QuadSums,
}

fn block_step(acc: BlockSums, w: BlockWeights, v: vec4<f32>) -> BlockSums {
    return BlockSums(quad_step(acc.c0, w.w0, v), quad_step(acc.c1, w.w1, v), quad_step(acc.c2, w.w2, v),
                     quad_step(acc.c3, w.w3, v));
}

fn quad_sums_store(q: Quad, slice: u32, channel0: u32, sums: QuadSums) {
    quad_store(q, 0u, slice, channel0, sums.p0);
    quad_store(q, 1u, slice, channel0, sums.p1);
    quad_store(q, 2u, slice, channel0, sums.p2);
    quad_store(q, 3u, slice, channel0, sums.p3);
}

fn block_store(q: Quad, slice: u32, channel0: u32, sums: BlockSums) {
    quad_sums_store(q, slice, channel0, sums.c0);
    quad_sums_store(q, slice, channel0 + 16u, sums.c1);
    quad_sums_store(q, slice, channel0 + 32u, sums.c2);
    quad_sums_store(q, slice, channel0 + 48u, sums.c3);
}

@compute @workgroup_size(WORKGROUP)
fn conv2d_subgroups(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                    @builtin(num_workgroups) groups: vec3<u32>,
                    @builtin(subgroup_invocation_id) lane: u32) {
    let t = blocked_tile(wid.x + wid.y * groups.x, SUBGROUP_VECS);
    let slice = t.slice;
    let channel_block = t.channel_block;
    // The same for the whole workgroup: no subgroup is split.
    if (slice >= params.slices) {
        return;
    }
    let qa = quad(t.first_pixel + lid.x);
    let qb = quad(t.first_pixel + 4u * WORKGROUP + lid.x);
    let in_plane = params.in_height * params.in_width;
    let relu_in = has(RELU_INPUT);
    var sums_a: BlockSums;
    var sums_b: BlockSums;
    for (var ky = 0u; ky < params.kernel; ky++) {
        for (var kx = 0u; kx < params.kernel; kx++) {
            let ta = quad_tap(qa, ky, kx);
            let tb = quad_tap(qb, ky, kx);
            let tap_row = ((slice * params.kernel + ky) * params.kernel + kx) * params.in_channels;
            // Past the block's last channel vec4 the lanes read the next row (or the
            // buffer's slack): accumulators that are never stored.
            var row = tap_row * params.channel_vecs + channel_block * SUBGROUP_VECS + lane;
            for (var ci = 0u; ci < params.in_channels; ci++) {
                let w = block_weights(weights[row], weights[row + 8u]);
                sums_a = block_step(sums_a, w, quad_values(ta, ci * in_plane, relu_in));
                sums_b = block_step(sums_b, w, quad_values(tb, ci * in_plane, relu_in));
                row += params.channel_vecs;
            }
        }
    }
    let channel0 = channel_block * SUBGROUP_VECS * 4u;
    block_store(qa, slice, channel0, sums_a);
    block_store(qb, slice, channel0, sums_b);
}

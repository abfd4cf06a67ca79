// resample.wgsl — resizes and re-arrangements of feature grids with PyTorch semantics.
//
// resize_bilinear:          [P, h, w] → [P, H, W] over P = B·C planes (F.interpolate,
//                           mode='bilinear', no antialias). align_corners: source
//                           i·(in−1)/(out−1); otherwise max((i+0.5)·in/out − 0.5, 0). Taps
//                           floor(src) and floor(src)+1, both clamped to in−1.
// resize_bicubic_pos_embed: DINOv2's position-embedding resize (MODEL.md §5.1): pos_embed
//                           [1, 1 + P·P, C] → [1 + H·W, C], row 0 (cls) copied, the P x P
//                           token grid resized bicubically (Keys a = −0.75, align_corners
//                           false, PyTorch's scale_factor semantics: source (i+0.5)/sf − 0.5
//                           with the given sf, unclamped; the four taps clamped to the border).
// pixel_shuffle:            [B, C·r², H, W] → [B, C, H·r, W·r],
//                           out[b, c, y, x] = in[b, c·r² + (y % r)·r + x % r, y / r, x / r].
// `scale` is the source step per output pixel (y, x): in/out or (in−1)/(out−1) for
// bilinear, 1/sf for bicubic (exactly 1 gives the identity).
// Bindings: 0 params, 1 input, 2 output (rw).
// Dispatch: one thread per output value, ceil(count / 64) workgroups, folded.

struct Params {
    planes: u32,        // B·C planes of the output (bicubic: channels C)
    in_height: u32,
    in_width: u32,
    out_height: u32,
    out_width: u32,
    factor: u32,        // pixel_shuffle r
    align_corners: u32,
    _pad: u32,
    scale: vec4<f32>,   // y, x
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> input: array<f32>;
@group(0) @binding(2) var<storage, read_write> output: array<f32>;

struct LinearTaps {
    lo: u32,
    hi: u32,
    weight_hi: f32,
}

fn linear_taps(i: u32, scale: f32, size: u32) -> LinearTaps {
    var src = f32(i) * scale;
    if (params.align_corners == 0u) {
        src = max((f32(i) + 0.5) * scale - 0.5, 0.0);
    }
    let lo = min(u32(src), size - 1u);
    return LinearTaps(lo, min(lo + 1u, size - 1u), src - f32(lo));
}

@compute @workgroup_size(WORKGROUP)
fn resize_bilinear(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                   @builtin(num_workgroups) groups: vec3<u32>) {
    let t = thread_index(wid, lid, groups);
    let out_plane = params.out_height * params.out_width;
    if (t >= params.planes * out_plane) {
        return;
    }
    let plane = t / out_plane;
    let r = t % out_plane;
    let ty = linear_taps(r / params.out_width, params.scale.x, params.in_height);
    let tx = linear_taps(r % params.out_width, params.scale.y, params.in_width);
    let base = plane * params.in_height * params.in_width;
    let row_lo = base + ty.lo * params.in_width;
    let row_hi = base + ty.hi * params.in_width;
    let top = mix(input[row_lo + tx.lo], input[row_lo + tx.hi], tx.weight_hi);
    let bottom = mix(input[row_hi + tx.lo], input[row_hi + tx.hi], tx.weight_hi);
    output[t] = mix(top, bottom, ty.weight_hi);
}

// Keys' cubic convolution weights (a = −0.75, PyTorch's bicubic) of the taps
// floor(src) − 1 … floor(src) + 2 at fraction t.
fn cubic_weights(t: f32) -> vec4<f32> {
    let a = -0.75;
    let near = vec2<f32>(t, 1.0 - t);
    let far = vec2<f32>(t + 1.0, 2.0 - t);
    let n = ((a + 2.0) * near - (a + 3.0)) * near * near + 1.0;
    let f = ((a * far - 5.0 * a) * far + 8.0 * a) * far - 4.0 * a;
    return vec4<f32>(f.x, n.x, n.y, f.y);
}

struct CubicTaps {
    index: vec4<u32>,
    weight: vec4<f32>,
}

fn cubic_taps(i: u32, inverse_scale: f32, size: u32) -> CubicTaps {
    let src = (f32(i) + 0.5) * inverse_scale - 0.5;
    let base = floor(src);
    let index = clamp(vec4<i32>(i32(base)) + vec4<i32>(-1, 0, 1, 2), vec4<i32>(0), vec4<i32>(i32(size) - 1));
    return CubicTaps(vec4<u32>(index), cubic_weights(src - base));
}

@compute @workgroup_size(WORKGROUP)
fn resize_bicubic_pos_embed(@builtin(workgroup_id) wid: vec3<u32>,
                            @builtin(local_invocation_id) lid: vec3<u32>,
                            @builtin(num_workgroups) groups: vec3<u32>) {
    let t = thread_index(wid, lid, groups);
    let channels = params.planes;
    let cells = params.out_height * params.out_width;
    if (t >= (1u + cells) * channels) {
        return;
    }
    let token = t / channels;
    let c = t % channels;
    if (token == 0u) {
        output[t] = input[c];
        return;
    }
    let cell = token - 1u;
    let ty = cubic_taps(cell / params.out_width, params.scale.x, params.in_height);
    let tx = cubic_taps(cell % params.out_width, params.scale.y, params.in_width);
    var sum = 0.0;
    for (var a = 0u; a < 4u; a++) {
        let row = 1u + ty.index[a] * params.in_width;
        var along = 0.0;
        for (var b = 0u; b < 4u; b++) {
            along += tx.weight[b] * input[(row + tx.index[b]) * channels + c];
        }
        sum += ty.weight[a] * along;
    }
    output[t] = sum;
}

@compute @workgroup_size(WORKGROUP)
fn pixel_shuffle(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                 @builtin(num_workgroups) groups: vec3<u32>) {
    let t = thread_index(wid, lid, groups);
    let out_plane = params.out_height * params.out_width;
    if (t >= params.planes * out_plane) {
        return;
    }
    let plane = t / out_plane; // b·C + c
    let r = t % out_plane;
    let y = r / params.out_width;
    let x = r % params.out_width;
    let f = params.factor;
    let source_plane = plane * f * f + (y % f) * f + x % f;
    output[t] = input[(source_plane * params.in_height + y / f) * params.in_width + x / f];
}

// pooling.wgsl — max pooling with PyTorch semantics (max_pool2d, ceil_mode=False): a
// k x k window with stride s over a zero-based grid padded by p on every side, padded
// taps counting as −inf (so a window always holds at least one real pixel when p < k),
// output side (n + 2p − k) / s + 1. The ResNet stem uses 3 x 3 / 2, padding 1.
// Bindings: 0 params, 1 input [B, C, H, W], 2 output [B, C, Ho, Wo] (rw).
// Dispatch: one thread per output value, ceil(B·C·Ho·Wo / 64) workgroups, folded.

struct Params {
    planes: u32, // B·C
    in_height: u32,
    in_width: u32,
    out_height: u32,
    out_width: u32,
    kernel: u32,
    stride: u32,
    padding: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> input: array<f32>;
@group(0) @binding(2) var<storage, read_write> output: array<f32>;

@compute @workgroup_size(WORKGROUP)
fn max_pool2d(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
              @builtin(num_workgroups) groups: vec3<u32>) {
    let t = thread_index(wid, lid, groups);
    let out_plane = params.out_height * params.out_width;
    if (t >= params.planes * out_plane) {
        return;
    }
    let plane = t / out_plane;
    let r = t % out_plane;
    let y0 = i32((r / params.out_width) * params.stride) - i32(params.padding);
    let x0 = i32((r % params.out_width) * params.stride) - i32(params.padding);
    // The window clipped to the image: the padded taps it drops are −inf.
    let y_lo = max(y0, 0);
    let y_hi = min(y0 + i32(params.kernel), i32(params.in_height));
    let x_lo = max(x0, 0);
    let x_hi = min(x0 + i32(params.kernel), i32(params.in_width));
    let base = plane * params.in_height * params.in_width;
    var best = -bitcast<f32>(0x7f800000u);
    for (var y = y_lo; y < y_hi; y++) {
        for (var x = x_lo; x < x_hi; x++) {
            best = max(best, input[base + u32(y) * params.in_width + u32(x)]);
        }
    }
    output[t] = best;
}

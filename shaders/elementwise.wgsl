// elementwise.wgsl — pointwise operations of the network (MODEL.md §5) and the per-pixel
// output activations (§5.6); also the exact-erf GELU that matmul.wgsl fuses into its
// epilogue (compiled in front of it), and a register-only FMA kernel that measures the
// adapter's arithmetic peak.
//
// Entry points, bindings and dispatch (one thread per item, ceil(items / 64) workgroups
// of 64, folded past 65535):
// - gelu_in_place: 0 elementwise_params, 1 values [count] (rw).       Items: count.
// - accumulate: 0 elementwise_params, 1 values [count] (rw) += 2 addend [count].
//               Items: count.
// - outputs:    0 output_params, 3 head [V,5,H,W] channels (x, p1, p2, p3, u),
//               4 cameras [V] (Camera, common.wgsl), 5 depth [V,H,W] (rw),
//               6 points [V,H,W,3] (rw), 7 points_head [V,H,W,3] (rw),
//               8 confidence [V,H,W] (rw).                             Items: V·H·W.
// - fma_peak:   8 sink [threads] vec4 (rw), written so the compiler keeps the chains.
//               Items: any thread count (each does 8·8·FMA_STEPS vec4 fma).
// Names are prefixed where a bare one would clash with matmul.wgsl, which is compiled
// after this file.

struct ElementwiseParams {
    count: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

struct OutputParams {
    width: u32,
    height: u32,
    views: u32,
    _pad: u32,
    log_min_depth: f32,       // log d_min
    log_depth_span: f32,      // log(d_max / d_min)
    _pad1: f32,
    _pad2: f32,
}

@group(0) @binding(0) var<uniform> elementwise_params: ElementwiseParams;
@group(0) @binding(0) var<uniform> output_params: OutputParams;
@group(0) @binding(1) var<storage, read_write> values: array<f32>;
@group(0) @binding(2) var<storage, read> addend: array<f32>;
@group(0) @binding(3) var<storage, read> head: array<f32>;
@group(0) @binding(4) var<storage, read> cameras: array<Camera>;
@group(0) @binding(5) var<storage, read_write> depth: array<f32>;
@group(0) @binding(6) var<storage, read_write> points: array<f32>;
@group(0) @binding(7) var<storage, read_write> points_head: array<f32>;
@group(0) @binding(8) var<storage, read_write> confidence: array<f32>;
@group(0) @binding(8) var<storage, read_write> sink: array<vec4<f32>>;

// erfc(z) for z ≥ 0 as t·exp(−z² + P(t)), t = 1/(1 + z/2), with the Chebyshev-fitted
// polynomial of Numerical Recipes (erfcc): relative error below 1.2e-7 in exact
// arithmetic; in f32 the error of −z² makes it ~1e-5 relative far in the tail, where
// erfc is tiny. Absolute error below 4e-7 everywhere, and no cancellation for large z.
fn erfc_nonnegative(z: f32) -> f32 {
    let t = 1.0 / (1.0 + 0.5 * z);
    var p = 0.17087277;
    p = fma(p, t, -0.82215223);
    p = fma(p, t, 1.48851587);
    p = fma(p, t, -1.13520398);
    p = fma(p, t, 0.27886807);
    p = fma(p, t, -0.18628806);
    p = fma(p, t, 0.09678418);
    p = fma(p, t, 0.37409196);
    p = fma(p, t, 1.00002368);
    p = fma(p, t, -1.26551223);
    return t * exp(p - z * z);
}

// Exact GELU x·Φ(x), Φ(x) = erfc(−x/√2)/2. The tail term erfc(|x|/√2)/2 is computed
// directly, so negative inputs keep their relative accuracy (no 1 − erf cancellation).
fn gelu(x: f32) -> f32 {
    let tail = 0.5 * erfc_nonnegative(abs(x) * 0.70710678118654752);
    return x * select(tail, 1.0 - tail, x >= 0.0);
}

@compute @workgroup_size(WORKGROUP)
fn gelu_in_place(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                 @builtin(num_workgroups) groups: vec3<u32>) {
    let i = thread_index(wid, lid, groups);
    if (i < elementwise_params.count) {
        values[i] = gelu(values[i]);
    }
}

@compute @workgroup_size(WORKGROUP)
fn accumulate(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
              @builtin(num_workgroups) groups: vec3<u32>) {
    let i = thread_index(wid, lid, groups);
    if (i < elementwise_params.count) {
        values[i] += addend[i];
    }
}

// exp(u) overflows f32 past u ≈ 88.72; clamping u there keeps the confidence finite
// (at most 1 + e^88 ≈ 1.65e38) so that weights built from it never become inf or NaN.
const MAX_CONFIDENCE_LOG: f32 = 88.0;

@compute @workgroup_size(WORKGROUP)
fn outputs(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
           @builtin(num_workgroups) groups: vec3<u32>) {
    let i = thread_index(wid, lid, groups);
    let plane = output_params.width * output_params.height;
    let view = i / plane;
    if (view >= output_params.views) {
        return;
    }
    let pixel = i - view * plane;
    let channel = view * 5u * plane + pixel;
    // σ(x) = 1/(1 + e^−x) saturates cleanly: e^−x = inf gives 0, e^−x = 0 gives 1.
    let sigma = 1.0 / (1.0 + exp(-head[channel]));
    let d = exp(output_params.log_min_depth + output_params.log_depth_span * sigma);
    let cam = cameras[view];
    let image_point = vec2<f32>(f32(pixel % output_params.width) + 0.5, f32(pixel / output_params.width) + 0.5);
    let point = cam.centre.xyz + d * camera_ray(cam, image_point);
    depth[i] = d;
    points[3u * i] = point.x;
    points[3u * i + 1u] = point.y;
    points[3u * i + 2u] = point.z;
    points_head[3u * i] = head[channel + plane];
    points_head[3u * i + 1u] = head[channel + 2u * plane];
    points_head[3u * i + 2u] = head[channel + 3u * plane];
    confidence[i] = 1.0 + exp(min(head[channel + 4u * plane], MAX_CONFIDENCE_LOG));
}

const FMA_STEPS: u32 = 512u; // loop iterations of 8 dependent fma per chain

// Eight dependent fma: long enough that the loop's own cost is small beside them.
fn fma_chain(a: vec4<f32>, b: vec4<f32>, c: vec4<f32>) -> vec4<f32> {
    let a4 = fma(fma(fma(fma(a, b, c), b, c), b, c), b, c);
    return fma(fma(fma(fma(a4, b, c), b, c), b, c), b, c);
}

// Eight independent vec4 fma chains in registers: 2·4·8·8·FMA_STEPS flops per thread.
@compute @workgroup_size(WORKGROUP)
fn fma_peak(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
            @builtin(num_workgroups) groups: vec3<u32>) {
    let i = thread_index(wid, lid, groups);
    // Seeds from the thread index, so nothing folds at compile time.
    let s = vec4(f32(i) * 1e-9);
    let b = vec4(0.9999999);
    let c = vec4(1e-7);
    var a0 = s; var a1 = s + 1.0; var a2 = s + 2.0; var a3 = s + 3.0;
    var a4 = s + 4.0; var a5 = s + 5.0; var a6 = s + 6.0; var a7 = s + 7.0;
    for (var t = 0u; t < FMA_STEPS; t++) {
        a0 = fma_chain(a0, b, c); a1 = fma_chain(a1, b, c); a2 = fma_chain(a2, b, c); a3 = fma_chain(a3, b, c);
        a4 = fma_chain(a4, b, c); a5 = fma_chain(a5, b, c); a6 = fma_chain(a6, b, c); a7 = fma_chain(a7, b, c);
    }
    sink[i] = a0 + a1 + a2 + a3 + a4 + a5 + a6 + a7;
}

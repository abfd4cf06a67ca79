// ncc_features.wgsl — classical matching features (MODEL.md §3).
//
// At each stride-S location (x, y) of each view: the 8x8 block of grey values
// 0.299R + 0.587G + 0.114B centred on the location (columns S*x + S/2 - 4 ... + 3,
// indices clamped), minus its mean, divided by its L2 norm (zero when the norm is
// below 1e-6), so dot products of two features are NCC values.
// grey_images: the grey values [V,H,W] themselves, for kernels that build blocks at
// continuous positions (global_cost_volume.wgsl's exact-block sweep).
// Bindings: 0 params, 1 images [V,3,H,W] RGB in [0,1], 2 features [V,h,w,64] as vec4 (rw),
//           3 grey [V,H,W] (rw).
// Dispatch: one thread per (view, y, x) feature location (grey: per pixel),
//           ceil(threads / 64) workgroups, folded.

struct Params {
    width: u32,
    height: u32,
    views: u32,
    stride: u32,
    feature_width: u32,
    feature_height: u32,
    grey_offset: u32,   // where this page's grey images start in the grey buffer
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> images: array<f32>;
@group(0) @binding(2) var<storage, read_write> features: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> grey: array<f32>;

fn grey_at(image: u32, plane: u32, p: u32) -> f32 {
    return 0.299 * images[image + p] + 0.587 * images[image + p + plane] + 0.114 * images[image + p + 2u * plane];
}

const BLOCK: i32 = 8;
const FLAT_NORM: f32 = 1e-6;

@compute @workgroup_size(WORKGROUP)
fn ncc_features(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                @builtin(num_workgroups) groups: vec3<u32>) {
    let i = thread_index(wid, lid, groups);
    let cells = params.feature_width * params.feature_height;
    let view = i / cells;
    if (view >= params.views) {
        return;
    }
    let cell = i - view * cells;
    let fx = cell % params.feature_width;
    let fy = cell / params.feature_width;
    let plane = params.width * params.height;
    let image = view * 3u * plane;
    let x0 = i32(fx * params.stride + params.stride / 2u) - BLOCK / 2;
    let y0 = i32(fy * params.stride + params.stride / 2u) - BLOCK / 2;
    var block: array<f32, 64>;
    var sum = 0.0;
    for (var dy = 0; dy < BLOCK; dy++) {
        let sy = u32(clamp(y0 + dy, 0, i32(params.height) - 1));
        for (var dx = 0; dx < BLOCK; dx++) {
            let sx = u32(clamp(x0 + dx, 0, i32(params.width) - 1));
            let g = grey_at(image, plane, sy * params.width + sx);
            block[dy * BLOCK + dx] = g;
            sum += g;
        }
    }
    let mean = sum / 64.0;
    var squares = 0.0;
    for (var k = 0; k < 64; k++) {
        let c = block[k] - mean;
        squares += c * c;
    }
    let norm = sqrt(squares);
    let scale = select(1.0 / norm, 0.0, norm < FLAT_NORM);
    let out = i * 16u;
    for (var k = 0; k < 16; k++) {
        features[out + u32(k)] = (vec4<f32>(block[4 * k], block[4 * k + 1], block[4 * k + 2], block[4 * k + 3]) - mean) * scale;
    }
}

@compute @workgroup_size(WORKGROUP)
fn grey_images(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
               @builtin(num_workgroups) groups: vec3<u32>) {
    let i = thread_index(wid, lid, groups);
    let plane = params.width * params.height;
    let view = i / plane;
    if (view >= params.views) {
        return;
    }
    grey[params.grey_offset + i] = grey_at(view * 3u * plane, plane, i - view * plane);
}

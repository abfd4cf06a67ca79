// global_cost_volume.wgsl — the visibility-aware multi-view cost (MODEL.md §3) at
// two kinds of sample points, sharing one cost function:
//
// global_cost_volume:          the cell centres of the global grid over the frustum box,
//                              p = (u z, v z, z); output [G_z, G_v, G_u].
// sequence_to_one_cost_volume: the conventional per-view volumes, p = c_r + d_j * ray
//                              of each cell of each reference view r; output [V, T, h, w].
// refine_cost_volume:          a per-view sweep around a prior depth map [V, h, w]:
//                              d_j = prior * exp(step * (j - (T-1)/2)); cost 0 where the
//                              prior is 0 (invalid); output [V, T, h, w].
// The per-view entries cover views first_view .. first_view + V - 1 (chunks that fit a
// binding) and write their output from index 0.
// With EXACT_BLOCKS (refine only), a view's feature at its projection y is not
// interpolated between stored stride-S blocks but built there: the 8x8 grey block
// centred on y, sampled bilinearly (all 64 taps share one set of weights, so a 9x9
// pixel window serves them), mean removed, L2-normalised. Interpolating stored blocks
// favours depths whose projections land on the block grid; exact blocks do not.
//
// cost(p): every view v with x = R_v p + t_v, x_z > 0 and its pixel inside [0,W]x[0,H]
// contributes F_v sampled bilinearly at (x_img * w/W - 0.5, y_img * h/H - 0.5), taps
// clamped; S = sum F, Q = sum |F|^2 over the n seeing views; cost = (|S|^2 - Q) / (n(n-1)),
// 0 when n < 2. One pass over the views, the 64-channel sum held in 16 vec4 registers.
// Features are pixel-major [V,h,w,64] as vec4, split over up to four bindings ("pages")
// of views_per_page views each so all views stay bound when they exceed one binding;
// or, with TEXEL_FEATURES, the same values as one rgba32float texture array, layer v
// holding view v and texel (16x + c, y) channels 4c … 4c + 3 of block (x, y). CPU
// rasterisers read the texels: lavapipe fetches a texel for all lanes at once, where a
// storage load is a loop over the lanes, and the global volume ran ~30% faster so.
// Bindings: 0 params, 1 cameras [V], 2 depths [T], 3..6 feature pages, 7 costs (rw),
//           8 prior depth [all V, h, w] (refine only), 9 grey images [V, H, W] (exact blocks),
//           10 feature texels.
// Dispatch: one thread per output value, ceil(count / 64) workgroups, folded.

struct Params {
    views: u32,
    feature_width: u32,
    feature_height: u32,
    views_per_page: u32,
    grid: vec4<u32>,     // G_u, G_v, G_z (global) or w, h, T (sequence-to-one), count
    box_lo: vec4<f32>,   // u, v, log z of the frustum box's low corner
    cell: vec4<f32>,     // cell size along u, v, log z
    first_view: u32,
    sweep_step: f32,     // log-depth step of refine_cost_volume
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> cameras: array<Camera>;
@group(0) @binding(2) var<storage, read> depths: array<f32>;
@group(0) @binding(3) var<storage, read> page0: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> page1: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> page2: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read> page3: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read_write> costs: array<f32>;
@group(0) @binding(8) var<storage, read> prior: array<f32>;
@group(0) @binding(9) var<storage, read> grey: array<f32>;
@group(0) @binding(10) var feature_texels: texture_2d_array<f32>;

const VEC4S: u32 = 16u;

// Pipeline constants: PAGED when the features span more than one page (otherwise the
// page switch folds away), TEXEL_FEATURES when they are texels, EXACT_BLOCKS for the
// exact-block sweep.
override PAGED: bool = true;
override TEXEL_FEATURES: bool = false;
override EXACT_BLOCKS: bool = false;

fn feature(page: u32, index: u32) -> vec4<f32> {
    if (!PAGED) {
        return page0[index];
    }
    switch page {
        case 0u: { return page0[index]; }
        case 1u: { return page1[index]; }
        case 2u: { return page2[index]; }
        default: { return page3[index]; }
    }
}

// Stored feature of view v at continuous feature coordinates f: bilinear over the
// four nearest blocks, taps clamped.
fn interpolated_feature(v: u32, f: vec2<f32>, out: ptr<function, array<vec4<f32>, 16>>) {
    let fw = params.feature_width;
    let fh = params.feature_height;
    let base = floor(f);
    let t = f - base;
    let x0 = u32(clamp(base.x, 0.0, f32(fw - 1u)));
    let x1 = u32(clamp(base.x + 1.0, 0.0, f32(fw - 1u)));
    let y0 = u32(clamp(base.y, 0.0, f32(fh - 1u)));
    let y1 = u32(clamp(base.y + 1.0, 0.0, f32(fh - 1u)));
    let page = v / params.views_per_page;
    let start = (v - page * params.views_per_page) * fw * fh;
    let i00 = (start + y0 * fw + x0) * VEC4S;
    let i01 = (start + y0 * fw + x1) * VEC4S;
    let i10 = (start + y1 * fw + x0) * VEC4S;
    let i11 = (start + y1 * fw + x1) * VEC4S;
    let w00 = (1.0 - t.x) * (1.0 - t.y);
    let w01 = t.x * (1.0 - t.y);
    let w10 = (1.0 - t.x) * t.y;
    let w11 = t.x * t.y;
    if (TEXEL_FEATURES) {
        let layer = i32(v);
        for (var c = 0u; c < VEC4S; c++) {
            (*out)[c] = w00 * textureLoad(feature_texels, vec2(x0 * VEC4S + c, y0), layer, 0)
                      + w01 * textureLoad(feature_texels, vec2(x1 * VEC4S + c, y0), layer, 0)
                      + w10 * textureLoad(feature_texels, vec2(x0 * VEC4S + c, y1), layer, 0)
                      + w11 * textureLoad(feature_texels, vec2(x1 * VEC4S + c, y1), layer, 0);
        }
        return;
    }
    for (var c = 0u; c < VEC4S; c++) {
        (*out)[c] = w00 * feature(page, i00 + c) + w01 * feature(page, i01 + c)
                  + w10 * feature(page, i10 + c) + w11 * feature(page, i11 + c);
    }
}

// The NCC block of view v built at continuous image point `pix` (see the header).
fn exact_block(v: u32, pix: vec2<f32>, size: vec2<f32>, out: ptr<function, array<vec4<f32>, 16>>) {
    let w = i32(size.x);
    let h = i32(size.y);
    // Tap k of the block sits at pix + (k - 3.5); in pixel-centre coordinates that is
    // pix - 4 + k, so all taps share the fraction of pix - 4.
    let origin = pix - 4.0;
    let base = floor(origin);
    let t = origin - base;
    let x0 = i32(base.x);
    let y0 = i32(base.y);
    let plane = u32(w * h) * v;
    var window: array<f32, 81>;
    for (var dy = 0; dy < 9; dy++) {
        let sy = clamp(y0 + dy, 0, h - 1);
        for (var dx = 0; dx < 9; dx++) {
            window[dy * 9 + dx] = grey[plane + u32(sy * w + clamp(x0 + dx, 0, w - 1))];
        }
    }
    var block: array<f32, 64>;
    var sum = 0.0;
    for (var k = 0; k < 64; k++) {
        let i = (k / 8) * 9 + k % 8;
        let g = mix(mix(window[i], window[i + 1], t.x), mix(window[i + 9], window[i + 10], t.x), t.y);
        block[k] = g;
        sum += g;
    }
    let mean = sum / 64.0;
    var squares = 0.0;
    for (var k = 0; k < 64; k++) {
        block[k] -= mean;
        squares += block[k] * block[k];
    }
    let norm = sqrt(squares);
    let scale = select(1.0 / norm, 0.0, norm < 1e-6);
    for (var c = 0; c < 16; c++) {
        (*out)[c] = vec4<f32>(block[4 * c], block[4 * c + 1], block[4 * c + 2], block[4 * c + 3]) * scale;
    }
}

fn cost(p: vec3<f32>) -> f32 {
    var sum: array<vec4<f32>, 16>;
    var value: array<vec4<f32>, 16>;
    var squares = 0.0;
    var seeing = 0u;
    for (var v = 0u; v < params.views; v++) {
        let cam = cameras[v];
        let x = cam.rotation * p + cam.translation.xyz;
        if (x.z <= 0.0) {
            continue;
        }
        let pix = cam.intrinsics.xy * x.xy / x.z + cam.intrinsics.zw;
        if (any(pix < vec2<f32>(0.0)) || any(pix > cam.size.xy)) {
            continue;
        }
        if (EXACT_BLOCKS) {
            exact_block(v, pix, cam.size.xy, &value);
        } else {
            let f = pix * vec2<f32>(f32(params.feature_width), f32(params.feature_height)) / cam.size.xy - 0.5;
            interpolated_feature(v, f, &value);
        }
        for (var c = 0u; c < VEC4S; c++) {
            sum[c] += value[c];
            squares += dot(value[c], value[c]);
        }
        seeing += 1u;
    }
    if (seeing < 2u) {
        return 0.0;
    }
    var total = 0.0;
    for (var c = 0u; c < VEC4S; c++) {
        total += dot(sum[c], sum[c]);
    }
    return (total - squares) / f32(seeing * (seeing - 1u));
}

@compute @workgroup_size(WORKGROUP)
fn global_cost_volume(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                      @builtin(num_workgroups) groups: vec3<u32>) {
    let i = thread_index(wid, lid, groups);
    if (i >= params.grid.w) {
        return;
    }
    let plane = params.grid.x * params.grid.y;
    let iz = i / plane;
    let rest = i - iz * plane;
    let index = vec3<f32>(f32(rest % params.grid.x), f32(rest / params.grid.x), f32(iz)) + 0.5;
    let q = params.box_lo.xyz + index * params.cell.xyz;
    let z = exp(q.z);
    costs[i] = cost(vec3<f32>(q.xy * z, z));
}

struct RaySample {
    view: u32,
    j: u32,
    centre: vec3<f32>,
    ray: vec3<f32>,
}

// Decodes output index i of a [V, T, h, w] per-view volume into its view, hypothesis
// and the ray through its cell.
fn ray_sample(i: u32) -> RaySample {
    let cells = params.grid.x * params.grid.y;
    let column = i / cells;
    let cell = i - column * cells;
    let local_view = column / params.grid.z;
    let cam = cameras[params.first_view + local_view];
    let centre = vec2<f32>(cell_centre(cell % params.grid.x, params.grid.x, cam.size.x),
                           cell_centre(cell / params.grid.x, params.grid.y, cam.size.y));
    return RaySample(params.first_view + local_view, column - local_view * params.grid.z, cam.centre.xyz,
                     camera_ray(cam, centre));
}

@compute @workgroup_size(WORKGROUP)
fn sequence_to_one_cost_volume(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                               @builtin(num_workgroups) groups: vec3<u32>) {
    let i = thread_index(wid, lid, groups);
    if (i >= params.grid.w) {
        return;
    }
    let s = ray_sample(i);
    costs[i] = cost(s.centre + depths[s.j] * s.ray);
}

@compute @workgroup_size(WORKGROUP)
fn refine_cost_volume(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                      @builtin(num_workgroups) groups: vec3<u32>) {
    let i = thread_index(wid, lid, groups);
    if (i >= params.grid.w) {
        return;
    }
    let s = ray_sample(i);
    let cells = params.grid.x * params.grid.y;
    let prior_depth = prior[s.view * cells + i % cells];
    if (prior_depth <= 0.0) {
        costs[i] = 0.0;
        return;
    }
    let d = prior_depth * exp(params.sweep_step * (f32(s.j) - 0.5 * f32(params.grid.z - 1u)));
    costs[i] = cost(s.centre + d * s.ray);
}

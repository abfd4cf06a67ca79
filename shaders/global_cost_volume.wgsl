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
//
// cost(p): every view v with x = R_v p + t_v, x_z > 0 and its pixel inside [0,W]x[0,H]
// contributes F_v sampled bilinearly at (x_img * w/W - 0.5, y_img * h/H - 0.5), taps
// clamped; S = sum F, Q = sum |F|^2 over the n seeing views; cost = (|S|^2 - Q) / (n(n-1)),
// 0 when n < 2. One pass over the views, the 64-channel sum held in 16 vec4 registers.
// Features are pixel-major [V,h,w,64] as vec4, split over up to four bindings ("pages")
// of views_per_page views each so all views stay bound when they exceed one binding.
// Bindings: 0 params, 1 cameras [V], 2 depths [T], 3..6 feature pages, 7 costs (rw),
//           8 prior depth [all V, h, w] (refine only).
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

const VEC4S: u32 = 16u;

fn feature(page: u32, index: u32) -> vec4<f32> {
    switch page {
        case 0u: { return page0[index]; }
        case 1u: { return page1[index]; }
        case 2u: { return page2[index]; }
        default: { return page3[index]; }
    }
}

fn cost(p: vec3<f32>) -> f32 {
    var sum: array<vec4<f32>, 16>;
    var squares = 0.0;
    var seeing = 0u;
    let fw = params.feature_width;
    let fh = params.feature_height;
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
        let f = pix * vec2<f32>(f32(fw), f32(fh)) / cam.size.xy - 0.5;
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
        for (var c = 0u; c < VEC4S; c++) {
            let value = w00 * feature(page, i00 + c) + w01 * feature(page, i01 + c)
                      + w10 * feature(page, i10 + c) + w11 * feature(page, i11 + c);
            sum[c] += value;
            squares += dot(value, value);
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

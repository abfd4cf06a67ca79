// view_volumes.wgsl — per-view cost volumes interpolated from the global one (MODEL.md §3).
//
// For cell (x, y) of an h x w grid over view v and hypothesis d_j: the point
// c_v + d_j * ray becomes (u, v, log z) in view-0 coordinates; it is 0 when z <= 0 or
// outside the frustum box (faces widened by `face_tolerance` cells, since the box was
// built from these very points), else the global grid sampled trilinearly at
// continuous index (q - lo) / cell - 0.5, taps clamped (grid_sample, align_corners =
// false, border padding). One thread per (view, cell) walks all hypotheses, so the ray
// is computed once.
// Views first_view .. first_view + V - 1 are sampled (chunks that fit a binding).
// Bindings: 0 params, 1 cameras [all V], 2 depths [T], 3 global [G_z, G_v, G_u],
//           4 volumes [V, T, h, w] (rw).
// Dispatch: ceil(V*h*w / 64) workgroups, folded.

struct Params {
    views: u32,
    width: u32,
    height: u32,
    hypotheses: u32,
    grid: vec4<u32>,    // G_u, G_v, G_z, first view
    box_lo: vec4<f32>,  // u, v, log z; w = face tolerance in cells
    box_hi: vec4<f32>,
    cell: vec4<f32>,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> cameras: array<Camera>;
@group(0) @binding(2) var<storage, read> depths: array<f32>;
@group(0) @binding(3) var<storage, read> global_volume: array<f32>;
@group(0) @binding(4) var<storage, read_write> volumes: array<f32>;

fn global_at(u: i32, v: i32, z: i32) -> f32 {
    let g = vec3<i32>(params.grid.xyz) - 1;
    let c = clamp(vec3<i32>(u, v, z), vec3<i32>(0), g);
    return global_volume[(u32(c.z) * params.grid.y + u32(c.y)) * params.grid.x + u32(c.x)];
}

fn sample_global(p: vec3<f32>) -> f32 {
    if (p.z <= 0.0) {
        return 0.0;
    }
    let q = vec3<f32>(p.xy / p.z, log(p.z));
    let tolerance = params.box_lo.w * params.cell.xyz;
    if (any(q < params.box_lo.xyz - tolerance) || any(q > params.box_hi.xyz + tolerance)) {
        return 0.0;
    }
    let index = (q - params.box_lo.xyz) / params.cell.xyz - 0.5;
    let base = floor(index);
    let t = index - base;
    let b = vec3<i32>(base);
    let c00 = mix(global_at(b.x, b.y, b.z), global_at(b.x + 1, b.y, b.z), t.x);
    let c10 = mix(global_at(b.x, b.y + 1, b.z), global_at(b.x + 1, b.y + 1, b.z), t.x);
    let c01 = mix(global_at(b.x, b.y, b.z + 1), global_at(b.x + 1, b.y, b.z + 1), t.x);
    let c11 = mix(global_at(b.x, b.y + 1, b.z + 1), global_at(b.x + 1, b.y + 1, b.z + 1), t.x);
    return mix(mix(c00, c10, t.y), mix(c01, c11, t.y), t.z);
}

@compute @workgroup_size(WORKGROUP)
fn view_volumes(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                @builtin(num_workgroups) groups: vec3<u32>) {
    let i = thread_index(wid, lid, groups);
    let cells = params.width * params.height;
    let view = i / cells;
    if (view >= params.views) {
        return;
    }
    let cell = i - view * cells;
    let cam = cameras[params.grid.w + view];
    let centre = vec2<f32>(cell_centre(cell % params.width, params.width, cam.size.x),
                           cell_centre(cell / params.width, params.height, cam.size.y));
    let ray = camera_ray(cam, centre);
    for (var j = 0u; j < params.hypotheses; j++) {
        volumes[(view * params.hypotheses + j) * cells + cell] = sample_global(cam.centre.xyz + depths[j] * ray);
    }
}

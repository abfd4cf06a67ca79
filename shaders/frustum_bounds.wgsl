// frustum_bounds.wgsl — the frustum box of the global cost volume (MODEL.md §3).
//
// For every view, every cell centre of its h x w feature grid and every depth
// hypothesis d_j: the point c + d_j * ray in view-0 coordinates; points with
// z <= z_floor are dropped; (u, v) = (x/z, y/z) clamped to [-uv_clamp, uv_clamp];
// the box is the min / max of u, v and log z. One thread per (view, cell) walks all
// hypotheses and merges its extremes with atomics on order-preserving u32 encodings
// of the floats (WGSL has no float atomics); the host decodes them.
// Bindings: 0 params, 1 cameras [V], 2 depths [T], 3 bounds [6] atomic u32 (rw):
//           min u, min v, min log z, max u, max v, max log z; initialised by the host.
// Dispatch: ceil(V*h*w / 64) workgroups, folded.

struct Params {
    views: u32,
    feature_width: u32,
    feature_height: u32,
    hypotheses: u32,
    z_floor: f32,
    uv_clamp: f32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> cameras: array<Camera>;
@group(0) @binding(2) var<storage, read> depths: array<f32>;
@group(0) @binding(3) var<storage, read_write> bounds: array<atomic<u32>, 6>;

// Monotone map from f32 to u32: unsigned order of the result is float order.
fn ordered(f: f32) -> u32 {
    let b = bitcast<u32>(f);
    return select(b | 0x80000000u, ~b, (b & 0x80000000u) != 0u);
}

@compute @workgroup_size(WORKGROUP)
fn frustum_bounds(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                  @builtin(num_workgroups) groups: vec3<u32>) {
    let i = thread_index(wid, lid, groups);
    let cells = params.feature_width * params.feature_height;
    let view = i / cells;
    if (view >= params.views) {
        return;
    }
    let cell = i - view * cells;
    let cam = cameras[view];
    let centre = vec2<f32>(cell_centre(cell % params.feature_width, params.feature_width, cam.size.x),
                           cell_centre(cell / params.feature_width, params.feature_height, cam.size.y));
    let ray = camera_ray(cam, centre);
    var lo = vec3<f32>(3.4e38);
    var hi = vec3<f32>(-3.4e38);
    var any = false;
    for (var j = 0u; j < params.hypotheses; j++) {
        let p = cam.centre.xyz + depths[j] * ray;
        if (p.z <= params.z_floor) {
            continue;
        }
        let q = vec3<f32>(clamp(p.xy / p.z, vec2<f32>(-params.uv_clamp), vec2<f32>(params.uv_clamp)), log(p.z));
        lo = min(lo, q);
        hi = max(hi, q);
        any = true;
    }
    if (any) {
        atomicMin(&bounds[0], ordered(lo.x));
        atomicMin(&bounds[1], ordered(lo.y));
        atomicMin(&bounds[2], ordered(lo.z));
        atomicMax(&bounds[3], ordered(hi.x));
        atomicMax(&bounds[4], ordered(hi.y));
        atomicMax(&bounds[5], ordered(hi.z));
    }
}

// ray_map.wgsl — per-pixel camera rays (MODEL.md §2) and the point maps they give.
//
// ray_map:          rays[v, c, y, x] for c = (o_x, o_y, o_z, d_x, d_y, d_z), origin c_v / s,
//                   direction R^T K^-1 (x+0.5, y+0.5, 1). One thread per (view, pixel).
// points_from_depth: points[v, y, x, :] = c_v + depth[v, y, x] * d (0 where depth is 0).
//                   One thread per (view, pixel).
// Bindings: 0 params (uniform), 1 cameras [V], 2 rays [V,6,H,W] (rw),
//           3 depth [V,H,W], 4 points [V,H,W,3] (rw).
// Dispatch: ceil(V*H*W / 64) workgroups, folded.

struct Params {
    width: u32,
    height: u32,
    views: u32,
    inverse_scale: f32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> cameras: array<Camera>;
@group(0) @binding(2) var<storage, read_write> rays: array<f32>;
@group(0) @binding(3) var<storage, read> depth: array<f32>;
@group(0) @binding(4) var<storage, read_write> points: array<f32>;

struct Pixel {
    view: u32,
    x: u32,
    y: u32,
    valid: bool,
}

fn pixel_of(i: u32) -> Pixel {
    let plane = params.width * params.height;
    let view = i / plane;
    let rest = i - view * plane;
    return Pixel(view, rest % params.width, rest / params.width, view < params.views);
}

@compute @workgroup_size(WORKGROUP)
fn ray_map(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
           @builtin(num_workgroups) groups: vec3<u32>) {
    let i = thread_index(wid, lid, groups);
    let px = pixel_of(i);
    if (!px.valid) {
        return;
    }
    let cam = cameras[px.view];
    let d = camera_ray(cam, vec2<f32>(f32(px.x) + 0.5, f32(px.y) + 0.5));
    let o = cam.centre.xyz * params.inverse_scale;
    let plane = params.width * params.height;
    let base = px.view * 6u * plane + px.y * params.width + px.x;
    rays[base] = o.x;
    rays[base + plane] = o.y;
    rays[base + 2u * plane] = o.z;
    rays[base + 3u * plane] = d.x;
    rays[base + 4u * plane] = d.y;
    rays[base + 5u * plane] = d.z;
}

@compute @workgroup_size(WORKGROUP)
fn points_from_depth(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
                     @builtin(num_workgroups) groups: vec3<u32>) {
    let i = thread_index(wid, lid, groups);
    let px = pixel_of(i);
    if (!px.valid) {
        return;
    }
    let cam = cameras[px.view];
    let z = depth[i];
    var p = vec3<f32>(0.0);
    if (z > 0.0) {
        p = cam.centre.xyz + z * camera_ray(cam, vec2<f32>(f32(px.x) + 0.5, f32(px.y) + 0.5));
    }
    points[3u * i] = p.x;
    points[3u * i + 1u] = p.y;
    points[3u * i + 2u] = p.z;
}

// common.wgsl — prepended to every kernel family by the kernels crate.
// Camera layout (160 bytes, matches s2smvs_geometry::GpuCamera) and the folded 1D
// thread index every kernel uses: dispatches larger than 65535 workgroups per
// dimension are folded into (x, y) by the host (runtime::dispatch_grid).

struct Camera {
    rotation: mat3x3<f32>,   // world-to-camera R
    ray_matrix: mat3x3<f32>, // R^T K^-1: homogeneous pixel -> world ray with camera z = 1
    translation: vec4<f32>,  // t
    centre: vec4<f32>,       // c = -R^T t
    intrinsics: vec4<f32>,   // fx, fy, cx, cy
    size: vec4<f32>,         // image width, height the intrinsics refer to
}

const WORKGROUP: u32 = 64u;

fn thread_index(wid: vec3<u32>, lid: vec3<u32>, groups: vec3<u32>) -> u32 {
    return (wid.x + wid.y * groups.x) * WORKGROUP + lid.x;
}

// Continuous image coordinate of the centre of cell `index` of `cells` over `extent` pixels.
fn cell_centre(index: u32, cells: u32, extent: f32) -> f32 {
    return (f32(index) + 0.5) * extent / f32(cells);
}

fn camera_ray(cam: Camera, image_point: vec2<f32>) -> vec3<f32> {
    return cam.ray_matrix * vec3<f32>(image_point, 1.0);
}

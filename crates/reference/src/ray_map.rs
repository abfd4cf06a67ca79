use glam::DVec2;
use s2smvs_geometry::Camera;

/// Ray map `[V, 6, H, W]` (MODEL.md §2): origin `c_i / scale`, then the unnormalised
/// direction `Rᵀ K⁻¹ (x+0.5, y+0.5, 1)` of every pixel. `cameras` are rebased on view 0.
pub fn ray_map(cameras: &[Camera], scale: f64) -> Vec<f32> {
    let mut out = Vec::new();
    for cam in cameras {
        let (w, h) = (cam.width as usize, cam.height as usize);
        let origin = cam.centre() / scale;
        let mut planes = vec![0.0f32; 6 * w * h];
        for y in 0..h {
            for x in 0..w {
                let d = cam.ray(DVec2::new(x as f64 + 0.5, y as f64 + 0.5));
                for (c, v) in [origin.x, origin.y, origin.z, d.x, d.y, d.z].into_iter().enumerate() {
                    planes[c * w * h + y * w + x] = v as f32;
                }
            }
        }
        out.extend(planes);
    }
    out
}

/// World points `c_i + D · d` of per-view depth maps `[V, H, W]`, as `[V, H, W, 3]`;
/// pixels with depth 0 (invalid) give the zero point.
pub fn points_from_depth(cameras: &[Camera], depth: &[f32]) -> Vec<f32> {
    let mut out = Vec::with_capacity(depth.len() * 3);
    let mut offset = 0;
    for cam in cameras {
        let (w, h) = (cam.width as usize, cam.height as usize);
        let c = cam.centre();
        for i in 0..w * h {
            let d = depth[offset + i] as f64;
            let p = if d > 0.0 {
                c + d * cam.ray(DVec2::new((i % w) as f64 + 0.5, (i / w) as f64 + 0.5))
            } else {
                glam::DVec3::ZERO
            };
            out.extend([p.x as f32, p.y as f32, p.z as f32]);
        }
        offset += w * h;
    }
    out
}

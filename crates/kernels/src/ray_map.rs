//! Ray maps and point maps (`shaders/ray_map.wgsl`).

use crate::Shader;
use bytemuck::{Pod, Zeroable};
use s2smvs_runtime::{Gpu, GpuError, Tensor};

#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct RayMapParams {
    pub width: u32,
    pub height: u32,
    pub views: u32,
    /// `1 / s`, the scene scale that ray origins are divided by.
    pub inverse_scale: f32,
}

impl RayMapParams {
    fn pixels(&self) -> u64 {
        self.views as u64 * self.width as u64 * self.height as u64
    }
}

pub struct RayMap {
    shader: Shader,
}

impl RayMap {
    pub fn new(gpu: &Gpu) -> Result<Self, GpuError> {
        Ok(RayMap { shader: Shader::new(gpu, "ray_map.wgsl", &["ray_map", "points_from_depth"])? })
    }

    /// `rays` `[V, 6, H, W]` from `cameras` (`GpuCamera` per view).
    pub fn rays(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        p: &RayMapParams,
        cameras: &Tensor,
        rays: &Tensor,
    ) {
        let params = gpu.uniform("ray_map", p);
        let bindings = [(0, params.as_entire_binding()), (1, cameras.binding()), (2, rays.binding())];
        self.shader.dispatch(gpu, pass, "ray_map", &bindings, p.pixels());
    }

    /// `points` `[V, H, W, 3]` = `c + D · d` from `depth` `[V, H, W]` (0 stays the zero point).
    pub fn points(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        p: &RayMapParams,
        cameras: &Tensor,
        depth: &Tensor,
        points: &Tensor,
    ) {
        let params = gpu.uniform("points_from_depth", p);
        let bindings = [
            (0, params.as_entire_binding()),
            (1, cameras.binding()),
            (3, depth.binding()),
            (4, points.binding()),
        ];
        self.shader.dispatch(gpu, pass, "points_from_depth", &bindings, p.pixels());
    }
}

/// Uploads cameras (rebased, at processing size) in the kernels' layout.
pub fn upload_cameras(gpu: &Gpu, cameras: &[s2smvs_geometry::Camera]) -> Result<Tensor, GpuError> {
    let data: Vec<s2smvs_geometry::GpuCamera> = cameras.iter().map(|c| c.gpu()).collect();
    gpu.upload("cameras", &data)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_scenes::{self, assert_close, run};
    use s2smvs_reference::ray_map as reference;

    #[test]
    fn ray_and_point_maps_match_the_reference() {
        let gpu = test_scenes::gpu();
        let kernel = RayMap::new(gpu).unwrap();
        // 3 views looking in different directions, odd size: the 64-thread workgroups
        // straddle rows and views.
        let cams = test_scenes::diverse_cameras(3, 37, 23);
        let scale = 0.7;
        let p = RayMapParams { width: 37, height: 23, views: 3, inverse_scale: (1.0 / scale) as f32 };
        let cameras = upload_cameras(gpu, &cams).unwrap();
        let rays = gpu.zeros("rays", 4 * 6 * p.pixels()).unwrap();
        let depth: Vec<f32> =
            (0..p.pixels()).map(|i| if i % 7 == 0 { 0.0 } else { 0.5 + (i % 13) as f32 * 0.37 }).collect();
        let depth_gpu = gpu.upload("depth", &depth).unwrap();
        let points = gpu.zeros("points", 4 * 3 * p.pixels()).unwrap();
        run(gpu, |pass| {
            kernel.rays(gpu, pass, &p, &cameras, &rays);
            kernel.points(gpu, pass, &p, &cameras, &depth_gpu, &points);
        });
        // f32 matrix-vector products of O(1) values: a few ulps of the largest term.
        assert_close(
            "ray map",
            &gpu.read::<f32>(&rays).unwrap(),
            &reference::ray_map(&cams, scale),
            1e-5,
            1e-5,
        );
        assert_close(
            "points",
            &gpu.read::<f32>(&points).unwrap(),
            &reference::points_from_depth(&cams, &depth),
            2e-5,
            1e-5,
        );
    }

    /// 2560 x 1664 pixels are 66,560 workgroups of 64: past the 65,535 per dimension
    /// that a dispatch may have, so the grid is folded into two dimensions.
    #[test]
    fn grids_beyond_the_dispatch_limit_are_folded() {
        let gpu = test_scenes::gpu();
        let kernel = RayMap::new(gpu).unwrap();
        let (w, h) = (2560u32, 1664u32);
        assert!((w * h) as u64 / 64 > gpu.report.max_workgroups_per_dimension as u64);
        let cams = test_scenes::diverse_cameras(1, w, h);
        let p = RayMapParams { width: w, height: h, views: 1, inverse_scale: 1.0 };
        let cameras = upload_cameras(gpu, &cams).unwrap();
        let rays = gpu.zeros("rays", 4 * 6 * p.pixels()).unwrap();
        run(gpu, |pass| kernel.rays(gpu, pass, &p, &cameras, &rays));
        assert_close(
            "folded ray map",
            &gpu.read::<f32>(&rays).unwrap(),
            &reference::ray_map(&cams, 1.0),
            1e-5,
            1e-5,
        );
    }

    /// A kernel bound wrongly is a typed validation error naming the stage, not a panic.
    #[test]
    fn binding_mistakes_surface_as_validation_errors() {
        let gpu = test_scenes::gpu();
        let kernel = RayMap::new(gpu).unwrap();
        let cams = test_scenes::diverse_cameras(1, 8, 8);
        let p = RayMapParams { width: 8, height: 8, views: 1, inverse_scale: 1.0 };
        let cameras = upload_cameras(gpu, &cams).unwrap();
        let mut schedule = s2smvs_runtime::Schedule::new(gpu, true);
        // The uniform bound where a storage buffer belongs.
        let result = schedule.stage("misbound", |pass| {
            let params = gpu.uniform("ray_map", &p);
            let bindings =
                [(0, params.as_entire_binding()), (1, cameras.binding()), (2, params.as_entire_binding())];
            kernel.shader.dispatch(gpu, pass, "ray_map", &bindings, 64);
            Ok::<_, s2smvs_runtime::GpuError>(())
        });
        match result {
            Err(s2smvs_runtime::GpuError::Validation { stage, .. }) => assert_eq!(stage, "misbound"),
            other => panic!("expected a validation error, got {:?}", other.map(|_| ())),
        }
    }
}

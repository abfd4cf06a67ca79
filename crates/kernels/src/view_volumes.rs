//! Per-view volumes by trilinear sampling of the global grid (`shaders/view_volumes.wgsl`).

use crate::Shader;
use bytemuck::{Pod, Zeroable};
use s2smvs_geometry::GlobalGrid;
use s2smvs_runtime::{Gpu, GpuError, Tensor};

/// Face tolerance of the box test in cells (see `s2smvs_reference::cost_volume::BOX_FACE_TOLERANCE`).
pub const BOX_FACE_TOLERANCE: f32 = 1e-4;

#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct ViewVolumeParams {
    pub views: u32,
    pub width: u32,
    pub height: u32,
    pub hypotheses: u32,
    /// G_u, G_v, G_z and the first view sampled.
    pub grid: [u32; 4],
    pub box_lo: [f32; 4],
    pub box_hi: [f32; 4],
    pub cell: [f32; 4],
}

impl ViewVolumeParams {
    /// Volumes of `views` views starting at `first_view`, on a `width x height` cell grid.
    pub fn new(
        grid: &GlobalGrid,
        first_view: u32,
        views: u32,
        width: u32,
        height: u32,
        hypotheses: u32,
    ) -> Self {
        let (lo, hi, cell) = (grid.frustum.lo, grid.frustum.hi, grid.cell_size());
        let [gu, gv, gz] = grid.cells;
        ViewVolumeParams {
            views,
            width,
            height,
            hypotheses,
            grid: [gu, gv, gz, first_view],
            box_lo: [lo.x as f32, lo.y as f32, lo.z as f32, BOX_FACE_TOLERANCE],
            box_hi: [hi.x as f32, hi.y as f32, hi.z as f32, 0.0],
            cell: [cell.x as f32, cell.y as f32, cell.z as f32, 0.0],
        }
    }

    pub fn values(&self) -> u64 {
        self.views as u64 * self.hypotheses as u64 * self.width as u64 * self.height as u64
    }
}

pub struct ViewVolumes {
    shader: Shader,
}

impl ViewVolumes {
    pub fn new(gpu: &Gpu) -> Result<Self, GpuError> {
        Ok(ViewVolumes { shader: Shader::new(gpu, "view_volumes.wgsl", &["view_volumes"])? })
    }

    /// `volumes` `[V, T, h, w]` sampled from `global` for the views in `cameras`.
    #[allow(clippy::too_many_arguments)]
    pub fn encode(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        p: &ViewVolumeParams,
        cameras: &Tensor,
        depths: &Tensor,
        global: &Tensor,
        volumes: &Tensor,
    ) {
        let params = gpu.uniform("view_volumes", p);
        let bindings = [
            (0, params.as_entire_binding()),
            (1, cameras.binding()),
            (2, depths.binding()),
            (3, global.binding()),
            (4, volumes.binding()),
        ];
        let threads = p.views as u64 * p.width as u64 * p.height as u64;
        self.shader.dispatch(gpu, pass, "view_volumes", &bindings, threads);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ray_map::upload_cameras;
    use crate::test_scenes::{self, assert_samples_close, run};
    use s2smvs_geometry::DepthRange;
    use s2smvs_reference::cost_volume as reference;
    use s2smvs_reference::features::ncc_features;

    #[test]
    fn sampled_volumes_match_the_reference() {
        let gpu = test_scenes::gpu();
        let kernel = ViewVolumes::new(gpu).unwrap();
        for (views, w, h, grid_w, grid_h) in [(3usize, 70, 54, 17, 13), (8, 56, 84, 8, 12)] {
            let cams = test_scenes::diverse_cameras(views, w, h);
            let images = test_scenes::textured_images(views, w, h, 2);
            let features = ncc_features(&images, views, w, h, 4);
            let range = DepthRange::new(0.5, 20.0).unwrap();
            let t = 11;
            let global = reference::global_cost_volume(&features, &cams, &range, t).unwrap();
            let expected = reference::view_volumes(&global, &cams, &range, t, grid_w, grid_h);
            let depths: Vec<f32> = range.hypotheses(t).iter().map(|d| *d as f32).collect();
            let p = ViewVolumeParams::new(&global.grid, 0, views as u32, grid_w, grid_h, t as u32);
            let cameras = upload_cameras(gpu, &cams).unwrap();
            let depth_gpu = gpu.upload("depths", &depths).unwrap();
            let global_gpu = gpu.upload("global", &global.values_f32()).unwrap();
            let volumes = gpu.zeros("volumes", 4 * p.values()).unwrap();
            run(gpu, |pass| kernel.encode(gpu, pass, &p, &cameras, &depth_gpu, &global_gpu, &volumes));
            // Trilinear weights of f32 log/divide coordinates: the index carries ~1e-6
            // cells of error and neighbouring cells differ by at most 2, so 1e-4.
            assert_samples_close(
                &format!("view volumes, {views} views"),
                &gpu.read::<f32>(&volumes).unwrap(),
                &expected,
                1e-4,
            );
        }
    }
}

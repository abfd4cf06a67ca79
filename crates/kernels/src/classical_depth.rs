//! Winner-take-all depth and its log-depth upsampling (`shaders/classical_depth.wgsl`).

use crate::Shader;
use bytemuck::{Pod, Zeroable};
use s2smvs_geometry::DepthRange;
use s2smvs_runtime::{Gpu, GpuError, Tensor};

#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct ClassicalParams {
    pub views: u32,
    pub hypotheses: u32,
    pub width: u32,
    pub height: u32,
    pub full_width: u32,
    pub full_height: u32,
    pub min_confidence: f32,
    pub log_min_depth: f32,
    pub log_span: f32,
    /// First view of the volumes bound (the cell maps hold all views).
    pub first_view: u32,
    /// Log-depth step of a sweep around a prior; 0 for the global range.
    pub sweep_step: f32,
    /// Window radius of `median_filter` (at most 2).
    pub median_radius: u32,
    /// `upsample`: taps further than this in log depth from the nearest tap are left
    /// out (0: plain bilinear).
    pub edge_log_threshold: f32,
    /// `winner_take_all` of a sweep: cells below the threshold keep the prior's depth.
    pub keep_prior: u32,
    pub _pad: [u32; 2],
}

impl ClassicalParams {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        views: u32,
        hypotheses: u32,
        cells: (u32, u32),
        full: (u32, u32),
        range: &DepthRange,
        min_confidence: f32,
    ) -> Self {
        ClassicalParams {
            views,
            hypotheses,
            width: cells.0,
            height: cells.1,
            full_width: full.0,
            full_height: full.1,
            min_confidence,
            log_min_depth: range.min.ln() as f32,
            log_span: range.log_span() as f32,
            first_view: 0,
            sweep_step: 0.0,
            median_radius: 1,
            edge_log_threshold: 0.0,
            keep_prior: 0,
            _pad: [0; 2],
        }
    }

    /// The same for the volumes of views `first_view ..` only.
    pub fn for_views(&self, first_view: u32, views: u32) -> Self {
        ClassicalParams { first_view, views, ..*self }
    }

    pub fn cells(&self) -> u64 {
        self.views as u64 * self.width as u64 * self.height as u64
    }

    pub fn pixels(&self) -> u64 {
        self.views as u64 * self.full_width as u64 * self.full_height as u64
    }
}

/// Thresholds of the consistency filter, as the shader's `Consistency` uniform.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct ConsistencyParams {
    pub min_views: u32,
    pub max_reprojection: f32,
    pub max_relative_depth: f32,
    pub _pad: u32,
}

pub struct ClassicalDepth {
    shader: Shader,
}

impl ClassicalDepth {
    pub fn new(gpu: &Gpu) -> Result<Self, GpuError> {
        let entries = ["winner_take_all", "upsample_log_depth", "consistency_filter", "median_filter"];
        Ok(ClassicalDepth { shader: Shader::new(gpu, "classical_depth.wgsl", &entries)? })
    }

    /// Cell depth and confidence `[all V, h, w]` from volumes `[V, T, h, w]` of views
    /// `p.first_view ..`; `prior` (cell depth of all views) is read when `p.sweep_step > 0`.
    #[allow(clippy::too_many_arguments)]
    pub fn winner_take_all(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        p: &ClassicalParams,
        volumes: &Tensor,
        prior: &Tensor,
        cell_depth: &Tensor,
        cell_confidence: &Tensor,
    ) {
        let params = gpu.uniform("winner_take_all", p);
        let bindings = [
            (0, params.as_entire_binding()),
            (1, volumes.binding()),
            (2, cell_depth.binding()),
            (3, cell_confidence.binding()),
            (6, prior.binding()),
        ];
        self.shader.dispatch(gpu, pass, "winner_take_all", &bindings, p.cells());
    }

    /// Full-size depth and confidence `[V, H, W]` from the cell maps.
    #[allow(clippy::too_many_arguments)]
    pub fn upsample(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        p: &ClassicalParams,
        cell_depth: &Tensor,
        cell_confidence: &Tensor,
        depth: &Tensor,
        confidence: &Tensor,
    ) {
        let params = gpu.uniform("upsample_log_depth", p);
        let bindings = [
            (0, params.as_entire_binding()),
            (2, cell_depth.binding()),
            (3, cell_confidence.binding()),
            (4, depth.binding()),
            (5, confidence.binding()),
        ];
        self.shader.dispatch(gpu, pass, "upsample_log_depth", &bindings, p.pixels());
    }

    /// `filtered` `[V, h, w]`: the median of the valid `cell_depth` values around each cell.
    pub fn median_filter(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        p: &ClassicalParams,
        cell_depth: &Tensor,
        filtered: &Tensor,
    ) {
        let params = gpu.uniform("median_filter", p);
        let bindings = [(0, params.as_entire_binding()), (2, cell_depth.binding()), (8, filtered.binding())];
        self.shader.dispatch(gpu, pass, "median_filter", &bindings, p.cells());
    }

    /// `filtered` `[V, H, W]`: `depth` where at least `c.min_views` other views confirm it.
    #[allow(clippy::too_many_arguments)]
    pub fn consistency_filter(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        p: &ClassicalParams,
        c: &ConsistencyParams,
        cameras: &Tensor,
        depth: &Tensor,
        filtered: &Tensor,
    ) {
        let params = gpu.uniform("consistency_filter", p);
        let consistency = gpu.uniform("consistency", c);
        let bindings = [
            (0, params.as_entire_binding()),
            (4, depth.binding()),
            (7, cameras.binding()),
            (8, filtered.binding()),
            (9, consistency.as_entire_binding()),
        ];
        self.shader.dispatch(gpu, pass, "consistency_filter", &bindings, p.pixels());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_scenes::{self, assert_close, run};
    use s2smvs_reference::classical as reference;

    /// Volumes with a clear, randomly placed peak per column (some at the ends, some
    /// flat, some below the threshold) so every branch of the kernel is taken.
    fn volumes(views: usize, t: usize, cells: usize) -> Vec<f32> {
        let mut out = vec![0.0f32; views * t * cells];
        let mut seed = 12345u64;
        let mut next = || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (seed >> 33) as f32 / (1u64 << 31) as f32
        };
        for v in 0..views {
            for cell in 0..cells {
                let peak = (next() * t as f32) as usize % t;
                let height = next();
                let flat = cell % 17 == 0;
                for j in 0..t {
                    let d = j as f32 - peak as f32 - 0.3 * next();
                    let value = if flat { 0.2 } else { height * (-d * d / 3.0).exp() + 0.01 * next() };
                    out[(v * t + j) * cells + cell] = value;
                }
            }
        }
        out
    }

    #[test]
    fn winner_take_all_and_upsampling_match_the_reference() {
        let gpu = test_scenes::gpu();
        let kernel = ClassicalDepth::new(gpu).unwrap();
        let (views, t, w, h, full_w, full_h) = (3usize, 19usize, 23u32, 17u32, 92u32, 68u32);
        let range = DepthRange::new(0.7, 45.0).unwrap();
        let cells = (w * h) as usize;
        let input = volumes(views, t, cells);
        let p = ClassicalParams::new(views as u32, t as u32, (w, h), (full_w, full_h), &range, 0.15);
        let volumes = gpu.upload("volumes", &input).unwrap();
        let cell_depth = gpu.zeros("cell depth", 4 * p.cells()).unwrap();
        let cell_confidence = gpu.zeros("cell confidence", 4 * p.cells()).unwrap();
        let depth = gpu.zeros("depth", 4 * p.pixels()).unwrap();
        let confidence = gpu.zeros("confidence", 4 * p.pixels()).unwrap();
        run(gpu, |pass| {
            kernel.winner_take_all(gpu, pass, &p, &volumes, &volumes, &cell_depth, &cell_confidence);
            kernel.upsample(gpu, pass, &p, &cell_depth, &cell_confidence, &depth, &confidence);
        });
        let expected =
            reference::winner_take_all(&input, views, t, cells, reference::Hypotheses::Range(&range), 0.15);
        let got_depth = gpu.read::<f32>(&cell_depth).unwrap();
        // The argmax sees identical f32 inputs, so the winner is the same; the
        // parabola vertex and exp are f32 vs f64: relative 1e-5 of the depth.
        assert_close("cell depth", &got_depth, &expected.depth, 0.0, 1e-5);
        assert_close(
            "cell confidence",
            &gpu.read::<f32>(&cell_confidence).unwrap(),
            &expected.confidence,
            0.0,
            0.0,
        );
        assert!(expected.depth.contains(&0.0) && expected.depth.iter().any(|d| *d > 0.0));
        let up = reference::upsample(&expected, views, (w, h), (full_w, full_h), None);
        assert_close("depth", &gpu.read::<f32>(&depth).unwrap(), &up.depth, 0.0, 2e-5);
        assert_close("confidence", &gpu.read::<f32>(&confidence).unwrap(), &up.confidence, 1e-6, 1e-5);
        // Edge-aware: the cells' depths span 0.7-45, so a threshold of 0.5 in log depth
        // leaves many taps out.
        let edge = ClassicalParams { edge_log_threshold: 0.5, ..p };
        run(gpu, |pass| {
            kernel.upsample(gpu, pass, &edge, &cell_depth, &cell_confidence, &depth, &confidence)
        });
        let up = reference::upsample(&expected, views, (w, h), (full_w, full_h), Some(0.5));
        assert_close("edge-aware depth", &gpu.read::<f32>(&depth).unwrap(), &up.depth, 0.0, 2e-5);
    }
}

#[cfg(test)]
mod sweep_and_consistency_tests {
    use super::*;
    use crate::ray_map::upload_cameras;
    use crate::test_scenes::{self, assert_close, run};
    use s2smvs_reference::classical as reference;

    #[test]
    fn winner_take_all_around_a_prior_matches_the_reference() {
        let gpu = test_scenes::gpu();
        let kernel = ClassicalDepth::new(gpu).unwrap();
        let (views, t, w, h) = (2usize, 9usize, 21u32, 11u32);
        let cells = (w * h) as usize;
        let input: Vec<f32> = (0..views * t * cells).map(|i| ((i * 7919) % 113) as f32 / 113.0).collect();
        let prior: Vec<f32> =
            (0..views * cells).map(|i| if i % 5 == 0 { 0.0 } else { 1.0 + i as f32 * 0.01 }).collect();
        let step = 0.01;
        let range = s2smvs_geometry::DepthRange::new(1.0, 2.0).unwrap();
        let base = ClassicalParams {
            sweep_step: step,
            ..ClassicalParams::new(2, t as u32, (w, h), (w, h), &range, 0.3)
        };
        let volumes = gpu.upload("volumes", &input[cells * t..]).unwrap();
        let prior_gpu = gpu.upload("prior", &prior).unwrap();
        let cell_depth = gpu.zeros("cell depth", 4 * base.cells()).unwrap();
        let cell_confidence = gpu.zeros("cell confidence", 4 * base.cells()).unwrap();
        let first = gpu.upload("volumes", &input[..cells * t]).unwrap();
        for keep_prior in [false, true] {
            let all = ClassicalParams { keep_prior: keep_prior as u32, ..base };
            // The volumes of view 1 alone, then of view 0, as separate chunks.
            run(gpu, |pass| {
                let p1 = all.for_views(1, 1);
                kernel.winner_take_all(gpu, pass, &p1, &volumes, &prior_gpu, &cell_depth, &cell_confidence);
                let p0 = all.for_views(0, 1);
                kernel.winner_take_all(gpu, pass, &p0, &first, &prior_gpu, &cell_depth, &cell_confidence);
            });
            let placement = reference::Hypotheses::Sweep { prior: &prior, step: step as f64, keep_prior };
            let expected = reference::winner_take_all(&input, views, t, cells, placement, 0.3);
            assert_close("sweep depth", &gpu.read::<f32>(&cell_depth).unwrap(), &expected.depth, 0.0, 1e-5);
            assert!(expected.depth.iter().filter(|d| **d > 0.0).count() > cells / 2);
        }
    }

    #[test]
    fn median_filter_matches_the_reference() {
        let gpu = test_scenes::gpu();
        let kernel = ClassicalDepth::new(gpu).unwrap();
        let (views, w, h) = (3usize, 19u32, 13u32);
        let depth: Vec<f32> = (0..views * (w * h) as usize)
            .map(|i| if i % 4 == 1 { 0.0 } else { ((i * 7919) % 101) as f32 })
            .collect();
        let range = s2smvs_geometry::DepthRange::new(1.0, 2.0).unwrap();
        let input = gpu.upload("depth", &depth).unwrap();
        let filtered = gpu.zeros("filtered", 4 * depth.len() as u64).unwrap();
        for radius in [1u32, 2] {
            let p = ClassicalParams {
                median_radius: radius,
                ..ClassicalParams::new(3, 1, (w, h), (w, h), &range, 0.0)
            };
            run(gpu, |pass| kernel.median_filter(gpu, pass, &p, &input, &filtered));
            let expected = reference::median_filter(&depth, views, w as usize, h as usize, radius as usize);
            // A median selects one of its inputs: exact.
            assert_close("median", &gpu.read::<f32>(&filtered).unwrap(), &expected, 0.0, 0.0);
        }
    }

    #[test]
    fn consistency_filter_matches_the_reference() {
        let gpu = test_scenes::gpu();
        let kernel = ClassicalDepth::new(gpu).unwrap();
        let (w, h) = (45u32, 31u32);
        let cams = test_scenes::diverse_cameras(4, w, h);
        // Depth maps of one plane z = 5 (view-0 frame), analytically, with corrupted
        // pixels: those must go, the rest must mostly stay.
        let mut depth = Vec::new();
        for cam in &cams {
            for y in 0..h {
                for x in 0..w {
                    let ray = cam.ray(glam::DVec2::new(x as f64 + 0.5, y as f64 + 0.5));
                    let t = (5.0 - cam.centre().z) / ray.z;
                    let p = cam.centre() + t * ray;
                    let z = cam.world_to_camera(p).z;
                    depth.push(if t > 0.0 && z > 0.0 { z as f32 } else { 0.0 });
                }
            }
        }
        for i in (0..depth.len()).step_by(11) {
            depth[i] *= 1.2;
        }
        let check = reference::Consistency { min_views: 1, max_reprojection: 1.0, max_relative_depth: 0.01 };
        let (expected, near) = reference::consistency_filter(&cams, &depth, &check);
        let range = s2smvs_geometry::DepthRange::new(1.0, 2.0).unwrap();
        let p = ClassicalParams::new(4, 1, (w, h), (w, h), &range, 0.0);
        let c = ConsistencyParams { min_views: 1, max_reprojection: 1.0, max_relative_depth: 0.01, _pad: 0 };
        let cameras = upload_cameras(gpu, &cams).unwrap();
        let depth_gpu = gpu.upload("depth", &depth).unwrap();
        let filtered = gpu.zeros("filtered", 4 * depth.len() as u64).unwrap();
        run(gpu, |pass| kernel.consistency_filter(gpu, pass, &p, &c, &cameras, &depth_gpu, &filtered));
        let got = gpu.read::<f32>(&filtered).unwrap();
        // Pixels whose decision sat on a threshold or pixel edge within rounding are
        // skipped; the rest must be identical (the filter only keeps or zeroes).
        let mut compared = 0;
        for i in 0..got.len() {
            if !near[i] {
                assert_eq!(got[i], expected[i], "pixel {i}: depth {}", depth[i]);
                compared += 1;
            }
        }
        assert!(compared * 10 >= got.len() * 9, "compared only {compared} of {}", got.len());
        let kept = expected.iter().filter(|d| **d > 0.0).count();
        let dropped_corrupt =
            (0..depth.len()).step_by(11).filter(|i| depth[*i] > 0.0 && expected[*i] == 0.0).count();
        assert!(kept > depth.len() / 4, "the consistent plane is kept ({kept})");
        assert!(
            dropped_corrupt * 10 >= (depth.len() / 11) * 8,
            "corrupted depths are dropped ({dropped_corrupt})"
        );
    }
}

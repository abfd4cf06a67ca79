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
    pub _pad: [u32; 3],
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
            _pad: [0; 3],
        }
    }

    pub fn cells(&self) -> u64 {
        self.views as u64 * self.width as u64 * self.height as u64
    }

    pub fn pixels(&self) -> u64 {
        self.views as u64 * self.full_width as u64 * self.full_height as u64
    }
}

pub struct ClassicalDepth {
    shader: Shader,
}

impl ClassicalDepth {
    pub fn new(gpu: &Gpu) -> Result<Self, GpuError> {
        let entries = ["winner_take_all", "upsample_log_depth"];
        Ok(ClassicalDepth { shader: Shader::new(gpu, "classical_depth.wgsl", &entries)? })
    }

    /// Cell depth and confidence `[V, h, w]` from volumes `[V, T, h, w]`.
    pub fn winner_take_all(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        p: &ClassicalParams,
        volumes: &Tensor,
        cell_depth: &Tensor,
        cell_confidence: &Tensor,
    ) {
        let params = gpu.uniform("winner_take_all", p);
        let bindings = [
            (0, params.as_entire_binding()),
            (1, volumes.binding()),
            (2, cell_depth.binding()),
            (3, cell_confidence.binding()),
        ];
        self.shader.dispatch(gpu, pass, "winner_take_all", &bindings, p.cells());
    }

    /// Full-size depth and confidence `[V, H, W]` from the cell maps.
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
            kernel.winner_take_all(gpu, pass, &p, &volumes, &cell_depth, &cell_confidence);
            kernel.upsample(gpu, pass, &p, &cell_depth, &cell_confidence, &depth, &confidence);
        });
        let expected = reference::winner_take_all(&input, views, t, cells, &range, 0.15);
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
        assert!(expected.depth.iter().any(|d| *d == 0.0) && expected.depth.iter().any(|d| *d > 0.0));
        let up = reference::upsample(&expected, views, w, h, full_w, full_h);
        assert_close("depth", &gpu.read::<f32>(&depth).unwrap(), &up.depth, 0.0, 2e-5);
        assert_close("confidence", &gpu.read::<f32>(&confidence).unwrap(), &up.confidence, 1e-6, 1e-5);
    }
}

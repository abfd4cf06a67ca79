//! Pointwise kernels of the network and its output activations
//! (`shaders/elementwise.wgsl`), and the FMA-peak probe the benchmarks report.

use super::matmul::{require_elements, seconds_per_run, ShapeError};
use crate::Shader;
use bytemuck::{Pod, Zeroable};
use s2smvs_geometry::DepthRange;
use s2smvs_runtime::{Gpu, GpuError, Tensor};

const FILE: &str = "elementwise.wgsl";
/// Mirror of `FMA_STEPS`: each fma_peak thread does 8 chains x 8 fma x FMA_STEPS vec4
/// fma, 8 flops each.
const FMA_FLOPS_PER_THREAD: f64 = 8.0 * 8.0 * 512.0 * 8.0;

#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
struct ElementwiseParams {
    count: u32,
    _pad: [u32; 3],
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
struct OutputParams {
    width: u32,
    height: u32,
    views: u32,
    _pad: u32,
    log_min_depth: f32,
    log_depth_span: f32,
    _pad1: [f32; 2],
}

/// The per-pixel outputs of MODEL.md §5.6, each row-major per view.
pub struct OutputMaps<'a> {
    /// `[V, H, W]` metric depth inside `[d_min, d_max]`.
    pub depth: &'a Tensor,
    /// `[V, H, W, 3]` world points `c_i + D·d`.
    pub points: &'a Tensor,
    /// `[V, H, W, 3]` the head's own point map `(p1, p2, p3)`.
    pub points_head: &'a Tensor,
    /// `[V, H, W]` `1 + exp(min(u, 88))`: finite (≤ 1.65e38) where `exp(u)` would
    /// overflow f32, so weights derived from it never become inf or NaN.
    pub confidence: &'a Tensor,
}

pub struct Elementwise {
    shader: Shader,
}

impl Elementwise {
    pub fn new(gpu: &Gpu) -> Result<Self, GpuError> {
        let entries = ["gelu_in_place", "accumulate", "outputs", "fma_peak"];
        Ok(Elementwise { shader: Shader::new(gpu, FILE, &entries)? })
    }

    fn count_params(gpu: &Gpu, count: u32) -> wgpu::Buffer {
        gpu.uniform("elementwise", &ElementwiseParams { count, _pad: [0; 3] })
    }

    /// `values[i] = gelu(values[i])` (exact erf form) for the first `count` values.
    pub fn gelu(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        count: u32,
        values: &Tensor,
    ) -> Result<(), ShapeError> {
        require_elements("gelu", values, count as u64, "values")?;
        let params = Self::count_params(gpu, count);
        let bindings = [(0, params.as_entire_binding()), (1, values.binding())];
        self.shader.dispatch(gpu, pass, "gelu_in_place", &bindings, count as u64);
        Ok(())
    }

    /// `values[i] += addend[i]` for the first `count` values.
    pub fn accumulate(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        count: u32,
        values: &Tensor,
        addend: &Tensor,
    ) -> Result<(), ShapeError> {
        require_elements("accumulate", values, count as u64, "values")?;
        require_elements("accumulate", addend, count as u64, "addend")?;
        let params = Self::count_params(gpu, count);
        let bindings = [(0, params.as_entire_binding()), (1, values.binding()), (2, addend.binding())];
        self.shader.dispatch(gpu, pass, "accumulate", &bindings, count as u64);
        Ok(())
    }

    /// The outputs of MODEL.md §5.6 from the head's `[V, 5, H, W]` channels
    /// (x, p1, p2, p3, u), with `cameras` (`GpuCamera` per view, rebased, at processing
    /// size: `ray_map::upload_cameras`) and the hypotheses' depth `range`.
    #[allow(clippy::too_many_arguments)]
    pub fn outputs(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        views: u32,
        height: u32,
        width: u32,
        range: &DepthRange,
        head: &Tensor,
        cameras: &Tensor,
        maps: OutputMaps<'_>,
    ) -> Result<(), ShapeError> {
        let pixels = views as u64 * height as u64 * width as u64;
        require_elements("outputs", head, 5 * pixels, "head [V, 5, H, W]")?;
        let camera_bytes = std::mem::size_of::<s2smvs_geometry::GpuCamera>() as u64;
        require_elements("outputs", cameras, views as u64 * camera_bytes / 4, "cameras [V]")?;
        require_elements("outputs", maps.depth, pixels, "depth [V, H, W]")?;
        require_elements("outputs", maps.points, 3 * pixels, "points [V, H, W, 3]")?;
        require_elements("outputs", maps.points_head, 3 * pixels, "points_head [V, H, W, 3]")?;
        require_elements("outputs", maps.confidence, pixels, "confidence [V, H, W]")?;
        let p = OutputParams {
            width,
            height,
            views,
            _pad: 0,
            log_min_depth: range.min.ln() as f32,
            log_depth_span: range.log_span() as f32,
            _pad1: [0.0; 2],
        };
        let params = gpu.uniform("outputs", &p);
        let bindings = [
            (0, params.as_entire_binding()),
            (3, head.binding()),
            (4, cameras.binding()),
            (5, maps.depth.binding()),
            (6, maps.points.binding()),
            (7, maps.points_head.binding()),
            (8, maps.confidence.binding()),
        ];
        self.shader.dispatch(gpu, pass, "outputs", &bindings, pixels);
        Ok(())
    }

    /// The adapter's fma throughput in GFLOP/s: `threads` threads of register-only fma
    /// chains (enough threads to fill the device: 64k is plenty for a CPU, a GPU wants
    /// millions), averaged over `repeats` runs.
    pub fn fma_peak(&self, gpu: &Gpu, threads: u32, repeats: u32) -> Result<f64, GpuError> {
        let sink = gpu.zeros("fma sink", threads as u64 * 16)?;
        let run = |pass: &mut wgpu::ComputePass<'_>| {
            self.shader.dispatch(gpu, pass, "fma_peak", &[(8, sink.binding())], threads as u64);
        };
        let seconds = seconds_per_run(gpu, repeats, run, run)?;
        Ok(threads as f64 * FMA_FLOPS_PER_THREAD / seconds / 1e9)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::network::matmul::tests::values;
    use crate::ray_map::upload_cameras;
    use crate::test_scenes::{self, assert_close, run};
    use s2smvs_network::HostTensor;
    use s2smvs_reference::network::{gelu_erf, outputs};

    #[test]
    fn gelu_matches_the_exact_erf_form_over_the_whole_range() {
        let gpu = test_scenes::gpu();
        let kernel = Elementwise::new(gpu).unwrap();
        // Dense over [-12, 12] (where the tail matters and where it underflows), the
        // extremes and exact zeros.
        let mut x: Vec<f32> = (0..24001).map(|i| -12.0 + i as f32 * 0.001).collect();
        x.extend([0.0, -0.0, 30.0, -30.0, 1e-30, -1e-30, 1e30, -1e30]);
        let values = gpu.upload("x", &x).unwrap();
        run(gpu, |pass| kernel.gelu(gpu, pass, x.len() as u32, &values).unwrap());
        let got = gpu.read::<f32>(&values).unwrap();
        let expected: Vec<f32> = x.iter().map(|v| gelu_erf(*v)).collect();
        // The erfc fit is within 4e-7 absolute, times |x|/2, plus f32 rounding of x·Φ.
        assert_close("gelu", &got, &expected, 1e-6, 2e-6);
        // Φ = gelu/x carries the erf error: erf = 2Φ − 1 within 1e-6 (the f32 division
        // adds ≤ 6e-8).
        let worst_erf = x
            .iter()
            .zip(got.iter().zip(&expected))
            .filter(|(x, _)| x.abs() >= 0.25 && x.abs() <= 12.0)
            .map(|(x, (g, e))| 2.0 * ((g / x) as f64 - (*e as f64 / *x as f64)).abs())
            .fold(0.0, f64::max);
        assert!(worst_erf < 1e-6, "erf error {worst_erf:e}");
        // The negative tail keeps relative accuracy (no 1 − erf cancellation).
        for (g, e) in got.iter().zip(&expected).filter(|(_, e)| e.abs() > 1e-30 && **e < -1e-12) {
            assert!(((g - e) / e).abs() < 1e-4, "gelu tail: {g} vs {e}");
        }
    }

    #[test]
    fn accumulate_adds_in_place() {
        let gpu = test_scenes::gpu();
        let kernel = Elementwise::new(gpu).unwrap();
        let (a, b) = (values(1001, 1), values(1001, 2));
        let (ta, tb) = (gpu.upload("a", &a).unwrap(), gpu.upload("b", &b).unwrap());
        run(gpu, |pass| kernel.accumulate(gpu, pass, 1000, &ta, &tb).unwrap());
        let mut expected: Vec<f32> = a.iter().zip(&b).map(|(x, y)| x + y).collect();
        expected[1000] = a[1000];
        assert_eq!(gpu.read::<f32>(&ta).unwrap(), expected, "the value past count stays");
    }

    #[test]
    fn outputs_match_the_reference_including_saturated_channels() {
        let gpu = test_scenes::gpu();
        let kernel = Elementwise::new(gpu).unwrap();
        let (views, h, w) = (3usize, 13usize, 19usize);
        let cameras = test_scenes::diverse_cameras(views, w as u32, h as u32);
        let range = DepthRange::new(0.4, 37.0).unwrap();
        let plane = h * w;
        // Channel values over ±6 and a few extremes: σ saturating at both ends, and u
        // past the overflow of exp.
        let mut head: Vec<f32> = values(views * 5 * plane, 3).iter().map(|v| 6.0 * v).collect();
        head[0] = 200.0; // x of view 0, pixel 0: σ = 1
        head[1] = -200.0; // σ = 0
        head[4 * plane] = 95.0; // u of view 0, pixel 0: exp overflows f32
        let head_tensor = gpu.upload("head", &head).unwrap();
        let camera_tensor = upload_cameras(gpu, &cameras).unwrap();
        let pixels = (views * plane) as u64;
        let maps: Vec<Tensor> =
            [1, 3, 3, 1].iter().map(|c| gpu.zeros("map", c * pixels * 4).unwrap()).collect();
        let output =
            OutputMaps { depth: &maps[0], points: &maps[1], points_head: &maps[2], confidence: &maps[3] };
        run(gpu, |pass| {
            kernel
                .outputs(
                    gpu,
                    pass,
                    views as u32,
                    h as u32,
                    w as u32,
                    &range,
                    &head_tensor,
                    &camera_tensor,
                    output,
                )
                .unwrap()
        });
        let expected = outputs(&HostTensor::new([views, 5, h, w], head), &cameras, &range);
        let read = |t: &Tensor| gpu.read::<f32>(t).unwrap();
        // exp of a log depth ≤ log 37 in f32: a few ulp relative.
        assert_close("depth", &read(&maps[0]), &expected.depth, 0.0, 2e-6);
        // Points: f32 ray (≤ 1e-7 relative) times depth, plus the centre.
        assert_close("points", &read(&maps[1]), &expected.points, 1e-5, 1e-5);
        assert_eq!(read(&maps[2]), expected.points_head, "points_head is a copy");
        let confidence = read(&maps[3]);
        assert_close("saturated confidence", &confidence[..1], &[1.0 + 88.0f32.exp()], 0.0, 2e-6);
        assert!(expected.confidence[0].is_infinite(), "the reference overflows there");
        assert_close("confidence", &confidence[1..], &expected.confidence[1..], 0.0, 2e-6);
    }
}

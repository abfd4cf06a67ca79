//! Frustum box reduction (`shaders/frustum_bounds.wgsl`).

use crate::Shader;
use bytemuck::{Pod, Zeroable};
use glam::DVec3;
use s2smvs_geometry::{FrustumBox, GeometryError};
use s2smvs_runtime::{Gpu, GpuError, Tensor};

#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct FrustumParams {
    pub views: u32,
    pub feature_width: u32,
    pub feature_height: u32,
    pub hypotheses: u32,
    pub z_floor: f32,
    pub uv_clamp: f32,
    pub _pad: [u32; 2],
}

/// The float-to-u32 map of the shader: unsigned order equals float order.
fn ordered(f: f32) -> u32 {
    let b = f.to_bits();
    if b & 0x8000_0000 != 0 {
        !b
    } else {
        b | 0x8000_0000
    }
}

fn unordered(u: u32) -> f32 {
    f32::from_bits(if u & 0x8000_0000 != 0 { u & 0x7fff_ffff } else { !u })
}

pub struct FrustumBounds {
    shader: Shader,
}

impl FrustumBounds {
    pub fn new(gpu: &Gpu) -> Result<Self, GpuError> {
        Ok(FrustumBounds { shader: Shader::new(gpu, "frustum_bounds.wgsl", &["frustum_bounds"])? })
    }

    /// The 6-word accumulator, initialised to an empty box.
    pub fn accumulator(gpu: &Gpu) -> Result<Tensor, GpuError> {
        let lo = ordered(f32::INFINITY);
        let hi = ordered(f32::NEG_INFINITY);
        gpu.upload("frustum bounds", &[lo, lo, lo, hi, hi, hi])
    }

    pub fn encode(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        p: &FrustumParams,
        cameras: &Tensor,
        depths: &Tensor,
        bounds: &Tensor,
    ) {
        let params = gpu.uniform("frustum_bounds", p);
        let bindings = [
            (0, params.as_entire_binding()),
            (1, cameras.binding()),
            (2, depths.binding()),
            (3, bounds.binding()),
        ];
        let threads = p.views as u64 * p.feature_width as u64 * p.feature_height as u64;
        self.shader.dispatch(gpu, pass, "frustum_bounds", &bindings, threads);
    }

    /// Decodes the accumulator read back from the GPU.
    pub fn decode(words: &[u32]) -> Result<FrustumBox, GeometryError> {
        let f: Vec<f64> = words.iter().map(|w| unordered(*w) as f64).collect();
        let (lo, hi) = (DVec3::new(f[0], f[1], f[2]), DVec3::new(f[3], f[4], f[5]));
        if !(lo.is_finite() && hi.is_finite()) || lo.cmpgt(hi).any() {
            return Err(GeometryError::EmptyFrustum);
        }
        Ok(FrustumBox { lo, hi })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ray_map::upload_cameras;
    use crate::test_scenes::{self, run};
    use s2smvs_geometry::{DepthRange, UV_CLAMP, Z_FLOOR_FRACTION};

    #[test]
    fn ordering_map_is_monotone_and_invertible() {
        let values = [f32::NEG_INFINITY, -3.0, -1e-30, -0.0, 0.0, 1e-30, 2.5, f32::INFINITY];
        for w in values.windows(2) {
            assert!(ordered(w[0]) <= ordered(w[1]), "{w:?}");
        }
        for v in values {
            assert_eq!(unordered(ordered(v)).to_bits(), v.to_bits());
        }
    }

    #[test]
    fn box_matches_the_reference_for_cameras_in_all_directions() {
        let gpu = test_scenes::gpu();
        let kernel = FrustumBounds::new(gpu).unwrap();
        // V = 8 cameras facing different ways, some behind view 0, so the z floor and
        // the u, v clamp both bite; 13 hypotheses.
        for views in [2usize, 3, 8] {
            let cams = test_scenes::diverse_cameras(views, 90, 66);
            let range = DepthRange::new(0.4, 30.0).unwrap();
            let t = 13;
            let depths: Vec<f32> = range.hypotheses(t).iter().map(|d| *d as f32).collect();
            let p = FrustumParams {
                views: views as u32,
                feature_width: 90 / 4,
                feature_height: 66 / 4,
                hypotheses: t as u32,
                z_floor: (Z_FLOOR_FRACTION * range.min) as f32,
                uv_clamp: UV_CLAMP as f32,
                _pad: [0; 2],
            };
            let cameras = upload_cameras(gpu, &cams).unwrap();
            let depth_gpu = gpu.upload("depths", &depths).unwrap();
            let bounds = FrustumBounds::accumulator(gpu).unwrap();
            run(gpu, |pass| kernel.encode(gpu, pass, &p, &cameras, &depth_gpu, &bounds));
            let got = FrustumBounds::decode(&gpu.read::<u32>(&bounds).unwrap()).unwrap();
            let expected = FrustumBox::from_samples(&cams, &range, t, 4).unwrap();
            // Extremes of f32 divisions and logs of the same points: relative 1e-5.
            for (g, e) in [(got.lo, expected.lo), (got.hi, expected.hi)] {
                assert!(
                    (g - e).abs().max_element() < 1e-5 * e.abs().max_element().max(1.0),
                    "{views}: {g} vs {e}"
                );
            }
        }
    }
}

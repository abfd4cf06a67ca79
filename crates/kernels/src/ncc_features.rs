//! Classical NCC matching features (`shaders/ncc_features.wgsl`).

use crate::Shader;
use bytemuck::{Pod, Zeroable};
use s2smvs_runtime::{Gpu, GpuError, Tensor};

#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct NccParams {
    pub width: u32,
    pub height: u32,
    pub views: u32,
    pub stride: u32,
    pub feature_width: u32,
    pub feature_height: u32,
    /// Element offset at which `grey` writes (pages of views into one buffer).
    pub grey_offset: u32,
    pub _pad: u32,
}

impl NccParams {
    pub fn new(width: u32, height: u32, views: u32, stride: u32) -> Self {
        NccParams {
            width,
            height,
            views,
            stride,
            feature_width: width / stride,
            feature_height: height / stride,
            grey_offset: 0,
            _pad: 0,
        }
    }

    pub fn locations(&self) -> u64 {
        self.views as u64 * self.feature_width as u64 * self.feature_height as u64
    }

    /// Bytes of the feature tensor: 64 f32 channels per location.
    pub fn feature_bytes(&self) -> u64 {
        self.locations() * 64 * 4
    }
}

pub struct NccFeatures {
    shader: Shader,
}

impl NccFeatures {
    pub fn new(gpu: &Gpu) -> Result<Self, GpuError> {
        Ok(NccFeatures { shader: Shader::new(gpu, "ncc_features.wgsl", &["ncc_features", "grey_images"])? })
    }

    /// `features` `[V, h, w, 64]` from planar RGB `images` `[V, 3, H, W]`.
    pub fn encode(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        p: &NccParams,
        images: &Tensor,
        features: &Tensor,
    ) {
        let params = gpu.uniform("ncc_features", p);
        let bindings = [(0, params.as_entire_binding()), (1, images.binding()), (2, features.binding())];
        self.shader.dispatch(gpu, pass, "ncc_features", &bindings, p.locations());
    }

    /// Grey images `[V, H, W]` from planar RGB `images` `[V, 3, H, W]` (`p.stride` unused).
    pub fn grey(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        p: &NccParams,
        images: &Tensor,
        grey: &Tensor,
    ) {
        let params = gpu.uniform("grey_images", p);
        let bindings = [(0, params.as_entire_binding()), (1, images.binding()), (3, grey.binding())];
        let pixels = p.views as u64 * p.width as u64 * p.height as u64;
        self.shader.dispatch(gpu, pass, "grey_images", &bindings, pixels);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_scenes::{self, assert_close, run};
    use s2smvs_reference::features::{grey_images, ncc_features};

    #[test]
    fn features_match_the_reference_including_flat_blocks_and_borders() {
        let gpu = test_scenes::gpu();
        let kernel = NccFeatures::new(gpu).unwrap();
        for (w, h, stride) in [(70, 46, 4), (37, 29, 2)] {
            let mut images = test_scenes::textured_images(3, w, h, 5);
            // A flat patch in view 1 must give exact zeros on both sides.
            for y in 0..16 {
                for x in 0..16 {
                    for c in 0..3 {
                        images[(3 + c) * (w * h) as usize + (y * w + x) as usize] = 0.25;
                    }
                }
            }
            let p = NccParams::new(w, h, 3, stride);
            let input = gpu.upload("images", &images).unwrap();
            let features = gpu.zeros("features", p.feature_bytes()).unwrap();
            run(gpu, |pass| kernel.encode(gpu, pass, &p, &input, &features));
            let expected = ncc_features(&images, 3, w, h, stride);
            let grey = gpu.zeros("grey", 4 * 3 * (w * h) as u64).unwrap();
            run(gpu, |pass| kernel.grey(gpu, pass, &p, &input, &grey));
            // One weighted sum of three values: a couple of ulps.
            assert_close(
                "grey",
                &gpu.read::<f32>(&grey).unwrap(),
                &grey_images(&images, 3, w, h),
                1e-6,
                1e-6,
            );
            // Unit vectors from 64 f32 sums of O(1) grey values: mean and norm carry
            // about 64 ulps, so 1e-5 on components of magnitude up to 1.
            assert_close("ncc features", &gpu.read::<f32>(&features).unwrap(), &expected.data, 1e-5, 1e-4);
            assert!(expected.data.iter().any(|v| *v != 0.0), "texture gives non-zero features");
            let flat = expected.vector(1, 1, 1);
            assert!(flat.iter().all(|v| *v == 0.0), "flat block is the zero vector");
        }
    }
}

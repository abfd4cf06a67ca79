//! Max pooling (`shaders/pooling.wgsl`), PyTorch `max_pool2d` semantics.

use crate::network::convolution::{conv_output_size, ImageShape};
use crate::Shader;
use bytemuck::{Pod, Zeroable};
use s2smvs_runtime::{Gpu, GpuError, Tensor};

#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
struct PoolParams {
    planes: u32,
    in_height: u32,
    in_width: u32,
    out_height: u32,
    out_width: u32,
    kernel: u32,
    stride: u32,
    padding: u32,
}

pub struct Pooling {
    shader: Shader,
}

impl Pooling {
    pub fn new(gpu: &Gpu) -> Result<Self, GpuError> {
        Ok(Pooling { shader: Shader::new(gpu, "pooling.wgsl", &["max_pool2d"])? })
    }

    /// `output [B, C, Ho, Wo] = max_pool2d(input [B, C, H, W], kernel, stride, padding)`,
    /// padded taps −inf, `Ho = (H + 2p − k)/s + 1` (the ResNet stem: 3, 2, 1).
    #[allow(clippy::too_many_arguments)]
    pub fn max_pool2d(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        input: &Tensor,
        shape: ImageShape,
        channels: u32,
        kernel: u32,
        stride: u32,
        padding: u32,
        output: &Tensor,
    ) {
        assert!(
            padding < kernel,
            "every window must hold a real pixel (padding {padding} < kernel {kernel})"
        );
        let p = PoolParams {
            planes: shape.batch * channels,
            in_height: shape.height,
            in_width: shape.width,
            out_height: conv_output_size(shape.height, kernel, stride, padding),
            out_width: conv_output_size(shape.width, kernel, stride, padding),
            kernel,
            stride,
            padding,
        };
        let count = p.planes as u64 * p.out_height as u64 * p.out_width as u64;
        assert!(output.bytes >= count * 4, "{}: {} bytes, {count} values needed", output.name, output.bytes);
        let params = gpu.uniform("max_pool2d", &p);
        let bindings = [(0, params.as_entire_binding()), (1, input.binding()), (2, output.binding())];
        self.shader.dispatch(gpu, pass, "max_pool2d", &bindings, count);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::network::layout::tests::random_tensor;
    use crate::test_scenes::{self, run};
    use s2smvs_reference::network::max_pool2d;

    #[test]
    fn max_pool_matches_the_reference_with_minus_infinity_padding() {
        let gpu = test_scenes::gpu();
        let pooling = Pooling::new(gpu).unwrap();
        // Odd and even sides (output floor((n − 1)/2) + 1), B = 3; all-negative inputs,
        // so zero padding instead of −inf would show at every border.
        for (b, c, h, w) in [(3usize, 5usize, 11usize, 8usize), (1, 2, 4, 4), (2, 3, 1, 7)] {
            let x = random_tensor(&[b, c, h, w], (h * w) as u64, 1.0);
            let x =
                s2smvs_network::HostTensor::new(x.shape.clone(), x.data.iter().map(|v| v - 1.0).collect());
            let want = max_pool2d(&x, 3, 2, 1);
            let input = gpu.upload("x", &x.data).unwrap();
            let output = gpu.zeros("y", want.numel() as u64 * 4).unwrap();
            let shape = ImageShape { batch: b as u32, height: h as u32, width: w as u32 };
            run(gpu, |pass| pooling.max_pool2d(gpu, pass, &input, shape, c as u32, 3, 2, 1, &output));
            // A maximum selects one input value: exact.
            assert_eq!(gpu.read::<f32>(&output).unwrap(), want.data, "{b}x{c}x{h}x{w}");
        }
    }
}

//! Resizes and re-arrangements of feature grids (`shaders/resample.wgsl`): bilinear
//! resize (both align_corners modes), DINOv2's bicubic position-embedding resize
//! (MODEL.md §5.1) and pixel shuffle, each with PyTorch's semantics.

use crate::network::convolution::ImageShape;
use crate::Shader;
use bytemuck::{Pod, Zeroable};
use s2smvs_runtime::{Gpu, GpuError, Tensor};

#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
struct ResampleParams {
    planes: u32,
    in_height: u32,
    in_width: u32,
    out_height: u32,
    out_width: u32,
    factor: u32,
    align_corners: u32,
    _pad: u32,
    scale: [f32; 4],
}

pub struct Resample {
    shader: Shader,
}

impl Resample {
    pub fn new(gpu: &Gpu) -> Result<Self, GpuError> {
        let entries = ["resize_bilinear", "resize_bicubic_pos_embed", "pixel_shuffle"];
        Ok(Resample { shader: Shader::new(gpu, "resample.wgsl", &entries)? })
    }

    #[allow(clippy::too_many_arguments)]
    fn encode(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        entry: &str,
        p: &ResampleParams,
        input: &Tensor,
        output: &Tensor,
        count: u64,
    ) {
        assert!(output.bytes >= count * 4, "{}: {} bytes, {count} values needed", output.name, output.bytes);
        let params = gpu.uniform(entry, p);
        let bindings = [(0, params.as_entire_binding()), (1, input.binding()), (2, output.binding())];
        self.shader.dispatch(gpu, pass, entry, &bindings, count);
    }

    /// `output [B, C, H, W]` = bilinear resize of `input [B, C, h, w]` (`shape` is the
    /// input's) to `out_height x out_width` (`F.interpolate(size=…, mode='bilinear')`).
    #[allow(clippy::too_many_arguments)]
    pub fn resize_bilinear(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        input: &Tensor,
        shape: ImageShape,
        channels: u32,
        out_height: u32,
        out_width: u32,
        align_corners: bool,
        output: &Tensor,
    ) {
        // Source step per output pixel, computed in f64 like the reference.
        let step = |input: u32, output: u32| -> f32 {
            let step = if !align_corners {
                input as f64 / output as f64
            } else if output > 1 {
                (input - 1) as f64 / (output - 1) as f64
            } else {
                0.0
            };
            step as f32
        };
        let p = ResampleParams {
            planes: shape.batch * channels,
            in_height: shape.height,
            in_width: shape.width,
            out_height,
            out_width,
            factor: 1,
            align_corners: align_corners as u32,
            _pad: 0,
            scale: [step(shape.height, out_height), step(shape.width, out_width), 0.0, 0.0],
        };
        let count = p.planes as u64 * out_height as u64 * out_width as u64;
        self.encode(gpu, pass, "resize_bilinear", &p, input, output, count);
    }

    /// DINOv2's `interpolate_pos_encoding`: `pos_embed [1, 1 + P², C]` for a `grid_height
    /// x grid_width` patch grid → `[1 + grid_height·grid_width, C]`, the cls row kept and
    /// the P x P part resized bicubically with scale factors `((grid + offset)/P)` per side
    /// (`offset` is DINOv2's `interpolate_offset`, `s2smvs_network::POS_EMBED_OFFSET`),
    /// or copied unchanged when the grid is P x P.
    #[allow(clippy::too_many_arguments)]
    pub fn resize_bicubic_pos_embed(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        pos_embed: &Tensor,
        pos_grid: u32,
        channels: u32,
        grid_height: u32,
        grid_width: u32,
        offset: f64,
        output: &Tensor,
    ) {
        let identity = grid_height == pos_grid && grid_width == pos_grid;
        // PyTorch's scale_factor semantics: output floor(P·sf), source step 1/sf.
        let inverse_scale = |grid: u32| -> f32 {
            if identity {
                return 1.0;
            }
            let sf = (grid as f64 + offset) / pos_grid as f64;
            assert_eq!(
                (pos_grid as f64 * sf).floor() as u32,
                grid,
                "scale factor {sf} does not give {grid} cells"
            );
            (1.0 / sf) as f32
        };
        let p = ResampleParams {
            planes: channels,
            in_height: pos_grid,
            in_width: pos_grid,
            out_height: grid_height,
            out_width: grid_width,
            factor: 1,
            align_corners: 0,
            _pad: 0,
            scale: [inverse_scale(grid_height), inverse_scale(grid_width), 0.0, 0.0],
        };
        let count = (1 + grid_height as u64 * grid_width as u64) * channels as u64;
        self.encode(gpu, pass, "resize_bicubic_pos_embed", &p, pos_embed, output, count);
    }

    /// PyTorch `pixel_shuffle(r)`: `input [B, C·r², H, W]` (`shape` is its batch and
    /// sides) → `output [B, C, H·r, W·r]`.
    #[allow(clippy::too_many_arguments)]
    pub fn pixel_shuffle(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        input: &Tensor,
        shape: ImageShape,
        out_channels: u32,
        factor: u32,
        output: &Tensor,
    ) {
        let p = ResampleParams {
            planes: shape.batch * out_channels,
            in_height: shape.height,
            in_width: shape.width,
            out_height: shape.height * factor,
            out_width: shape.width * factor,
            factor,
            align_corners: 0,
            _pad: 0,
            scale: [0.0; 4],
        };
        let count = p.planes as u64 * p.out_height as u64 * p.out_width as u64;
        self.encode(gpu, pass, "pixel_shuffle", &p, input, output, count);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::network::layout::tests::random_tensor;
    use crate::test_scenes::{self, assert_close, run};
    use s2smvs_network::POS_EMBED_OFFSET;
    use s2smvs_reference::network::{pixel_shuffle, resize_bicubic_pos_embed, resize_bilinear};

    #[test]
    fn bilinear_matches_the_reference_up_down_and_in_both_modes() {
        let gpu = test_scenes::gpu();
        let resample = Resample::new(gpu).unwrap();
        // The DPT fusion resizes (up to the next level, odd sides, and refinenet1's
        // non-integer ratio to H/4), a shrink, a single output row, B = 3.
        for (b, c, (h, w), (oh, ow)) in [
            (3usize, 5usize, (7usize, 9usize), (15usize, 17usize)),
            (1, 4, (17, 23), (34, 46)),
            (2, 3, (16, 16), (14, 11)),
            (1, 2, (5, 3), (1, 8)),
        ] {
            let x = random_tensor(&[b, c, h, w], (oh * ow) as u64, 1.0);
            let input = gpu.upload("x", &x.data).unwrap();
            let shape = ImageShape { batch: b as u32, height: h as u32, width: w as u32 };
            for align_corners in [true, false] {
                let want = resize_bilinear(&x, oh, ow, align_corners);
                let output = gpu.zeros("y", want.numel() as u64 * 4).unwrap();
                run(gpu, |pass| {
                    resample.resize_bilinear(
                        gpu,
                        pass,
                        &input,
                        shape,
                        c as u32,
                        oh as u32,
                        ow as u32,
                        align_corners,
                        &output,
                    )
                });
                // Source positions in f32 (error ~ |src|·ulp ≈ 3e-6 for sides < 50) move a
                // convex combination of O(1) values by at most that times the local slope (≤ 2).
                let what = format!("{b}x{c}x{h}x{w} → {oh}x{ow}, align_corners {align_corners}");
                assert_close(&what, &gpu.read::<f32>(&output).unwrap(), &want.data, 1e-5, 1e-5);
            }
        }
    }

    #[test]
    fn bicubic_pos_embed_resize_matches_the_reference_and_is_exact_on_the_native_grid() {
        let gpu = test_scenes::gpu();
        let resample = Resample::new(gpu).unwrap();
        let (p, c) = (7usize, 13usize);
        let pos = random_tensor(&[1, 1 + p * p, c], 11, 1.0);
        let input = gpu.upload("pos_embed", &pos.data).unwrap();
        // Up in one side and down in the other, both up, both down, and the native grid.
        for (gh, gw) in [(5usize, 11usize), (9, 10), (3, 4), (7, 7)] {
            let want = resize_bicubic_pos_embed(&pos, gh, gw);
            let output = gpu.zeros("resized", want.numel() as u64 * 4).unwrap();
            run(gpu, |pass| {
                resample.resize_bicubic_pos_embed(
                    gpu,
                    pass,
                    &input,
                    p as u32,
                    c as u32,
                    gh as u32,
                    gw as u32,
                    POS_EMBED_OFFSET,
                    &output,
                )
            });
            let got = gpu.read::<f32>(&output).unwrap();
            if (gh, gw) == (p, p) {
                assert_eq!(got, pos.data, "the native grid keeps the embedding unchanged");
            }
            // 16 taps with weights summing to 1 (|w| ≤ 1.2 in total magnitude ~1.3) over O(1)
            // values; f32 source positions and weights: a few ulp of the largest term.
            assert_close(&format!("{gh}x{gw}"), &got, &want.data, 1e-5, 1e-5);
        }
    }

    #[test]
    fn pixel_shuffle_matches_the_reference() {
        let gpu = test_scenes::gpu();
        let resample = Resample::new(gpu).unwrap();
        // The head's r = 4 with 5 output channels, and r = 3 on odd sides, B = 3.
        for (b, c, r, h, w) in [(2usize, 5usize, 4usize, 3usize, 5usize), (3, 2, 3, 5, 7)] {
            let x = random_tensor(&[b, c * r * r, h, w], (r * h) as u64, 1.0);
            let want = pixel_shuffle(&x, r);
            let input = gpu.upload("x", &x.data).unwrap();
            let output = gpu.zeros("y", want.numel() as u64 * 4).unwrap();
            let shape = ImageShape { batch: b as u32, height: h as u32, width: w as u32 };
            run(gpu, |pass| resample.pixel_shuffle(gpu, pass, &input, shape, c as u32, r as u32, &output));
            assert_eq!(gpu.read::<f32>(&output).unwrap(), want.data, "a permutation is exact");
        }
    }
}

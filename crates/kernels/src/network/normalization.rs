//! LayerNorm and the trunk's per-head q/k LayerNorm + 2D RoPE
//! (`shaders/normalization.wgsl`).
//!
//! The q/k norm and RoPE run as their own pass over the q and the k Linear outputs rather than
//! inside the attention kernel: attention reads every key once per block of queries
//! (`N / queries-per-block` times), so normalising and rotating at the load would repeat
//! that work per read, while this pass touches each q and k once (O(N·C), well under 1%
//! of attention's O(N²·C)).

use super::matmul::{require_elements, RowOffsets, ShapeError};
use crate::Shader;
use bytemuck::{Pod, Zeroable};
use s2smvs_runtime::{Gpu, GpuError, Tensor};

const FILE: &str = "normalization.wgsl";
const QK_NORM: u32 = 1;
const QK_ROPE: u32 = 2;

#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
struct NormParams {
    rows: u32,
    dim: u32,
    eps: f32,
    x_row: u32,
    y_row: u32,
    _pad: [u32; 3],
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
struct QkParams {
    tokens: u32,
    heads: u32,
    head_dim: u32,
    flags: u32,
    tokens_per_frame: u32,
    grid_width: u32,
    position_offset: f32,
    log2_base: f32,
    eps: f32,
    _pad: [u32; 3],
}

/// Affine parameters of a LayerNorm over the last dimension (`weight`, `bias` `[dim]`).
#[derive(Clone, Copy)]
pub struct NormAffine<'a> {
    pub weight: &'a Tensor,
    pub bias: &'a Tensor,
    pub eps: f32,
}

/// The frame block's 2D RoPE: tokens are the patches of frames of `tokens_per_frame`
/// tokens, row-major over `grid_width` columns; patch (row, column) is rotated by
/// (row + `offset`, column + `offset`) at frequencies `base^(−2i/(head_dim/2))`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rope {
    pub tokens_per_frame: u32,
    pub grid_width: u32,
    pub offset: f32,
    pub base: f32,
}

/// The heads of a q or k Linear output `[tokens, heads, head_dim]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HeadShape {
    pub tokens: u32,
    pub heads: u32,
    pub head_dim: u32,
}

impl HeadShape {
    pub fn elements(&self) -> u64 {
        self.tokens as u64 * self.heads as u64 * self.head_dim as u64
    }
}

pub struct Normalization {
    shader: Shader,
    /// Bound in place of the q/k affine when there is no norm (never read).
    unused: Tensor,
}

impl Normalization {
    pub fn new(gpu: &Gpu) -> Result<Self, GpuError> {
        Ok(Normalization {
            shader: Shader::new(gpu, FILE, &["layer_norm", "head_norm_rope"])?,
            unused: gpu.zeros("normalization unused", 16)?,
        })
    }

    /// `y [rows, dim] = LayerNorm(x [rows, dim])` with `affine`; `dim` is a multiple of 4.
    #[allow(clippy::too_many_arguments)]
    pub fn layer_norm(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        rows: u32,
        dim: u32,
        affine: NormAffine<'_>,
        x: &Tensor,
        y: &Tensor,
    ) -> Result<(), ShapeError> {
        self.layer_norm_at(gpu, pass, rows, dim, RowOffsets::default(), affine, x, y)
    }

    /// The same on rows `offsets.x ..` of `x` into rows `offsets.y ..` of `y`.
    #[allow(clippy::too_many_arguments)]
    pub fn layer_norm_at(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        rows: u32,
        dim: u32,
        offsets: RowOffsets,
        affine: NormAffine<'_>,
        x: &Tensor,
        y: &Tensor,
    ) -> Result<(), ShapeError> {
        if dim == 0 || !dim.is_multiple_of(4) {
            return Err(ShapeError {
                kernel: "layer_norm",
                message: format!("dimension {dim} is not a positive multiple of 4"),
            });
        }
        let rows_from = |first: u32| (first as u64 + rows as u64) * dim as u64;
        require_elements("layer_norm", x, rows_from(offsets.x), "x [rows, dim] from its row offset")?;
        require_elements("layer_norm", y, rows_from(offsets.y), "y [rows, dim] from its row offset")?;
        require_elements("layer_norm", affine.weight, dim as u64, "weight [dim]")?;
        require_elements("layer_norm", affine.bias, dim as u64, "bias [dim]")?;
        let p = NormParams { rows, dim, eps: affine.eps, x_row: offsets.x, y_row: offsets.y, _pad: [0; 3] };
        let params = gpu.uniform("layer_norm", &p);
        let bindings = [
            (0, params.as_entire_binding()),
            (1, x.binding()),
            (2, affine.weight.binding()),
            (3, affine.bias.binding()),
            (4, y.binding()),
        ];
        self.shader.dispatch(gpu, pass, "layer_norm", &bindings, rows as u64);
        Ok(())
    }

    /// In place on `x` `[tokens, heads, head_dim]` (q or k): every head gets its
    /// LayerNorm over head_dim with `norm` (q_norm for q, k_norm for k) if given, then
    /// `rope` if given. With RoPE `head_dim` is a multiple of 4.
    pub fn head_norm_rope(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        shape: HeadShape,
        norm: Option<NormAffine<'_>>,
        rope: Option<Rope>,
        x: &Tensor,
    ) -> Result<(), ShapeError> {
        let HeadShape { tokens, heads, head_dim } = shape;
        require_elements("head_norm_rope", x, shape.elements(), "x [tokens, heads, head_dim]")?;
        let mut flags = 0;
        let mut eps = 0.0;
        let mut affine = [&self.unused; 2];
        if let Some(n) = norm {
            for (t, what) in [(n.weight, "weight"), (n.bias, "bias")] {
                require_elements("head_norm_rope", t, head_dim as u64, what)?;
            }
            flags |= QK_NORM;
            eps = n.eps;
            affine = [n.weight, n.bias];
        }
        let (mut tokens_per_frame, mut grid_width, mut offset, mut log2_base) = (1, 1, 0.0, 0.0);
        if let Some(r) = rope {
            if !head_dim.is_multiple_of(4) {
                return Err(ShapeError {
                    kernel: "head_norm_rope",
                    message: format!("RoPE needs head_dim divisible by 4, not {head_dim}"),
                });
            }
            if r.grid_width == 0
                || r.tokens_per_frame == 0
                || !r.tokens_per_frame.is_multiple_of(r.grid_width)
            {
                return Err(ShapeError {
                    kernel: "head_norm_rope",
                    message: format!(
                        "{} tokens per frame are not rows of {} patches",
                        r.tokens_per_frame, r.grid_width
                    ),
                });
            }
            flags |= QK_ROPE;
            (tokens_per_frame, grid_width, offset, log2_base) =
                (r.tokens_per_frame, r.grid_width, r.offset, r.base.log2());
        }
        if flags == 0 || tokens == 0 || heads == 0 {
            return Ok(());
        }
        let p = QkParams {
            tokens,
            heads,
            head_dim,
            flags,
            tokens_per_frame,
            grid_width,
            position_offset: offset,
            log2_base,
            eps,
            _pad: [0; 3],
        };
        let params = gpu.uniform("head_norm_rope", &p);
        let bindings = [
            (0, params.as_entire_binding()),
            (5, x.binding()),
            (6, affine[0].binding()),
            (7, affine[1].binding()),
        ];
        self.shader.dispatch(gpu, pass, "head_norm_rope", &bindings, tokens as u64 * heads as u64);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::network::matmul::tests::values;
    use crate::test_scenes::{self, assert_close, run};
    use s2smvs_network::{HostTensor, ROPE_BASE, ROPE_OFFSET};
    use s2smvs_reference::network::{layer_norm, rope_2d};

    #[test]
    fn layer_norm_matches_the_reference_with_both_epsilons_and_a_large_mean() {
        let gpu = test_scenes::gpu();
        let kernel = Normalization::new(gpu).unwrap();
        for (rows, dim, eps, offset) in
            [(77u32, 68u32, 1e-6f32, 0.0f32), (5, 1536, 1e-5, 0.0), (70, 64, 1e-6, 100.0)]
        {
            let n = (rows * dim) as usize;
            // A mean of 100 over a spread of ±1 loses everything in E[x²] − E[x]² in f32.
            let x: Vec<f32> = values(n, 7).iter().map(|v| v + offset).collect();
            let weight: Vec<f32> = values(dim as usize, 8).iter().map(|v| 1.0 + 0.5 * v).collect();
            let bias = values(dim as usize, 9);
            let (xt, wt, bt) = (
                gpu.upload("x", &x).unwrap(),
                gpu.upload("w", &weight).unwrap(),
                gpu.upload("b", &bias).unwrap(),
            );
            let y = gpu.zeros("y", n as u64 * 4).unwrap();
            let affine = NormAffine { weight: &wt, bias: &bt, eps };
            run(gpu, |pass| kernel.layer_norm(gpu, pass, rows, dim, affine, &xt, &y).unwrap());
            let expected = layer_norm(
                &HostTensor::new([rows as usize, dim as usize], x),
                &HostTensor::new([dim as usize], weight),
                &HostTensor::new([dim as usize], bias),
                eps,
            );
            // Normalised values are O(1) (|x − mean| / std ≤ √dim, typically ≤ 2); f32
            // statistics over dim terms, mean of 100 included, stay within ~dim·ulp(100)
            // of the centred values: 2e-5 relative to the spread.
            assert_close(
                &format!("layer norm {rows}x{dim} +{offset}"),
                &gpu.read::<f32>(&y).unwrap(),
                &expected.data,
                2e-5,
                2e-5,
            );
        }
    }

    /// Rows 70.. of x into rows 3.. of y (70 + 77 rows cross workgroups of 64 unevenly);
    /// y's other rows must stay as they were.
    #[test]
    fn layer_norm_on_a_row_range_writes_only_that_range() {
        let gpu = test_scenes::gpu();
        let kernel = Normalization::new(gpu).unwrap();
        let (rows, dim, skip_x, skip_y) = (77usize, 68usize, 70usize, 3usize);
        let x = values((skip_x + rows) * dim, 7);
        let weight: Vec<f32> = values(dim, 8).iter().map(|v| 1.0 + 0.5 * v).collect();
        let bias = values(dim, 9);
        let before = values((skip_y + rows + 2) * dim, 10);
        let (xt, wt, bt, y) = (
            gpu.upload("x", &x).unwrap(),
            gpu.upload("w", &weight).unwrap(),
            gpu.upload("b", &bias).unwrap(),
            gpu.upload("y", &before).unwrap(),
        );
        let affine = NormAffine { weight: &wt, bias: &bt, eps: 1e-6 };
        let offsets = RowOffsets { x: skip_x as u32, y: skip_y as u32 };
        run(gpu, |pass| {
            kernel.layer_norm_at(gpu, pass, rows as u32, dim as u32, offsets, affine, &xt, &y).unwrap()
        });
        let normed = layer_norm(
            &HostTensor::new([rows, dim], x[skip_x * dim..].to_vec()),
            &HostTensor::new([dim], weight),
            &HostTensor::new([dim], bias),
            1e-6,
        );
        let mut expected = before;
        expected[skip_y * dim..(skip_y + rows) * dim].copy_from_slice(&normed.data);
        // As layer_norm_matches_the_reference_with_both_epsilons_and_a_large_mean; a write
        // outside the range would be off by O(1).
        assert_close("layer norm on rows 70..", &gpu.read::<f32>(&y).unwrap(), &expected, 2e-5, 2e-5);
    }

    #[test]
    fn head_norm_and_rope_match_the_reference() {
        let gpu = test_scenes::gpu();
        let kernel = Normalization::new(gpu).unwrap();
        // 3 frames of a 4 x 5 patch grid; head_dim 32 (tiny model) and 64 (base); 3 heads
        // so that 60 tokens give 180 threads, crossing workgroups of 64 unevenly.
        for (head_dim, with_norm, with_rope) in
            [(32u32, true, true), (64, true, true), (64, false, true), (32, true, false)]
        {
            let (frames, grid_h, grid_w, heads) = (3usize, 4usize, 5usize, 3usize);
            let hd = head_dim as usize;
            let tokens = frames * grid_h * grid_w;
            let x = values(tokens * heads * hd, 11);
            let weight: Vec<f32> = values(hd, 20).iter().map(|v| 1.0 + v).collect();
            let bias = values(hd, 21);
            let (wt, bt) = (gpu.upload("weight", &weight).unwrap(), gpu.upload("bias", &bias).unwrap());
            let buffer = gpu.upload("x", &x).unwrap();
            let eps = 1e-6;
            let norm = with_norm.then_some(NormAffine { weight: &wt, bias: &bt, eps });
            let rope = with_rope.then_some(Rope {
                tokens_per_frame: (grid_h * grid_w) as u32,
                grid_width: grid_w as u32,
                offset: ROPE_OFFSET as f32,
                base: ROPE_BASE as f32,
            });
            let shape = HeadShape { tokens: tokens as u32, heads: heads as u32, head_dim };
            run(gpu, |pass| kernel.head_norm_rope(gpu, pass, shape, norm, rope, &buffer).unwrap());
            // The reference on the same data: every head a row, normed, then rotated.
            let mut expected = HostTensor::new([tokens * heads, hd], x);
            if with_norm {
                expected =
                    layer_norm(&expected, &HostTensor::new([hd], weight), &HostTensor::new([hd], bias), eps);
            }
            for (r, head) in expected.data.chunks_mut(hd).enumerate() {
                let patch = (r / heads) % (grid_h * grid_w);
                if with_rope {
                    rope_2d(head, patch / grid_w + ROPE_OFFSET, patch % grid_w + ROPE_OFFSET);
                }
            }
            // O(1) values; the f32 angle (position ≤ 5 times a frequency ≤ 1) is off by
            // ≤ 1 ulp of 5 and f32 sin/cos add a few ulp: 1e-5 absolute.
            let got = gpu.read::<f32>(&buffer).unwrap();
            assert_close(
                &format!("head norm/rope d={head_dim} norm={with_norm} rope={with_rope}"),
                &got,
                &expected.data,
                1e-5,
                1e-5,
            );
        }
    }
}

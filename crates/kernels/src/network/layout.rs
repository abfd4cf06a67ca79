//! The network's data movements and input normalisations (`shaders/layout.wgsl`):
//! token ↔ channel-first transposes, channel concatenation, cls token drop / prepend
//! (with the position embedding added), ImageNet image normalisation, and the matcher
//! features' L2 normalisation into the pixel-major layout of the cost-volume kernels,
//! and the patches of the patch embeds as matmul rows ([`Layout::patchify`]). The
//! transposes, concatenations and cls moves are one strided copy
//! ([`Layout::strided_copy`]).

use crate::network::convolution::ImageShape;
use crate::Shader;
use bytemuck::{Pod, Zeroable};
use s2smvs_runtime::{Gpu, Tensor};

const FILE: &str = "layout.wgsl";
/// Mirror of layout.wgsl's COPY_RUN: consecutive elements per strided_copy thread.
const COPY_RUN: u64 = 16;

#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
struct LayoutParams {
    extent: [u32; 4],
    out_stride: [u32; 4],
    in_stride: [u32; 4],
    add_stride: [u32; 4],
}

/// The affine element index `base + b·batch + i·row + j·col` of a strided copy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Strides {
    pub batch: u32,
    pub row: u32,
    pub col: u32,
    pub base: u32,
}

impl Strides {
    /// Row-major `[B, rows, cols]` starting at `base`.
    pub fn dense(rows: u32, cols: u32, base: u32) -> Self {
        Strides { batch: rows * cols, row: cols, col: 1, base }
    }

    fn packed(self) -> [u32; 4] {
        [self.batch, self.row, self.col, self.base]
    }
}

/// A batch of token sequences `[B, N, C]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TokenShape {
    pub batch: u32,
    pub tokens: u32,
    pub channels: u32,
}

impl TokenShape {
    pub fn count(&self) -> u64 {
        self.batch as u64 * self.tokens as u64 * self.channels as u64
    }
}

pub struct Layout {
    shader: Shader,
}

impl Layout {
    pub fn new(gpu: &Gpu) -> Result<Self, s2smvs_runtime::GpuError> {
        Ok(Layout {
            shader: Shader::new(
                gpu,
                FILE,
                &["strided_copy", "normalise_images", "normalise_features", "patchify"],
            )?,
        })
    }

    /// `output[o(b, i, j)] = input[s(b, i, j)] (+ addend[a(b, i, j)])` for every
    /// `(b, i, j)` of `extent`.
    #[allow(clippy::too_many_arguments)]
    pub fn strided_copy(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        extent: [u32; 3],
        input: &Tensor,
        input_strides: Strides,
        addend: Option<(&Tensor, Strides)>,
        output: &Tensor,
        output_strides: Strides,
    ) {
        let p = LayoutParams {
            extent: [extent[0], extent[1], extent[2], addend.is_some() as u32],
            out_stride: output_strides.packed(),
            in_stride: input_strides.packed(),
            add_stride: addend.map_or([0; 4], |(_, s)| s.packed()),
        };
        let params = gpu.uniform("strided_copy", &p);
        let bindings = [
            (0, params.as_entire_binding()),
            (1, input.binding()),
            // Not read without an addend; any read-only buffer fills the binding.
            (2, addend.map_or(input, |(a, _)| a).binding()),
            (3, output.binding()),
        ];
        let runs = extent[0] as u64 * extent[1] as u64 * (extent[2] as u64).div_ceil(COPY_RUN);
        self.shader.dispatch(gpu, pass, "strided_copy", &bindings, runs);
    }

    /// Tokens `[B, N, C]` → channel-first `[B, C, N]` (`[B, C, h, w]` with N = h·w).
    pub fn tokens_to_image(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        tokens: &Tensor,
        shape: TokenShape,
        output: &Tensor,
    ) {
        let TokenShape { batch, tokens: n, channels: c } = shape;
        let read = Strides { batch: n * c, row: 1, col: c, base: 0 };
        self.strided_copy(gpu, pass, [batch, c, n], tokens, read, None, output, Strides::dense(c, n, 0));
    }

    /// Channel-first `[B, C, N]` → tokens `[B, N, C]`.
    pub fn image_to_tokens(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        image: &Tensor,
        shape: TokenShape,
        output: &Tensor,
    ) {
        let TokenShape { batch, tokens: n, channels: c } = shape;
        let read = Strides { batch: n * c, row: 1, col: n, base: 0 };
        self.strided_copy(gpu, pass, [batch, n, c], image, read, None, output, Strides::dense(n, c, 0));
    }

    /// `count` consecutive elements from element `from` of `input` to element `to` of
    /// `output`: moves a chunk's views or rows between whole tensors and chunk-sized ones.
    #[allow(clippy::too_many_arguments)]
    pub fn copy(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        input: &Tensor,
        from: u32,
        output: &Tensor,
        to: u32,
        count: u32,
    ) {
        let at = |base| Strides { batch: 0, row: 0, col: 1, base };
        self.strided_copy(gpu, pass, [1, 1, count], input, at(from), None, output, at(to));
    }

    /// Rows `rows` of `[R, C1]` and of `[R, C2]` side by side → `[rows.len(), C1 + C2]`
    /// (`torch.cat(dim=-1)` of a row range: layers whose concatenated input exceeds a
    /// storage binding take it a chunk of rows at a time).
    #[allow(clippy::too_many_arguments)]
    pub fn concat_channels(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        first: &Tensor,
        first_channels: u32,
        second: &Tensor,
        second_channels: u32,
        rows: std::ops::Range<u32>,
        output: &Tensor,
    ) {
        let width = first_channels + second_channels;
        let count = rows.end - rows.start;
        for (part, channels, offset) in
            [(first, first_channels, 0), (second, second_channels, first_channels)]
        {
            let write = Strides { batch: 0, row: width, col: 1, base: offset };
            let read = Strides::dense(count, channels, rows.start * channels);
            self.strided_copy(gpu, pass, [1, count, channels], part, read, None, output, write);
        }
    }

    /// `[B, 1 + N, C]` → `[B, N, C]` without the leading cls token; `shape` is the output's.
    pub fn drop_cls(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        tokens: &Tensor,
        shape: TokenShape,
        output: &Tensor,
    ) {
        let TokenShape { batch, tokens: n, channels: c } = shape;
        let read = Strides { batch: (n + 1) * c, row: c, col: 1, base: c };
        self.strided_copy(gpu, pass, [batch, n, c], tokens, read, None, output, Strides::dense(n, c, 0));
    }

    /// `[B, N, C]` → `[B, 1 + N, C]` with `cls [C]` in front of every sequence and, if
    /// given, the position embedding `[1 + N, C]` added to every sequence (the cls row
    /// included), as DINOv2 embeds its tokens; `shape` is the input's.
    #[allow(clippy::too_many_arguments)]
    pub fn prepend_cls(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        tokens: &Tensor,
        cls: &Tensor,
        position: Option<&Tensor>,
        shape: TokenShape,
        output: &Tensor,
    ) {
        let TokenShape { batch, tokens: n, channels: c } = shape;
        let write = Strides::dense(n + 1, c, 0);
        // Row 0 of cls and of the position embedding, the same for every sequence.
        let first_row = Strides { batch: 0, row: 0, col: 1, base: 0 };
        let cls_add = position.map(|pos| (pos, first_row));
        self.strided_copy(gpu, pass, [batch, 1, c], cls, first_row, cls_add, output, write);
        let token_add = position.map(|pos| (pos, Strides { batch: 0, row: c, col: 1, base: c }));
        let token_write = Strides { base: c, ..write };
        self.strided_copy(
            gpu,
            pass,
            [batch, n, c],
            tokens,
            Strides::dense(n, c, 0),
            token_add,
            output,
            token_write,
        );
    }

    /// ImageNet normalisation of RGB images `[B, 3, H, W]` in [0, 1] (MODEL.md §0).
    pub fn normalise_images(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        images: &Tensor,
        shape: ImageShape,
        output: &Tensor,
    ) {
        let p =
            LayoutParams { extent: [shape.batch, 3, shape.height * shape.width, 0], ..Zeroable::zeroed() };
        let params = gpu.uniform("normalise_images", &p);
        let bindings = [(0, params.as_entire_binding()), (1, images.binding()), (3, output.binding())];
        self.shader.dispatch(gpu, pass, "normalise_images", &bindings, shape.pixels() * 3);
    }

    /// Matcher features `[V, C, h, w]` of views `first .. first + shape.batch` →
    /// L2-normalised pixel-major `[shape.batch, h, w, C]` (MODEL.md §3; a zero vector
    /// stays zero), the layout `global_cost_volume.wgsl` reads; `output` holds only those
    /// views (one feature page).
    #[allow(clippy::too_many_arguments)]
    pub fn normalise_features(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        features: &Tensor,
        first: u32,
        shape: ImageShape,
        channels: u32,
        output: &Tensor,
    ) {
        let p = LayoutParams {
            extent: [shape.batch, channels, shape.height * shape.width, first],
            ..Zeroable::zeroed()
        };
        let params = gpu.uniform("normalise_features", &p);
        let bindings = [(0, params.as_entire_binding()), (1, features.binding()), (3, output.binding())];
        self.shader.dispatch(gpu, pass, "normalise_features", &bindings, shape.pixels());
    }
}

impl Layout {
    /// The length of a [`Layout::patchify`] row of `channels` x `patch`²: that count,
    /// rounded up to whole vec4 (the matmul's K).
    pub fn patch_row(channels: u32, patch: u32) -> u32 {
        (channels * patch * patch).next_multiple_of(4)
    }

    /// Non-overlapping `patch` x `patch` patches of `input [B, C, H, W]` (`shape`, C =
    /// `channels`) as rows of `patch_row`: patch (b, py, px) is row `(b·gh + py)·gw + px`
    /// of the `B·gh·gw` (gh = H/p, gw = W/p) and holds `x[b, c, py·p + ky, px·p + kx]` at
    /// column `(c·p + ky)·p + kx`, zeros after `C·p²`. Sides past the last whole patch are
    /// dropped, as a stride-p convolution drops them. Writes the rows `patches` from row 0
    /// of `output`: a chunk that fits a binding.
    #[allow(clippy::too_many_arguments)]
    pub fn patchify(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        input: &Tensor,
        shape: ImageShape,
        channels: u32,
        patch: u32,
        patches: std::ops::Range<u32>,
        output: &Tensor,
    ) {
        let (gh, gw) = (shape.height / patch, shape.width / patch);
        assert!(patches.end <= shape.batch * gh * gw, "patch rows {patches:?} of {}", shape.batch * gh * gw);
        let rows = patches.len() as u32;
        let row = Self::patch_row(channels, patch);
        assert!(
            output.bytes >= rows as u64 * row as u64 * 4,
            "{}: {} bytes for {rows} patch rows of {row}",
            output.name,
            output.bytes
        );
        let p = LayoutParams {
            extent: [rows, channels, patch, row],
            out_stride: [patches.start, 0, 0, 0],
            in_stride: [shape.height, shape.width, gh, gw],
            add_stride: [0; 4],
        };
        let params = gpu.uniform("patchify", &p);
        let bindings = [(0, params.as_entire_binding()), (1, input.binding()), (3, output.binding())];
        self.shader.dispatch(gpu, pass, "patchify", &bindings, rows as u64 * channels as u64 * patch as u64);
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::test_scenes::{self, assert_close, run};
    use s2smvs_network::{HostTensor, SplitMix64};
    use s2smvs_reference::network::{
        concat_last, image_to_tokens, matching_features, normalise_images, patchify, tokens_to_image,
    };

    /// Uniform values in `[−scale, scale)`, reproducible from `seed`.
    pub(crate) fn random_tensor(shape: &[usize], seed: u64, scale: f32) -> HostTensor {
        let mut rng = SplitMix64::new(seed);
        let n = shape.iter().product();
        HostTensor::new(
            shape.to_vec(),
            (0..n).map(|_| ((2.0 * rng.uniform() - 1.0) as f32) * scale).collect(),
        )
    }

    fn read(gpu: &Gpu, t: &Tensor) -> Vec<f32> {
        gpu.read::<f32>(t).unwrap()
    }

    #[test]
    fn transposes_and_concatenation_match_the_reference() {
        let gpu = test_scenes::gpu();
        let layout = Layout::new(gpu).unwrap();
        let (b, c, h, w) = (3, 5, 7, 9);
        let image = random_tensor(&[b, c, h, w], 1, 1.0);
        let tokens = image_to_tokens(&image);
        let shape = TokenShape { batch: b as u32, tokens: (h * w) as u32, channels: c as u32 };
        let other = random_tensor(&[b, h * w, 7], 2, 1.0);
        let other_shape = TokenShape { channels: 7, ..shape };

        let image_in = gpu.upload("image", &image.data).unwrap();
        let other_in = gpu.upload("other", &other.data).unwrap();
        let tokens_out = gpu.zeros("tokens", shape.count() * 4).unwrap();
        let image_out = gpu.zeros("image back", shape.count() * 4).unwrap();
        let concat_out = gpu.zeros("concat", (shape.count() + other_shape.count()) * 4).unwrap();
        // Rows 50..131 of the 189 (a chunk of the chunked merges), and elements 7..107 copied
        // to 3.. of a tensor whose other elements stay zero.
        let (first, last) = (50usize, 131usize);
        let part_out = gpu.zeros("concat rows", ((last - first) * 12) as u64 * 4).unwrap();
        let copied = gpu.zeros("copied", 110 * 4).unwrap();
        let (c1, c2) = (c as u32, 7);
        run(gpu, |pass| {
            layout.image_to_tokens(gpu, pass, &image_in, shape, &tokens_out);
            layout.tokens_to_image(gpu, pass, &tokens_out, shape, &image_out);
            let all = 0..shape.batch * shape.tokens;
            layout.concat_channels(gpu, pass, &tokens_out, c1, &other_in, c2, all, &concat_out);
            let part = first as u32..last as u32;
            layout.concat_channels(gpu, pass, &tokens_out, c1, &other_in, c2, part, &part_out);
            layout.copy(gpu, pass, &image_in, 7, &copied, 3, 100);
        });
        // Pure data movement: exact.
        assert_eq!(read(gpu, &tokens_out), tokens.data);
        assert_eq!(read(gpu, &image_out), tokens_to_image(&tokens, h, w).data);
        let concatenated = concat_last(&tokens, &other).data;
        assert_eq!(read(gpu, &concat_out), concatenated);
        assert_eq!(read(gpu, &part_out), concatenated[first * 12..last * 12]);
        let mut want = vec![0.0; 110];
        want[3..103].copy_from_slice(&image.data[7..107]);
        assert_eq!(read(gpu, &copied), want);
    }

    #[test]
    fn cls_token_prepend_with_position_and_drop() {
        let gpu = test_scenes::gpu();
        let layout = Layout::new(gpu).unwrap();
        let (b, n, c) = (3, 13, 6);
        let tokens = random_tensor(&[b, n, c], 3, 1.0);
        let cls = random_tensor(&[c], 4, 1.0);
        let position = random_tensor(&[1 + n, c], 5, 1.0);
        let shape = TokenShape { batch: b as u32, tokens: n as u32, channels: c as u32 };
        let tokens_in = gpu.upload("tokens", &tokens.data).unwrap();
        let cls_in = gpu.upload("cls", &cls.data).unwrap();
        let position_in = gpu.upload("position", &position.data).unwrap();
        let with_cls = gpu.zeros("with cls", (b * (n + 1) * c) as u64 * 4).unwrap();
        let dropped = gpu.zeros("dropped", shape.count() * 4).unwrap();
        run(gpu, |pass| {
            layout.prepend_cls(gpu, pass, &tokens_in, &cls_in, Some(&position_in), shape, &with_cls);
            layout.drop_cls(gpu, pass, &with_cls, shape, &dropped);
        });
        // Expected by slicing: sequence v is (cls ++ tokens[v]) + position.
        let mut want = Vec::new();
        for v in 0..b {
            let sequence = cls.data.iter().chain(&tokens.data[v * n * c..(v + 1) * n * c]);
            want.extend(sequence.zip(&position.data).map(|(x, p)| x + p));
        }
        // One f32 addition per element, the same one on both sides: exact.
        let got = read(gpu, &with_cls);
        assert_eq!(got, want);
        let kept: Vec<f32> = want.chunks(c * (n + 1)).flat_map(|s| s[c..].to_vec()).collect();
        assert_eq!(read(gpu, &dropped), kept);
    }

    #[test]
    fn image_and_feature_normalisation_match_the_reference() {
        let gpu = test_scenes::gpu();
        let layout = Layout::new(gpu).unwrap();
        let (v, h, w) = (3, 9, 11);
        let images = random_tensor(&[v, 3, h, w], 6, 0.5);
        let images = HostTensor::new(images.shape.clone(), images.data.iter().map(|x| x + 0.5).collect());
        let c = 64;
        let mut features = random_tensor(&[v, c, h, w], 7, 2.0);
        // Pixel (view 1, y 2, x 3) is the zero vector.
        for ch in 0..c {
            features.data[((c + ch) * h + 2) * w + 3] = 0.0;
        }
        let images_in = gpu.upload("images", &images.data).unwrap();
        let features_in = gpu.upload("features", &features.data).unwrap();
        let images_out = gpu.zeros("normalised", images.numel() as u64 * 4).unwrap();
        // Views 1..3 only, as one page of a paged feature tensor.
        let page = gpu.zeros("feature page", (2 * h * w * c) as u64 * 4).unwrap();
        let shape = ImageShape { batch: v as u32, height: h as u32, width: w as u32 };
        run(gpu, |pass| {
            layout.normalise_images(gpu, pass, &images_in, shape, &images_out);
            layout.normalise_features(
                gpu,
                pass,
                &features_in,
                1,
                ImageShape { batch: 2, ..shape },
                c as u32,
                &page,
            );
        });
        // A subtraction and a division in f32 against the f64 reference: 1 ulp of ~2.6.
        assert_close("images", &read(gpu, &images_out), &normalise_images(&images).data, 1e-6, 1e-6);
        let want = matching_features(&features);
        let want_page = &want.data[h * w * c..];
        // Unit vectors from a 64-term f32 sum of squares and a reciprocal: a few ulp.
        let got = read(gpu, &page);
        assert_close("features", &got, want_page, 1e-6, 1e-6);
        let zero = ((2 * w + 3) * c)..((2 * w + 4) * c);
        assert!(got[zero].iter().all(|x| *x == 0.0), "a zero vector stays zero");
    }

    #[test]
    fn patches_match_the_reference() {
        let gpu = test_scenes::gpu();
        let layout = Layout::new(gpu).unwrap();
        // The patch embeds' own shapes, small: 3 and 6 channels at 14 x 14 (K = 588 and
        // 1176, whole vec4) over sides with remainders, and 2 x 2 patches of 16 channels;
        // then 5 channels of 3 x 3 patches, K = 45 padded to 48. Each runs 504 to 1440
        // threads: 8 or more workgroups of 64.
        for (b, c, h, w, p) in [(2, 3, 30, 45, 14), (2, 6, 28, 28, 14), (3, 16, 10, 6, 2), (3, 5, 10, 13, 3)]
        {
            let x = random_tensor(&[b, c, h, w], 8 + p as u64, 1.0);
            let row = Layout::patch_row(c as u32, p as u32) as usize;
            let want = patchify(&x, p, row);
            let input = gpu.upload("image", &x.data).unwrap();
            // Filled with NaN first, so that the padding is seen to be written.
            let output = gpu.upload("patches", &vec![f32::NAN; want.numel()]).unwrap();
            let shape = ImageShape { batch: b as u32, height: h as u32, width: w as u32 };
            let all = want.numel() / row;
            // And a chunk from the middle: rows 5 .. all − 2, from row 0.
            let chunk = gpu.upload("chunk", &vec![f32::NAN; (all - 7) * row]).unwrap();
            run(gpu, |pass| {
                layout.patchify(gpu, pass, &input, shape, c as u32, p as u32, 0..all as u32, &output);
                layout.patchify(gpu, pass, &input, shape, c as u32, p as u32, 5..all as u32 - 2, &chunk);
            });
            // Pure data movement: exact.
            let what = format!("{c} channels, {p} x {p} patches of {h} x {w}");
            assert_eq!(read(gpu, &output), want.data, "{what}");
            assert_eq!(
                read(gpu, &chunk),
                want.data[5 * row..(all - 2) * row],
                "{what}, rows 5 .. {}",
                all - 2
            );
        }
    }
}

//! The DA2-style DPT head (MODEL.md §5.5): four trunk steps, normed and projected to
//! four levels, fused coarse to fine, projected and pixel-shuffled to `[V, 5, H, W]`.

use super::layers::{add, Context, Conv, ConvFusion, ConvTranspose, LayerNorm, Linear, Maps, Tokens};
use super::trunk::Step;
use crate::EngineError;
use s2smvs_kernels::network::matmul::Epilogue;
use s2smvs_network as host;
use s2smvs_network::{HEAD_OUT_CHANNELS, HEAD_SHUFFLE};
use s2smvs_runtime::GpuError;
use std::ops::Range;

/// Views per submission of the head. Its chunks then repeat the same tensor sizes, so
/// after the first each runs on the scratch buffers of the one before instead of fresh
/// ones (whose zeroing and page faults were a sixth of a 4-view head on lavapipe), and
/// its working set stays one view's: the forward's peak memory was the head's (4 views:
/// 1232 MiB with all views at once, 1007 with two per chunk, 942 with one, all at the
/// same speed).
pub(crate) const HEAD_CHUNK_VIEWS: u64 = 1;

/// DPT residual conv unit: `x + conv2(ReLU(conv1(ReLU(x))))`.
pub struct ResidualConvUnit {
    pub conv1: Conv,
    pub conv2: Conv,
}

impl ResidualConvUnit {
    fn new(cx: &mut Context<'_, '_>, u: &host::ResidualConvUnit) -> Result<Self, GpuError> {
        Ok(ResidualConvUnit { conv1: Conv::new(cx, &u.conv1)?, conv2: Conv::new(cx, &u.conv2)? })
    }

    pub fn forward(&self, cx: &mut Context<'_, '_>, x: &Maps) -> Result<Maps, GpuError> {
        let y = self.conv1.forward(cx, x, ConvFusion::RELU_BOTH)?;
        self.conv2.forward(cx, &y, ConvFusion::NONE.plus(x))
    }
}

/// DPT fusion: `[x + unit1(skip)]`, unit2, bilinear resize (align_corners), 1x1 `out_conv`.
pub struct FusionBlock {
    pub unit1: Option<ResidualConvUnit>,
    pub unit2: ResidualConvUnit,
    pub out_conv: Conv,
}

impl FusionBlock {
    fn new(cx: &mut Context<'_, '_>, f: &host::FeatureFusionBlock) -> Result<Self, GpuError> {
        Ok(FusionBlock {
            unit1: f.res_conf_unit1.as_ref().map(|u| ResidualConvUnit::new(cx, u)).transpose()?,
            unit2: ResidualConvUnit::new(cx, &f.res_conf_unit2)?,
            out_conv: Conv::new(cx, &f.out_conv)?,
        })
    }

    pub fn forward(
        &self,
        cx: &mut Context<'_, '_>,
        x: &Maps,
        skip: Option<&Maps>,
        size: (u32, u32),
    ) -> Result<Maps, GpuError> {
        let summed;
        let input = match skip {
            Some(s) => {
                let unit1 = self.unit1.as_ref().expect("a fusion block with a skip input has resConfUnit1");
                let u = unit1.forward(cx, s)?;
                let out = Maps::output(cx.gpu, "fusion sum", x.batch, x.channels, x.height, x.width)?;
                add(cx, &u, x, &out);
                summed = out;
                &summed
            }
            None => x,
        };
        let y = self.unit2.forward(cx, input)?;
        let r = Maps::output(cx.gpu, "fusion resized", y.batch, y.channels, size.0, size.1)?;
        let (input, channels) = (&y.tensor, y.channels);
        cx.kernels.resample.resize_bilinear(
            cx.gpu,
            cx.pass,
            input,
            y.shape(),
            channels,
            size.0,
            size.1,
            true,
            &r.tensor,
        );
        self.out_conv.forward(cx, &r, ConvFusion::NONE)
    }
}

/// One of the head's resize layers.
pub enum Resize {
    Up(ConvTranspose),
    Identity,
    Down(Conv),
}

pub struct Head {
    /// LayerNorm(2·dim), eps 1e-5, applied to each of the four inputs.
    pub norm: LayerNorm,
    /// The 1x1 `projects` convolutions, run as matmuls on the normed tokens (the matmul
    /// kernels are faster than the convolution's on these 2C-deep reductions).
    pub projects: Vec<Linear>,
    pub resize_layers: Vec<Resize>,
    pub layer_rn: Vec<Conv>,
    /// Index 0 = refinenet1.
    pub refinenets: Vec<FusionBlock>,
    pub proj: Conv,
    /// 1-based trunk steps feeding the four levels.
    pub steps: [usize; 4],
}

impl Head {
    pub fn new(cx: &mut Context<'_, '_>, h: &host::DptHead) -> Result<Head, GpuError> {
        let mut projects = Vec::new();
        let mut resize_layers = Vec::new();
        let mut layer_rn = Vec::new();
        for i in 0..4 {
            projects.push(Linear::pointwise(cx, &h.projects[i])?);
            resize_layers.push(match &h.resize_layers[i] {
                host::Resize::Up(t) => Resize::Up(ConvTranspose::new(cx, t)?),
                host::Resize::Identity => Resize::Identity,
                host::Resize::Down(c) => Resize::Down(Conv::new(cx, c)?),
            });
            layer_rn.push(Conv::new(cx, &h.layer_rn[i])?);
        }
        let refinenets = h.refinenets.iter().map(|f| FusionBlock::new(cx, f)).collect::<Result<_, _>>()?;
        Ok(Head {
            norm: LayerNorm::new(cx.gpu, &h.norm)?,
            projects,
            resize_layers,
            layer_rn,
            refinenets,
            proj: Conv::new(cx, &h.proj)?,
            steps: h.steps,
        })
    }

    /// Elements of one view's largest activation in the head for `height x width` images
    /// (patch grid `grid`): what bounds the views per chunk.
    pub(crate) fn view_elements(&self, grid: (u32, u32), height: u32, width: u32) -> u64 {
        let area = |(h, w): (u32, u32)| h as u64 * w as u64;
        let widest = |c: &Conv| c.weights.in_channels.max(c.weights.out_channels) as u64;
        let quarter = (height / HEAD_SHUFFLE as u32, width / HEAD_SHUFFLE as u32);
        let mut largest = (HEAD_OUT_CHANNELS as u64 * area((height, width)))
            .max(self.proj.weights.out_channels as u64 * area(quarter));
        let mut sizes = Vec::with_capacity(4);
        for i in 0..4 {
            // The normed tokens, their projection and its image, and (after the resize) the
            // level's layer_rn, its input being the resize's output.
            let project = &self.projects[i];
            largest = largest.max(project.in_features.max(project.out_features) as u64 * area(grid));
            let size = match &self.resize_layers[i] {
                Resize::Up(t) => (grid.0 * t.stride, grid.1 * t.stride),
                Resize::Identity => grid,
                Resize::Down(c) => c.out_size(grid.0, grid.1),
            };
            largest = largest.max(widest(&self.layer_rn[i]) * area(size));
            sizes.push(size);
        }
        // Refinenet i works at level i's size and resizes to level i − 1's (refinenet 1 to
        // a quarter of the image) before its out_conv.
        for (i, r) in self.refinenets.iter().enumerate() {
            let target = if i == 0 { quarter } else { sizes[i - 1] };
            largest = largest.max(widest(&r.out_conv) * area(sizes[i]).max(area(target)));
        }
        largest
    }

    /// The head's LayerNorm on views `views` of a step's `concat(frame, global)`:
    /// `[views, N, 2C]`, one level's input for a chunk of views.
    fn normed_views(
        &self,
        cx: &mut Context<'_, '_>,
        step: &Step,
        views: Range<u32>,
    ) -> Result<Tokens, EngineError> {
        let (f, g) = (step.frame.shape, step.global.shape);
        let rows = views.start * f.tokens..views.end * f.tokens;
        let n = views.end - views.start;
        let both = Tokens::output(cx.gpu, "head input", n, f.tokens, f.channels + g.channels)?;
        let (frame, global) = ((&step.frame.tensor, f.channels), (&step.global.tensor, g.channels));
        cx.kernels.layout.concat_channels(
            cx.gpu,
            cx.pass,
            frame.0,
            frame.1,
            global.0,
            global.1,
            rows,
            &both.tensor,
        );
        self.norm.forward(cx, &both)
    }

    /// The head on views `views` of the trunk's steps (all K; it picks `steps`):
    /// `[views, 5, H, W]`.
    pub fn forward(
        &self,
        cx: &mut Context<'_, '_>,
        steps: &[Step],
        views: Range<u32>,
        grid: (u32, u32),
        (height, width): (u32, u32),
    ) -> Result<Maps, EngineError> {
        let normed = self
            .steps
            .iter()
            .map(|&i| self.normed_views(cx, &steps[i - 1], views.clone()))
            .collect::<Result<Vec<_>, _>>()?;
        let normed = [&normed[0], &normed[1], &normed[2], &normed[3]];
        self.forward_normed(cx, normed, grid, (height, width))
    }

    /// The head on its four inputs *after* the head's LayerNorm (`[V, N, 2C]` each, in
    /// level order): `[V, 5, H, W]`.
    pub fn forward_normed(
        &self,
        cx: &mut Context<'_, '_>,
        normed: [&Tokens; 4],
        grid: (u32, u32),
        (height, width): (u32, u32),
    ) -> Result<Maps, EngineError> {
        let mut levels = Vec::with_capacity(4);
        for (i, t) in normed.iter().enumerate() {
            let projected = self.projects[i].forward(cx, t, Epilogue::Store)?;
            let s = projected.shape;
            let x = Maps {
                tensor: cx.gpu.scratch("head level", 4 * s.count())?,
                batch: s.batch,
                channels: s.channels,
                height: grid.0,
                width: grid.1,
            };
            cx.kernels.layout.tokens_to_image(cx.gpu, cx.pass, &projected.tensor, s, &x.tensor);
            let x = match &self.resize_layers[i] {
                Resize::Up(t) => t.forward(cx, &x)?,
                Resize::Identity => x,
                Resize::Down(c) => c.forward(cx, &x, ConvFusion::NONE)?,
            };
            levels.push(self.layer_rn[i].forward(cx, &x, ConvFusion::NONE)?);
        }
        let size = |m: &Maps| (m.height, m.width);
        let r = &self.refinenets;
        let path4 = r[3].forward(cx, &levels[3], None, size(&levels[2]))?;
        let path3 = r[2].forward(cx, &path4, Some(&levels[2]), size(&levels[1]))?;
        let path2 = r[1].forward(cx, &path3, Some(&levels[1]), size(&levels[0]))?;
        let quarter = (height / HEAD_SHUFFLE as u32, width / HEAD_SHUFFLE as u32);
        let path1 = r[0].forward(cx, &path2, Some(&levels[0]), quarter)?;
        let p = self.proj.forward(cx, &path1, ConvFusion::NONE)?;
        let (f, channels) = (HEAD_SHUFFLE as u32, HEAD_OUT_CHANNELS as u32);
        let out = Maps::output(cx.gpu, "head output", p.batch, channels, height, width)?;
        cx.kernels.resample.pixel_shuffle(cx.gpu, cx.pass, &p.tensor, p.shape(), channels, f, &out.tensor);
        Ok(out)
    }
}

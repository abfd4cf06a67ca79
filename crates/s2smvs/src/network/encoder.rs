//! The DINOv2 encoder (MODEL.md §5.1): patch embedding, cls token and resized position
//! embedding, pre-norm blocks attending within each view, final norm.

use super::block::{Attend, Block};
use super::layers::{Context, LayerNorm, Maps, PatchEmbed, Tokens};
use crate::EngineError;
use s2smvs_network as host;
use s2smvs_network::POS_EMBED_OFFSET;
use s2smvs_runtime::{GpuError, Tensor};

pub struct Encoder {
    pub patch_embed: PatchEmbed,
    pub cls_token: Tensor,
    pub pos_embed: Tensor,
    pub pos_grid: u32,
    pub dim: u32,
    pub blocks: Vec<Block>,
    pub norm: LayerNorm,
}

impl Encoder {
    pub fn new(cx: &mut Context<'_, '_>, e: &host::Encoder) -> Result<Encoder, GpuError> {
        let gpu = cx.gpu;
        let own = |what: &str, t: &host::HostTensor| gpu.upload(&format!("{}.{what}", e.name), &t.data);
        Ok(Encoder {
            patch_embed: PatchEmbed::new(cx, &e.patch_embed)?,
            cls_token: own("cls_token", &e.cls_token)?,
            pos_embed: own("pos_embed", &e.pos_embed)?,
            pos_grid: e.pos_grid as u32,
            dim: e.cls_token.last_dim() as u32,
            blocks: e.blocks.iter().map(|b| Block::new(cx, b)).collect::<Result<_, _>>()?,
            norm: LayerNorm::new(gpu, &e.norm)?,
        })
    }

    /// Patch embedding, cls token prepended, position embedding (bicubically resized)
    /// added: `[V, 1 + N, C]`, the first block's input.
    pub fn embed(&self, cx: &mut Context<'_, '_>, images: &Maps) -> Result<Tokens, EngineError> {
        let patches = self.patch_embed.forward(cx, images)?;
        let (gh, gw) = self.patch_embed.out_size(images.height, images.width);
        let (gpu, c) = (cx.gpu, self.dim);
        let pos = gpu.scratch("resized pos_embed", 4 * (1 + (gh * gw) as u64) * c as u64)?;
        let (embed, grid) = (&self.pos_embed, self.pos_grid);
        cx.kernels.resample.resize_bicubic_pos_embed(
            gpu,
            cx.pass,
            embed,
            grid,
            c,
            gh,
            gw,
            POS_EMBED_OFFSET,
            &pos,
        );
        let out = Tokens::output(gpu, "encoder tokens (with cls)", images.batch, 1 + gh * gw, c)?;
        let (cls, shape) = (&self.cls_token, patches.shape);
        cx.kernels.layout.prepend_cls(gpu, cx.pass, &patches.tensor, cls, Some(&pos), shape, &out.tensor);
        Ok(out)
    }

    /// Block `i` on the tokens `x` (attention within each view), in place.
    pub fn block(&self, cx: &mut Context<'_, '_>, i: usize, x: &Tokens) -> Result<(), EngineError> {
        self.blocks[i].forward_in_place(cx, x, Attend::WithinViews)
    }

    /// After the blocks: the final norm, cls dropped: `[V, N, C]`.
    pub fn finish(&self, cx: &mut Context<'_, '_>, x: &Tokens) -> Result<Tokens, EngineError> {
        let x = self.norm.forward(cx, x)?;
        let s = x.shape;
        let out = Tokens::output(cx.gpu, "encoder tokens", s.batch, s.tokens - 1, s.channels)?;
        cx.kernels.layout.drop_cls(cx.gpu, cx.pass, &x.tensor, out.shape, &out.tensor);
        Ok(out)
    }
}

//! The pre-norm transformer block with LayerScale (MODEL.md §5.1, §5.4): the encoder's
//! blocks and the trunk's frame and global blocks.

use super::layers::{longest, shape_error, Context, LayerNorm, Linear, Mlp, Tokens};
use crate::EngineError;
use s2smvs_kernels::network::attention::AttentionShape;
use s2smvs_kernels::network::matmul::{Epilogue, RowOffsets};
use s2smvs_kernels::network::normalization::{HeadShape, Rope};
use s2smvs_network as host;
use s2smvs_network::{ROPE_BASE, ROPE_OFFSET};
use s2smvs_runtime::{Gpu, GpuError, Tensor};

/// Which tokens attend to which in a block.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Attend {
    /// Within each view (the encoder's blocks).
    WithinViews,
    /// Within each view, q and k rotated by 2D RoPE over the `(h, w)` patch grid (the
    /// trunk's frame block).
    WithinViewsRope { grid: (u32, u32) },
    /// All `V·N` tokens as one sequence (the trunk's global block).
    AcrossViews,
}

impl Attend {
    /// Equal sequences that attention runs within, for tokens of `views` views.
    fn sequences(self, views: u32) -> u32 {
        match self {
            Attend::WithinViews | Attend::WithinViewsRope { .. } => views,
            Attend::AcrossViews => 1,
        }
    }

    /// The RoPE of q and k: positions row + 1 and column + 1 of the patch grid.
    fn rope(self) -> Option<Rope> {
        match self {
            Attend::WithinViewsRope { grid: (h, w) } => Some(Rope {
                tokens_per_frame: h * w,
                grid_width: w,
                offset: ROPE_OFFSET as f32,
                base: ROPE_BASE as f32,
            }),
            Attend::WithinViews | Attend::AcrossViews => None,
        }
    }
}

/// Multi-head self-attention: the fused `qkv` Linear split at upload into `q`, `k`, `v`
/// (three outputs that each fit a binding where the fused one may not), optional
/// per-head q/k LayerNorm, attention, `proj`.
pub struct Attention {
    pub q: Linear,
    pub k: Linear,
    pub v: Linear,
    pub q_norm: Option<LayerNorm>,
    pub k_norm: Option<LayerNorm>,
    pub proj: Linear,
    pub heads: u32,
}

impl Attention {
    pub fn new(cx: &mut Context<'_, '_>, a: &host::Attention) -> Result<Attention, GpuError> {
        let gpu = cx.gpu;
        let norm = |n: &Option<host::LayerNorm>| n.as_ref().map(|n| LayerNorm::new(gpu, n)).transpose();
        Ok(Attention {
            q: Linear::part(cx, &a.qkv, ("q", 0, 3))?,
            k: Linear::part(cx, &a.qkv, ("k", 1, 3))?,
            v: Linear::part(cx, &a.qkv, ("v", 2, 3))?,
            q_norm: norm(&a.q_norm)?,
            k_norm: norm(&a.k_norm)?,
            proj: Linear::new(cx, &a.proj)?,
            heads: a.heads as u32,
        })
    }

    /// `[q, k, v]` of `x`, each `[tokens, heads, head_dim]`, q and k with their per-head
    /// LayerNorm and, where `attend` says so, 2D RoPE applied in place: the attention
    /// kernel's inputs.
    pub fn qkv_normed(
        &self,
        cx: &mut Context<'_, '_>,
        x: &Tokens,
        attend: Attend,
    ) -> Result<[Tokens; 3], EngineError> {
        let c = x.shape.channels;
        let gpu = cx.gpu;
        let (query, key, value) = (self.q.output(gpu, x)?, self.k.output(gpu, x)?, self.v.output(gpu, x)?);
        // One copy of x into texels for the three (Matmul::encode_products).
        let products = [
            self.q.product(Epilogue::Store, &query.tensor),
            self.k.product(Epilogue::Store, &key.tensor),
            self.v.product(Epilogue::Store, &value.tensor),
        ];
        cx.kernels
            .matmul
            .encode_products(gpu, cx.pass, x.rows(), c, RowOffsets::default(), &x.tensor, &products)
            .map_err(|e| shape_error("linear", e))?;
        let shape = HeadShape { tokens: x.rows(), heads: self.heads, head_dim: c / self.heads };
        let rope = attend.rope();
        for (t, norm) in [(&query, &self.q_norm), (&key, &self.k_norm)] {
            let affine = norm.as_ref().map(LayerNorm::affine);
            cx.kernels
                .norm
                .head_norm_rope(gpu, cx.pass, shape, affine, rope, &t.tensor)
                .map_err(|e| shape_error("head_norm_rope", e))?;
        }
        Ok([query, key, value])
    }
}

/// Pre-norm transformer block with LayerScale: `x += ls1·attn(norm1 x)`,
/// `x += ls2·mlp(norm2 x)`.
pub struct Block {
    pub norm1: LayerNorm,
    pub attn: Attention,
    pub ls1: Tensor,
    pub norm2: LayerNorm,
    pub mlp: Mlp,
    pub ls2: Tensor,
}

impl Block {
    pub fn new(cx: &mut Context<'_, '_>, b: &host::Block) -> Result<Block, GpuError> {
        let gpu: &Gpu = cx.gpu;
        let scale = |s: &host::LayerScale| gpu.upload(&format!("{}.gamma", s.name), &s.gamma.data);
        Ok(Block {
            norm1: LayerNorm::new(gpu, &b.norm1)?,
            attn: Attention::new(cx, &b.attn)?,
            ls1: scale(&b.ls1)?,
            norm2: LayerNorm::new(gpu, &b.norm2)?,
            mlp: Mlp::new(cx, &b.mlp)?,
            ls2: scale(&b.ls2)?,
        })
    }

    /// `x += ls2·mlp(norm2 x)` in place (the block's second half), a chunk of rows at a
    /// time: the hidden activation `[rows, 4C]` exceeds a binding at 8 base-size views.
    /// Each chunk is normalised from its rows of `x`, goes through fc1 (GELU) into a
    /// chunk-sized hidden tensor, and fc2 adds it back into the same rows.
    pub fn mlp_residual(&self, cx: &mut Context<'_, '_>, x: &Tokens) -> Result<(), EngineError> {
        let c = x.shape.channels;
        let (fc1, fc2) = (&self.mlp.fc1, &self.mlp.fc2);
        let gpu = cx.gpu;
        let ranges = gpu.chunks("mlp hidden", x.rows(), 4 * fc1.out_features as u64)?;
        let rows = longest(&ranges);
        let normed = gpu.scratch("mlp normed rows", 4 * rows * c as u64)?;
        let hidden = gpu.scratch("mlp hidden rows", 4 * rows * fc1.out_features as u64)?;
        let residual = Epilogue::Residual { gamma: Some(&self.ls2) };
        for r in ranges {
            let n = r.end - r.start;
            let from = RowOffsets { x: r.start, y: 0 };
            self.norm2.encode(cx, n, c, from, &x.tensor, &normed)?;
            fc1.encode(cx, n, RowOffsets::default(), &normed, Epilogue::Gelu, &hidden)?;
            let into = RowOffsets { x: 0, y: r.start };
            fc2.encode(cx, n, into, &hidden, residual, &x.tensor)?;
        }
        Ok(())
    }

    /// The whole block on `x` (left unchanged) into `out`, a tensor of `x`'s shape.
    pub fn forward_into(
        &self,
        cx: &mut Context<'_, '_>,
        x: &Tokens,
        out: &Tokens,
        attend: Attend,
    ) -> Result<(), EngineError> {
        cx.kernels.layout.copy(cx.gpu, cx.pass, &x.tensor, 0, &out.tensor, 0, x.shape.count() as u32);
        self.forward_in_place(cx, out, attend)
    }

    /// [`Block::forward_into`] with `x` as its residual stream: `x` becomes the block's
    /// output (the encoder's blocks, whose inputs nothing reads again: a copy of the
    /// stream per block saved).
    pub fn forward_in_place(
        &self,
        cx: &mut Context<'_, '_>,
        x: &Tokens,
        attend: Attend,
    ) -> Result<(), EngineError> {
        let s = x.shape;
        let h = self.norm1.forward(cx, x)?;
        let [q, key, value] = self.attn.qkv_normed(cx, &h, attend)?;
        let attended = Tokens::output(cx.gpu, "attention out", s.batch, s.tokens, s.channels)?;
        let rows = s.batch * s.tokens;
        let groups = attend.sequences(s.batch);
        let shape = AttentionShape { batches: groups, tokens: rows / groups, heads: self.attn.heads };
        cx.kernels
            .attention
            .encode(cx.gpu, cx.pass, shape, &q.tensor, &key.tensor, &value.tensor, &attended.tensor)
            .map_err(|e| shape_error("attention", e))?;
        let residual = Epilogue::Residual { gamma: Some(&self.ls1) };
        let whole = RowOffsets::default();
        self.attn.proj.encode(cx, rows, whole, &attended.tensor, residual, &x.tensor)?;
        self.mlp_residual(cx, x)
    }
}

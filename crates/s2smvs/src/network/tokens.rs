//! Ray and cost tokens (MODEL.md §5.2, §5.3): a patch embed of a per-view map merged into
//! the tokens, `t = merge(concat(t, embed(maps)))`.

use super::layers::{longest, Context, Maps, Mlp, PatchEmbed, Tokens};
use crate::EngineError;
use s2smvs_kernels::network::matmul::{Epilogue, RowOffsets};
use s2smvs_network as host;
use s2smvs_runtime::GpuError;

/// `ray_embed` and `ray_merge`, or `cost_embed` and `cost_merge`.
pub struct TokenMerge {
    pub embed: PatchEmbed,
    pub merge: Mlp,
}

impl TokenMerge {
    pub fn new(
        cx: &mut Context<'_, '_>,
        embed: &host::Conv2d,
        merge: &host::Mlp,
    ) -> Result<TokenMerge, GpuError> {
        Ok(TokenMerge { embed: PatchEmbed::new(cx, embed)?, merge: Mlp::new(cx, merge)? })
    }

    /// `merge(concat(tokens, embed(maps)))`: `[V, N, C]`.
    pub fn forward(
        &self,
        cx: &mut Context<'_, '_>,
        tokens: &Tokens,
        maps: &Maps,
    ) -> Result<Tokens, EngineError> {
        let embedded = self.embed.forward(cx, maps)?;
        self.merge_concat(cx, tokens, &embedded)
    }

    /// `merge(concat(t, other))`, a chunk of rows at a time: the concatenation `[V·N, 2C]`
    /// exceeds a binding at 16 base-size views.
    fn merge_concat(
        &self,
        cx: &mut Context<'_, '_>,
        t: &Tokens,
        other: &Tokens,
    ) -> Result<Tokens, EngineError> {
        let (a, b) = (t.shape, other.shape);
        assert!(a.batch == b.batch && a.tokens == b.tokens, "merge: {a:?} vs {b:?}");
        let Mlp { fc1, fc2 } = &self.merge;
        let width = a.channels + b.channels;
        let hidden = fc1.out_features;
        let gpu = cx.gpu;
        let out = Tokens::output(gpu, "merge out", a.batch, a.tokens, fc2.out_features)?;
        let ranges = gpu.chunks("merge input", t.rows(), 4 * width.max(hidden) as u64)?;
        let rows = longest(&ranges);
        let both = gpu.scratch("merge input rows", 4 * rows * width as u64)?;
        let h = gpu.scratch("merge hidden rows", 4 * rows * hidden as u64)?;
        for r in ranges {
            let n = r.end - r.start;
            let first = r.start;
            let (x, y) = ((&t.tensor, a.channels), (&other.tensor, b.channels));
            cx.kernels.layout.concat_channels(gpu, cx.pass, x.0, x.1, y.0, y.1, r, &both);
            fc1.encode(cx, n, RowOffsets::default(), &both, Epilogue::Gelu, &h)?;
            let into = RowOffsets { x: 0, y: first };
            fc2.encode(cx, n, into, &h, Epilogue::Store, &out.tensor)?;
        }
        Ok(out)
    }
}

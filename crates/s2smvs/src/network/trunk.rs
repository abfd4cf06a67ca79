//! The looped trunk (MODEL.md §5.4): one frame block and one global block shared across
//! K steps, each step's outputs kept for the head.

use super::block::{Attend, Block};
use super::layers::{Context, Tokens};
use crate::EngineError;
use s2smvs_network as host;
use s2smvs_runtime::{Gpu, GpuError};

/// One trunk step's outputs, `[V, N, C]` each: the frame block's and the global block's
/// (which feeds the next step). The head reads their channel concatenation `[V, N, 2C]`
/// a chunk of views at a time; whole it exceeds a binding at 16 base-size views.
pub struct Step {
    pub frame: Tokens,
    pub global: Tokens,
}

impl Step {
    /// A step for tokens of `x`'s shape, for the trunk to write.
    pub(crate) fn output(gpu: &Gpu, x: &Tokens) -> Result<Step, GpuError> {
        let s = x.shape;
        let output = |name| Tokens::output(gpu, name, s.batch, s.tokens, s.channels);
        Ok(Step { frame: output("trunk frame out")?, global: output("trunk global out")? })
    }

    /// A step given as `concat(frame, global)` `[V, N, 2C]` (the reference's and
    /// PyTorch's layout), uploaded as its two halves.
    pub fn upload(gpu: &Gpu, name: &str, t: &host::HostTensor) -> Result<Step, GpuError> {
        let [v, n, c2] = t.dims();
        let half = |part: usize, what: &str| {
            let data =
                t.data.chunks(c2).flat_map(|row| row[part * c2 / 2..(part + 1) * c2 / 2].to_vec()).collect();
            Tokens::upload(gpu, &format!("{name} ({what})"), &host::HostTensor::new([v, n, c2 / 2], data))
        };
        Ok(Step { frame: half(0, "frame")?, global: half(1, "global")? })
    }

    /// Both halves read back and concatenated per token: `[V, N, 2C]`.
    pub fn read(&self, gpu: &Gpu) -> Result<Vec<f32>, GpuError> {
        let frame: Vec<f32> = gpu.read(&self.frame.tensor)?;
        let global: Vec<f32> = gpu.read(&self.global.tensor)?;
        let c = self.frame.shape.channels as usize;
        Ok(frame.chunks(c).zip(global.chunks(c)).flat_map(|(a, b)| a.iter().chain(b).copied()).collect())
    }
}

pub struct Trunk {
    pub frame: Block,
    pub global: Block,
    pub steps: usize,
}

impl Trunk {
    pub fn new(cx: &mut Context<'_, '_>, t: &host::Trunk) -> Result<Trunk, GpuError> {
        Ok(Trunk { frame: Block::new(cx, &t.frame)?, global: Block::new(cx, &t.global)?, steps: t.steps })
    }

    /// One step on `x` (the cost tokens, or the previous step's global output) into
    /// `out`'s two tensors, each of `x`'s shape: the frame block with RoPE over the
    /// `grid` of patches, then the global block over all `V·N` tokens (same memory).
    pub fn step(
        &self,
        cx: &mut Context<'_, '_>,
        x: &Tokens,
        grid: (u32, u32),
        out: &Step,
    ) -> Result<(), EngineError> {
        self.frame.forward_into(cx, x, &out.frame, Attend::WithinViewsRope { grid })?;
        self.global.forward_into(cx, &out.frame, &out.global, Attend::AcrossViews)
    }
}

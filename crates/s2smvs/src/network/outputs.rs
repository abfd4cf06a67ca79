//! Per-pixel outputs from the head's channels (MODEL.md §5.6).

use super::layers::{shape_error, Context, Maps};
use crate::EngineError;
use s2smvs_geometry::DepthRange;
use s2smvs_kernels::network::elementwise::OutputMaps;
use s2smvs_runtime::{Gpu, GpuError, StageTiming, Tensor};

/// Per-pixel outputs on the GPU (MODEL.md §5.6).
pub struct NetworkMaps {
    pub views: u32,
    pub height: u32,
    pub width: u32,
    /// `[V, H, W]`.
    pub depth: Tensor,
    /// `[V, H, W, 3]` world points `c + D·d`.
    pub points: Tensor,
    /// `[V, H, W, 3]` the head's own point map.
    pub points_head: Tensor,
    /// `[V, H, W]` `Σ = 1 + exp(u)`.
    pub confidence: Tensor,
    pub stages: Vec<StageTiming>,
}

/// The same on the host.
pub struct HostNetworkMaps {
    pub depth: Vec<f32>,
    pub points: Vec<f32>,
    pub points_head: Vec<f32>,
    pub confidence: Vec<f32>,
}

impl NetworkMaps {
    /// Depth over `range`, both point maps and Σ from the head's `[V, 5, H, W]` channels
    /// (x, p1, p2, p3, u) and the views' `cameras` (uploaded, rebased, at processing size).
    pub(crate) fn new(
        cx: &mut Context<'_, '_>,
        head: &Maps,
        cameras: &Tensor,
        range: &DepthRange,
    ) -> Result<NetworkMaps, EngineError> {
        let (v, h, w) = (head.batch, head.height, head.width);
        let gpu = cx.gpu;
        let plane = 4 * (v * h * w) as u64;
        let depth = gpu.zeros("network depth", plane)?;
        let points = gpu.zeros("network points", 3 * plane)?;
        let points_head = gpu.zeros("network points_head", 3 * plane)?;
        let confidence = gpu.zeros("network confidence", plane)?;
        let maps =
            OutputMaps { depth: &depth, points: &points, points_head: &points_head, confidence: &confidence };
        cx.kernels
            .elementwise
            .outputs(gpu, cx.pass, v, h, w, range, &head.tensor, cameras, maps)
            .map_err(|e| shape_error("outputs", e))?;
        Ok(NetworkMaps {
            views: v,
            height: h,
            width: w,
            depth,
            points,
            points_head,
            confidence,
            stages: vec![],
        })
    }

    pub fn read(&self, gpu: &Gpu) -> Result<HostNetworkMaps, GpuError> {
        Ok(HostNetworkMaps {
            depth: gpu.read(&self.depth)?,
            points: gpu.read(&self.points)?,
            points_head: gpu.read(&self.points_head)?,
            confidence: gpu.read(&self.confidence)?,
        })
    }
}

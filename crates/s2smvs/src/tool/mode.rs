//! The reconstruction mode: the one place where it is chosen, and what each mode does
//! with a chunk. Without weights: the weight-free classical mode (MODEL.md §3-§4). With
//! `--weights`: the network (§5), which takes its depth range from MODEL.md §1 or the
//! user, never from sparse points (its depth activation is defined on that range), and
//! whose confidence Σ is written for every pixel, never used to mask depth.

use super::processing_size::ProcessingSize;
use super::ToolError;
use crate::classical::{Classical, ClassicalSettings, Views};
use crate::network::{stage_totals, NetworkGpu};
use crate::{EngineError, Gpu, GpuError};
use s2smvs_geometry::DepthRange;
use std::path::Path;

/// Both modes boxed: the engine is built once and moved about, and its variants differ
/// widely in size.
pub enum Engine {
    Classical {
        kernels: Box<Classical>,
        settings: ClassicalSettings,
    },
    Network {
        network: Box<NetworkGpu>,
        config: serde_json::Value,
        /// The size the weights were trained at (their `training` metadata), if they say.
        trained_size: Option<ProcessingSize>,
    },
}

/// One chunk's results at processing size, `[V, H, W]` in the chunk's view order.
pub struct ChunkMaps {
    pub depth: Vec<f32>,
    pub confidence: Vec<f32>,
    /// The network's own point map `[V, H, W, 3]` (network mode only).
    pub points_head: Option<Vec<f32>>,
    /// Seconds per engine stage, in order of first appearance.
    pub stages: Vec<(String, f64)>,
    /// The engine's own account of the chunk (grids, ranges, peak memory), for the report.
    pub details: serde_json::Value,
}

/// Chooses the mode: the network with weights, else classical with
/// `ClassicalSettings::default()`.
pub fn choose(gpu: &Gpu, weights: Option<&Path>) -> Result<Engine, ToolError> {
    if let Some(path) = weights {
        let invalid = |e: s2smvs_network::WeightsError| ToolError::Invalid(format!("--weights: {e}"));
        let weights = s2smvs_network::Weights::open(path).map_err(invalid)?;
        let trained_size =
            weights.training().and_then(|t| t.size).map(|(height, width)| ProcessingSize { height, width });
        let model = s2smvs_network::Model::new(weights).map_err(invalid)?;
        let config = serde_json::from_str(&model.config.to_json()).unwrap_or_default();
        let network = NetworkGpu::new(gpu, &model).map_err(|source| ToolError::Engine {
            context: format!("uploading {}", path.display()),
            source,
        })?;
        return Ok(Engine::Network { network: Box::new(network), config, trained_size });
    }
    let kernels = Classical::new(gpu)
        .map_err(|source| ToolError::Engine { context: "compiling the classical kernels".into(), source })?;
    Ok(Engine::Classical { kernels: Box::new(kernels), settings: ClassicalSettings::default() })
}

impl Engine {
    pub fn name(&self) -> &'static str {
        match self {
            Engine::Classical { .. } => "classical",
            Engine::Network { .. } => "network",
        }
    }

    /// The processing size used without `--size`, if the mode has its own: weights made
    /// at one size run at it (MODEL.md §6 `training.size`).
    pub fn trained_size(&self) -> Option<ProcessingSize> {
        match self {
            Engine::Classical { .. } => None,
            Engine::Network { trained_size, .. } => *trained_size,
        }
    }

    /// Whether a chunk's depth range may come from the sparse points its views observe.
    pub fn ranges_from_sparse_points(&self) -> bool {
        match self {
            Engine::Classical { .. } => true,
            Engine::Network { .. } => false,
        }
    }

    pub fn settings(&self) -> serde_json::Value {
        match self {
            Engine::Classical { settings, .. } => serde_json::to_value(settings).unwrap_or_default(),
            Engine::Network { config, .. } => config.clone(),
        }
    }

    /// Refuses chunks of `views` views at `width x height` that cannot fit the adapter,
    /// before any image is loaded (resizing them to a size the engine then refuses could
    /// take minutes and gigabytes). The network uploads a chunk's images `[V, 3, H, W]` as
    /// one tensor (`NetworkGpu::forward`); its other tensors go through the same size
    /// check as they are allocated, so a run is refused at the first that does not fit.
    pub fn check_fits(&self, gpu: &Gpu, views: u32, width: u32, height: u32) -> Result<(), EngineError> {
        match self {
            Engine::Classical { settings, .. } => Classical::check_fits(gpu, views, width, height, settings),
            Engine::Network { .. } => {
                let bytes = 12 * views as u64 * width as u64 * height as u64;
                let limit = gpu.report.max_storage_binding.min(gpu.report.max_buffer_size);
                if bytes > limit {
                    return Err(GpuError::TensorTooLarge { name: "images".into(), bytes, limit }.into());
                }
                Ok(())
            }
        }
    }

    pub fn reconstruct(
        &self,
        gpu: &Gpu,
        views: &Views<'_>,
        range: DepthRange,
    ) -> Result<ChunkMaps, EngineError> {
        match self {
            Engine::Classical { kernels, settings } => {
                let maps = kernels.reconstruct(gpu, views, range, settings)?;
                let host = maps.read(gpu)?;
                Ok(ChunkMaps {
                    depth: host.depth,
                    confidence: host.confidence,
                    points_head: None,
                    stages: maps.report.stages.clone(),
                    details: serde_json::to_value(&maps.report).unwrap_or_default(),
                })
            }
            Engine::Network { network, .. } => {
                let maps = network.forward(gpu, views.images, views.cameras, &range, true)?;
                let host = maps.read(gpu)?;
                Ok(ChunkMaps {
                    depth: host.depth,
                    confidence: host.confidence,
                    points_head: Some(host.points_head),
                    stages: stage_totals(&maps.stages),
                    details: serde_json::json!({ "depth_range": [range.min, range.max] }),
                })
            }
        }
    }
}

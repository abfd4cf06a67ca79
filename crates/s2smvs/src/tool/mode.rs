//! The reconstruction mode: the one place where it is chosen, and what each mode does
//! with a chunk. Today only the weight-free classical mode exists (MODEL.md §3-§4); the
//! network (§5) will be another variant chosen here when `--weights` is given, and it
//! will take its depth range from MODEL.md §1 or the user, never from sparse points.

use super::ToolError;
use crate::classical::{Classical, ClassicalSettings, Views};
use crate::{EngineError, Gpu};
use s2smvs_geometry::DepthRange;
use std::path::Path;

pub enum Engine {
    Classical { kernels: Classical, settings: ClassicalSettings },
}

/// One chunk's results at processing size, `[V, H, W]` in the chunk's view order.
pub struct ChunkMaps {
    pub depth: Vec<f32>,
    pub confidence: Vec<f32>,
    /// Seconds per engine stage, in order of first appearance.
    pub stages: Vec<(String, f64)>,
    /// The engine's own account of the chunk (grids, ranges, peak memory), for the report.
    pub details: serde_json::Value,
}

/// Chooses the mode: the network with weights (not in this build yet), else classical
/// with `ClassicalSettings::default()`.
pub fn choose(gpu: &Gpu, weights: Option<&Path>) -> Result<Engine, ToolError> {
    if let Some(path) = weights {
        return Err(ToolError::Invalid(format!(
            "--weights {}: the network mode is not available in this build yet; \
             run without --weights for the weight-free classical mode",
            path.display()
        )));
    }
    let kernels = Classical::new(gpu)
        .map_err(|source| ToolError::Engine { context: "compiling the classical kernels".into(), source })?;
    Ok(Engine::Classical { kernels, settings: ClassicalSettings::default() })
}

impl Engine {
    pub fn name(&self) -> &'static str {
        match self {
            Engine::Classical { .. } => "classical",
        }
    }

    /// Whether a chunk's depth range may come from the sparse points its views observe.
    pub fn ranges_from_sparse_points(&self) -> bool {
        match self {
            Engine::Classical { .. } => true,
        }
    }

    pub fn settings(&self) -> serde_json::Value {
        match self {
            Engine::Classical { settings, .. } => serde_json::to_value(settings).unwrap_or_default(),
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
                    stages: maps.report.stages.clone(),
                    details: serde_json::to_value(&maps.report).unwrap_or_default(),
                })
            }
        }
    }
}

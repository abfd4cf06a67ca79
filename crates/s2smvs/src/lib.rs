//! S2S-MVS on the GPU: dense depth, confidence and point maps for every view of a set of
//! calibrated photos.
//!
//! [`classical`] is the weight-free mode (MODEL.md §3-§4 and the later stages it
//! allows), [`network`] the S2S-MVS network (§5); both build their global cost volume
//! with [`cost_volume`]. Every entry point takes a [`Gpu`], which is either our own device
//! ([`Gpu::new`]) or the application's ([`Gpu::from_device`]); results come back as GPU
//! tensors the application can bind, and as host arrays on request.

pub mod classical;
pub mod cost_volume;
mod error;
pub mod network;
pub mod tool;

pub use error::EngineError;
pub use s2smvs_geometry as geometry;
pub use s2smvs_runtime::{Gpu, GpuError, Tensor};

use s2smvs_runtime::{wgpu, Schedule};

/// Records stage `name` of `schedule` through `record`, in the engine's error type.
pub(crate) fn stage<R>(
    schedule: &mut Schedule<'_>,
    name: &str,
    record: impl FnOnce(&mut wgpu::ComputePass<'_>) -> Result<R, EngineError>,
) -> Result<R, EngineError> {
    schedule.stage(name, record)
}

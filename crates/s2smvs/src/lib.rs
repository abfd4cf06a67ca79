//! S2S-MVS on the GPU: dense depth, confidence and point maps for every view of a set of
//! calibrated photos.
//!
//! [`classical`] is the weight-free mode (MODEL.md §3-§4 and the later stages it
//! allows). Every entry point takes a [`Gpu`], which is either our own device
//! ([`Gpu::new`]) or the application's ([`Gpu::from_device`]); results come back as GPU
//! tensors the application can bind, and as host arrays on request.

pub mod classical;
mod error;
pub mod network;
pub mod tool;

pub use error::EngineError;
pub use s2smvs_geometry as geometry;
pub use s2smvs_runtime::{Gpu, GpuError, Tensor};

//! The GPU substrate every pipeline runs on: one wgpu device (our own or the
//! application's), tensors that respect the adapter's binding limits, per-stage
//! scheduling with timings and memory accounting, readback, and typed errors.

mod device;
mod error;
mod profile;
mod schedule;
mod tensor;

pub use device::{AdapterReport, Gpu, KernelProfile};
pub use error::GpuError;
pub use profile::KernelTime;
pub use schedule::{dispatch_grid, stage_totals, Schedule, StageTiming};
pub use tensor::{MemoryStats, PagedTensor, Tensor, Texels};
pub use wgpu;

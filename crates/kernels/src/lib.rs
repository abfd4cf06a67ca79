//! The WGSL compute kernels of `shaders/`, one family per file, each with its typed
//! binding here: the uniform struct (bytemuck, laid out as the WGSL `Params`), the
//! buffers it binds, and its dispatch shape. Each binding's test against the CPU
//! reference sits beside it.
//!
//! Data path: `ray_map` (geometry) → `ncc_features` → `frustum_bounds` →
//! `global_cost_volume` → `view_volumes` → `classical_depth`.

pub mod classical_depth;
pub mod frustum_bounds;
pub mod global_cost_volume;
pub mod ncc_features;
pub mod network;
pub mod ray_map;
mod shader;
pub mod view_volumes;

#[cfg(test)]
mod test_scenes;

pub use shader::{KernelVariants, Shader, Variant, SOURCES};

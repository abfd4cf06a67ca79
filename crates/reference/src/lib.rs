//! Plain CPU implementations of everything the GPU computes: the oracle the kernel
//! tests compare against. Written for obviousness, not speed; geometry in `f64`.

pub mod classical;
pub mod cost_volume;
pub mod features;
pub mod network;
pub mod ray_map;

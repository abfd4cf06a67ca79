//! The reconstruction tool: what the `s2smvs` binary runs, as a library, so that wgpu
//! applications and tests can run it without the binary.
//!
//! [`reconstruct::run`] (or [`reconstruct::run_on`] with the application's [`crate::Gpu`])
//! goes from a calibrated image set to an output folder:
//! 1. read the cameras: a COLMAP sparse model or a camera JSON file ([`reconstruct::Input`]);
//! 2. choose the mode ([`mode::choose`], the one place: classical today, the network
//!    later) and the processing size ([`processing_size`]: multiples of 28);
//! 3. split the views into chunks of overlapping views ([`chunks`]), rebase each chunk's
//!    cameras on its view 0, pick its depth range ([`depth_range`]) and check it has a
//!    baseline and overlap ([`scene_checks`]); check the chunks fit the adapter; load and
//!    resize every image. Nothing is written before all of this has passed;
//! 4. open the output folder, removing an earlier run's `report.json` first; for each
//!    chunk, with a progress bar, reconstruct it on the GPU and write the outputs of the
//!    views it is responsible for at their images' own size ([`resample`], [`outputs`]);
//! 5. fuse all depth maps into `points.ply` in the input's world frame, write the COLMAP
//!    dense workspace ([`colmap_workspace`]) and, last, `report.json` ([`report`]), the
//!    folder's completion marker.
//!
//! [`eval::run`] scores such a folder against a synthetic scene's ground truth (MODEL.md
//! §7) and [`demo::run`] chains scene generation, reconstruction and evaluation. [`args`]
//! turns a command line into these calls' arguments. Every failure is a [`ToolError`]
//! naming the flag, file, field or chunk at fault; nothing is written outside the output
//! folder, and every file is written atomically.

pub mod args;
pub mod chunks;
pub mod colmap_workspace;
pub mod demo;
pub mod depth_range;
mod error;
pub mod eval;
pub mod mode;
pub mod outputs;
pub mod processing_size;
pub mod reconstruct;
pub mod report;
pub mod resample;
pub mod scene_checks;

pub use error::ToolError;

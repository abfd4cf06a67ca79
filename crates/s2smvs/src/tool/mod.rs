//! The reconstruction tool: what the `s2smvs` binary runs, as a library, so that wgpu
//! applications and tests can run it without the binary.
//!
//! [`reconstruct::run`] (or [`reconstruct::run_on`] with the application's [`crate::Gpu`])
//! goes from a calibrated image set to an output folder in three steps, which
//! `s2smvs plan`, `reconstruct --plan FILE --chunk K` and `s2smvs fuse DIR` also run one
//! at a time, in separate processes on separate machines if need be:
//! 1. [`plan`]: read the cameras (a COLMAP sparse model or a camera JSON file,
//!    [`reconstruct::Input`]); choose the mode ([`mode::choose`], the one place) and the
//!    processing size ([`processing_size`]: multiples of 28); split the views into
//!    chunks of overlapping views and give each view its fusion neighbours ([`chunks`]);
//!    pick each chunk's depth range ([`depth_range`]) and check it has a baseline and
//!    overlap ([`scene_checks`]); check the chunks fit the adapter; decode every image.
//!    Nothing is written before all of this has passed; then `plan.json`, with an
//!    earlier run's `report.json` removed first;
//! 2. [`chunk`], for each chunk: reconstruct it on the GPU and write the outputs of the
//!    views it is responsible for at their images' own size ([`resample`], [`outputs`]),
//!    their fusion inputs, and last its marker `chunks/K.json`;
//! 3. [`fuse`]: stream every view's fusion inputs into `points.ply` in the input's world
//!    frame, write the COLMAP dense workspace's model ([`colmap_workspace`]) and, last,
//!    `report.json` ([`report`]), the folder's completion marker.
//!
//! [`eval::run`] scores such a folder against a synthetic scene's ground truth (MODEL.md
//! §7) and [`demo::run`] chains scene generation, reconstruction and evaluation. [`args`]
//! turns a command line into these calls' arguments. Every failure is a [`ToolError`]
//! naming the flag, file, field or chunk at fault; nothing is written outside the output
//! folder, and every file is written atomically.

pub mod args;
pub mod chunk;
pub mod chunks;
pub mod colmap_workspace;
pub mod demo;
pub mod depth_range;
mod error;
pub mod eval;
pub mod fuse;
pub mod mode;
pub mod outputs;
pub mod plan;
pub mod processing_size;
pub mod reconstruct;
pub mod report;
pub mod resample;
pub mod scene_checks;

pub use error::ToolError;

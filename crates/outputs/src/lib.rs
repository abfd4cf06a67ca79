//! Everything the reconstruction tool writes to disk, and the scores it reports.
//!
//! - [`atomic`]: an output folder that refuses to clobber earlier results and path tricks,
//!   and temp-file-and-rename writes so a crash never leaves a half-written file.
//! - [`npy`]: NumPy `.npy` arrays (depth, confidence, point maps) for Python tooling.
//! - [`depth_vis`]: turbo-coloured inverse-depth previews (PNG).
//! - [`ply`]: binary PLY point clouds with colour, normal and confidence.
//! - [`colmap_dense`]: COLMAP's dense depth/normal map format, and normals from depth.
//! - [`fusion`]: multi-view consistency fusion of depth maps into one point cloud.
//! - [`metrics`]: the evaluation of MODEL.md §7 (AUC of relative point error, coverage,
//!   AbsRel, inlier ratio).
//!
//! Conventions are MODEL.md §0: row-major `[H, W]` maps, pixel centres at `(x+0.5, y+0.5)`,
//! world-to-camera poses `x_cam = R X + t`, depth is camera-frame z. Nothing here panics on
//! file contents or user data: failures are [`OutputError`]s that name the file at fault.

pub mod atomic;
pub mod colmap_dense;
pub mod depth_vis;
mod error;
pub mod fusion;
pub mod metrics;
pub mod npy;
pub mod ply;

pub use atomic::{write_atomic, write_atomic_with, OutputDir};
pub use colmap_dense::{normals_from_depth, normals_to_world};
pub use depth_vis::depth_to_turbo_png;
pub use error::OutputError;
pub use fusion::{
    fuse, fuse_streaming, Fused, FusionCounts, FusionGraph, FusionMaps, FusionParams, FusionSource,
    FusionSummary, FusionView,
};
pub use metrics::{ause, evaluate, format_table, EvalView, Metrics};
pub use ply::{read_ply, write_ply, PlyPoint, PlyStream};

#[cfg(test)]
mod test_util;

//! `report.json`: what was run on what, how long it took and what came out, so that a
//! result can be reproduced and a slow or sparse one explained.
//!
//! It is also the completion marker of an output folder: written last, and removed
//! before a run writes anything else into the folder, so a folder with it holds one
//! complete run and a folder without it an incomplete one (`s2smvs eval` refuses it).
//!
//! Everything in it is a function of the inputs, the arguments and the adapter, except
//! what the run cost: the `timings` object (seconds and peak memory) and every field
//! named `*_seconds` or `stages` (per chunk, and inside each chunk's `engine`). Two runs on the same inputs
//! and adapter write reports that are identical once those are dropped (tested in
//! `tests/bad_runs.rs`); they stay in the report because a slow run is explained by them.

use super::depth_range::ChosenRange;
use super::processing_size::ProcessingSize;
use super::ToolError;
use crate::Gpu;
use s2smvs_outputs::{write_atomic, FusionCounts, FusionParams, OutputDir};
use serde::{Deserialize, Serialize};

/// The report's name in the output folder.
pub const FILE: &str = "report.json";

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub tool: String,
    /// The adapter of chunk 0 (each chunk names its own: a distributed run may use several).
    pub adapter: Adapter,
    pub mode: String,
    pub input: InputSummary,
    pub processing_size: ProcessingSize,
    pub views_per_chunk: usize,
    /// The user's `--depth-range`, if any.
    pub depth_range_override: Option<(f64, f64)>,
    /// The engine's settings.
    pub settings: serde_json::Value,
    pub fusion: FusionParams,
    /// Views fusion compared each view's pixels with, and held at most at once.
    pub fusion_neighbours: usize,
    pub fusion_cache_views: usize,
    /// Views' maps fusion read back: the number of views when none was read twice.
    pub fusion_loads: usize,
    /// Whether `colmap/` was written.
    pub colmap_workspace: bool,
    pub chunks: Vec<ChunkReport>,
    pub views: Vec<ViewReport>,
    pub fused_points: usize,
    pub fusion_counts: FusionCounts,
    pub timings: Timings,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Adapter {
    pub name: String,
    pub backend: String,
    pub device_type: String,
    pub driver: String,
    pub kernels: String,
}

impl Adapter {
    pub fn of(gpu: &Gpu) -> Adapter {
        let r = &gpu.report;
        Adapter {
            name: r.name.clone(),
            backend: r.backend.clone(),
            device_type: r.device_type.clone(),
            driver: r.driver.clone(),
            kernels: format!("{:?}", r.profile),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputSummary {
    /// "colmap" or "cameras".
    pub kind: String,
    pub paths: Vec<String>,
    pub views: usize,
    pub sparse_points: usize,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChunkReport {
    /// Image names; the first is the anchor (the chunk's view 0).
    pub views: Vec<String>,
    /// The views whose outputs come from this chunk.
    pub outputs: Vec<String>,
    pub depth_range: ChosenRange,
    pub adapter: Adapter,
    /// Seconds in the engine (GPU, including reading its results back) and writing the
    /// chunk's view outputs.
    pub engine_seconds: f64,
    pub write_seconds: f64,
    /// Seconds per engine stage.
    pub stages: Vec<(String, f64)>,
    /// The engine's own report (grids, ranges per pass, peak GPU memory).
    pub engine: serde_json::Value,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewReport {
    pub name: String,
    pub stem: String,
    /// Index into `chunks` of the chunk its outputs come from.
    pub chunk: usize,
    pub width: u32,
    pub height: u32,
    /// Pixels with a valid depth at the image's own size, and their share.
    pub valid_pixels: u64,
    pub valid_share: f64,
    /// Points of `points.ply` seeded from this view.
    pub fused_points: usize,
}

/// What a run cost. In a run spread over processes (`s2smvs plan`, `reconstruct --plan`,
/// `fuse`), seconds are summed over the chunks' processes and fusion's, and the peak is
/// the largest of theirs.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Timings {
    /// Choosing the mode and compiling its kernels.
    pub setup_seconds: f64,
    pub read_input_seconds: f64,
    /// Decoding the images and resizing them to the processing size.
    pub load_images_seconds: f64,
    pub engine_seconds: f64,
    pub write_views_seconds: f64,
    pub fusion_seconds: f64,
    pub total_seconds: f64,
    /// Engine stages summed over chunks, in order of first appearance.
    pub stages: Vec<(String, f64)>,
    /// The process's peak resident memory (`VmHWM`; Linux only).
    pub peak_rss_bytes: Option<u64>,
}

impl Timings {
    pub fn add_chunk(&mut self, chunk: &ChunkReport) {
        self.engine_seconds += chunk.engine_seconds;
        self.write_views_seconds += chunk.write_seconds;
        for (name, seconds) in &chunk.stages {
            match self.stages.iter_mut().find(|(n, _)| n == name) {
                Some((_, total)) => *total += seconds,
                None => self.stages.push((name.clone(), *seconds)),
            }
        }
    }
}

/// This process's peak resident set size so far, from `/proc/self/status` (Linux).
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: u64 = line.trim_start_matches("VmHWM:").trim().trim_end_matches("kB").trim().parse().ok()?;
    Some(kib * 1024)
}

impl Report {
    pub fn write(&self, out: &OutputDir) -> Result<(), ToolError> {
        let json = serde_json::to_vec_pretty(self).map_err(|e| ToolError::Invalid(format!("{FILE}: {e}")))?;
        write_atomic(&out.path(FILE)?, &json)?;
        Ok(())
    }
}

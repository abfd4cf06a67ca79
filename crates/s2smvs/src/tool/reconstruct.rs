//! `s2smvs reconstruct`: the driver from a calibrated image set to the output folder.

use super::chunk;
use super::fuse;
use super::plan;
use super::processing_size::ProcessingSize;
use super::report::{self, InputSummary, Report, Timings};
use super::ToolError;
use crate::Gpu;
use indicatif::{ProgressBar, ProgressStyle};
use s2smvs_geometry::DepthRange;
use s2smvs_input::{read_camera_json, read_colmap, InputScene};
use s2smvs_outputs::OutputDir;
use std::path::{Path, PathBuf};
use std::time::Instant;

pub const DEFAULT_VIEWS_PER_CHUNK: usize = 8;

/// Where the cameras and images come from.
#[derive(Debug, Clone, PartialEq)]
pub enum Input {
    /// A COLMAP sparse model and the folder its image names are relative to.
    Colmap { sparse: PathBuf, images: PathBuf },
    /// A camera JSON file (image paths relative to the file).
    Cameras(PathBuf),
}

impl Input {
    pub fn read(&self) -> Result<InputScene, ToolError> {
        Ok(match self {
            Input::Colmap { sparse, images } => read_colmap(sparse, images)?,
            Input::Cameras(path) => read_camera_json(path)?,
        })
    }

    pub fn summary(&self, scene: &InputScene) -> InputSummary {
        let show = |p: &Path| p.display().to_string();
        let (kind, paths) = match self {
            Input::Colmap { sparse, images } => ("colmap", vec![show(sparse), show(images)]),
            Input::Cameras(path) => ("cameras", vec![show(path)]),
        };
        InputSummary { kind: kind.into(), paths, views: scene.views.len(), sparse_points: scene.points.len() }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct ReconstructArgs {
    pub input: Input,
    pub out: PathBuf,
    pub views_per_chunk: usize,
    /// None: the weights' training size if they record one, else
    /// [`ProcessingSize::default_for`] the first image.
    pub size: Option<ProcessingSize>,
    /// Overrides every chunk's range.
    pub depth_range: Option<DepthRange>,
    pub weights: Option<PathBuf>,
    pub overwrite: bool,
    /// Write the COLMAP dense workspace `colmap/`.
    pub colmap: bool,
    /// Draw a progress bar on stderr (only when it is a terminal).
    pub progress: bool,
}

impl ReconstructArgs {
    /// The defaults of the command line for `input` and `out`.
    pub fn new(input: Input, out: PathBuf) -> ReconstructArgs {
        ReconstructArgs {
            input,
            out,
            views_per_chunk: DEFAULT_VIEWS_PER_CHUNK,
            size: None,
            depth_range: None,
            weights: None,
            overwrite: false,
            colmap: true,
            progress: false,
        }
    }

    pub fn validate(&self) -> Result<(), ToolError> {
        if self.views_per_chunk < 2 {
            return Err(ToolError::Usage(format!(
                "--views-per-chunk {}: a chunk needs at least 2 views",
                self.views_per_chunk
            )));
        }
        Ok(())
    }
}

/// What a run produced; `report` is also in `out/report.json`.
#[derive(Debug, Clone)]
pub struct Summary {
    pub out: PathBuf,
    pub report: Report,
}

/// Runs on our own device ([`Gpu::new`]).
pub fn run(args: &ReconstructArgs) -> Result<Summary, ToolError> {
    args.validate()?;
    let gpu =
        Gpu::new().map_err(|e| ToolError::Engine { context: "opening the GPU".into(), source: e.into() })?;
    run_on(&gpu, args)
}

/// Runs on the application's device: `plan`, every chunk and `fuse` in one process,
/// sharing the engine, so the outputs are exactly theirs.
///
/// Every input is validated before the output folder is created or touched: the mode
/// and its weights, the cameras, every chunk's baseline, depth range and overlap
/// (`scene_checks`), whether a chunk fits the adapter, and every image (decoded). A
/// refused run leaves `--out` exactly as it was. The folder is then opened and the
/// earlier run's `report.json`, the completion marker, removed before anything else is
/// written, so that a run stopped half way leaves no report beside its new files; the
/// report is written last.
pub fn run_on(gpu: &Gpu, args: &ReconstructArgs) -> Result<Summary, ToolError> {
    let start = Instant::now();
    let prepared = plan::prepare(gpu, args)?;
    let plan = &prepared.plan;
    let out = OutputDir::create(&args.out, args.overwrite)?;
    out.remove(report::FILE)?;
    let sha256 = plan::write(&out, plan)?;
    let mut timings = Timings {
        setup_seconds: prepared.setup_seconds,
        read_input_seconds: prepared.read_input_seconds,
        load_images_seconds: prepared.load_images_seconds,
        ..Timings::default()
    };
    let bar = progress_bar(args.progress, plan.chunks.len());
    let mut records = Vec::with_capacity(plan.chunks.len());
    for k in 0..plan.chunks.len() {
        bar.set_message(plan.views[plan.chunks[k].views[0]].name.clone());
        let record = chunk::execute(gpu, &prepared.engine, plan, &sha256, &out, k, 0.0)?;
        timings.load_images_seconds += record.timings.load_images_seconds;
        records.push(record);
        bar.inc(1);
    }
    bar.finish_and_clear();
    let report = fuse::write_outputs(&out, plan, records, timings, start)?;
    Ok(Summary { out: args.out.clone(), report })
}

fn progress_bar(visible: bool, chunks: usize) -> ProgressBar {
    if !visible {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(chunks as u64);
    let style =
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} chunks, {elapsed} (anchor {msg})")
            .map(|s| s.progress_chars("=> "))
            .unwrap_or_else(|_| ProgressStyle::default_bar());
    bar.set_style(style);
    bar.set_prefix("reconstructing");
    bar
}

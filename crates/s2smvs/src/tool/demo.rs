//! `s2smvs demo`: the whole tool on a scene with a known answer.
//!
//! Renders the built-in synthetic scene into `DIR/scene` (a COLMAP text model, PNG images
//! and ground-truth depth), reconstructs it into `DIR/reconstruction` exactly as
//! `s2smvs reconstruct` would, and scores it with `s2smvs eval`
//! (`DIR/reconstruction/eval.json`). `DIR` holds a marker file; a folder with the marker
//! is the demo's own and is written over (files of the same names are replaced, nothing
//! is deleted), any other non-empty folder is refused.

use super::eval::{self, EvalArgs, Evaluation};
use super::processing_size::ProcessingSize;
use super::reconstruct::{self, Input, ReconstructArgs, Summary};
use super::ToolError;
use s2smvs_outputs::{write_atomic, OutputDir, OutputError};
use s2smvs_scene::{render, write_scene, SceneSpec};
use std::path::{Path, PathBuf};
use std::time::Instant;

pub const DEFAULT_OUT: &str = "s2smvs-demo";
/// The file that marks a folder as the demo's.
pub const MARKER: &str = ".s2smvs-demo";

#[derive(Debug, Clone, PartialEq)]
pub struct DemoArgs {
    pub out: PathBuf,
    pub size: Option<ProcessingSize>,
    /// Views of the synthetic scene (more than 8 makes several chunks).
    pub views: usize,
    pub progress: bool,
}

impl Default for DemoArgs {
    fn default() -> Self {
        DemoArgs {
            out: DEFAULT_OUT.into(),
            size: None,
            views: SceneSpec::default_demo().views,
            progress: false,
        }
    }
}

impl DemoArgs {
    pub fn validate(&self) -> Result<(), ToolError> {
        if self.views < 2 {
            return Err(ToolError::Usage(format!("--views {}: the demo needs at least 2 views", self.views)));
        }
        Ok(())
    }
}

#[derive(Debug, Clone)]
pub struct DemoSummary {
    pub scene: PathBuf,
    pub reconstruction: Summary,
    pub evaluation: Evaluation,
    pub render_seconds: f64,
    pub total_seconds: f64,
}

/// The demo's folder: created, or reused when it carries the marker.
fn claim(dir: &Path) -> Result<OutputDir, ToolError> {
    let ours = dir.join(MARKER).is_file();
    let out = OutputDir::create(dir, ours).map_err(|e| match e {
        OutputError::Refused { .. } => ToolError::Invalid(format!(
            "{}: the folder is not empty and is not an earlier demo's output (no {MARKER} file); \
             choose another --out",
            dir.display()
        )),
        other => other.into(),
    })?;
    let note = "This folder was written by `s2smvs demo`; the demo may write over it again.\n";
    write_atomic(&out.path(MARKER)?, note.as_bytes())?;
    Ok(out)
}

pub fn run(args: &DemoArgs) -> Result<DemoSummary, ToolError> {
    let start = Instant::now();
    args.validate()?;
    let out = claim(&args.out)?;
    let scene_dir = out.root().join("scene");
    let spec = SceneSpec { views: args.views, ..SceneSpec::default_demo() };
    write_scene(&render(&spec), &scene_dir)?;
    let render_seconds = start.elapsed().as_secs_f64();

    let input = Input::Colmap { sparse: scene_dir.join("sparse"), images: scene_dir.join("images") };
    let reconstruction_dir = out.root().join("reconstruction");
    let recon = ReconstructArgs {
        size: args.size,
        overwrite: true,
        progress: args.progress,
        ..ReconstructArgs::new(input, reconstruction_dir.clone())
    };
    let reconstruction = reconstruct::run(&recon)?;
    let evaluation = eval::run(&EvalArgs { pred: reconstruction_dir, gt: scene_dir.clone(), json: None })?;
    Ok(DemoSummary {
        scene: scene_dir,
        reconstruction,
        evaluation,
        render_seconds,
        total_seconds: start.elapsed().as_secs_f64(),
    })
}

//! `s2smvs eval`: MODEL.md §7 metrics of a reconstruction against a synthetic scene's
//! ground truth.
//!
//! The prediction must be a complete run: its folder holds `report.json`, which a run
//! writes last. The scene folder is what `s2smvs_scene::write_scene` writes: `sparse/` (the COLMAP
//! model, whose cameras are the exact ones the images were rendered with), `images/`, and
//! `gt/S.npy`, the true camera-frame depth at every pixel centre at the image's size (0
//! where the ray hits nothing). The prediction is a reconstruction's `depth/S.npy`, at
//! the same size, and its `confidence/S.npy`, which AUSE ranks pixels by (a folder
//! without confidence maps gets no AUSE). Both become point maps in the frame of the
//! first view (the cameras rebased on it); the scores are `s2smvs_outputs::metrics`,
//! per view and pooled over the scene's pixels.
//!
//! On real photos the sparse points are the only ground truth: [`sparse_agreement`]
//! is the share of their observations that a reconstruction's depth puts within 5%.

use super::outputs::{confidence_path, depth_path};
use super::report;
use super::ToolError;
use s2smvs_geometry::rebase_to_first_view;
use s2smvs_input::{read_colmap, InputScene};
use s2smvs_outputs::{evaluate, format_table, npy, write_atomic, EvalView, Metrics};
use serde::Serialize;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, PartialEq)]
pub struct EvalArgs {
    /// A reconstruction's output folder.
    pub pred: PathBuf,
    /// The scene folder.
    pub gt: PathBuf,
    /// Where to write the scores; None: `pred/eval.json`.
    pub json: Option<PathBuf>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ViewScore {
    pub name: String,
    pub stem: String,
    #[serde(flatten)]
    pub metrics: Metrics,
}

#[derive(Debug, Clone, Serialize)]
pub struct Evaluation {
    pub pred: PathBuf,
    pub gt: PathBuf,
    pub views: Vec<ViewScore>,
    pub overall: Metrics,
    /// Where the JSON went.
    #[serde(skip)]
    pub json: PathBuf,
}

impl Evaluation {
    /// The per-view table (rows are view indices, in the scene's image order) and the
    /// pooled row.
    pub fn table(&self) -> String {
        let per_view: Vec<Metrics> = self.views.iter().map(|v| v.metrics).collect();
        format_table(&per_view, &self.overall)
    }
}

/// An `f32 [H, W]` map of the expected size.
fn read_map(path: &Path, width: u32, height: u32) -> Result<Vec<f32>, ToolError> {
    let (shape, data) = npy::read_f32(path)?;
    if shape != [height as usize, width as usize] {
        return Err(ToolError::Invalid(format!(
            "{}: shape {shape:?}, but the view's camera is {width}x{height} (expected [{height}, {width}])",
            path.display()
        )));
    }
    Ok(data)
}

/// Sparse-point observations of one view: those inside the image in front of the
/// camera, those where the depth map has a valid depth, and those within 5% of it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct SparseAgreement {
    pub observations: usize,
    pub with_depth: usize,
    pub within_5_percent: usize,
}

impl SparseAgreement {
    /// Within 5% over all observations (a missing depth counts as a miss).
    pub fn share(&self) -> f64 {
        self.within_5_percent as f64 / self.observations as f64
    }

    pub fn add(&mut self, other: &SparseAgreement) {
        self.observations += other.observations;
        self.with_depth += other.with_depth;
        self.within_5_percent += other.within_5_percent;
    }
}

/// Per view of `scene`: its sparse points' camera-frame depths, each in every view of
/// its track, against `depths[v]` (the view's depth map at its image's own size,
/// invalid where not finite and positive) at the pixel the point projects into.
pub fn sparse_agreement(scene: &InputScene, depths: &[Vec<f32>]) -> Vec<SparseAgreement> {
    let mut tally = vec![SparseAgreement::default(); scene.views.len()];
    for point in &scene.points {
        for &v in &point.views {
            let camera = &scene.views[v].camera;
            let cam = camera.world_to_camera(point.xyz);
            let px = camera.camera_to_image(cam);
            let inside =
                px.x >= 0.0 && px.y >= 0.0 && px.x < camera.width as f64 && px.y < camera.height as f64;
            if !(cam.z > 0.0 && inside) {
                continue;
            }
            let ours = depths[v][px.y as usize * camera.width as usize + px.x as usize] as f64;
            tally[v].observations += 1;
            if ours.is_finite() && ours > 0.0 {
                tally[v].with_depth += 1;
                tally[v].within_5_percent += ((ours - cam.z).abs() <= 0.05 * cam.z) as usize;
            }
        }
    }
    tally
}

pub fn run(args: &EvalArgs) -> Result<Evaluation, ToolError> {
    // Without its completion marker a folder may hold a run stopped half way, whose maps
    // would be scored beside an earlier run's.
    let marker = args.pred.join(report::FILE);
    if !marker.is_file() {
        return Err(ToolError::Invalid(format!(
            "--pred {}: no {} there, so it is not a complete reconstruction (a run that was \
             stopped or failed leaves none); rerun `s2smvs reconstruct` with --overwrite",
            args.pred.display(),
            report::FILE
        )));
    }
    let scene = read_colmap(&args.gt.join("sparse"), &args.gt.join("images"))?;
    let cameras = rebase_to_first_view(&scene.cameras());
    let mut maps = Vec::with_capacity(scene.views.len());
    for (view, camera) in scene.views.iter().zip(&cameras) {
        let gt =
            read_map(&args.gt.join("gt").join(format!("{}.npy", view.stem)), camera.width, camera.height)?;
        let pred = read_map(&args.pred.join(depth_path(&view.stem)), camera.width, camera.height)?;
        let confidence = args.pred.join(confidence_path(&view.stem));
        let confidence =
            confidence.is_file().then(|| read_map(&confidence, camera.width, camera.height)).transpose()?;
        maps.push((pred, gt, confidence));
    }
    // AUSE ranks the pooled pixels, so it needs every view's confidence or none.
    let ranked = maps.iter().all(|m| m.2.is_some());
    let views = maps
        .iter()
        .zip(&cameras)
        .enumerate()
        .map(|(i, ((pred, gt, confidence), camera))| {
            let view = EvalView::new(i, *camera, pred, gt)?;
            match confidence {
                Some(c) if ranked => view.with_confidence(i, c),
                _ => Ok(view),
            }
        })
        .collect::<Result<Vec<_>, _>>()?;
    let (per_view, overall) = evaluate(&views);
    let evaluation = Evaluation {
        pred: args.pred.clone(),
        gt: args.gt.clone(),
        views: scene
            .views
            .iter()
            .zip(per_view)
            .map(|(v, metrics)| ViewScore { name: v.name.clone(), stem: v.stem.clone(), metrics })
            .collect(),
        overall,
        json: args.json.clone().unwrap_or_else(|| args.pred.join("eval.json")),
    };
    let json = serde_json::to_vec_pretty(&evaluation)
        .map_err(|e| ToolError::Invalid(format!("{}: {e}", evaluation.json.display())))?;
    write_atomic(&evaluation.json, &json)?;
    Ok(evaluation)
}

//! `s2smvs reconstruct --plan DIR/plan.json --chunk K`: one chunk of a plan, into the
//! plan's folder, by any process on any machine that sees the folder.
//!
//! A chunk writes the files of the views it outputs (`outputs`), their fusion inputs
//! `fusion/S.npy` (`float32 [5, H, W]` at processing size: depth, confidence and the
//! image's red, green and blue, what `fuse` reads back), their images' copies in the
//! COLMAP workspace, and last its marker `chunks/K.json`: the chunk's report, its views'
//! reports and the plan's SHA-256. So:
//! - **Idempotent.** A chunk whose marker is there for this plan, with every fusion input
//!   it lists, is complete: running it again changes nothing and says so.
//! - **Crash-safe.** Each file is atomic; the marker goes first (with `report.json`, which
//!   a chunk invalidates) and comes back last, so a chunk killed half way has no marker
//!   and is run again in full by the next try, on this machine or another.
//! - **Refused before it writes.** The plan, the chunk index, the weights (their SHA-256
//!   against the plan's), the engine's settings, the chunk against this adapter and the
//!   chunk's images (decoded) are checked before anything in the folder changes.
//!
//! Chunks write disjoint files (each view is output by one chunk), so any number may run
//! at once. Temp files of a chunk run that died are removed by `fuse`, which runs when
//! no chunk does.

use super::colmap_workspace;
use super::mode::{self, Engine};
use super::outputs::{self, ViewMaps};
use super::plan::{self, Plan};
use super::report::{self, Adapter, ChunkReport, Timings, ViewReport};
use super::resample::{resample, resample_channels, Size};
use super::ToolError;
use crate::classical::Views;
use crate::Gpu;
use s2smvs_input::{load_view_image, resize_image};
use s2smvs_outputs::{npy, write_atomic, OutputDir};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Chunk `k`'s marker in the plan's folder.
pub fn marker_path(k: usize) -> String {
    format!("chunks/{k}.json")
}

/// View `stem`'s fusion inputs.
pub fn fusion_path(stem: &str) -> String {
    format!("fusion/{stem}.npy")
}

/// Planes of a fusion input: depth, confidence, red, green, blue.
pub const FUSION_PLANES: usize = 5;

/// `chunks/K.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChunkRecord {
    pub plan_sha256: String,
    pub chunk: usize,
    pub report: ChunkReport,
    /// The reports of the views it outputs (`fused_points` is filled in by `fuse`).
    pub views: Vec<ViewReport>,
    /// This chunk's share of the run's costs (`setup_seconds` is 0 when a plain
    /// `reconstruct` ran it with the engine it had set up already).
    pub timings: Timings,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ChunkArgs {
    pub plan: PathBuf,
    pub chunk: usize,
}

/// What a chunk run did.
#[derive(Debug, Clone)]
pub struct ChunkOutcome {
    pub dir: PathBuf,
    pub record: ChunkRecord,
    /// False when the chunk was complete already and nothing was written.
    pub ran: bool,
}

/// The folder a plan lives in, which its chunks and fusion write.
pub fn plan_dir(plan_file: &Path) -> PathBuf {
    match plan_file.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// Chunk `k`'s marker, if it is there, parses and belongs to this plan and chunk, and
/// every fusion input it promises is there. Anything else is an incomplete chunk; the
/// reason says which.
pub fn complete_record(dir: &Path, plan: &Plan, sha256: &str, k: usize) -> Result<ChunkRecord, String> {
    let marker = dir.join(marker_path(k));
    let bytes = std::fs::read(&marker).map_err(|_| format!("no {}", marker_path(k)))?;
    let record: ChunkRecord = serde_json::from_slice(&bytes)
        .map_err(|e| format!("{} is not a chunk marker: {e}", marker_path(k)))?;
    if record.plan_sha256 != sha256 || record.chunk != k {
        return Err(format!("{} belongs to another plan or chunk", marker_path(k)));
    }
    let names = |vs: &[usize]| vs.iter().map(|&v| plan.views[v].name.clone()).collect::<Vec<_>>();
    let chunk = &plan.chunks[k];
    let reported: Vec<String> = record.views.iter().map(|v| v.name.clone()).collect();
    if record.report.views != names(&chunk.views)
        || record.report.outputs != names(&chunk.outputs)
        || reported != names(&chunk.outputs)
    {
        return Err(format!("{} does not list the plan's views of the chunk", marker_path(k)));
    }
    for &v in &chunk.outputs {
        let file = fusion_path(&plan.views[v].stem);
        if !dir.join(&file).is_file() {
            return Err(format!("{file} is missing"));
        }
    }
    Ok(record)
}

/// Runs on our own device ([`Gpu::new`]).
pub fn run(args: &ChunkArgs) -> Result<ChunkOutcome, ToolError> {
    let (plan, sha256) = read_plan(args)?;
    let dir = plan_dir(&args.plan);
    if let Ok(record) = complete_record(&dir, &plan, &sha256, args.chunk) {
        return Ok(ChunkOutcome { dir, record, ran: false });
    }
    let gpu =
        Gpu::new().map_err(|e| ToolError::Engine { context: "opening the GPU".into(), source: e.into() })?;
    run_checked(&gpu, &plan, &sha256, dir, args.chunk)
}

/// Runs on the application's device.
pub fn run_on(gpu: &Gpu, args: &ChunkArgs) -> Result<ChunkOutcome, ToolError> {
    let (plan, sha256) = read_plan(args)?;
    let dir = plan_dir(&args.plan);
    if let Ok(record) = complete_record(&dir, &plan, &sha256, args.chunk) {
        return Ok(ChunkOutcome { dir, record, ran: false });
    }
    run_checked(gpu, &plan, &sha256, dir, args.chunk)
}

fn read_plan(args: &ChunkArgs) -> Result<(Plan, String), ToolError> {
    let (plan, sha256) = Plan::read(&args.plan)?;
    if args.chunk >= plan.chunks.len() {
        return Err(ToolError::Usage(format!(
            "--chunk {}: {} has chunks 0 to {}",
            args.chunk,
            args.plan.display(),
            plan.chunks.len() - 1
        )));
    }
    Ok((plan, sha256))
}

fn run_checked(
    gpu: &Gpu,
    plan: &Plan,
    sha256: &str,
    dir: PathBuf,
    k: usize,
) -> Result<ChunkOutcome, ToolError> {
    let start = Instant::now();
    let engine = engine_for(gpu, plan)?;
    let setup_seconds = start.elapsed().as_secs_f64();
    let out = OutputDir::open(&dir)?;
    let record = execute(gpu, &engine, plan, sha256, &out, k, setup_seconds)?;
    Ok(ChunkOutcome { dir, record, ran: true })
}

/// The plan's engine on this machine, refused when it is not the one planned: other
/// weights (by SHA-256) or other settings.
pub fn engine_for(gpu: &Gpu, plan: &Plan) -> Result<Engine, ToolError> {
    let weights = plan.weights.as_ref().map(|w| PathBuf::from(&w.path));
    if let Some(w) = &plan.weights {
        let found = plan::file_sha256(Path::new(&w.path))?;
        if found != w.sha256 {
            return Err(ToolError::Invalid(format!(
                "--weights {}: SHA-256 {found}, the plan was made with {}: plan again",
                w.path, w.sha256
            )));
        }
    }
    let engine = mode::choose(gpu, weights.as_deref())?;
    if engine.settings() != plan.settings {
        return Err(ToolError::Invalid(format!(
            "the plan's {} settings are not this tool's: plan again",
            plan.mode
        )));
    }
    Ok(engine)
}

/// Checks chunk `k` against the adapter and decodes its images, then writes its outputs
/// and, last, its marker (see the module doc). `setup_seconds` is what setting up
/// `engine` cost this process for this chunk.
pub fn execute(
    gpu: &Gpu,
    engine: &Engine,
    plan: &Plan,
    sha256: &str,
    out: &OutputDir,
    k: usize,
    setup_seconds: f64,
) -> Result<ChunkRecord, ToolError> {
    let start = Instant::now();
    let chunk = &plan.chunks[k];
    let context = plan.chunk_context(k);
    let size = plan.processing_size;
    engine
        .check_fits(gpu, chunk.views.len() as u32, size.width, size.height)
        .map_err(|source| ToolError::Engine { context: format!("{context} at --size {size}"), source })?;
    let load = Instant::now();
    let mut pixels = Vec::with_capacity(chunk.views.len() * 3 * (size.width * size.height) as usize);
    for &v in &chunk.views {
        let image = load_view_image(&plan.views[v].input_view(v))?;
        pixels.extend_from_slice(&resize_image(&image, size.width, size.height).data);
    }
    let load_images_seconds = load.elapsed().as_secs_f64();

    // The folder changes from here: first what says the chunk or the run is complete.
    out.remove(report::FILE)?;
    out.remove(&marker_path(k))?;
    let engine_start = Instant::now();
    let rebased = plan.rebased_cameras(k);
    let maps = engine
        .reconstruct(gpu, &Views { images: &pixels, cameras: &rebased }, chunk.depth_range.range())
        .map_err(|source| ToolError::Engine { context: context.clone(), source })?;
    let engine_seconds = engine_start.elapsed().as_secs_f64();

    let write = Instant::now();
    let plane = (size.width * size.height) as usize;
    let from = Size { width: size.width, height: size.height };
    let mut views = Vec::with_capacity(chunk.outputs.len());
    for &v in &chunk.outputs {
        let m = chunk.views.iter().position(|&c| c == v).expect("outputs are members");
        let view = &plan.views[v];
        let camera = view.camera.camera();
        let depth = &maps.depth[m * plane..(m + 1) * plane];
        let confidence = &maps.confidence[m * plane..(m + 1) * plane];
        let colors = &pixels[3 * m * plane..3 * (m + 1) * plane];
        let fusion: Vec<f32> = [depth, confidence, colors].concat();
        npy::write_f32(
            &out.path(&fusion_path(&view.stem))?,
            &[FUSION_PLANES, from.height as usize, from.width as usize],
            &fusion,
        )?;
        let to = Size { width: camera.width, height: camera.height };
        let (native_depth, native_confidence) = resample(depth, confidence, from, to);
        if let Some(points_head) = &maps.points_head {
            let points = resample_channels(&points_head[3 * m * plane..3 * (m + 1) * plane], 3, from, to);
            outputs::write_points_head(out, &view.stem, camera.width, camera.height, &points)?;
        }
        let maps = ViewMaps { camera: &camera, depth: &native_depth, confidence: &native_confidence };
        outputs::write_view(out, &view.stem, view.colmap_name.as_deref(), &maps)?;
        if let Some(name) = &view.colmap_name {
            colmap_workspace::copy_image(out, Path::new(&view.image), name)?;
        }
        let valid_pixels = native_depth.iter().filter(|d| **d > 0.0).count() as u64;
        views.push(ViewReport {
            name: view.name.clone(),
            stem: view.stem.clone(),
            chunk: k,
            width: camera.width,
            height: camera.height,
            valid_pixels,
            valid_share: valid_pixels as f64 / native_depth.len() as f64,
            fused_points: 0,
        });
    }
    let write_seconds = write.elapsed().as_secs_f64();
    let name = |v: &usize| plan.views[*v].name.clone();
    let report = ChunkReport {
        views: chunk.views.iter().map(name).collect(),
        outputs: chunk.outputs.iter().map(name).collect(),
        depth_range: chunk.depth_range,
        adapter: Adapter::of(gpu),
        engine_seconds,
        write_seconds,
        stages: maps.stages,
        engine: maps.details,
    };
    let mut timings = Timings {
        setup_seconds,
        load_images_seconds,
        total_seconds: setup_seconds + start.elapsed().as_secs_f64(),
        peak_rss_bytes: report::peak_rss_bytes(),
        ..Timings::default()
    };
    timings.add_chunk(&report);
    let record = ChunkRecord { plan_sha256: sha256.to_string(), chunk: k, report, views, timings };
    let json = serde_json::to_vec_pretty(&record)
        .map_err(|e| ToolError::Invalid(format!("{}: {e}", marker_path(k))))?;
    write_atomic(&out.path(&marker_path(k))?, &json)?;
    Ok(record)
}

//! `s2smvs reconstruct`: the driver from a calibrated image set to the output folder.

use super::chunks::{self, Chunk};
use super::colmap_workspace;
use super::depth_range::{self, ChosenRange, SparseDepths};
use super::mode::{self, Engine};
use super::outputs::{self, ViewMaps};
use super::processing_size::ProcessingSize;
use super::report::{self, Adapter, ChunkReport, InputSummary, Report, Timings, ViewReport};
use super::resample::{resample, resample_channels, Size};
use super::scene_checks;
use super::ToolError;
use crate::classical::Views;
use crate::Gpu;
use indicatif::{ProgressBar, ProgressStyle};
use s2smvs_geometry::{rebase_to_first_view, Camera, DepthRange};
use s2smvs_input::{load_view_image, read_camera_json, read_colmap, resize_image, InputScene, RgbImage};
use s2smvs_outputs::{fuse, write_ply, FusionParams, FusionView, OutputDir};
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

    fn summary(&self, scene: &InputScene) -> InputSummary {
        let show = |p: &Path| p.display().to_string();
        let (kind, paths) = match self {
            Input::Colmap { sparse, images } => ("colmap", vec![show(sparse), show(images)]),
            Input::Cameras(path) => ("cameras", vec![show(path)]),
        };
        InputSummary { kind, paths, views: scene.views.len(), sparse_points: scene.points.len() }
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

/// Processing-size results of one view.
struct ViewResult {
    depth: Vec<f32>,
    confidence: Vec<f32>,
    report: ViewReport,
}

/// A chunk with everything decided before the first write: its cameras at processing
/// size rebased on its anchor, and its depth range.
struct PlannedChunk {
    chunk: Chunk,
    context: String,
    rebased: Vec<Camera>,
    range: ChosenRange,
}

/// Everything a chunk needs besides its own views.
struct Context<'a> {
    gpu: &'a Gpu,
    engine: &'a Engine,
    scene: &'a InputScene,
    size: ProcessingSize,
    colmap_names: Option<Vec<String>>,
    out: OutputDir,
}

/// Runs on the application's device.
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
    args.validate()?;
    let engine = mode::choose(gpu, args.weights.as_deref())?;
    let setup_seconds = start.elapsed().as_secs_f64();
    let scene = args.input.read()?;
    if scene.views.len() < 2 {
        return Err(ToolError::Invalid(format!(
            "{}: {} view(s); a reconstruction needs at least 2",
            args.input.summary(&scene).paths[0],
            scene.views.len()
        )));
    }
    scene_checks::check_cameras(&scene)?;
    let first = &scene.views[0].camera;
    let size = args
        .size
        .or_else(|| engine.trained_size())
        .unwrap_or_else(|| ProcessingSize::default_for(first.width, first.height));
    let sparse = engine.ranges_from_sparse_points().then(|| SparseDepths::new(&scene));
    let plan = plan_chunks(&scene, args, size, sparse.as_ref())?;
    let largest = plan.iter().map(|p| p.chunk.views.len()).max().unwrap_or(0);
    engine.check_fits(gpu, largest as u32, size.width, size.height).map_err(|source| ToolError::Engine {
        context: format!("--size {size} with chunks of {largest} views"),
        source,
    })?;
    let mut timings = Timings {
        setup_seconds,
        read_input_seconds: start.elapsed().as_secs_f64() - setup_seconds,
        ..Timings::default()
    };

    // Every image now, before the folder is touched, so that a bad one refuses the run;
    // fusion needs every view's colours at the end anyway.
    let load = Instant::now();
    let images = scene
        .views
        .iter()
        .map(|v| Ok(resize_image(&load_view_image(v)?, size.width, size.height)))
        .collect::<Result<Vec<RgbImage>, ToolError>>()?;
    timings.load_images_seconds = load.elapsed().as_secs_f64();

    let out = OutputDir::create(&args.out, args.overwrite)?;
    out.remove(report::FILE)?;
    let ctx = Context {
        gpu,
        engine: &engine,
        scene: &scene,
        size,
        colmap_names: args.colmap.then(|| colmap_workspace::names(&scene)),
        out,
    };
    let bar = progress_bar(args.progress, plan.len());
    let mut results: Vec<Option<ViewResult>> = (0..scene.views.len()).map(|_| None).collect();
    let mut chunk_reports = Vec::with_capacity(plan.len());
    for (index, planned) in plan.iter().enumerate() {
        bar.set_message(scene.views[planned.chunk.views[0]].name.clone());
        let report = ctx.chunk(index, planned, &images, &mut results)?;
        timings.add_chunk(&report);
        chunk_reports.push(report);
        bar.inc(1);
    }
    bar.finish_and_clear();
    let results: Vec<ViewResult> =
        results.into_iter().map(|r| r.expect("every view is in a chunk")).collect();

    let fusion_start = Instant::now();
    let fusion = fusion_params(scene.views.len());
    let fused = ctx.fuse(&results, &images, &fusion)?;
    write_ply(&ctx.out.path("points.ply")?, &fused.points)?;
    timings.fusion_seconds = fusion_start.elapsed().as_secs_f64();
    if let Some(names) = &ctx.colmap_names {
        colmap_workspace::write(&ctx.out, &scene, names)?;
    }

    let mut views: Vec<ViewReport> = results.into_iter().map(|r| r.report).collect();
    for (view, counts) in views.iter_mut().zip(&fused.per_view) {
        view.fused_points = counts.kept;
    }
    timings.total_seconds = start.elapsed().as_secs_f64();
    let report = Report {
        tool: format!("s2smvs {}", env!("CARGO_PKG_VERSION")),
        adapter: Adapter::of(gpu),
        mode: engine.name(),
        input: args.input.summary(&scene),
        processing_size: size,
        views_per_chunk: args.views_per_chunk,
        depth_range_override: args.depth_range.map(|r| (r.min, r.max)),
        settings: engine.settings(),
        fusion,
        colmap_workspace: args.colmap,
        chunks: chunk_reports,
        views,
        fused_points: fused.points.len(),
        fusion_counts: fused.total,
        timings,
    };
    report.write(&ctx.out)?;
    Ok(Summary { out: args.out.clone(), report })
}

/// The chunks, each checked (`scene_checks`) and given its depth range.
fn plan_chunks(
    scene: &InputScene,
    args: &ReconstructArgs,
    size: ProcessingSize,
    sparse: Option<&SparseDepths>,
) -> Result<Vec<PlannedChunk>, ToolError> {
    let chunks = chunks::plan(scene, args.views_per_chunk);
    let count = chunks.len();
    chunks
        .into_iter()
        .enumerate()
        .map(|(index, chunk)| {
            let anchor = &scene.views[chunk.views[0]].name;
            let context = format!("chunk {}/{count} (anchor {anchor})", index + 1);
            let cameras: Vec<Camera> =
                chunk.views.iter().map(|&v| scene.views[v].camera.resized(size.width, size.height)).collect();
            let rebased = rebase_to_first_view(&cameras);
            // Before the range: without sparse points the range needs the baseline too.
            scene_checks::check_baseline(scene, &context, &chunk, &rebased)?;
            let range = depth_range::choose(args.depth_range, sparse, &chunk.views, &rebased)
                .map_err(|e| ToolError::Engine { context: context.clone(), source: e.into() })?;
            scene_checks::check_overlap(scene, &context, &chunk, &rebased, &range.range())?;
            Ok(PlannedChunk { chunk, context, rebased, range })
        })
        .collect()
}

/// Fusion's defaults (see `FusionParams`: a seed and two confirming views within 2 px
/// and 1% depth), asking for fewer confirmations only when there are not enough views.
fn fusion_params(views: usize) -> FusionParams {
    let defaults = FusionParams::default();
    FusionParams { min_consistent_views: defaults.min_consistent_views.min(views - 1), ..defaults }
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

impl Context<'_> {
    fn processing_camera(&self, view: usize) -> Camera {
        self.scene.views[view].camera.resized(self.size.width, self.size.height)
    }

    /// Reconstructs one chunk and writes the views whose outputs it gives.
    fn chunk(
        &self,
        index: usize,
        planned: &PlannedChunk,
        images: &[RgbImage],
        results: &mut [Option<ViewResult>],
    ) -> Result<ChunkReport, ToolError> {
        let PlannedChunk { chunk, context, rebased, range } = planned;
        let name = |v: usize| self.scene.views[v].name.clone();
        let engine_start = Instant::now();
        let pixels: Vec<f32> = chunk.views.iter().flat_map(|&v| images[v].data.iter().copied()).collect();
        let maps = self
            .engine
            .reconstruct(self.gpu, &Views { images: &pixels, cameras: rebased }, range.range())
            .map_err(|source| ToolError::Engine { context: context.clone(), source })?;
        let engine_seconds = engine_start.elapsed().as_secs_f64();

        let write = Instant::now();
        let plane = (self.size.width * self.size.height) as usize;
        let from = Size { width: self.size.width, height: self.size.height };
        for &v in &chunk.outputs {
            let k = chunk.views.iter().position(|&c| c == v).expect("outputs are members");
            let depth = maps.depth[k * plane..(k + 1) * plane].to_vec();
            let confidence = maps.confidence[k * plane..(k + 1) * plane].to_vec();
            let view = &self.scene.views[v];
            let camera = &view.camera;
            let to = Size { width: camera.width, height: camera.height };
            let (native_depth, native_confidence) = resample(&depth, &confidence, from, to);
            if let Some(points_head) = &maps.points_head {
                let points = resample_channels(&points_head[3 * k * plane..3 * (k + 1) * plane], 3, from, to);
                outputs::write_points_head(&self.out, &view.stem, camera.width, camera.height, &points)?;
            }
            let colmap_name = self.colmap_names.as_ref().map(|n| n[v].as_str());
            let maps = ViewMaps { camera, depth: &native_depth, confidence: &native_confidence };
            outputs::write_view(&self.out, &view.stem, colmap_name, &maps)?;
            let valid_pixels = native_depth.iter().filter(|d| **d > 0.0).count() as u64;
            let report = ViewReport {
                name: view.name.clone(),
                stem: view.stem.clone(),
                chunk: index,
                width: camera.width,
                height: camera.height,
                valid_pixels,
                valid_share: valid_pixels as f64 / native_depth.len() as f64,
                fused_points: 0,
            };
            results[v] = Some(ViewResult { depth, confidence, report });
        }
        Ok(ChunkReport {
            views: chunk.views.iter().map(|&v| name(v)).collect(),
            outputs: chunk.outputs.iter().map(|&v| name(v)).collect(),
            depth_range: *range,
            engine_seconds,
            write_seconds: write.elapsed().as_secs_f64(),
            stages: maps.stages,
            engine: maps.details,
        })
    }

    /// Fuses all views at processing size, with their cameras in the input's world
    /// frame: the depth maps hold no more detail at the images' own size.
    fn fuse(
        &self,
        results: &[ViewResult],
        images: &[RgbImage],
        params: &FusionParams,
    ) -> Result<s2smvs_outputs::Fused, ToolError> {
        let cameras: Vec<Camera> = (0..results.len()).map(|v| self.processing_camera(v)).collect();
        let views: Vec<FusionView> = results
            .iter()
            .zip(images)
            .zip(&cameras)
            .map(|((r, image), camera)| FusionView {
                camera: *camera,
                depth: &r.depth,
                confidence: &r.confidence,
                colors: &image.data,
            })
            .collect();
        Ok(fuse(&views, params)?)
    }
}

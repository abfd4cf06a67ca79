//! `s2smvs plan`: everything decided about a run before its first chunk, in one file,
//! `DIR/plan.json`, so that its chunks can run in any order, on any machine that sees the
//! folder, and be fused after (`reconstruct --plan`, `fuse`).
//!
//! Planning checks every input exactly as `reconstruct` does before it writes (the mode
//! and its weights, the cameras, every chunk's baseline, depth range and overlap, the
//! chunks against this machine's adapter, every image decoded in full) and then writes
//! the plan and nothing else. The plan holds what the chunks and fusion need and nothing
//! that depends on when or where it was made: the views (name, stem, image path made
//! absolute, native camera, COLMAP workspace name, fusion neighbours), the chunks (views,
//! outputs, depth range), the processing size, the mode with its settings and the
//! weights' SHA-256, and fusion's parameters. Plain `reconstruct` writes the same plan and
//! runs through it, which is why its outputs and those of plan + every chunk + fuse are
//! the same bytes.
//!
//! Whoever reads a plan checks it as input (`Plan::read`): its format and tool version,
//! every index, camera, stem and range, so that a damaged or hand-edited plan is refused
//! by field instead of writing outside the folder or panicking. Chunks record the plan's
//! SHA-256 in their markers, so a chunk run for another plan is never fused with this one.

use super::chunks;
use super::colmap_workspace;
use super::depth_range::{self, ChosenRange, SparseDepths};
use super::mode::{self, Engine};
use super::processing_size::{ProcessingSize, MULTIPLE};
use super::reconstruct::ReconstructArgs;
use super::report::{self, InputSummary};
use super::scene_checks;
use super::ToolError;
use crate::Gpu;
use glam::{DMat3, DVec3};
use s2smvs_geometry::{rebase_to_first_view, Camera, DepthRange, Intrinsics};
use s2smvs_input::{load_view_image, InputScene, InputView};
use s2smvs_outputs::{write_atomic, FusionParams, OutputDir};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::HashSet;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The plan's name in the output folder.
pub const FILE: &str = "plan.json";
/// The plan's format; a reader refuses any other.
pub const FORMAT: &str = "s2smvs-plan/1";
/// Fusion's neighbourhoods are never smaller than this, so that a seed can meet the
/// default `min_consistent_views` even with `--views-per-chunk 2`.
const MIN_FUSION_NEIGHBOURS: usize = 2;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Plan {
    pub format: String,
    /// The tool that wrote it; chunks and fusion refuse a plan of another version.
    pub tool: String,
    /// "classical" or "network".
    pub mode: String,
    /// The network's weights (network mode only).
    pub weights: Option<WeightsFile>,
    /// The engine's settings, as `report.json` gives them.
    pub settings: serde_json::Value,
    pub input: InputSummary,
    pub processing_size: ProcessingSize,
    pub views_per_chunk: usize,
    pub depth_range_override: Option<(f64, f64)>,
    pub colmap_workspace: bool,
    pub fusion: FusionParams,
    /// How many neighbours each view's fusion list holds at most, and how many views'
    /// maps fusion holds at once (`s2smvs_outputs::FusionGraph`).
    pub fusion_neighbours: usize,
    pub fusion_cache_views: usize,
    /// `chunks.len()`, on a line of its own near the top for job scripts.
    pub chunk_count: usize,
    pub chunks: Vec<PlanChunk>,
    pub views: Vec<PlanView>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WeightsFile {
    pub path: String,
    pub sha256: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanChunk {
    /// Indices into `views`; the first is the anchor.
    pub views: Vec<usize>,
    /// The views whose outputs come from this chunk, ascending.
    pub outputs: Vec<usize>,
    pub depth_range: ChosenRange,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanView {
    pub name: String,
    pub stem: String,
    /// The image file, absolute.
    pub image: String,
    /// Its name in the COLMAP workspace (when `colmap_workspace`).
    pub colmap_name: Option<String>,
    pub camera: PlanCamera,
    /// The views fusion checks this view's pixels against, ascending.
    pub neighbours: Vec<usize>,
}

/// A pinhole camera at the image's native size; `rotation` row by row (world to camera).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanCamera {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub rotation: [[f64; 3]; 3],
    pub translation: [f64; 3],
}

impl PlanCamera {
    fn of(c: &Camera) -> PlanCamera {
        let k = &c.intrinsics;
        let row = |r: usize| c.rotation.row(r).to_array();
        PlanCamera {
            width: c.width,
            height: c.height,
            fx: k.fx,
            fy: k.fy,
            cx: k.cx,
            cy: k.cy,
            rotation: [row(0), row(1), row(2)],
            translation: c.translation.to_array(),
        }
    }

    pub fn camera(&self) -> Camera {
        let r = self.rotation.map(DVec3::from_array);
        Camera {
            intrinsics: Intrinsics { fx: self.fx, fy: self.fy, cx: self.cx, cy: self.cy },
            rotation: DMat3::from_cols(r[0], r[1], r[2]).transpose(),
            translation: DVec3::from_array(self.translation),
            width: self.width,
            height: self.height,
        }
    }
}

impl PlanView {
    /// The view as the input readers give it (for image loading).
    pub fn input_view(&self, index: usize) -> InputView {
        InputView {
            image_id: index as u32 + 1,
            name: self.name.clone(),
            stem: self.stem.clone(),
            image_path: PathBuf::from(&self.image),
            camera: self.camera.camera(),
        }
    }
}

impl Plan {
    /// View `v`'s camera at the processing size, in the input's world frame.
    pub fn processing_camera(&self, v: usize) -> Camera {
        self.views[v].camera.camera().resized(self.processing_size.width, self.processing_size.height)
    }

    /// How chunk `k` is named in messages.
    pub fn chunk_context(&self, k: usize) -> String {
        let anchor = &self.views[self.chunks[k].views[0]].name;
        format!("chunk {k} (anchor {anchor})")
    }

    /// Chunk `k`'s cameras at processing size, rebased on its anchor.
    pub fn rebased_cameras(&self, k: usize) -> Vec<Camera> {
        let cameras: Vec<Camera> = self.chunks[k].views.iter().map(|&v| self.processing_camera(v)).collect();
        rebase_to_first_view(&cameras)
    }

    pub fn to_bytes(&self) -> Vec<u8> {
        let mut bytes = serde_json::to_vec_pretty(self).expect("a plan is plain data");
        bytes.push(b'\n');
        bytes
    }

    /// Reads and checks `path`; returns the plan and its SHA-256 (hex).
    pub fn read(path: &Path) -> Result<(Plan, String), ToolError> {
        let bytes = std::fs::read(path)
            .map_err(|e| ToolError::Invalid(format!("{}: cannot read the plan: {e}", path.display())))?;
        let bad = |m: String| ToolError::Invalid(format!("{}: {m}", path.display()));
        let plan: Plan = serde_json::from_slice(&bytes)
            .map_err(|e| bad(format!("not a plan written by s2smvs plan: {e}")))?;
        if plan.format != FORMAT {
            return Err(bad(format!("format {:?}: expected {FORMAT:?}", plan.format)));
        }
        if plan.tool != tool_name() {
            return Err(bad(format!(
                "written by {}, this is {}: plan again with this version",
                plan.tool,
                tool_name()
            )));
        }
        plan.validate().map_err(bad)?;
        Ok((plan, sha256_hex(&bytes)))
    }

    /// Everything a reader relies on, each problem naming its field.
    fn validate(&self) -> Result<(), String> {
        let n = self.views.len();
        let size = self.processing_size;
        if size.width == 0 || size.height == 0 || size.width % MULTIPLE != 0 || size.height % MULTIPLE != 0 {
            return Err(format!("processing_size {size}: not positive multiples of {MULTIPLE}"));
        }
        if n < 2 {
            return Err(format!("views: {n} view(s); a reconstruction needs at least 2"));
        }
        if !matches!((self.mode.as_str(), &self.weights), ("classical", None) | ("network", Some(_))) {
            return Err(format!(
                "mode {:?}: expected \"classical\" without weights or \"network\" with",
                self.mode
            ));
        }
        if self.fusion_neighbours == 0 || self.fusion_cache_views <= self.fusion_neighbours {
            return Err(format!(
                "fusion_neighbours {} and fusion_cache_views {}: the cache must hold a view and its neighbours",
                self.fusion_neighbours, self.fusion_cache_views
            ));
        }
        let mut stems = HashSet::new();
        for (v, view) in self.views.iter().enumerate() {
            let field = format!("views[{v}] ({})", view.name);
            view.camera.camera().validate(v).map_err(|e| format!("{field}: camera: {e}"))?;
            let plain = |s: &str| {
                !s.is_empty()
                    && !s.starts_with('.')
                    && !s.contains("..")
                    && s.chars().all(|c| c.is_ascii_alphanumeric() || "._-".contains(c))
            };
            if !plain(&view.stem) || !stems.insert(view.stem.to_ascii_lowercase()) {
                return Err(format!("{field}: stem {:?} is not a unique plain file stem", view.stem));
            }
            if self.colmap_workspace != view.colmap_name.is_some() {
                return Err(format!("{field}: colmap_name must be given exactly when colmap_workspace is"));
            }
            let list = &view.neighbours;
            let ascending = list.windows(2).all(|w| w[0] < w[1]);
            if !ascending || list.iter().any(|&j| j >= n || j == v) || list.len() > self.fusion_neighbours {
                return Err(format!(
                    "{field}: neighbours {list:?} are not at most {} ascending other views",
                    self.fusion_neighbours
                ));
            }
        }
        if self.chunk_count != self.chunks.len() || self.chunks.is_empty() {
            return Err(format!("chunk_count {} for {} chunks", self.chunk_count, self.chunks.len()));
        }
        let mut outputs = vec![false; n];
        for (k, chunk) in self.chunks.iter().enumerate() {
            let unique: HashSet<&usize> = chunk.views.iter().collect();
            let in_range = chunk.views.iter().all(|&v| v < n);
            if chunk.views.is_empty()
                || chunk.views.len() > self.views_per_chunk
                || !in_range
                || unique.len() != chunk.views.len()
            {
                return Err(format!(
                    "chunks[{k}]: views {:?} are not 1 to {} distinct views below {n}",
                    chunk.views, self.views_per_chunk
                ));
            }
            let ascending = chunk.outputs.windows(2).all(|w| w[0] < w[1]);
            if !ascending || !chunk.outputs.iter().all(|o| chunk.views.contains(o)) {
                return Err(format!("chunks[{k}]: outputs {:?} are not ascending members", chunk.outputs));
            }
            for &o in &chunk.outputs {
                if std::mem::replace(&mut outputs[o], true) {
                    return Err(format!("chunks[{k}]: view {o} is output by an earlier chunk too"));
                }
            }
            let r = &chunk.depth_range;
            DepthRange::new(r.min, r.max).map_err(|e| format!("chunks[{k}]: depth_range: {e}"))?;
        }
        if let Some(v) = outputs.iter().position(|o| !o) {
            return Err(format!("views[{v}] ({}) is output by no chunk", self.views[v].name));
        }
        Ok(())
    }
}

/// `s2smvs <version>`, as plans and reports name the tool.
pub fn tool_name() -> String {
    format!("s2smvs {}", env!("CARGO_PKG_VERSION"))
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    hex(&Sha256::digest(bytes))
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The SHA-256 of a file, read in pieces.
pub fn file_sha256(path: &Path) -> Result<String, ToolError> {
    let cannot = |e: std::io::Error| ToolError::Invalid(format!("--weights {}: {e}", path.display()));
    let mut file = std::fs::File::open(path).map_err(cannot)?;
    let mut hasher = Sha256::new();
    let mut buffer = vec![0u8; 1 << 20];
    loop {
        let read = file.read(&mut buffer).map_err(cannot)?;
        if read == 0 {
            return Ok(hex(&hasher.finalize()));
        }
        hasher.update(&buffer[..read]);
    }
}

/// A path as the plan stores it: absolute (so that jobs started elsewhere find it) and text.
fn absolute_text(path: &Path) -> Result<String, ToolError> {
    let absolute = std::path::absolute(path)
        .map_err(|e| ToolError::Invalid(format!("{}: cannot make the path absolute: {e}", path.display())))?;
    absolute
        .to_str()
        .map(String::from)
        .ok_or_else(|| ToolError::Invalid(format!("{}: the path is not valid UTF-8", path.display())))
}

/// A checked plan and the engine that checked it.
pub struct Prepared {
    pub plan: Plan,
    pub engine: Engine,
    /// Choosing the mode and compiling its kernels.
    pub setup_seconds: f64,
    pub read_input_seconds: f64,
    /// Decoding every image to check it.
    pub load_images_seconds: f64,
}

/// Checks every input of `args` on `gpu` and makes the plan; writes nothing.
pub fn prepare(gpu: &Gpu, args: &ReconstructArgs) -> Result<Prepared, ToolError> {
    let start = Instant::now();
    args.validate()?;
    // The loader's checks first: they name the file and the tensor at fault.
    let engine = mode::choose(gpu, args.weights.as_deref())?;
    let weights = args
        .weights
        .as_deref()
        .map(|path| {
            Ok::<_, ToolError>(WeightsFile { path: absolute_text(path)?, sha256: file_sha256(path)? })
        })
        .transpose()?;
    let setup_seconds = start.elapsed().as_secs_f64();
    let scene = args.input.read()?;
    let input = args.input.summary(&scene);
    if scene.views.len() < 2 {
        return Err(ToolError::Invalid(format!(
            "{}: {} view(s); a reconstruction needs at least 2",
            input.paths[0],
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
    let chunks = plan_chunks(&scene, args, size, sparse.as_ref())?;
    let largest = chunks.iter().map(|c| c.views.len()).max().unwrap_or(0);
    engine.check_fits(gpu, largest as u32, size.width, size.height).map_err(|source| ToolError::Engine {
        context: format!("--size {size} with chunks of {largest} views"),
        source,
    })?;
    let read_input_seconds = start.elapsed().as_secs_f64() - setup_seconds;

    // Every image now, one at a time, so that a bad one refuses the run before any write.
    let load = Instant::now();
    for view in &scene.views {
        load_view_image(view)?;
    }
    let load_images_seconds = load.elapsed().as_secs_f64();

    let fusion_neighbours = (args.views_per_chunk - 1).max(MIN_FUSION_NEIGHBOURS);
    let neighbours = chunks::neighbours(&scene, fusion_neighbours);
    let colmap_names = args.colmap.then(|| colmap_workspace::names(&scene));
    let views = scene
        .views
        .iter()
        .zip(neighbours)
        .enumerate()
        .map(|(v, (view, neighbours))| {
            Ok(PlanView {
                name: view.name.clone(),
                stem: view.stem.clone(),
                image: absolute_text(&view.image_path)?,
                colmap_name: colmap_names.as_ref().map(|names| names[v].clone()),
                camera: PlanCamera::of(&view.camera),
                neighbours,
            })
        })
        .collect::<Result<Vec<_>, ToolError>>()?;
    let plan = Plan {
        format: FORMAT.into(),
        tool: tool_name(),
        mode: engine.name().into(),
        weights,
        settings: engine.settings(),
        input,
        processing_size: size,
        views_per_chunk: args.views_per_chunk,
        depth_range_override: args.depth_range.map(|r| (r.min, r.max)),
        colmap_workspace: args.colmap,
        fusion: fusion_params(scene.views.len()),
        fusion_neighbours,
        // Two chunks' worth: a seed view and its neighbours, and as many again so that
        // the next seeds' neighbours are mostly there already.
        fusion_cache_views: 2 * (fusion_neighbours + 1),
        chunk_count: chunks.len(),
        chunks,
        views,
    };
    // What readers check, checked here too: a plan this writes is one they accept.
    plan.validate().map_err(|m| ToolError::Invalid(format!("the plan made: {m}")))?;
    Ok(Prepared { plan, engine, setup_seconds, read_input_seconds, load_images_seconds })
}

/// The chunks, each checked (`scene_checks`) and given its depth range.
fn plan_chunks(
    scene: &InputScene,
    args: &ReconstructArgs,
    size: ProcessingSize,
    sparse: Option<&SparseDepths>,
) -> Result<Vec<PlanChunk>, ToolError> {
    let chunks = chunks::plan(scene, args.views_per_chunk);
    let count = chunks.len();
    chunks
        .into_iter()
        .enumerate()
        .map(|(index, chunk)| {
            let anchor = &scene.views[chunk.views[0]].name;
            let context = format!("chunk {index} of {count} (anchor {anchor})");
            let cameras: Vec<Camera> =
                chunk.views.iter().map(|&v| scene.views[v].camera.resized(size.width, size.height)).collect();
            let rebased = rebase_to_first_view(&cameras);
            // Before the range: without sparse points the range needs the baseline too.
            scene_checks::check_baseline(scene, &context, &chunk, &rebased)?;
            let range = depth_range::choose(args.depth_range, sparse, &chunk.views, &rebased)
                .map_err(|e| ToolError::Engine { context: context.clone(), source: e.into() })?;
            scene_checks::check_overlap(scene, &context, &chunk, &rebased, &range.range())?;
            Ok(PlanChunk { views: chunk.views, outputs: chunk.outputs, depth_range: range })
        })
        .collect()
}

/// Fusion's defaults (see `FusionParams`: a seed and two confirming views within 2 px
/// and 1% depth), asking for fewer confirmations only when there are not enough views.
fn fusion_params(views: usize) -> FusionParams {
    let defaults = FusionParams::default();
    FusionParams { min_consistent_views: defaults.min_consistent_views.min(views - 1), ..defaults }
}

/// Writes `plan` into `out` atomically; returns its SHA-256.
pub fn write(out: &OutputDir, plan: &Plan) -> Result<String, ToolError> {
    let bytes = plan.to_bytes();
    write_atomic(&out.path(FILE)?, &bytes)?;
    Ok(sha256_hex(&bytes))
}

/// What `s2smvs plan` did.
#[derive(Debug, Clone)]
pub struct PlanSummary {
    pub file: PathBuf,
    pub plan: Plan,
    pub sha256: String,
}

/// `s2smvs plan`: checks every input on our own device and writes `--out/plan.json`.
/// A folder that holds an earlier run needs `--overwrite`; its `report.json` is removed
/// (the folder's run is no longer the plan's), everything else is left as it is.
pub fn run(args: &ReconstructArgs) -> Result<PlanSummary, ToolError> {
    args.validate()?;
    let gpu =
        Gpu::new().map_err(|e| ToolError::Engine { context: "opening the GPU".into(), source: e.into() })?;
    let prepared = prepare(&gpu, args)?;
    let out = OutputDir::create(&args.out, args.overwrite)?;
    out.remove(report::FILE)?;
    let sha256 = write(&out, &prepared.plan)?;
    Ok(PlanSummary { file: out.path(FILE)?, plan: prepared.plan, sha256 })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cameras_round_trip_exactly() {
        let rotation = DMat3::from_euler(glam::EulerRot::XYZ, 0.1, -0.7, 0.3);
        let camera = Camera {
            intrinsics: Intrinsics { fx: 501.25, fy: 499.0, cx: 320.1, cy: 239.9 },
            rotation,
            translation: DVec3::new(0.1, -2.0, 3.5),
            width: 640,
            height: 480,
        };
        let json = serde_json::to_string(&PlanCamera::of(&camera)).unwrap();
        let back: PlanCamera = serde_json::from_str(&json).unwrap();
        assert_eq!(back.camera(), camera);
    }
}

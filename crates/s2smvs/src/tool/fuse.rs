//! `s2smvs fuse DIR`: the finished chunks of `DIR/plan.json` fused into `points.ply`,
//! the COLMAP workspace's model files, and `report.json`, written last.
//!
//! Every chunk must be complete (`chunk::complete_record`); otherwise the command is
//! refused, naming every chunk that is missing or incomplete and why, before anything
//! is written. No GPU is needed. Fusion streams (`s2smvs_outputs::fuse_streaming`): each
//! view's depth, confidence and colours are read back from `fusion/S.npy` when the view
//! or one of its neighbours (the plan's `neighbours`, from the chunk plan's overlap
//! ranking) is seeded, and dropped when the cache needs the room; the cloud goes to disk
//! as it grows. Host memory is thus bounded by `fusion_cache_views` views' maps, not by
//! the number of views (README, Guarantees).

use super::chunk::{self, ChunkRecord, FUSION_PLANES};
use super::colmap_workspace;
use super::plan::{self, Plan};
use super::reconstruct::Summary;
use super::report::{self, Report, Timings, ViewReport};
use super::ToolError;
use s2smvs_geometry::Camera;
use s2smvs_outputs::{
    fuse_streaming, npy, FusionGraph, FusionMaps, FusionSource, OutputDir, OutputError, PlyStream,
};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Debug, Clone, PartialEq)]
pub struct FuseArgs {
    pub dir: PathBuf,
}

/// Runs `fuse` on `args.dir` (see the module doc).
pub fn run(args: &FuseArgs) -> Result<Summary, ToolError> {
    let start = Instant::now();
    let (plan, sha256) = Plan::read(&args.dir.join(plan::FILE))?;
    let records = complete_chunks(&args.dir, &plan, &sha256)?;
    // With every chunk complete, no chunk run writes here any more: temp files left are
    // those of runs that died.
    let out = OutputDir::create(&args.dir, true)?;
    out.remove(report::FILE)?;
    let mut timings = Timings::default();
    for record in &records {
        let t = &record.timings;
        timings.setup_seconds += t.setup_seconds;
        timings.load_images_seconds += t.load_images_seconds;
        timings.total_seconds += t.total_seconds;
        timings.peak_rss_bytes = timings.peak_rss_bytes.max(t.peak_rss_bytes);
    }
    let report = write_outputs(&out, &plan, records, timings, start)?;
    Ok(Summary { out: args.dir.clone(), report })
}

/// Every chunk's marker, or an error naming each chunk that is not complete.
pub fn complete_chunks(dir: &Path, plan: &Plan, sha256: &str) -> Result<Vec<ChunkRecord>, ToolError> {
    let mut records = Vec::with_capacity(plan.chunks.len());
    let mut problems = Vec::new();
    for k in 0..plan.chunks.len() {
        match chunk::complete_record(dir, plan, sha256, k) {
            Ok(record) => records.push(record),
            Err(why) => problems.push(format!("{}: {why}", plan.chunk_context(k))),
        }
    }
    if problems.is_empty() {
        return Ok(records);
    }
    const SHOWN: usize = 10;
    let more = problems.len().saturating_sub(SHOWN);
    let mut message = format!(
        "{}: {} of {} chunks are not complete (run `s2smvs reconstruct --plan {} --chunk K` for them): {}",
        dir.display(),
        problems.len(),
        plan.chunks.len(),
        dir.join(plan::FILE).display(),
        problems[..problems.len().min(SHOWN)].join("; ")
    );
    if more > 0 {
        message.push_str(&format!("; and {more} more"));
    }
    Err(ToolError::Invalid(message))
}

/// Each view's fusion inputs, read back from the chunks' files.
struct FusionFiles<'a> {
    out: &'a OutputDir,
    plan: &'a Plan,
}

impl FusionSource for FusionFiles<'_> {
    fn load(&self, view: usize) -> Result<FusionMaps, OutputError> {
        let path = self.out.path(&chunk::fusion_path(&self.plan.views[view].stem))?;
        let (shape, data) = npy::read_f32(&path)?;
        let size = self.plan.processing_size;
        let (h, w) = (size.height as usize, size.width as usize);
        if shape != [FUSION_PLANES, h, w] {
            return Err(OutputError::Input {
                reason: format!(
                    "{}: shape {shape:?}, the plan's processing size needs [{FUSION_PLANES}, {h}, {w}]",
                    path.display()
                ),
            });
        }
        // Copies, not `split_off`: the cache holds them, and the split-off head would
        // keep the whole file's capacity.
        let plane = h * w;
        Ok(FusionMaps {
            depth: data[..plane].to_vec(),
            confidence: data[plane..2 * plane].to_vec(),
            colors: data[2 * plane..].to_vec(),
        })
    }
}

/// Fuses, writes `points.ply` and the COLMAP model files, then `report.json` from the
/// chunks' records; `timings` carries what came before fusion (`start` is when this
/// process began, for the total).
pub fn write_outputs(
    out: &OutputDir,
    plan: &Plan,
    records: Vec<ChunkRecord>,
    mut timings: Timings,
    start: Instant,
) -> Result<Report, ToolError> {
    let fusion_start = Instant::now();
    let cameras: Vec<Camera> = (0..plan.views.len()).map(|v| plan.processing_camera(v)).collect();
    let neighbours: Vec<Vec<usize>> = plan.views.iter().map(|v| v.neighbours.clone()).collect();
    let graph =
        FusionGraph { cameras: &cameras, neighbours: &neighbours, cache_views: plan.fusion_cache_views };
    let mut cloud = PlyStream::create(&out.path("points.ply")?)?;
    let summary =
        fuse_streaming(&graph, &FusionFiles { out, plan }, &plan.fusion, &mut |points| cloud.write(points))?;
    let fused_points = cloud.finish()?;
    timings.fusion_seconds = fusion_start.elapsed().as_secs_f64();
    if plan.colmap_workspace {
        colmap_workspace::write_model(out, plan)?;
    }

    let mut views: Vec<Option<ViewReport>> = vec![None; plan.views.len()];
    let mut chunks = Vec::with_capacity(records.len());
    for (k, record) in records.into_iter().enumerate() {
        // In the chunk's output order: `complete_record` checked the names.
        for (&v, view) in plan.chunks[k].outputs.iter().zip(record.views) {
            views[v] = Some(view);
        }
        timings.add_chunk(&record.report);
        chunks.push(record.report);
    }
    let views: Vec<ViewReport> = views
        .into_iter()
        .zip(&summary.per_view)
        .map(|(view, counts)| ViewReport {
            fused_points: counts.kept,
            ..view.expect("every view is output once")
        })
        .collect();
    timings.total_seconds += start.elapsed().as_secs_f64();
    timings.peak_rss_bytes = timings.peak_rss_bytes.max(report::peak_rss_bytes());
    let report = Report {
        tool: plan.tool.clone(),
        adapter: chunks[0].adapter.clone(),
        mode: plan.mode.clone(),
        input: plan.input.clone(),
        processing_size: plan.processing_size,
        views_per_chunk: plan.views_per_chunk,
        depth_range_override: plan.depth_range_override,
        settings: plan.settings.clone(),
        fusion: plan.fusion,
        fusion_neighbours: plan.fusion_neighbours,
        fusion_cache_views: plan.fusion_cache_views,
        fusion_loads: summary.loads,
        colmap_workspace: plan.colmap_workspace,
        chunks,
        views,
        fused_points,
        fusion_counts: summary.total,
        timings,
    };
    report.write(out)?;
    Ok(report)
}

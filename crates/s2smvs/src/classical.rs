//! The weight-free classical mode on the GPU.
//!
//! Stage 1 is MODEL.md §3-§4 exactly: NCC block features at stride 4, the frustum box
//! (a GPU reduction), one global cost volume shared by all views, per-view volumes
//! sampled from it, winner-take-all with a sub-bin parabola. The later stages are the
//! ones §4 allows, each optional in [`ClassicalSettings`]:
//! 2. **range refinement**: the global pass again over a depth range taken from the
//!    stage-1 depths (robust percentiles, widened), so the same 128 bins are finer;
//! 3. **sweeps**: per-view sweeps around the current depth (a wide one on the
//!    feature grid, then a narrow one on a finer grid), scored
//!    with the same multi-view cost, but with each view's NCC block built at the exact
//!    projection rather than interpolated between stored blocks, then winner-take-all
//!    again. Exact blocks matter as much as the finer grid: interpolating between 8x8
//!    blocks 4 pixels apart favours depths whose projections fall on the block grid,
//!    which biases stage 1 by up to 2 pixels of disparity;
//! 4. **consistency**: a pixel survives when other views' depth maps confirm it.
//!
//! Then depth is upsampled to full size in log depth and turned into point maps.

use crate::cost_volume::{CostVolume, FeaturePages, GlobalStages, GlobalVolume};
use crate::{stage, EngineError};
use s2smvs_geometry::{Camera, CellGrid, DepthRange};
use s2smvs_kernels::classical_depth::{ClassicalDepth, ClassicalParams, ConsistencyParams};
use s2smvs_kernels::global_cost_volume::{GpuFeatures, FEATURE_PAGES};
use s2smvs_kernels::ncc_features::{NccFeatures, NccParams};
use s2smvs_kernels::ray_map::{upload_cameras, RayMap, RayMapParams};
use s2smvs_runtime::{stage_totals, Gpu, GpuError, Schedule, Tensor};
use serde::Serialize;

/// Stride of the matching-feature grid (MODEL.md §3).
pub const FEATURE_STRIDE: u32 = 4;

/// The per-view sweep of stage 3.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Sweep {
    /// The prior is median-filtered over `(2 r + 1)²` cells first (0: not at all, at
    /// most 2): isolated outliers of the previous stage would otherwise be swept around.
    pub prior_median_radius: u32,
    /// Cell size in pixels of the sweep grid.
    pub stride: u32,
    pub hypotheses: usize,
    /// Half-width of the sweep in log depth: it must cover stage 1's interpolation
    /// bias (about half a block spacing of disparity, 5-10% of depth at typical
    /// baselines).
    pub half_width: f64,
    /// Cells the sweep cannot confirm keep the prior's depth (for narrow refining
    /// sweeps) instead of becoming invalid (for wide ones, whose prior may be an outlier).
    pub keep_prior: bool,
}

/// The consistency filter of stage 4.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Consistency {
    pub min_views: u32,
    pub max_reprojection_px: f32,
    pub max_relative_depth: f32,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ClassicalSettings {
    /// Depth hypotheses T of the global volume (MODEL.md §1: 128).
    pub hypotheses: usize,
    /// Cells whose best cost (a mean NCC) is below this are invalid.
    pub min_confidence: f32,
    /// Final upsampling leaves out taps further than this in log depth from the
    /// nearest one (None: plain bilinear in log depth, as MODEL.md §4).
    pub edge_log_threshold: Option<f32>,
    pub range_refinement: bool,
    /// Sweeps applied in order, each around the depth the previous stage left.
    pub sweeps: Vec<Sweep>,
    pub consistency: Option<Consistency>,
    /// Wait after every stage so that its time can be reported (costs a little).
    pub timed: bool,
}

impl Default for ClassicalSettings {
    /// What `s2smvs reconstruct` runs: stage 1 and the two sweeps. Range refinement is
    /// off: a second global pass over a tighter range keeps stage 1's disparity bias
    /// (it is in pixels, not bins) and loses the blur that hid it; measured on the
    /// plane of tests/classical_depth.rs it lowers the share within 4% from 0.52 to
    /// 0.42. The consistency filter is off for depth maps (it trades coverage for
    /// precision, and MODEL.md §7 counts a dropped pixel as a miss); fusion applies
    /// its own consistency check to the point cloud.
    fn default() -> Self {
        ClassicalSettings {
            hypotheses: 128,
            min_confidence: 0.1,
            // 5%: well above the sweeps' errors, well below real depth edges.
            edge_log_threshold: Some(0.05),
            range_refinement: false,
            sweeps: vec![
                // Wide enough for stage 1's bias and most of its outliers, 1.7% steps.
                Sweep {
                    prior_median_radius: 2,
                    stride: 4,
                    hypotheses: 32,
                    half_width: 0.26,
                    keep_prior: false,
                },
                // Half resolution, 0.6% steps around that.
                Sweep {
                    prior_median_radius: 1,
                    stride: 2,
                    hypotheses: 9,
                    half_width: 0.025,
                    keep_prior: true,
                },
            ],
            consistency: None,
            timed: true,
        }
    }
}

impl ClassicalSettings {
    /// MODEL.md §3-§4 alone: one global pass, winner-take-all, upsampling.
    pub fn first_stage_only() -> Self {
        ClassicalSettings {
            range_refinement: false,
            sweeps: vec![],
            consistency: None,
            edge_log_threshold: None,
            ..Default::default()
        }
    }
}

/// Which volume stage 1 scores: the shared global one, or the conventional
/// sequence-to-one volume of every view (the baseline it replaces).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VolumeSource {
    Global,
    SequenceToOne,
}

/// Images at processing size and their cameras, rebased on view 0.
pub struct Views<'a> {
    /// Planar RGB in [0, 1], `[V, 3, H, W]`.
    pub images: &'a [f32],
    pub cameras: &'a [Camera],
}

impl Views<'_> {
    fn size(&self) -> Result<(u32, u32, u32), EngineError> {
        let first = self.cameras.first().ok_or_else(|| EngineError::Input("no views".into()))?;
        let (w, h) = (first.width, first.height);
        for (i, c) in self.cameras.iter().enumerate() {
            c.validate(i)?;
            if (c.width, c.height) != (w, h) {
                return Err(EngineError::Input(format!(
                    "view {i} is {}x{} but view 0 is {w}x{h}: all views of a chunk share the processing size",
                    c.width, c.height
                )));
            }
        }
        if w < 2 * FEATURE_STRIDE || h < 2 * FEATURE_STRIDE {
            return Err(EngineError::Input(format!("processing size {w}x{h} is below 8x8")));
        }
        let v = self.cameras.len() as u32;
        let expected = 3 * v as usize * w as usize * h as usize;
        if self.images.len() != expected {
            return Err(EngineError::Input(format!(
                "{} image values for {v} views of {w}x{h} (expected {expected})",
                self.images.len()
            )));
        }
        Ok((v, w, h))
    }
}

/// What the pipeline did, for reports and benchmarks.
#[derive(Debug, Clone, Serialize)]
pub struct ClassicalReport {
    /// Global grid `(G_u, G_v, G_z)` of each global pass.
    pub grids: Vec<[u32; 3]>,
    /// Depth range of each global pass.
    pub ranges: Vec<(f64, f64)>,
    pub stages: Vec<(String, f64)>,
    /// Bytes of GPU tensors at the peak (the engine's own account).
    pub peak_memory: u64,
}

/// Per-view results on the GPU, `[V, H, W]` (points `[V, H, W, 3]`), depth 0 where
/// invalid, in the view-0 frame.
pub struct DepthMaps {
    pub views: u32,
    pub width: u32,
    pub height: u32,
    pub depth: Tensor,
    pub confidence: Tensor,
    pub points: Tensor,
    pub report: ClassicalReport,
}

/// The same on the host.
pub struct HostDepthMaps {
    pub depth: Vec<f32>,
    pub confidence: Vec<f32>,
    pub points: Vec<f32>,
}

impl DepthMaps {
    pub fn read(&self, gpu: &Gpu) -> Result<HostDepthMaps, EngineError> {
        Ok(HostDepthMaps {
            depth: gpu.read(&self.depth)?,
            confidence: gpu.read(&self.confidence)?,
            points: gpu.read(&self.points)?,
        })
    }
}

/// Cell-grid depth and confidence of all views, `[V, h, w]`.
pub struct CellMaps {
    pub grid: CellGrid,
    pub depth: Tensor,
    pub confidence: Tensor,
}

/// The classical kernels, compiled once per device.
pub struct Classical {
    rays: RayMap,
    features: NccFeatures,
    volume: CostVolume,
    depth: ClassicalDepth,
}

/// The classical schedule's names for the global volume's two submissions.
const GLOBAL_STAGES: GlobalStages = GlobalStages { frustum: "frustum bounds", costs: "global cost volume" };

struct Pipeline<'g> {
    schedule: Schedule<'g>,
    cameras: Tensor,
    features: GpuFeatures,
    /// Grey images `[V, H, W]` for the sweep's exact blocks.
    grey: Tensor,
    views: u32,
    width: u32,
    height: u32,
    view0: Camera,
    report: ClassicalReport,
}

impl Classical {
    pub fn new(gpu: &Gpu) -> Result<Self, EngineError> {
        Ok(Classical {
            rays: RayMap::new(gpu)?,
            features: NccFeatures::new(gpu)?,
            volume: CostVolume::new(gpu)?,
            depth: ClassicalDepth::new(gpu)?,
        })
    }

    /// Full-size depth, confidence and point maps of every view.
    pub fn reconstruct(
        &self,
        gpu: &Gpu,
        views: &Views<'_>,
        range: DepthRange,
        settings: &ClassicalSettings,
    ) -> Result<DepthMaps, EngineError> {
        gpu.reset_peak_memory();
        let (v, w, h) = views.size()?;
        Self::check_fits(gpu, v, w, h, settings)?;
        let mut run = self.prepare(gpu, views, settings.timed)?;
        let mut pass_range = range;
        let mut cells = self.first_stage(&mut run, &pass_range, settings, VolumeSource::Global)?;
        if settings.range_refinement {
            if let Some(refined) = refined_range(gpu, &cells, &range, settings.min_confidence)? {
                pass_range = refined;
                cells = self.first_stage(&mut run, &pass_range, settings, VolumeSource::Global)?;
            }
        }
        for sweep in &settings.sweeps {
            cells = self.sweep(&mut run, &cells, sweep, settings.min_confidence)?;
        }
        self.finish(run, &cells, settings)
    }

    /// Stage 1 alone at cell resolution, from the global volume or the sequence-to-one
    /// baseline: what the two are compared on.
    pub fn first_stage_cells(
        &self,
        gpu: &Gpu,
        views: &Views<'_>,
        range: DepthRange,
        settings: &ClassicalSettings,
        source: VolumeSource,
    ) -> Result<(CellMaps, ClassicalReport), EngineError> {
        gpu.reset_peak_memory();
        let mut run = self.prepare(gpu, views, settings.timed)?;
        let cells = self.first_stage(&mut run, &range, settings, source)?;
        run.report.stages = stage_totals(&run.schedule.stages);
        run.report.peak_memory = gpu.memory().peak;
        Ok((cells, run.report))
    }

    /// Refuses a chunk of `views` views at `width x height` whose tensors cannot be bound
    /// on this adapter, before anything is computed (the tool calls it before it even
    /// loads the images): the point maps `[V, H, W, 3]` must fit one binding, and one
    /// view's share of the tensors split by view (features, stage-1 volumes) must fit
    /// one. Only the global cost volume, whose size depends on the frustum box, is left to
    /// its allocation. Sizes are computed in u64, so no product can wrap.
    pub fn check_fits(
        gpu: &Gpu,
        views: u32,
        width: u32,
        height: u32,
        settings: &ClassicalSettings,
    ) -> Result<(), EngineError> {
        let pixels = views as u64 * width as u64 * height as u64;
        let cells = (width / FEATURE_STRIDE) as u64 * (height / FEATURE_STRIDE) as u64;
        let view_features = 64 * 4 * cells;
        let limit = gpu.report.max_storage_binding.min(gpu.report.max_buffer_size);
        let too_large = |name: &str, bytes: u64, limit: u64| {
            Err(GpuError::TensorTooLarge { name: name.to_string(), bytes, limit }.into())
        };
        for (name, bytes) in [
            ("points", 12 * pixels),
            ("features (one view)", view_features),
            ("per-view volumes (one view)", 4 * settings.hypotheses as u64 * cells),
        ] {
            if bytes > limit {
                return too_large(name, bytes, limit);
            }
        }
        let pages = (views as u64).div_ceil(limit / view_features.max(1));
        if pages > FEATURE_PAGES as u64 {
            return too_large("features", view_features * views as u64, limit * FEATURE_PAGES as u64);
        }
        Ok(())
    }

    /// Uploads cameras and images, computes the stride-4 features (in pages of views
    /// that each fit a binding) and the grey images.
    fn prepare<'g>(&self, gpu: &'g Gpu, views: &Views<'_>, timed: bool) -> Result<Pipeline<'g>, EngineError> {
        let (v, w, h) = views.size()?;
        let mut schedule = Schedule::new(gpu, timed);
        let cameras = upload_cameras(gpu, views.cameras)?;
        let p = NccParams::new(w, h, v, FEATURE_STRIDE);
        let pages = FeaturePages::new(gpu, "features", v, p.feature_width, p.feature_height)?;
        let grey = gpu.zeros("grey images", 4 * (v * w * h) as u64)?;
        let plane = 3 * (w * h) as usize;
        for (page, features) in pages.views.iter().zip(&pages.tensors) {
            let images =
                gpu.upload("images", &views.images[page.start as usize * plane..page.end as usize * plane])?;
            let page_params = NccParams {
                grey_offset: page.start * w * h,
                ..NccParams::new(w, h, page.len() as u32, FEATURE_STRIDE)
            };
            stage(&mut schedule, "ncc features", |pass| {
                self.features.encode(gpu, pass, &page_params, &images, features);
                self.features.grey(gpu, pass, &page_params, &images, &grey);
                Ok(())
            })?;
        }
        let features = pages.into_features(gpu)?;
        let report = ClassicalReport { grids: vec![], ranges: vec![], stages: vec![], peak_memory: 0 };
        Ok(Pipeline {
            schedule,
            cameras,
            features,
            grey,
            views: v,
            width: w,
            height: h,
            view0: views.cameras[0],
            report,
        })
    }

    /// One pass of MODEL.md §3-§4 over `range` at the feature-grid resolution.
    fn first_stage(
        &self,
        run: &mut Pipeline<'_>,
        range: &DepthRange,
        settings: &ClassicalSettings,
        source: VolumeSource,
    ) -> Result<CellMaps, EngineError> {
        let gpu = run.schedule.gpu();
        let t = settings.hypotheses as u32;
        let grid = CellGrid::strided(run.width, run.height, FEATURE_STRIDE);
        let depths = CostVolume::depths(gpu, range, t)?;
        let global = match source {
            VolumeSource::Global => Some(self.global_volume(run, range, &depths, t)?),
            VolumeSource::SequenceToOne => None,
        };
        let cell_count = (run.views * grid.width * grid.height) as u64;
        let depth = gpu.zeros("cell depth", 4 * cell_count)?;
        let confidence = gpu.zeros("cell confidence", 4 * cell_count)?;
        let per_view = 4 * t as u64 * grid.cells() as u64;
        let chunks = gpu.chunks("per-view volumes", run.views, per_view)?;
        let volumes = gpu.zeros("per-view volumes", per_view * chunks[0].len() as u64)?;
        let wta = ClassicalParams::new(
            run.views,
            t,
            (grid.width, grid.height),
            (run.width, run.height),
            range,
            settings.min_confidence,
        );
        for chunk in chunks {
            let n = chunk.len() as u32;
            let cells = (grid.width, grid.height);
            match &global {
                Some(global) => stage(&mut run.schedule, "view volumes", |pass| {
                    let views = chunk.clone();
                    self.volume.view_volumes(
                        gpu,
                        pass,
                        global,
                        &run.cameras,
                        &depths,
                        views,
                        cells,
                        &volumes,
                    );
                    Ok(())
                })?,
                None => stage(&mut run.schedule, "sequence-to-one volumes", |pass| {
                    self.volume.cost.sequence_to_one(
                        gpu,
                        pass,
                        chunk.clone(),
                        cells,
                        t,
                        &run.features,
                        &run.cameras,
                        &depths,
                        &volumes,
                    );
                    Ok(())
                })?,
            }
            stage(&mut run.schedule, "winner take all", |pass| {
                let p = wta.for_views(chunk.start, n);
                self.depth.winner_take_all(gpu, pass, &p, &volumes, &volumes, &depth, &confidence);
                Ok(())
            })?;
        }
        Ok(CellMaps { grid, depth, confidence })
    }

    /// The global cost volume over `range` (MODEL.md §3), recorded in the report.
    fn global_volume(
        &self,
        run: &mut Pipeline<'_>,
        range: &DepthRange,
        depths: &Tensor,
        t: u32,
    ) -> Result<GlobalVolume, EngineError> {
        let (features, cameras) = (&run.features, &run.cameras);
        let global = self.volume.global(
            &mut run.schedule,
            GLOBAL_STAGES,
            features,
            cameras,
            &run.view0,
            range,
            depths,
            t,
        )?;
        run.report.grids.push(global.grid.cells);
        run.report.ranges.push((range.min, range.max));
        Ok(global)
    }

    /// Stage 3: sweep every view on a finer grid around the current depth.
    fn sweep(
        &self,
        run: &mut Pipeline<'_>,
        cells: &CellMaps,
        sweep: &Sweep,
        min_confidence: f32,
    ) -> Result<CellMaps, EngineError> {
        let gpu = run.schedule.gpu();
        let fine = CellGrid::strided(run.width, run.height, sweep.stride.max(1));
        let count = (run.views * fine.width * fine.height) as u64;
        let prior = gpu.zeros("sweep prior", 4 * count)?;
        let prior_confidence = gpu.zeros("sweep prior confidence", 4 * count)?;
        let t = sweep.hypotheses.max(2) as u32;
        let step = (2.0 * sweep.half_width / (t - 1) as f64) as f32;
        let unused_range = DepthRange { min: 1.0, max: 2.0 };
        let up = ClassicalParams::new(
            run.views,
            t,
            (cells.grid.width, cells.grid.height),
            (fine.width, fine.height),
            &unused_range,
            min_confidence,
        );
        let median = ClassicalParams { median_radius: sweep.prior_median_radius, ..up };
        let filtered = match sweep.prior_median_radius {
            0 => None,
            _ => Some(gpu.zeros("median prior", cells.depth.bytes)?),
        };
        stage(&mut run.schedule, "sweep prior", |pass| {
            if let Some(filtered) = &filtered {
                self.depth.median_filter(gpu, pass, &median, &cells.depth, filtered);
            }
            let source = filtered.as_ref().unwrap_or(&cells.depth);
            self.depth.upsample(gpu, pass, &up, source, &cells.confidence, &prior, &prior_confidence);
            Ok(())
        })?;
        drop(prior_confidence);
        let depth = gpu.zeros("sweep depth", 4 * count)?;
        let confidence = gpu.zeros("sweep confidence", 4 * count)?;
        let per_view = 4 * t as u64 * fine.cells() as u64;
        let chunks = gpu.chunks("sweep volumes", run.views, per_view)?;
        let volumes = gpu.zeros("sweep volumes", per_view * chunks[0].len() as u64)?;
        let wta = ClassicalParams {
            sweep_step: step,
            keep_prior: sweep.keep_prior as u32,
            ..ClassicalParams::new(
                run.views,
                t,
                (fine.width, fine.height),
                (run.width, run.height),
                &unused_range,
                min_confidence,
            )
        };
        for chunk in chunks {
            let n = chunk.len() as u32;
            stage(&mut run.schedule, "sweep volumes", |pass| {
                let cells = (fine.width, fine.height);
                self.volume.cost.refine(
                    gpu,
                    pass,
                    chunk.clone(),
                    cells,
                    t,
                    step,
                    &run.features,
                    Some(&run.grey),
                    &run.cameras,
                    &prior,
                    &volumes,
                );
                Ok(())
            })?;
            stage(&mut run.schedule, "winner take all", |pass| {
                self.depth.winner_take_all(
                    gpu,
                    pass,
                    &wta.for_views(chunk.start, n),
                    &volumes,
                    &prior,
                    &depth,
                    &confidence,
                );
                Ok(())
            })?;
        }
        Ok(CellMaps { grid: fine, depth, confidence })
    }

    /// Upsampling to full size, stage 4, and point maps.
    fn finish(
        &self,
        mut run: Pipeline<'_>,
        cells: &CellMaps,
        settings: &ClassicalSettings,
    ) -> Result<DepthMaps, EngineError> {
        let gpu = run.schedule.gpu();
        let pixels = (run.views * run.width * run.height) as u64;
        let unused_range = DepthRange { min: 1.0, max: 2.0 };
        let p = ClassicalParams {
            edge_log_threshold: settings.edge_log_threshold.unwrap_or(0.0),
            ..ClassicalParams::new(
                run.views,
                1,
                (cells.grid.width, cells.grid.height),
                (run.width, run.height),
                &unused_range,
                0.0,
            )
        };
        let mut depth = gpu.zeros("depth", 4 * pixels)?;
        let confidence = gpu.zeros("confidence", 4 * pixels)?;
        stage(&mut run.schedule, "upsample", |pass| {
            self.depth.upsample(gpu, pass, &p, &cells.depth, &cells.confidence, &depth, &confidence);
            Ok(())
        })?;
        if let Some(c) = &settings.consistency {
            let filtered = gpu.zeros("depth (consistent)", 4 * pixels)?;
            let params = ConsistencyParams {
                min_views: c.min_views,
                max_reprojection: c.max_reprojection_px,
                max_relative_depth: c.max_relative_depth,
                _pad: 0,
            };
            stage(&mut run.schedule, "consistency filter", |pass| {
                self.depth.consistency_filter(gpu, pass, &p, &params, &run.cameras, &depth, &filtered);
                Ok(())
            })?;
            depth = filtered;
        }
        let points = gpu.zeros("points", 12 * pixels)?;
        let rays =
            RayMapParams { width: run.width, height: run.height, views: run.views, inverse_scale: 1.0 };
        stage(&mut run.schedule, "point maps", |pass| {
            self.rays.points(gpu, pass, &rays, &run.cameras, &depth, &points);
            Ok(())
        })?;
        gpu.wait()?;
        run.report.stages = stage_totals(&run.schedule.stages);
        run.report.peak_memory = gpu.memory().peak;
        Ok(DepthMaps {
            views: run.views,
            width: run.width,
            height: run.height,
            depth,
            confidence,
            points,
            report: run.report,
        })
    }
}

/// Share of valid depths that the refined range must hold, and how far it is widened
/// beyond their percentiles (in log depth) to keep the surface's tails.
const RANGE_PERCENTILES: (f64, f64) = (0.02, 0.98);
const RANGE_WIDENING: f64 = 0.15;

/// Stage 2's range from stage 1's confident depths: their 2nd-98th percentiles,
/// widened by 15% each way and kept inside the original range. None when fewer than 1%
/// of the cells are valid (the first range stays).
fn refined_range(
    gpu: &Gpu,
    cells: &CellMaps,
    range: &DepthRange,
    min_confidence: f32,
) -> Result<Option<DepthRange>, EngineError> {
    let depth: Vec<f32> = gpu.read(&cells.depth)?;
    let confidence: Vec<f32> = gpu.read(&cells.confidence)?;
    let mut valid: Vec<f32> = depth
        .iter()
        .zip(&confidence)
        .filter(|(d, c)| **d > 0.0 && **c >= min_confidence)
        .map(|(d, _)| *d)
        .collect();
    if valid.len() * 100 < depth.len() {
        return Ok(None);
    }
    valid.sort_by(f32::total_cmp);
    let at = |q: f64| valid[((valid.len() - 1) as f64 * q).round() as usize] as f64;
    let lo = (at(RANGE_PERCENTILES.0) * (1.0 - RANGE_WIDENING)).max(range.min);
    let hi = (at(RANGE_PERCENTILES.1) * (1.0 + RANGE_WIDENING)).min(range.max);
    Ok(DepthRange::new(lo, hi).ok())
}

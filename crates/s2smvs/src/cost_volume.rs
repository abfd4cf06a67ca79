//! The global cost volume of MODEL.md §3 on the GPU, one driver for both modes: matching
//! features in pages of views → the frustum box (a GPU reduction, read back: it sizes
//! the grid) → the global grid and its costs → per-view volumes sampled from it. The
//! classical mode fills the pages with NCC blocks, the network with its matcher's
//! L2-normalised features; each names the stages by its own schedule.

use crate::{stage, EngineError};
use s2smvs_geometry::{Camera, DepthRange, GlobalGrid, UV_CLAMP, Z_FLOOR_FRACTION};
use s2smvs_kernels::frustum_bounds::{FrustumBounds, FrustumParams};
use s2smvs_kernels::global_cost_volume::{GpuFeatures, MultiViewCost, FEATURE_PAGES};
use s2smvs_kernels::view_volumes::{ViewVolumeParams, ViewVolumes};
use s2smvs_runtime::{wgpu, Gpu, GpuError, PagedTensor, Schedule, Tensor};
use std::ops::Range;

/// Channels of a matching feature vector: the matcher's 64 (MODEL.md §3), or an 8x8 NCC
/// block.
pub const FEATURE_CHANNELS: u64 = 64;

/// The kernels of the global cost volume, compiled once per device.
pub struct CostVolume {
    frustum: FrustumBounds,
    /// Also the classical sweeps' and the sequence-to-one baseline's cost.
    pub(crate) cost: MultiViewCost,
    sampling: ViewVolumes,
}

/// Pixel-major matching features `[V, h, w, 64]` in pages of whole views, each page one
/// binding, at most [`FEATURE_PAGES`] of them: what the cost kernels bind side by side.
pub struct FeaturePages {
    /// The views of each page.
    pub views: Vec<Range<u32>>,
    /// One zeroed tensor per page, for the mode to fill.
    pub tensors: Vec<Tensor>,
    pub width: u32,
    pub height: u32,
}

impl FeaturePages {
    /// Pages for `views` views of `width x height` feature vectors, as many views a page
    /// as fit one binding. Refuses `name` where one view does not fit, or all views need
    /// more than [`FEATURE_PAGES`] pages.
    pub fn new(gpu: &Gpu, name: &str, views: u32, width: u32, height: u32) -> Result<Self, EngineError> {
        let view_bytes = 4 * FEATURE_CHANNELS * width as u64 * height as u64;
        let ranges = gpu.chunks(&format!("{name} (one view)"), views, view_bytes)?;
        if ranges.len() > FEATURE_PAGES {
            return Err(GpuError::TensorTooLarge {
                name: name.to_string(),
                bytes: view_bytes * views as u64,
                limit: gpu.binding_limit() * FEATURE_PAGES as u64,
            }
            .into());
        }
        let tensors = ranges
            .iter()
            .enumerate()
            .map(|(i, r)| gpu.zeros(&format!("{name}[page {i}]"), view_bytes * r.len() as u64))
            .collect::<Result<_, _>>()?;
        Ok(FeaturePages { views: ranges, tensors, width, height })
    }

    /// The filled pages as the features the cost kernels read, in the store suited to
    /// the adapter (texels on a CPU rasteriser where they fit: the copy is submitted here).
    pub fn into_features(self, gpu: &Gpu) -> Result<GpuFeatures, EngineError> {
        let views = self.views.last().map_or(0, |r| r.end);
        let items_per_page = self.views.first().map_or(1, |r| r.len());
        let pages = PagedTensor { pages: self.tensors, items_per_page };
        Ok(GpuFeatures::paged(pages, views, self.width, self.height).for_adapter(gpu)?)
    }
}

/// The global cost volume over one depth range: its grid and its costs `[G_z, G_v, G_u]`.
pub struct GlobalVolume {
    pub grid: GlobalGrid,
    pub costs: Tensor,
}

/// What a mode calls the two submissions of [`CostVolume::global`] in its schedule.
#[derive(Debug, Clone, Copy)]
pub struct GlobalStages {
    pub frustum: &'static str,
    pub costs: &'static str,
}

impl CostVolume {
    pub fn new(gpu: &Gpu) -> Result<Self, EngineError> {
        Ok(CostVolume {
            frustum: FrustumBounds::new(gpu)?,
            cost: MultiViewCost::new(gpu)?,
            sampling: ViewVolumes::new(gpu)?,
        })
    }

    /// The hypotheses' depths `[T]` over `range` (MODEL.md §1), as the kernels read them.
    pub fn depths(gpu: &Gpu, range: &DepthRange, hypotheses: u32) -> Result<Tensor, GpuError> {
        let depths: Vec<f32> = range.hypotheses(hypotheses as usize).iter().map(|d| *d as f32).collect();
        gpu.upload("depths", &depths)
    }

    /// The frustum box of all views' hypotheses `depths` over `range`, the global grid of
    /// `hypotheses` depth cells over it (sized by view 0's focal lengths) and its costs.
    #[allow(clippy::too_many_arguments)]
    pub fn global(
        &self,
        schedule: &mut Schedule<'_>,
        stages: GlobalStages,
        features: &GpuFeatures,
        cameras: &Tensor,
        view0: &Camera,
        range: &DepthRange,
        depths: &Tensor,
        hypotheses: u32,
    ) -> Result<GlobalVolume, EngineError> {
        let gpu = schedule.gpu();
        let bounds = FrustumBounds::accumulator(gpu)?;
        let p = FrustumParams {
            views: features.views,
            feature_width: features.width,
            feature_height: features.height,
            hypotheses,
            z_floor: (Z_FLOOR_FRACTION * range.min) as f32,
            uv_clamp: UV_CLAMP as f32,
            _pad: [0; 2],
        };
        stage(schedule, stages.frustum, |pass| {
            self.frustum.encode(gpu, pass, &p, cameras, depths, &bounds);
            Ok(())
        })?;
        let frustum = FrustumBounds::decode(&gpu.read::<u32>(&bounds)?)?;
        let grid = GlobalGrid::new(frustum, view0, hypotheses as usize);
        let costs = gpu.zeros("global cost volume", 4 * grid.cell_count() as u64)?;
        stage(schedule, stages.costs, |pass| {
            self.cost.global(gpu, pass, &grid, features, cameras, &costs);
            Ok(())
        })?;
        Ok(GlobalVolume { grid, costs })
    }

    /// Per-view volumes `[views.len(), T, h, w]` of views `views` into `volumes`: the
    /// global volume sampled at the centres of a `cells` (w, h) grid over each view.
    #[allow(clippy::too_many_arguments)]
    pub fn view_volumes(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        global: &GlobalVolume,
        cameras: &Tensor,
        depths: &Tensor,
        views: Range<u32>,
        cells: (u32, u32),
        volumes: &Tensor,
    ) {
        let t = global.grid.cells[2];
        let p = ViewVolumeParams::new(&global.grid, views.start, views.len() as u32, cells.0, cells.1, t);
        self.sampling.encode(gpu, pass, &p, cameras, depths, &global.costs, volumes);
    }
}

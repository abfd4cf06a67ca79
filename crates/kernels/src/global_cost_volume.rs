//! The multi-view cost at global-grid cells and at per-view ray samples
//! (`shaders/global_cost_volume.wgsl`).

use crate::{Shader, Variant};
use bytemuck::{Pod, Zeroable};
use s2smvs_geometry::GlobalGrid;
use s2smvs_runtime::{Gpu, GpuError, KernelProfile, PagedTensor, Tensor, Texels};

/// vec4 per feature vector of 64 channels (global_cost_volume.wgsl's VEC4S).
const VEC4S: u32 = 16;

/// Feature bindings the shader has: all views must fit in this many pages.
pub const FEATURE_PAGES: usize = 4;

#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct CostParams {
    pub views: u32,
    pub feature_width: u32,
    pub feature_height: u32,
    pub views_per_page: u32,
    pub grid: [u32; 4],
    pub box_lo: [f32; 4],
    pub cell: [f32; 4],
    pub first_view: u32,
    pub sweep_step: f32,
    pub _pad: [u32; 2],
}

/// Where matching features live on the GPU.
pub enum FeatureStore {
    /// Pixel-major `[V, h, w, 64]` in storage buffers, paged by views: every adapter.
    Pages(PagedTensor),
    /// The same values as one rgba32float texture array: layer v is view v, texel
    /// (16x + c, y) channels 4c … 4c + 3 of block (x, y). What CPU rasterisers read
    /// (`global_cost_volume.wgsl`'s header says why).
    Texels(Texels),
}

/// Matching features on the GPU.
pub struct GpuFeatures {
    pub store: FeatureStore,
    pub views: u32,
    pub width: u32,
    pub height: u32,
}

impl GpuFeatures {
    /// Features `[V, h, w, 64]` held in `pages`.
    pub fn paged(pages: PagedTensor, views: u32, width: u32, height: u32) -> GpuFeatures {
        GpuFeatures { store: FeatureStore::Pages(pages), views, width, height }
    }

    /// These features in the store the cost kernels read fastest on this adapter:
    /// texels on a CPU rasteriser where the texture array fits the device, the pages
    /// otherwise.
    pub fn for_adapter(self, gpu: &Gpu) -> Result<GpuFeatures, GpuError> {
        if gpu.profile() == KernelProfile::Cpu
            && gpu.texel_layers_fit(self.width * VEC4S, self.height, self.views)
        {
            self.into_texels(gpu)
        } else {
            Ok(self)
        }
    }

    /// These features as one texel array: the pages are copied (the copy is submitted
    /// here) and released once it has run.
    pub fn into_texels(self, gpu: &Gpu) -> Result<GpuFeatures, GpuError> {
        match self.store {
            FeatureStore::Pages(pages) => {
                let texels = gpu.texel_array_from_pages(
                    "features (texels)",
                    &pages,
                    self.width * VEC4S,
                    self.height,
                    self.views,
                )?;
                Ok(GpuFeatures { store: FeatureStore::Texels(texels), ..self })
            }
            FeatureStore::Texels(_) => Ok(self),
        }
    }

    fn views_per_page(&self) -> u32 {
        match &self.store {
            FeatureStore::Pages(pages) => pages.items_per_page as u32,
            FeatureStore::Texels(_) => self.views,
        }
    }

    fn params(&self, grid: [u32; 4]) -> CostParams {
        CostParams {
            views: self.views,
            feature_width: self.width,
            feature_height: self.height,
            views_per_page: self.views_per_page(),
            grid,
            box_lo: [0.0; 4],
            cell: [0.0; 4],
            first_view: 0,
            sweep_step: 0.0,
            _pad: [0; 2],
        }
    }

    /// Parameters of a per-view entry: `views` (chunk) on a `cells` grid, T hypotheses.
    fn per_view_params(&self, views: std::ops::Range<u32>, cells: (u32, u32), hypotheses: u32) -> CostParams {
        let count = views.len() as u32 * hypotheses * cells.0 * cells.1;
        CostParams { first_view: views.start, ..self.params([cells.0, cells.1, hypotheses, count]) }
    }

    /// The pipeline label for this store: the one-page variants skip the page switch.
    fn variant(&self, base: Entry) -> &'static str {
        let paged = matches!(&self.store, FeatureStore::Pages(p) if p.pages.len() > 1);
        let texels = matches!(self.store, FeatureStore::Texels(_));
        match (base, paged, texels) {
            (Entry::Global, _, true) => "global texels",
            (Entry::Global, true, _) => "global paged",
            (Entry::Global, ..) => "global",
            (Entry::SequenceToOne, _, true) => "sequence-to-one texels",
            (Entry::SequenceToOne, true, _) => "sequence-to-one paged",
            (Entry::SequenceToOne, ..) => "sequence-to-one",
            (Entry::Refine, _, true) => "refine texels",
            (Entry::Refine, true, _) => "refine paged",
            (Entry::Refine, ..) => "refine",
        }
    }

    /// Bindings 3 … 6 (the pages; unused ones repeat page 0) and 10 (the texels); a
    /// store stands in for the other with `unbound`. The grey images of exact blocks
    /// (9), which every entry binds because `cost()` can read them: `unbound` where the
    /// dispatch does not use exact blocks.
    fn store_bindings<'a>(
        &'a self,
        grey: Option<&'a Tensor>,
        unbound: &'a Unbound,
    ) -> Vec<(u32, wgpu::BindingResource<'a>)> {
        let (pages, texels): (&[Tensor], &Texels) = match &self.store {
            FeatureStore::Pages(p) => (&p.pages, &unbound.texels),
            FeatureStore::Texels(t) => (std::slice::from_ref(&unbound.buffer), t),
        };
        let mut out: Vec<_> =
            (0..FEATURE_PAGES).map(|i| (3 + i as u32, pages.get(i).unwrap_or(&pages[0]).binding())).collect();
        out.push((9, grey.unwrap_or(&unbound.buffer).binding()));
        out.push((10, texels.binding()));
        out
    }
}

/// The cost entry points.
#[derive(Clone, Copy)]
enum Entry {
    Global,
    SequenceToOne,
    Refine,
}

/// What fills a binding that the dispatch never reads.
struct Unbound {
    buffer: Tensor,
    texels: Texels,
}

pub struct MultiViewCost {
    shader: Shader,
    unbound: Unbound,
}

impl MultiViewCost {
    pub fn new(gpu: &Gpu) -> Result<Self, GpuError> {
        let one_page = [("PAGED", 0.0)];
        let paged = [("PAGED", 1.0)];
        let texels = [("PAGED", 0.0), ("TEXEL_FEATURES", 1.0)];
        let variant = |label, entry, constants: &[(&'static str, f64)]| Variant {
            label,
            entry,
            constants: constants.to_vec(),
        };
        let variants = [
            variant("global", "global_cost_volume", &one_page),
            variant("global paged", "global_cost_volume", &paged),
            variant("global texels", "global_cost_volume", &texels),
            variant("sequence-to-one", "sequence_to_one_cost_volume", &one_page),
            variant("sequence-to-one paged", "sequence_to_one_cost_volume", &paged),
            variant("sequence-to-one texels", "sequence_to_one_cost_volume", &texels),
            variant("refine", "refine_cost_volume", &one_page),
            variant("refine paged", "refine_cost_volume", &paged),
            variant("refine texels", "refine_cost_volume", &texels),
            variant("refine exact", "refine_cost_volume", &[("PAGED", 0.0), ("EXACT_BLOCKS", 1.0)]),
        ];
        let unbound = Unbound {
            buffer: gpu.zeros("cost volume: unbound", 16)?,
            texels: gpu.texel_array_from_pages(
                "cost volume: unbound texels",
                &PagedTensor {
                    pages: vec![gpu.zeros("cost volume: unbound texel", 256)?],
                    items_per_page: 1,
                },
                16,
                1,
                1,
            )?,
        };
        Ok(MultiViewCost {
            shader: Shader::with_variants(gpu, "global_cost_volume.wgsl", &variants)?,
            unbound,
        })
    }

    /// Costs `[G_z, G_v, G_u]` at the cell centres of `grid`.
    pub fn global(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        grid: &GlobalGrid,
        features: &GpuFeatures,
        cameras: &Tensor,
        costs: &Tensor,
    ) {
        let [gu, gv, gz] = grid.cells;
        let count = grid.cell_count() as u32;
        let mut p = features.params([gu, gv, gz, count]);
        let (lo, cell) = (grid.frustum.lo, grid.cell_size());
        p.box_lo = [lo.x as f32, lo.y as f32, lo.z as f32, 0.0];
        p.cell = [cell.x as f32, cell.y as f32, cell.z as f32, 0.0];
        self.dispatch(gpu, pass, features.variant(Entry::Global), &p, features, None, cameras, costs, &[]);
    }

    /// Sequence-to-one volumes `[views.len(), T, h, w]`: each view of `views` as the
    /// reference, its `cells` (w, h) grid swept through `depths` `[T]`.
    #[allow(clippy::too_many_arguments)]
    pub fn sequence_to_one(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        views: std::ops::Range<u32>,
        cells: (u32, u32),
        hypotheses: u32,
        features: &GpuFeatures,
        cameras: &Tensor,
        depths: &Tensor,
        costs: &Tensor,
    ) {
        let p = features.per_view_params(views, cells, hypotheses);
        let label = features.variant(Entry::SequenceToOne);
        self.dispatch(gpu, pass, label, &p, features, None, cameras, costs, &[(2, depths.binding())]);
    }

    /// Sweep volumes `[views.len(), T, h, w]` around `prior` (cell depth `[all V, h, w]`,
    /// 0 = none): hypothesis j at `prior · exp(step (j − (T−1)/2))`. With `grey` images
    /// `[V, H, W]` the blocks are built at each projection (exact blocks) instead of
    /// interpolated from `features`.
    #[allow(clippy::too_many_arguments)]
    pub fn refine(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        views: std::ops::Range<u32>,
        cells: (u32, u32),
        hypotheses: u32,
        step: f32,
        features: &GpuFeatures,
        grey: Option<&Tensor>,
        cameras: &Tensor,
        prior: &Tensor,
        costs: &Tensor,
    ) {
        let p = CostParams { sweep_step: step, ..features.per_view_params(views, cells, hypotheses) };
        let label = if grey.is_some() { "refine exact" } else { features.variant(Entry::Refine) };
        self.dispatch(gpu, pass, label, &p, features, grey, cameras, costs, &[(8, prior.binding())]);
    }

    /// One dispatch of `label` over `p.grid[3]` outputs with the bindings every entry
    /// has (params, cameras, costs, feature pages, grey images) and the entry's `extra`.
    #[allow(clippy::too_many_arguments)]
    fn dispatch(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        label: &str,
        p: &CostParams,
        features: &GpuFeatures,
        grey: Option<&Tensor>,
        cameras: &Tensor,
        costs: &Tensor,
        extra: &[(u32, wgpu::BindingResource<'_>)],
    ) {
        let params = gpu.uniform(label, p);
        let mut bindings =
            vec![(0, params.as_entire_binding()), (1, cameras.binding()), (7, costs.binding())];
        bindings.extend(features.store_bindings(grey, &self.unbound));
        bindings.extend(extra.iter().cloned());
        self.shader.dispatch(gpu, pass, label, &bindings, p.grid[3] as u64);
    }
}

/// Uploads pixel-major features `[V, h, w, 64]` in as few pages as the binding limit allows.
pub fn upload_features(
    gpu: &Gpu,
    data: &[f32],
    views: u32,
    width: u32,
    height: u32,
) -> Result<GpuFeatures, GpuError> {
    let pages = gpu.upload_paged("features", data, views as usize, FEATURE_PAGES)?;
    Ok(GpuFeatures::paged(pages, views, width, height))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ray_map::upload_cameras;
    use crate::test_scenes::{self, assert_samples_close, run};
    use s2smvs_geometry::{DepthRange, FrustumBox};
    use s2smvs_reference::cost_volume as reference;
    use s2smvs_reference::features::{grey_images, ncc_features};

    /// The cost is a mean of NCC products (|value| <= 1) accumulated over up to 8 views
    /// x 4 taps x 64 channels in f32; 2e-5 absolute covers that summation. Samples whose
    /// visibility decision is within 1e-3 px of an image border are not compared: f32
    /// projection may decide them either way.
    const COST_TOLERANCE: f32 = 2e-5;

    fn scene(
        views: usize,
        w: u32,
        h: u32,
    ) -> (Vec<s2smvs_geometry::Camera>, s2smvs_reference::features::FeatureMaps) {
        let cams = test_scenes::diverse_cameras(views, w, h);
        let images = test_scenes::textured_images(views, w, h, 11);
        (cams, ncc_features(&images, views, w, h, 4))
    }

    /// The features in both stores: pages (every adapter) and texels (CPU rasterisers),
    /// whichever this adapter would pick.
    fn both_stores(
        gpu: &Gpu,
        features: &s2smvs_reference::features::FeatureMaps,
        views: usize,
    ) -> [GpuFeatures; 2] {
        let upload =
            || upload_features(gpu, &features.data, views as u32, features.width, features.height).unwrap();
        [upload(), upload().into_texels(gpu).unwrap()]
    }

    fn store_name(f: &GpuFeatures) -> &'static str {
        match f.store {
            FeatureStore::Pages(_) => "pages",
            FeatureStore::Texels(_) => "texels",
        }
    }

    #[test]
    fn a_cpu_rasteriser_reads_texels_where_they_fit() {
        let gpu = test_scenes::gpu();
        let small =
            upload_features(gpu, &vec![0.5; 3 * 4 * 5 * 64], 3, 5, 4).unwrap().for_adapter(gpu).unwrap();
        let on_cpu = gpu.profile() == KernelProfile::Cpu;
        assert_eq!(store_name(&small), if on_cpu { "texels" } else { "pages" });
        // One texel row wider than the device allows: the pages stay.
        let wide = gpu.report.max_texture_side / 16 + 1;
        let too_wide = upload_features(gpu, &vec![0.5; wide as usize * 64], 1, wide, 1)
            .unwrap()
            .for_adapter(gpu)
            .unwrap();
        assert_eq!(store_name(&too_wide), "pages");
    }

    #[test]
    fn global_volume_matches_the_reference() {
        let gpu = test_scenes::gpu();
        let kernel = MultiViewCost::new(gpu).unwrap();
        for views in [2usize, 3, 8] {
            let (cams, features) = scene(views, 66, 50);
            let range = DepthRange::new(0.5, 20.0).unwrap();
            let expected = reference::global_cost_volume(&features, &cams, &range, 9).unwrap();
            let cameras = upload_cameras(gpu, &cams).unwrap();
            for gpu_features in both_stores(gpu, &features, views) {
                let costs = gpu.zeros("global", 4 * expected.grid.cell_count() as u64).unwrap();
                run(gpu, |pass| kernel.global(gpu, pass, &expected.grid, &gpu_features, &cameras, &costs));
                let got = gpu.read::<f32>(&costs).unwrap();
                assert_samples_close(
                    &format!("global volume, {views} views, {}", store_name(&gpu_features)),
                    &got,
                    &expected.values,
                    COST_TOLERANCE,
                );
            }
        }
    }

    #[test]
    fn sequence_to_one_volumes_match_the_reference() {
        let gpu = test_scenes::gpu();
        let kernel = MultiViewCost::new(gpu).unwrap();
        for views in [2usize, 3] {
            let (cams, features) = scene(views, 74, 46);
            let range = DepthRange::new(0.5, 20.0).unwrap();
            let t = 7;
            let depths: Vec<f32> = range.hypotheses(t).iter().map(|d| *d as f32).collect();
            let (w, h) = (features.width, features.height);
            let expected = reference::sequence_to_one_volumes(&features, &cams, &range, t, w, h);
            let cameras = upload_cameras(gpu, &cams).unwrap();
            let depth_gpu = gpu.upload("depths", &depths).unwrap();
            for gpu_features in both_stores(gpu, &features, views) {
                let costs = gpu.zeros("seq2one", 4 * expected.len() as u64).unwrap();
                // Two chunks of views, as when the volumes exceed one binding.
                let split = (views / 2) as u32;
                let per_view = t * (w * h) as usize;
                let first = gpu.zeros("seq2one a", 4 * (split as usize * per_view) as u64).unwrap();
                run(gpu, |pass| {
                    kernel.sequence_to_one(
                        gpu,
                        pass,
                        0..split,
                        (w, h),
                        t as u32,
                        &gpu_features,
                        &cameras,
                        &depth_gpu,
                        &first,
                    );
                    let rest = split..views as u32;
                    kernel.sequence_to_one(
                        gpu,
                        pass,
                        rest,
                        (w, h),
                        t as u32,
                        &gpu_features,
                        &cameras,
                        &depth_gpu,
                        &costs,
                    );
                });
                let mut got = gpu.read::<f32>(&first).unwrap();
                got.extend(&gpu.read::<f32>(&costs).unwrap()[..(views - split as usize) * per_view]);
                let what = format!("sequence-to-one, {views} views, {}", store_name(&gpu_features));
                assert_samples_close(&what, &got, &expected, COST_TOLERANCE);
            }
        }
    }

    #[test]
    fn sweeps_around_a_prior_match_the_reference() {
        let gpu = test_scenes::gpu();
        let kernel = MultiViewCost::new(gpu).unwrap();
        let views = 3;
        let (cams, features) = scene(views, 66, 42);
        let (w, h) = (33u32, 21u32);
        let prior: Vec<f32> = (0..views * (w * h) as usize)
            .map(|i| if i % 9 == 0 { 0.0 } else { 2.0 + (i % 37) as f32 * 0.2 })
            .collect();
        let (t, step) = (8usize, 0.02f32);
        let images = test_scenes::textured_images(views, 66, 42, 11);
        let grey = grey_images(&images, views, 66, 42);
        let grey_gpu = gpu.upload("grey", &grey).unwrap();
        let cameras = upload_cameras(gpu, &cams).unwrap();
        let prior_gpu = gpu.upload("prior", &prior).unwrap();
        let stores = both_stores(gpu, &features, views);
        for (exact, gpu_features) in [(false, &stores[0]), (false, &stores[1]), (true, &stores[0])] {
            let matching = if exact {
                reference::Matching::ExactBlocks { grey: &grey }
            } else {
                reference::Matching::Interpolated(&features)
            };
            let expected = reference::sweep_volumes(matching, &cams, &prior, t, step as f64, w, h);
            let costs = gpu.zeros("sweep", 4 * expected.len() as u64).unwrap();
            let grey_binding = exact.then_some(&grey_gpu);
            run(gpu, |pass| {
                let all = 0..views as u32;
                let f = gpu_features;
                kernel.refine(
                    gpu,
                    pass,
                    all,
                    (w, h),
                    t as u32,
                    step,
                    f,
                    grey_binding,
                    &cameras,
                    &prior_gpu,
                    &costs,
                )
            });
            let what = if exact {
                "sweep, exact blocks".to_string()
            } else {
                format!("sweep, interpolated from {}", store_name(gpu_features))
            };
            assert_samples_close(&what, &gpu.read::<f32>(&costs).unwrap(), &expected, COST_TOLERANCE);
        }
    }

    #[test]
    fn views_that_share_nothing_give_zero_cost() {
        let gpu = test_scenes::gpu();
        let kernel = MultiViewCost::new(gpu).unwrap();
        let cams = test_scenes::opposed_cameras(40, 32);
        let images = test_scenes::textured_images(2, 40, 32, 3);
        let features = ncc_features(&images, 2, 40, 32, 4);
        let range = DepthRange::new(0.5, 20.0).unwrap();
        let frustum = FrustumBox::from_samples(&cams, &range, 5, 4).unwrap();
        let grid = GlobalGrid::new(frustum, &cams[0], 5);
        let gpu_features = upload_features(gpu, &features.data, 2, 10, 8).unwrap();
        let cameras = upload_cameras(gpu, &cams).unwrap();
        let costs = gpu.zeros("global", 4 * grid.cell_count() as u64).unwrap();
        run(gpu, |pass| kernel.global(gpu, pass, &grid, &gpu_features, &cameras, &costs));
        assert!(gpu.read::<f32>(&costs).unwrap().iter().all(|c| *c == 0.0), "no cell is seen by two views");
    }

    #[test]
    fn features_split_over_pages_give_the_same_costs_as_pages_and_as_texels() {
        let gpu = test_scenes::gpu();
        let kernel = MultiViewCost::new(gpu).unwrap();
        let (cams, features) = scene(8, 48, 40);
        let range = DepthRange::new(0.5, 20.0).unwrap();
        let expected = reference::global_cost_volume(&features, &cams, &range, 5).unwrap();
        // Pages of 3, 3 and 2 views, as when the feature maps exceed one binding.
        let per_view = features.data.len() / 8;
        let pages = features
            .data
            .chunks(per_view * 3)
            .map(|c| gpu.upload("page", c))
            .collect::<Result<Vec<_>, _>>()
            .unwrap();
        let paged =
            GpuFeatures::paged(PagedTensor { pages, items_per_page: 3 }, 8, features.width, features.height);
        let cameras = upload_cameras(gpu, &cams).unwrap();
        let costs = |f: &GpuFeatures| {
            let out = gpu.zeros("global", 4 * expected.grid.cell_count() as u64).unwrap();
            run(gpu, |pass| kernel.global(gpu, pass, &expected.grid, f, &cameras, &out));
            gpu.read::<f32>(&out).unwrap()
        };
        assert_samples_close("paged features", &costs(&paged), &expected.values, COST_TOLERANCE);
        // The three pages copied into one texel array, each at its views' layers.
        let texels = paged.into_texels(gpu).unwrap();
        assert_eq!(store_name(&texels), "texels");
        assert_samples_close("texels from pages", &costs(&texels), &expected.values, COST_TOLERANCE);
    }
}

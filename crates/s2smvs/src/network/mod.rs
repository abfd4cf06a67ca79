//! The S2S-MVS network (MODEL.md §5) on the GPU, composed from the kernels of
//! `s2smvs_kernels::network` and the global cost volume of [`crate::cost_volume`].
//!
//! Weights are uploaded (and convolution weights packed) once, one struct per block of
//! the host model (`s2smvs_network`), each built from its host struct (whose names label
//! its buffers) and with a forward that reads like the math and records into a
//! [`Context`]. The modules follow MODEL.md §5: [`encoder`], [`matcher`]
//! (§3's features), [`tokens`] (ray and cost tokens), [`trunk`], [`head`], [`outputs`],
//! on the [`layers`] and [`block`] they share. Data flow of [`NetworkGpu::forward`]
//! (V views of H x W, patch grid h x w, N = h·w): images → normalise → encoder tokens
//! `[V, N, C]`; normalised images → matcher `[V, 64, H/4, W/4]` → L2-normalised
//! pixel-major features → global cost volume → per-view volumes `[V, T, 2h, 2w]`; ray map
//! → ray tokens; volumes → cost tokens; trunk (K steps of frame and global outputs
//! `[V, N, C]` each) → DPT head (on their concatenations) `[V, 5, H, W]` → per-pixel
//! outputs.
//!
//! **Storage-binding limits.** Every tensor must fit one storage binding (128 MiB on
//! lavapipe); memory grows linearly with the views (no `(V·N)²` buffer: attention never
//! stores its scores). Where a whole activation would not fit, the layer runs over
//! chunks (`Gpu::chunks`): per-token layers over chunks of rows whose intermediates fit
//! (the MLP's hidden `[V·N, 4C]`, the merges' concatenation `[V·N, 2C]`), reading and
//! writing row ranges of their whole input and output; attention over q, k and v kept
//! as three tensors (the fused qkv `[V·N, 3C]` does not fit at 16 base-size views, each
//! third does); the per-view convolution stages (matcher, head) over chunks of views,
//! one submission each so that a chunk's activations are freed once it has run (the
//! head one view at a time, [`head::HEAD_CHUNK_VIEWS`]). What still does not fit (a
//! whole per-view input, or one view's largest activation) is refused by name with
//! `GpuError::TensorTooLarge`.

pub mod block;
pub mod encoder;
pub mod head;
pub mod layers;
pub mod matcher;
pub mod outputs;
pub mod tokens;
pub mod trunk;

pub use block::{Attend, Attention, Block};
pub use encoder::Encoder;
pub use head::{FusionBlock, Head, ResidualConvUnit, Resize};
pub use layers::{
    Context, Conv, ConvFusion, ConvTranspose, LayerNorm, Linear, Maps, Mlp, PatchEmbed, Tokens,
};
pub use matcher::{BasicBlock, Matcher};
pub use outputs::{HostNetworkMaps, NetworkMaps};
pub use s2smvs_runtime::stage_totals;
pub use tokens::TokenMerge;
pub use trunk::{Step, Trunk};

use crate::cost_volume::{CostVolume, FeaturePages, GlobalStages};
use crate::EngineError;
use head::HEAD_CHUNK_VIEWS;
use layers::longest;
use s2smvs_geometry::{scene_scale, Camera, DepthRange, GeometryError};
use s2smvs_kernels::network::attention::Attention as FusedAttention;
use s2smvs_kernels::network::convolution::{Convolution, ImageShape};
use s2smvs_kernels::network::elementwise::Elementwise;
use s2smvs_kernels::network::layout::Layout;
use s2smvs_kernels::network::matmul::Matmul;
use s2smvs_kernels::network::normalization::Normalization;
use s2smvs_kernels::network::pooling::Pooling;
use s2smvs_kernels::network::resample::Resample;
use s2smvs_kernels::ray_map::{upload_cameras, RayMap, RayMapParams};
use s2smvs_network::{Config, Model, HEAD_OUT_CHANNELS, MATCHER_CHANNELS};
use s2smvs_runtime::{Gpu, Schedule, Tensor};

/// Every kernel family the network uses, compiled once per device.
pub struct Kernels {
    pub conv: Convolution,
    pub pool: Pooling,
    pub resample: Resample,
    pub layout: Layout,
    pub matmul: Matmul,
    rays: RayMap,
    volume: CostVolume,
    pub norm: Normalization,
    pub elementwise: Elementwise,
    /// Fused attention specialised for the model's head size.
    pub attention: FusedAttention,
}

impl Kernels {
    pub fn new(gpu: &Gpu, head_dim: u32) -> Result<Kernels, EngineError> {
        Ok(Kernels {
            attention: FusedAttention::new(gpu, head_dim)?,
            conv: Convolution::new(gpu)?,
            pool: Pooling::new(gpu)?,
            resample: Resample::new(gpu)?,
            layout: Layout::new(gpu)?,
            matmul: Matmul::new(gpu)?,
            rays: RayMap::new(gpu)?,
            volume: CostVolume::new(gpu)?,
            norm: Normalization::new(gpu)?,
            elementwise: Elementwise::new(gpu)?,
        })
    }
}

/// The network schedule's name for every submission of its global cost volume.
const COST_VOLUME: &str = "cost volume";

/// The whole network's weights on the GPU.
pub struct NetworkGpu {
    pub kernels: Kernels,
    pub config: Config,
    pub encoder: Encoder,
    pub matcher: Matcher,
    /// `ray_embed` and `ray_merge` (MODEL.md §5.2).
    pub ray: TokenMerge,
    /// `cost_embed` and `cost_merge` (§5.3).
    pub cost: TokenMerge,
    pub trunk: Trunk,
    pub head: Head,
}

/// Images and cameras of one forward pass, uploaded.
pub struct Inputs {
    pub views: u32,
    pub height: u32,
    pub width: u32,
    /// Normalised images `[V, 3, H, W]`.
    pub normalised: Maps,
    pub cameras: Tensor,
    pub host_cameras: Vec<Camera>,
}

impl NetworkGpu {
    /// Uploads (and packs) every weight of `model` once.
    pub fn new(gpu: &Gpu, model: &Model) -> Result<NetworkGpu, EngineError> {
        let kernels = Kernels::new(gpu, model.config.head_dim() as u32)?;
        let mut schedule = Schedule::new(gpu, false);
        let (encoder, matcher, ray, cost, trunk, head) =
            crate::stage(&mut schedule, "upload weights", |pass| {
                let cx = &mut Context { gpu, kernels: &kernels, pass };
                let m = model;
                Ok((
                    Encoder::new(cx, &m.encoder)?,
                    Matcher::new(cx, &m.matcher)?,
                    TokenMerge::new(cx, &m.ray_embed, &m.ray_merge)?,
                    TokenMerge::new(cx, &m.cost_embed, &m.cost_merge)?,
                    Trunk::new(cx, &m.trunk)?,
                    Head::new(cx, &m.head)?,
                ))
            })?;
        gpu.wait()?;
        Ok(NetworkGpu { config: model.config.clone(), encoder, matcher, ray, cost, trunk, head, kernels })
    }

    /// Records stage `name` of `schedule` through `record`, with this network's kernels.
    fn stage<R>(
        &self,
        schedule: &mut Schedule<'_>,
        name: &str,
        record: impl FnOnce(&mut Context<'_, '_>) -> Result<R, EngineError>,
    ) -> Result<R, EngineError> {
        let gpu = schedule.gpu();
        crate::stage(schedule, name, |pass| record(&mut Context { gpu, kernels: &self.kernels, pass }))
    }

    /// Checks sizes (MODEL.md §0) and uploads images `[V, 3, H, W]` in [0, 1] (normalised on
    /// the GPU) and cameras (rebased on view 0, at processing size).
    pub fn inputs(
        &self,
        schedule: &mut Schedule<'_>,
        images: &[f32],
        cameras: &[Camera],
    ) -> Result<Inputs, EngineError> {
        let gpu = schedule.gpu();
        let first = cameras.first().ok_or_else(|| EngineError::Input("no views".into()))?;
        let (w, h) = (first.width, first.height);
        for (i, c) in cameras.iter().enumerate() {
            c.validate(i)?;
            if (c.width, c.height) != (w, h) {
                return Err(EngineError::Input(format!(
                    "view {i} is {}x{}, view 0 is {w}x{h}",
                    c.width, c.height
                )));
            }
        }
        let multiple = 2 * self.config.patch as u32;
        if h % multiple != 0 || w % multiple != 0 || h % 4 != 0 || w % 4 != 0 {
            return Err(EngineError::Input(format!(
                "processing size {w}x{h}: the network needs multiples of {multiple} in both sides"
            )));
        }
        let v = cameras.len() as u32;
        if images.len() != 3 * (v * w * h) as usize {
            return Err(EngineError::Input(format!(
                "{} image values for {v} views of 3x{h}x{w}",
                images.len()
            )));
        }
        let raw = gpu.upload("images", images)?;
        let normalised = Maps::output(gpu, "normalised images", v, 3, h, w)?;
        self.stage(schedule, "inputs", |cx| {
            cx.kernels.layout.normalise_images(gpu, cx.pass, &raw, normalised.shape(), &normalised.tensor);
            Ok(())
        })?;
        Ok(Inputs {
            views: v,
            height: h,
            width: w,
            normalised,
            cameras: upload_cameras(gpu, cameras)?,
            host_cameras: cameras.to_vec(),
        })
    }

    /// Patch grid `(h, w)` = `(H/14, W/14)`.
    pub fn grid(&self, inputs: &Inputs) -> (u32, u32) {
        let p = self.config.patch as u32;
        (inputs.height / p, inputs.width / p)
    }

    /// Encoder embedding (before the blocks): `[V, 1 + N, C]`.
    pub fn encoder_embedding(
        &self,
        schedule: &mut Schedule<'_>,
        inputs: &Inputs,
    ) -> Result<Tokens, EngineError> {
        self.stage(schedule, "encoder", |cx| self.encoder.embed(cx, &inputs.normalised))
    }

    /// The encoder `[V, N, C]`: the embedding, then one submission per block (a stage's
    /// intermediates stay allocated until it has run), then the final norm.
    pub fn encoder(&self, schedule: &mut Schedule<'_>, inputs: &Inputs) -> Result<Tokens, EngineError> {
        let x = self.encoder_embedding(schedule, inputs)?;
        for i in 0..self.encoder.blocks.len() {
            self.stage(schedule, "encoder", |cx| self.encoder.block(cx, i, &x))?;
        }
        self.stage(schedule, "encoder", |cx| self.encoder.finish(cx, &x))
    }

    /// Matcher features `[V, 64, H/4, W/4]`, a chunk of views per submission (the stem's
    /// `[V, 64, H/2, W/2]` exceeds a binding from 7 base-size views).
    pub fn matcher(&self, schedule: &mut Schedule<'_>, inputs: &Inputs) -> Result<Maps, EngineError> {
        let gpu = schedule.gpu();
        let (v, h, w) = (inputs.views, inputs.height, inputs.width);
        let (fh, fw) = self.matcher.out_size(h, w);
        let features = Maps::output(gpu, "matcher features", v, MATCHER_CHANNELS as u32, fh, fw)?;
        let view_bytes = 4 * self.matcher.view_elements(h, w);
        for views in gpu.chunks("matcher activation of one view", v, view_bytes)? {
            self.stage(schedule, "matcher", |cx| {
                let first = views.start;
                let images = inputs.normalised.views(cx, views)?;
                let part = self.matcher.forward(cx, &images)?;
                features.set_views(cx, first, &part);
                Ok(())
            })?;
        }
        Ok(features)
    }

    /// Per-view cost volumes `[V, T, 2H/14, 2W/14]` from the matcher's raw features
    /// (MODEL.md §3, network mode): L2-normalised pixel-major features in pages, the
    /// frustum box, the global volume, per-view sampling.
    pub fn cost_volumes(
        &self,
        schedule: &mut Schedule<'_>,
        inputs: &Inputs,
        features: &Maps,
        range: &DepthRange,
    ) -> Result<Maps, EngineError> {
        let gpu = schedule.gpu();
        let t = self.config.hypotheses as u32;
        let (v, fw, fh, c) = (inputs.views, features.width, features.height, features.channels);
        assert_eq!(c as usize, MATCHER_CHANNELS);
        let pages = FeaturePages::new(gpu, "matching features", v, fw, fh)?;
        self.stage(schedule, COST_VOLUME, |cx| {
            for (views, page) in pages.views.iter().zip(&pages.tensors) {
                let shape = ImageShape { batch: views.len() as u32, height: fh, width: fw };
                let source = &features.tensor;
                cx.kernels.layout.normalise_features(gpu, cx.pass, source, views.start, shape, c, page);
            }
            Ok(())
        })?;
        let pages = pages.into_features(gpu)?;
        let depths = CostVolume::depths(gpu, range, t)?;
        let volume = &self.kernels.volume;
        let stages = GlobalStages { frustum: COST_VOLUME, costs: COST_VOLUME };
        let cameras = &inputs.cameras;
        let global =
            volume.global(schedule, stages, &pages, cameras, &inputs.host_cameras[0], range, &depths, t)?;
        let p = self.config.patch as u32;
        let (hc, wc) = (2 * inputs.height / p, 2 * inputs.width / p);
        let volumes = Maps::output(gpu, "per-view cost volumes", v, t, hc, wc)?;
        self.stage(schedule, COST_VOLUME, |cx| {
            volume.view_volumes(gpu, cx.pass, &global, cameras, &depths, 0..v, (wc, hc), &volumes.tensor);
            Ok(())
        })?;
        Ok(volumes)
    }

    /// Ray map `[V, 6, H, W]` (origins divided by the scene scale, MODEL.md §2).
    pub fn ray_map(&self, schedule: &mut Schedule<'_>, inputs: &Inputs) -> Result<Maps, EngineError> {
        let gpu = schedule.gpu();
        // As the reference: no baseline (pure rotation with a user range) gives s = 1.
        let scale = match scene_scale(&inputs.host_cameras) {
            Ok(s) => s,
            Err(GeometryError::NoBaseline { .. }) => 1.0,
            Err(e) => return Err(e.into()),
        };
        let rays = Maps::output(gpu, "ray map", inputs.views, 6, inputs.height, inputs.width)?;
        let p = RayMapParams {
            width: inputs.width,
            height: inputs.height,
            views: inputs.views,
            inverse_scale: (1.0 / scale) as f32,
        };
        self.stage(schedule, "ray map", |cx| {
            cx.kernels.rays.rays(gpu, cx.pass, &p, &inputs.cameras, &rays.tensor);
            Ok(())
        })?;
        Ok(rays)
    }

    /// `ray_merge(concat(encoder tokens, ray_embed(rays)))`: `[V, N, C]`.
    pub fn ray_tokens(
        &self,
        schedule: &mut Schedule<'_>,
        encoder_tokens: &Tokens,
        rays: &Maps,
    ) -> Result<Tokens, EngineError> {
        self.stage(schedule, "ray tokens", |cx| self.ray.forward(cx, encoder_tokens, rays))
    }

    /// `cost_merge(concat(ray tokens, cost_embed(volumes)))`: `[V, N, C]`, the trunk's input.
    pub fn cost_tokens(
        &self,
        schedule: &mut Schedule<'_>,
        ray_tokens: &Tokens,
        volumes: &Maps,
    ) -> Result<Tokens, EngineError> {
        self.stage(schedule, "cost tokens", |cx| self.cost.forward(cx, ray_tokens, volumes))
    }

    /// The trunk's K steps from the cost tokens, one submission per step.
    pub fn trunk(
        &self,
        schedule: &mut Schedule<'_>,
        inputs: &Inputs,
        tokens: &Tokens,
    ) -> Result<Vec<Step>, EngineError> {
        let gpu = schedule.gpu();
        let grid = self.grid(inputs);
        // Every step's outputs stay live until the head, so they are made before the
        // first step. Made step by step, each pushed the live set past the peak while
        // the blocks' intermediates were kept, and the scratch pool, which frees what
        // it keeps rather than raise the peak, gave up the MLP's buffers for them: every
        // block allocated (and wgpu zeroed) its MLP buffers afresh.
        let steps =
            (0..self.trunk.steps).map(|_| Step::output(gpu, tokens)).collect::<Result<Vec<_>, _>>()?;
        for (i, step) in steps.iter().enumerate() {
            let x = if i == 0 { tokens } else { &steps[i - 1].global };
            self.stage(schedule, "trunk", |cx| self.trunk.step(cx, x, grid, step))?;
        }
        Ok(steps)
    }

    /// The head on the trunk's steps: `[V, 5, H, W]`, a chunk of views per submission
    /// (its finest maps, `[V, 128, H/3.5, W/3.5]` at base, exceed a binding from 11 views).
    pub fn head(
        &self,
        schedule: &mut Schedule<'_>,
        inputs: &Inputs,
        steps: &[Step],
    ) -> Result<Maps, EngineError> {
        let gpu = schedule.gpu();
        let grid = self.grid(inputs);
        let (v, h, w) = (inputs.views, inputs.height, inputs.width);
        let out = Maps::output(gpu, "head output", v, HEAD_OUT_CHANNELS as u32, h, w)?;
        let view_bytes = 4 * self.head.view_elements(grid, h, w);
        let per_binding = gpu.chunks("head activation of one view", v, view_bytes)?;
        let chunk = longest(&per_binding).min(HEAD_CHUNK_VIEWS) as usize;
        for first in (0..v).step_by(chunk) {
            let views = first..(first + chunk as u32).min(v);
            self.stage(schedule, "head", |cx| {
                let part = self.head.forward(cx, steps, views, grid, (h, w))?;
                out.set_views(cx, first, &part);
                Ok(())
            })?;
        }
        Ok(out)
    }

    /// The head from its four inputs after the head's LayerNorm: `[V, 5, H, W]`.
    pub fn head_normed(
        &self,
        schedule: &mut Schedule<'_>,
        inputs: &Inputs,
        normed: [&Tokens; 4],
    ) -> Result<Maps, EngineError> {
        let grid = self.grid(inputs);
        let size = (inputs.height, inputs.width);
        self.stage(schedule, "head", |cx| self.head.forward_normed(cx, normed, grid, size))
    }

    /// Per-pixel outputs from the head's channels (MODEL.md §5.6).
    pub fn outputs(
        &self,
        schedule: &mut Schedule<'_>,
        inputs: &Inputs,
        head_output: &Maps,
        range: &DepthRange,
    ) -> Result<NetworkMaps, EngineError> {
        self.stage(schedule, "outputs", |cx| NetworkMaps::new(cx, head_output, &inputs.cameras, range))
    }

    /// The whole forward pass: images `[V, 3, H, W]` in [0, 1], cameras rebased on view 0
    /// at processing size, the hypotheses' depth range. Stages (timed when `timed`):
    /// inputs, encoder, matcher, cost volume, ray map, ray tokens, cost tokens, trunk,
    /// head, outputs (several submissions share a name where a stage is split).
    pub fn forward(
        &self,
        gpu: &Gpu,
        images: &[f32],
        cameras: &[Camera],
        range: &DepthRange,
        timed: bool,
    ) -> Result<NetworkMaps, EngineError> {
        let mut schedule = Schedule::new(gpu, timed);
        let inputs = self.inputs(&mut schedule, images, cameras)?;
        let encoder_tokens = self.encoder(&mut schedule, &inputs)?;
        let features = self.matcher(&mut schedule, &inputs)?;
        let volumes = self.cost_volumes(&mut schedule, &inputs, &features, range)?;
        let rays = self.ray_map(&mut schedule, &inputs)?;
        let ray_tokens = self.ray_tokens(&mut schedule, &encoder_tokens, &rays)?;
        let cost_tokens = self.cost_tokens(&mut schedule, &ray_tokens, &volumes)?;
        let steps = self.trunk(&mut schedule, &inputs, &cost_tokens)?;
        let head = self.head(&mut schedule, &inputs, &steps)?;
        let mut maps = self.outputs(&mut schedule, &inputs, &head, range)?;
        gpu.wait()?;
        maps.stages = std::mem::take(&mut schedule.stages);
        Ok(maps)
    }
}

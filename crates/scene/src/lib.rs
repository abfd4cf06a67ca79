//! Deterministic synthetic multi-view scenes with exact ground truth, for tests, the
//! `s2smvs demo` command, evaluation and training data.
//!
//! The demo's scene ([`Family::Demo`], [`SceneSpec::default_demo`]) is a room corner
//! (floor, back wall, left wall) with boxes, some turned about the vertical, and
//! spheres standing on the floor, ray-cast analytically. Surfaces carry
//! a procedural texture defined on 3D surface points (multi-scale colour value noise,
//! stripes and spots: texture at every scale from about 2 to 50 pixels at the default
//! size) under view-independent Lambertian lighting, so photo-consistency holds exactly.
//! View 0 looks at the scene centre from 5 units away; the other views stand on an
//! ellipse around it at baselines of 6-12% of that distance and look at the same point,
//! each with a slight roll.
//!
//! The generated families ([`Family::GENERATED`], `family.rs`) each differ from it in
//! one thing that makes multi-view stereo hard: the camera rig (orbit, forward motion,
//! sideways, mixed, very narrow and very wide baselines, views looking at different
//! parts of the scene), occlusion, texture (weak, repetitive), depth extent or exposure
//! changes between views; their seed draws layout, cameras, lens and materials afresh,
//! their images carry sensor noise, and their sparse points are made as COLMAP makes
//! them (well-textured keypoints matched in the views that see them). Seeds are split
//! into tune and held-out ones in [`split`].
//!
//! Every view gets an anti-aliased 8-bit sRGB image (4 rotated-grid samples), ground-truth
//! depth (camera-frame z at pixel centres, 0 where no surface) and, for the scene, a
//! sparse cloud of surface points with the views that see them. [`write_scene`] stores
//! it all as PNGs, `.npy` depth maps and a COLMAP text model. Everything follows the
//! conventions of `s2smvs_geometry` (MODEL.md §0) and is a pure function of the
//! [`SceneSpec`]: the same spec gives the same bytes whatever the thread count.

mod colmap;
mod family;
mod material;
mod noise;
mod render;
mod rig;
pub mod split;
mod world;

pub use colmap::{write_model, write_scene, WriteError};
pub use family::Family;
pub use split::Split;

use glam::DVec3;
use s2smvs_geometry::Camera;

/// What to render.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct SceneSpec {
    pub family: Family,
    /// Number of views, at least 1.
    pub views: usize,
    pub width: u32,
    pub height: u32,
    /// For the demo's family: texture, colours and small jitter of the objects (the
    /// layout and the cameras are the same for every seed). For the generated ones:
    /// everything. Its split is [`Split::of`] it.
    pub seed: u64,
}

impl SceneSpec {
    /// The scene `s2smvs demo` reconstructs: 8 views of 644x476 pixels, seed 1.
    pub fn default_demo() -> Self {
        SceneSpec::demo(8, 644, 476, 1)
    }

    /// The demo's room with `views` views of `width x height`, seed `seed`.
    pub const fn demo(views: usize, width: u32, height: u32, seed: u64) -> Self {
        SceneSpec { family: Family::Demo, views, width, height, seed }
    }
}

#[derive(Debug, Clone)]
pub struct SyntheticView {
    /// Image file name, `view_000.png` for view 0.
    pub name: String,
    pub camera: Camera,
    pub image: image::RgbImage,
    /// Ground-truth depth (camera-frame z) at pixel centres, row-major `[H * W]`; 0 where
    /// the pixel centre's ray hits nothing.
    pub depth: Vec<f32>,
}

#[derive(Debug, Clone)]
pub struct SyntheticScene {
    /// What it was rendered from.
    pub spec: SceneSpec,
    pub views: Vec<SyntheticView>,
    /// Sparse surface points: position, colour and the indices of the views that see it
    /// (in front of the camera, inside the image, unoccluded), at least two each,
    /// ascending. Clear it for a model without sparse points (a calibrated rig's).
    pub points: Vec<(DVec3, [u8; 3], Vec<usize>)>,
}

/// Renders the scene `spec` describes, spreading rows over the available cores.
///
/// # Panics
/// If `spec` has no views or a zero image size.
pub fn render(spec: &SceneSpec) -> SyntheticScene {
    assert!(spec.views >= 1 && spec.width > 0 && spec.height > 0, "degenerate scene spec {spec:?}");
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let key = noise::seed_key(spec.seed);
    let view = |i: usize, camera: &Camera, (rgb, depth): (Vec<u8>, Vec<f32>)| {
        let image = image::RgbImage::from_raw(spec.width, spec.height, rgb)
            .expect("render_view returns width * height * 3 bytes");
        SyntheticView { name: format!("view_{i:03}.png"), camera: *camera, image, depth }
    };
    if spec.family == Family::Demo {
        let world = world::World::build(key);
        let cameras = rig::cameras(spec.views, spec.width, spec.height);
        let views = cameras
            .iter()
            .enumerate()
            .map(|(i, camera)| {
                view(i, camera, render::render_view(&world, camera, &render::Exposure::NONE, threads))
            })
            .collect();
        let points =
            render::sparse_points(&world, &cameras, key, render::SPARSE_SAMPLES.div_ceil(cameras.len()));
        return SyntheticScene { spec: *spec, views, points };
    }

    let key = noise::derive(key, 100 + spec.family.index());
    let mut draw = noise::Stream::new(noise::derive(key, 1));
    let recipe = spec.family.recipe(&mut draw);
    let (mut world, stage) = world::World::generate(recipe.layout, recipe.textures, key);
    let cameras = rig::rig_cameras(
        recipe.rig,
        &stage,
        spec.views,
        recipe.focal_per_width,
        spec.width,
        spec.height,
        &mut draw,
    );
    let centres: Vec<DVec3> = cameras.iter().map(Camera::centre).collect();
    world.clear_around(&centres, CAMERA_CLEARANCE);
    let views: Vec<SyntheticView> = cameras
        .iter()
        .enumerate()
        .map(|(i, camera)| {
            let exposure = recipe.exposure(i, &mut draw);
            view(i, camera, render::render_view(&world, camera, &exposure, threads))
        })
        .collect();
    let (w, h) = (spec.width as usize, spec.height as usize);
    let scores: Vec<Vec<f32>> = views.iter().map(|v| render::corner_scores(v.image.as_raw(), w, h)).collect();
    let images: Vec<&[u8]> = views.iter().map(|v| v.image.as_raw().as_slice()).collect();
    let points = render::detected_points(&world, &cameras, &images, &scores);
    SyntheticScene { spec: *spec, views, points }
}

/// The demo's room (seed `spec.seed`; `spec.family` is not used) seen from `spec.views`
/// cameras along a long sideways path (each view overlaps about ten neighbours and none
/// of the far ones), for runs whose size should not matter: the sparse cloud has points
/// under every view, so every chunk gets its range from them.
///
/// # Panics
/// As [`render`].
pub fn render_along_path(spec: &SceneSpec) -> SyntheticScene {
    assert!(spec.views >= 1 && spec.width > 0 && spec.height > 0, "degenerate scene spec {spec:?}");
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let key = noise::seed_key(spec.seed);
    let world = world::World::build(key);
    let cameras = rig::path_cameras(spec.views, spec.width, spec.height);
    let views = cameras
        .iter()
        .enumerate()
        .map(|(i, camera)| {
            let (rgb, depth) = render::render_view(&world, camera, &render::Exposure::NONE, threads);
            let image = image::RgbImage::from_raw(spec.width, spec.height, rgb)
                .expect("render_view returns width * height * 3 bytes");
            SyntheticView { name: format!("view_{i:03}.png"), camera: *camera, image, depth }
        })
        .collect();
    let points = render::sparse_points(&world, &cameras, key, render::PATH_SPARSE_SAMPLES_PER_VIEW);
    SyntheticScene { spec: *spec, views, points }
}

/// Generated surfaces closer than this to a camera centre are removed (scene units;
/// the working distances are 4-11).
const CAMERA_CLEARANCE: f64 = 0.3;

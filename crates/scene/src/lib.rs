//! Deterministic synthetic multi-view scenes with exact ground truth, for tests, the
//! `s2smvs demo` command and evaluation.
//!
//! A scene is a room corner (floor, back wall, left wall) with boxes, some turned about
//! the vertical, and spheres standing on the floor, ray-cast analytically. Surfaces carry
//! a procedural texture defined on 3D surface points (multi-scale colour value noise,
//! stripes and spots: texture at every scale from about 2 to 50 pixels at the default
//! size) under view-independent Lambertian lighting, so photo-consistency holds exactly.
//! View 0 looks at the scene centre from 5 units away; the other views stand on an
//! ellipse around it at baselines of 6-12% of that distance and look at the same point,
//! each with a slight roll.
//!
//! Every view gets an anti-aliased 8-bit sRGB image (4 rotated-grid samples), ground-truth
//! depth (camera-frame z at pixel centres, 0 where no surface) and, for the scene, a
//! sparse cloud of surface points with the views that see them. [`write_scene`] stores
//! it all as PNGs, `.npy` depth maps and a COLMAP text model. Everything follows the
//! conventions of `s2smvs_geometry` (MODEL.md §0) and is a pure function of the
//! [`SceneSpec`]: the same spec gives the same bytes whatever the thread count.

mod colmap;
mod material;
mod noise;
mod render;
mod rig;
mod world;

pub use colmap::{write_scene, WriteError};

use glam::DVec3;
use s2smvs_geometry::Camera;

/// What to render.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct SceneSpec {
    /// Number of views, at least 1.
    pub views: usize,
    pub width: u32,
    pub height: u32,
    /// Chooses texture, colours and small jitter of the objects; the layout and the
    /// cameras are the same for every seed.
    pub seed: u64,
}

impl SceneSpec {
    /// The scene `s2smvs demo` reconstructs: 8 views of 644x476 pixels, seed 1.
    pub fn default_demo() -> Self {
        SceneSpec { views: 8, width: 644, height: 476, seed: 1 }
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
    pub views: Vec<SyntheticView>,
    /// Sparse surface points: position, colour and the indices of the views that see it
    /// (in front of the camera, inside the image, unoccluded), at least two each.
    pub points: Vec<(DVec3, [u8; 3], Vec<usize>)>,
}

/// Renders the scene `spec` describes, spreading rows over the available cores.
///
/// # Panics
/// If `spec` has no views or a zero image size.
pub fn render(spec: &SceneSpec) -> SyntheticScene {
    assert!(spec.views >= 1 && spec.width > 0 && spec.height > 0, "degenerate scene spec {spec:?}");
    let key = noise::seed_key(spec.seed);
    let world = world::World::build(key);
    let cameras = rig::cameras(spec.views, spec.width, spec.height);
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let views = cameras
        .iter()
        .enumerate()
        .map(|(i, camera)| {
            let (rgb, depth) = render::render_view(&world, camera, threads);
            let image = image::RgbImage::from_raw(spec.width, spec.height, rgb)
                .expect("render_view returns width * height * 3 bytes");
            SyntheticView { name: format!("view_{i:03}.png"), camera: *camera, image, depth }
        })
        .collect();
    let points = render::sparse_points(&world, &cameras, key);
    SyntheticScene { views, points }
}

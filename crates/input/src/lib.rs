//! Reads what users give the reconstruction tool: the cameras and poses of their
//! photos and the photos themselves.
//!
//! Cameras come from a COLMAP sparse model ([`read_colmap`], binary or text), or from a
//! small JSON file for cameras calibrated elsewhere ([`read_camera_json`]). Either way
//! the result is an [`InputScene`]: one [`InputView`] per image with its pinhole camera
//! at the image's native size (world-to-camera `x_cam = R X + t`, pixel centres at
//! +0.5: MODEL.md §0), and the sparse points with the views that observe them.
//! Cameras with lens distortion are refused: the engine's geometry is pinhole only, so
//! distorted photos must be undistorted first (COLMAP's `image_undistorter`).
//!
//! Images are decoded to planar RGB in [0, 1] ([`load_image`], [`load_view_image`]) and
//! resized to the processing size with [`resize_image`].
//!
//! Everything read here is untrusted: malformed input of any kind gives an
//! [`InputError`] that names the file and the line, record or field at fault, never a
//! panic or an allocation sized by a number the file merely claims.

mod colmap_binary;
mod colmap_model;
mod colmap_text;
mod error;
mod image_io;
mod json;
mod stems;

pub use error::{InputError, Location};
pub use image_io::{load_image, load_view_image, resize_image, RgbImage};
pub use json::read_camera_json;

use s2smvs_geometry::Camera;
use std::path::{Path, PathBuf};

/// One input image and its camera.
#[derive(Debug, Clone, PartialEq)]
pub struct InputView {
    /// COLMAP's IMAGE_ID, or the index in the JSON list.
    pub image_id: u32,
    /// The image's name as the model writes it; may contain `/`.
    pub name: String,
    /// A file stem for this view's outputs: unique (case-insensitively) within the
    /// scene, only `[A-Za-z0-9._-]`, never empty, hidden or containing `..`.
    pub stem: String,
    pub image_path: PathBuf,
    /// The camera at the image's native size.
    pub camera: Camera,
}

/// A point of the sparse reconstruction.
#[derive(Debug, Clone, PartialEq)]
pub struct SparsePoint {
    pub xyz: glam::DVec3,
    pub rgb: [u8; 3],
    /// COLMAP's mean reprojection error in pixels.
    pub error: f64,
    /// Indices into [`InputScene::views`] of the views that observe the point,
    /// ascending and without repeats.
    pub views: Vec<usize>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct InputScene {
    pub views: Vec<InputView>,
    pub points: Vec<SparsePoint>,
}

impl InputScene {
    /// The views' cameras, in view order.
    pub fn cameras(&self) -> Vec<Camera> {
        self.views.iter().map(|v| v.camera).collect()
    }
}

/// Reads the COLMAP model in `sparse_dir` (binary `cameras.bin`, `images.bin`,
/// `points3D.bin`, or the `.txt` versions; binary when both are complete) whose image
/// names are relative to `image_dir`. Newer models' `rigs.bin` and `frames.bin` are
/// ignored: each image's own pose is all a reconstruction needs.
///
/// Views come in IMAGE_ID order, points in POINT3D_ID order. SIMPLE_PINHOLE and
/// PINHOLE cameras are taken as they are; SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV,
/// SIMPLE_DIVISION and DIVISION cameras are accepted only when every distortion
/// parameter is exactly zero (then they are the same projection); anything else is
/// refused with the camera id and model named.
pub fn read_colmap(sparse_dir: &Path, image_dir: &Path) -> Result<InputScene, InputError> {
    let Some(encoding) =
        [&colmap_binary::BINARY, &colmap_text::TEXT].into_iter().find(|e| e.is_complete(sparse_dir))
    else {
        return Err(InputError::NoModel { dir: sparse_dir.to_path_buf() });
    };
    let model = encoding.read(sparse_dir)?;
    colmap_model::assemble(model, image_dir)
}

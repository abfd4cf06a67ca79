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
//!
//! Each file reader has a twin on bytes already in memory ([`parse_colmap`],
//! [`parse_camera_json`], [`image_header_size`], [`decode_image`]) that the reader
//! itself goes through (the binary model is streamed through the same parser), so
//! the fuzz targets in `fuzz/` exercise exactly the code that reads users' files.

mod colmap_binary;
mod colmap_model;
mod colmap_text;
mod error;
mod image_io;
mod json;
mod stems;

pub use colmap_model::ColmapEncoding;
pub use error::{InputError, Location};
pub use image_io::{decode_image, image_header_size, load_image, load_view_image, resize_image, RgbImage};
pub use json::{parse_camera_json, read_camera_json, ImageSize};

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
        [ColmapEncoding::Binary, ColmapEncoding::Text].into_iter().find(|e| e.is_complete(sparse_dir))
    else {
        return Err(InputError::NoModel { dir: sparse_dir.to_path_buf() });
    };
    colmap_model::assemble(encoding.read(sparse_dir)?, image_dir)
}

/// [`read_colmap`] on the bytes of a model's three files (`cameras`, `images`,
/// `points`) already in memory, for callers that do not have them on disk (the fuzz
/// targets). Errors name the files as [`ColmapEncoding::paths`] of `sparse_dir` would;
/// nothing is read from disk.
pub fn parse_colmap(
    encoding: ColmapEncoding,
    sparse_dir: &Path,
    cameras: &[u8],
    images: &[u8],
    points: &[u8],
    image_dir: &Path,
) -> Result<InputScene, InputError> {
    colmap_model::assemble(encoding.parse(sparse_dir, [cameras, images, points])?, image_dir)
}

//! The COLMAP model as both file formats spell it, and its assembly into an
//! [`InputScene`]: every check that does not depend on the encoding lives here, so the
//! text and binary readers only parse.

use crate::error::{InputError, Location};
use crate::stems::{checked_relative_path, unique_stems};
use crate::{colmap_binary, colmap_text};
use crate::{InputScene, InputView, SparsePoint};
use glam::{DMat3, DQuat, DVec3};
use s2smvs_geometry::{Camera, Intrinsics};
use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

/// A COLMAP camera model: its id in binary files, its name in text files and how many
/// parameters it stores.
#[derive(Debug, PartialEq, Eq)]
pub(crate) struct CameraModel {
    pub id: i32,
    pub name: &'static str,
    pub num_params: usize,
    /// For models that reduce to a pinhole when every parameter after the focal
    /// length(s) and the principal point is zero: the number of focal lengths (1 or 2).
    pinhole_focals: Option<usize>,
}

const fn model(id: i32, name: &'static str, num_params: usize, pinhole_focals: Option<usize>) -> CameraModel {
    CameraModel { id, name, num_params, pinhole_focals }
}

/// COLMAP's models (src/colmap/sensor/models.h). SIMPLE_PINHOLE and PINHOLE have no
/// distortion terms, so the zero-distortion rule accepts them always. The radial,
/// OpenCV and division models with all distortion terms exactly zero are the same
/// projection, which is what a user gets by fixing distortion at zero in COLMAP; the
/// fisheye, FOV, EUCM and spherical models are not pinholes whatever their terms.
const CAMERA_MODELS: [CameraModel; 18] = [
    model(0, "SIMPLE_PINHOLE", 3, Some(1)),
    model(1, "PINHOLE", 4, Some(2)),
    model(2, "SIMPLE_RADIAL", 4, Some(1)),
    model(3, "RADIAL", 5, Some(1)),
    model(4, "OPENCV", 8, Some(2)),
    model(5, "OPENCV_FISHEYE", 8, None),
    model(6, "FULL_OPENCV", 12, Some(2)),
    model(7, "FOV", 5, None),
    model(8, "SIMPLE_RADIAL_FISHEYE", 4, None),
    model(9, "RADIAL_FISHEYE", 5, None),
    model(10, "THIN_PRISM_FISHEYE", 12, None),
    model(11, "RAD_TAN_THIN_PRISM_FISHEYE", 16, None),
    model(12, "SIMPLE_DIVISION", 4, Some(1)),
    model(13, "DIVISION", 5, Some(2)),
    model(14, "SIMPLE_FISHEYE", 3, None),
    model(15, "FISHEYE", 4, None),
    model(16, "EUCM", 6, None),
    model(17, "EQUIRECTANGULAR", 2, None),
];

impl CameraModel {
    pub fn from_id(id: i32) -> Option<&'static CameraModel> {
        CAMERA_MODELS.iter().find(|m| m.id == id)
    }

    pub fn from_name(name: &str) -> Option<&'static CameraModel> {
        CAMERA_MODELS.iter().find(|m| m.name == name)
    }

    /// `None` when the model, with these parameters, is not a pinhole projection.
    fn pinhole(&self, params: &[f64]) -> Option<Intrinsics> {
        let focals = self.pinhole_focals?;
        if params[focals + 2..].iter().any(|&p| p != 0.0) {
            return None;
        }
        let (fx, fy) = if focals == 1 { (params[0], params[0]) } else { (params[0], params[1]) };
        Some(Intrinsics { fx, fy, cx: params[focals], cy: params[focals + 1] })
    }
}

pub(crate) struct RawCamera {
    pub at: Location,
    pub id: u32,
    pub model: &'static CameraModel,
    pub width: u64,
    pub height: u64,
    /// Exactly `model.num_params` values (the readers check it).
    pub params: Vec<f64>,
}

pub(crate) struct RawImage {
    pub at: Location,
    pub id: u32,
    /// `(qw, qx, qy, qz)`, world-to-camera, not necessarily of unit length.
    pub qvec: [f64; 4],
    pub tvec: [f64; 3],
    pub camera_id: u32,
    pub name: String,
}

pub(crate) struct RawPoint {
    pub at: Location,
    pub id: u64,
    pub xyz: [f64; 3],
    pub rgb: [u8; 3],
    pub error: f64,
    /// The image id of every track element, duplicates included.
    pub track: Vec<u32>,
}

/// The two encodings of a COLMAP model.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ColmapEncoding {
    /// `cameras.bin`, `images.bin`, `points3D.bin`.
    Binary,
    /// `cameras.txt`, `images.txt`, `points3D.txt`.
    Text,
}

impl ColmapEncoding {
    /// The paths of the three files in `dir`: cameras, images, points.
    pub fn paths(self, dir: &Path) -> [PathBuf; 3] {
        let ext = match self {
            ColmapEncoding::Binary => "bin",
            ColmapEncoding::Text => "txt",
        };
        ["cameras", "images", "points3D"].map(|f| dir.join(format!("{f}.{ext}")))
    }

    /// Whether `dir` holds all three files.
    pub(crate) fn is_complete(self, dir: &Path) -> bool {
        self.paths(dir).iter().all(|p| p.is_file())
    }

    /// Parses the three files from disk; binary files are streamed.
    pub(crate) fn read(self, dir: &Path) -> Result<RawModel, InputError> {
        let [cameras_path, images_path, points_path] = self.paths(dir);
        let (cameras, images, points) = match self {
            ColmapEncoding::Binary => (
                colmap_binary::parse_cameras(colmap_binary::open(&cameras_path)?)?,
                colmap_binary::parse_images(colmap_binary::open(&images_path)?)?,
                colmap_binary::parse_points(colmap_binary::open(&points_path)?)?,
            ),
            ColmapEncoding::Text => {
                let read = |path: &Path| {
                    std::fs::read(path).map_err(|source| InputError::Io { path: path.to_path_buf(), source })
                };
                (
                    colmap_text::parse_cameras(&cameras_path, &read(&cameras_path)?)?,
                    colmap_text::parse_images(&images_path, &read(&images_path)?)?,
                    colmap_text::parse_points(&points_path, &read(&points_path)?)?,
                )
            }
        };
        Ok(RawModel { cameras_path, images_path, points_path, cameras, images, points })
    }

    /// Parses the three files' bytes (cameras, images, points), named in errors as
    /// the files of `dir` would be.
    pub(crate) fn parse(
        self,
        dir: &Path,
        [cameras, images, points]: [&[u8]; 3],
    ) -> Result<RawModel, InputError> {
        let [cameras_path, images_path, points_path] = self.paths(dir);
        let (cameras, images, points) = match self {
            ColmapEncoding::Binary => (
                colmap_binary::parse_cameras(colmap_binary::from_bytes(cameras, &cameras_path))?,
                colmap_binary::parse_images(colmap_binary::from_bytes(images, &images_path))?,
                colmap_binary::parse_points(colmap_binary::from_bytes(points, &points_path))?,
            ),
            ColmapEncoding::Text => (
                colmap_text::parse_cameras(&cameras_path, cameras)?,
                colmap_text::parse_images(&images_path, images)?,
                colmap_text::parse_points(&points_path, points)?,
            ),
        };
        Ok(RawModel { cameras_path, images_path, points_path, cameras, images, points })
    }
}

/// The three files of one model, as read.
pub(crate) struct RawModel {
    pub cameras_path: PathBuf,
    pub images_path: PathBuf,
    pub points_path: PathBuf,
    pub cameras: Vec<RawCamera>,
    pub images: Vec<RawImage>,
    pub points: Vec<RawPoint>,
}

/// How far a quaternion's length may be from 1. COLMAP normalises before it writes
/// (17 significant digits in text, exact doubles in binary), so its own files are off
/// by ~1e-16; a hand-edited or exported file that rounds each component to 4
/// decimals is off by at most 2e-4. Anything further is not a unit quaternion gone
/// slightly astray but a wrong field (a translation read as a rotation, a corrupt
/// record), and normalising it would silently invent a pose.
const QUATERNION_TOLERANCE: f64 = 1e-3;

/// `what` names the record and field, e.g. "image 5: translation".
fn require_finite(values: &[f64], what: &str, path: &Path, at: Location) -> Result<(), InputError> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(InputError::Malformed {
            path: path.to_path_buf(),
            at,
            reason: format!("{what} value {} is {}, not a finite number", i + 1, values[i]),
        }),
    }
}

/// A pinhole camera (pose still identity) from a COLMAP camera record.
fn convert_camera(camera: &RawCamera, path: &Path) -> Result<Camera, InputError> {
    let malformed =
        |reason: String| InputError::Malformed { path: path.to_path_buf(), at: camera.at, reason };
    require_finite(&camera.params, &format!("camera {}: parameter", camera.id), path, camera.at)?;
    let intrinsics = camera.model.pinhole(&camera.params).ok_or_else(|| InputError::UnsupportedCamera {
        path: path.to_path_buf(),
        at: camera.at,
        camera_id: camera.id,
        model: camera.model.name,
    })?;
    if intrinsics.fx <= 0.0 || intrinsics.fy <= 0.0 {
        return Err(malformed(format!(
            "camera {} has the focal length fx = {}, fy = {}, which is not positive",
            camera.id, intrinsics.fx, intrinsics.fy
        )));
    }
    let size = |v: u64| u32::try_from(v).ok().filter(|&v| v > 0);
    let (Some(width), Some(height)) = (size(camera.width), size(camera.height)) else {
        return Err(malformed(format!(
            "camera {} has the image size {}x{} (WIDTH x HEIGHT), outside 1..={}",
            camera.id,
            camera.width,
            camera.height,
            u32::MAX
        )));
    };
    Ok(Camera { intrinsics, rotation: DMat3::IDENTITY, translation: DVec3::ZERO, width, height })
}

/// Checks a world-to-camera COLMAP pose and turns it into `(R, t)`.
fn convert_pose(image: &RawImage, path: &Path) -> Result<(DMat3, DVec3), InputError> {
    require_finite(&image.qvec, &format!("image {}: quaternion", image.id), path, image.at)?;
    require_finite(&image.tvec, &format!("image {}: translation", image.id), path, image.at)?;
    let [w, x, y, z] = image.qvec;
    let q = DQuat::from_xyzw(x, y, z, w);
    let norm = q.length();
    if (norm - 1.0).abs() > QUATERNION_TOLERANCE {
        return Err(InputError::Malformed {
            path: path.to_path_buf(),
            at: image.at,
            reason: format!(
                "image {} has a quaternion of length {norm}, not a rotation (a unit quaternion, \
                 to within {QUATERNION_TOLERANCE})",
                image.id
            ),
        });
    }
    Ok((DMat3::from_quat(q / norm), DVec3::from_array(image.tvec)))
}

/// Builds the scene: views in image-id order, points in point-id order (older COLMAP
/// versions write both in hash-map order, which may differ between the text and binary
/// exports of one model).
pub(crate) fn assemble(model: RawModel, image_dir: &Path) -> Result<InputScene, InputError> {
    let mut cameras = HashMap::with_capacity(model.cameras.len());
    for raw in &model.cameras {
        let camera = convert_camera(raw, &model.cameras_path)?;
        if cameras.insert(raw.id, camera).is_some() {
            return Err(duplicate(&model.cameras_path, raw.at, "camera", raw.id.into()));
        }
    }

    let mut seen = HashSet::with_capacity(model.images.len());
    for raw in &model.images {
        if !seen.insert(raw.id) {
            return Err(duplicate(&model.images_path, raw.at, "image", raw.id.into()));
        }
    }
    let mut images: Vec<&RawImage> = model.images.iter().collect();
    images.sort_by_key(|image| image.id);
    if images.is_empty() {
        return Err(InputError::Malformed {
            path: model.images_path,
            at: Location::Header,
            reason: "the model has no registered images".into(),
        });
    }

    let names: Vec<&str> = images.iter().map(|image| image.name.as_str()).collect();
    let mut views = Vec::with_capacity(images.len());
    for (raw, stem) in images.iter().zip(unique_stems(&names)) {
        let path = &model.images_path;
        let camera = cameras.get(&raw.camera_id).ok_or_else(|| InputError::UnknownCamera {
            path: path.clone(),
            at: raw.at,
            image_id: raw.id,
            camera_id: raw.camera_id,
        })?;
        let (rotation, translation) = convert_pose(raw, path)?;
        let relative = checked_relative_path(&raw.name).map_err(|reason| InputError::BadImageName {
            path: path.clone(),
            at: raw.at,
            image_id: raw.id,
            name: raw.name.clone(),
            reason,
        })?;
        views.push(InputView {
            image_id: raw.id,
            name: raw.name.clone(),
            stem,
            image_path: image_dir.join(relative),
            camera: Camera { rotation, translation, ..*camera },
        });
    }

    let view_of: HashMap<u32, usize> = views.iter().enumerate().map(|(i, v)| (v.image_id, i)).collect();
    let mut seen = HashSet::with_capacity(model.points.len());
    let mut points = Vec::with_capacity(model.points.len());
    for raw in &model.points {
        let path = &model.points_path;
        if !seen.insert(raw.id) {
            return Err(duplicate(path, raw.at, "point", raw.id));
        }
        require_finite(&raw.xyz, &format!("point {}: position", raw.id), path, raw.at)?;
        require_finite(&[raw.error], &format!("point {}: ERROR", raw.id), path, raw.at)?;
        let mut track = raw
            .track
            .iter()
            .map(|image_id| {
                view_of.get(image_id).copied().ok_or_else(|| InputError::UnknownImage {
                    path: path.clone(),
                    at: raw.at,
                    point_id: raw.id,
                    image_id: *image_id,
                })
            })
            .collect::<Result<Vec<usize>, _>>()?;
        track.sort_unstable();
        track.dedup();
        points.push((
            raw.id,
            SparsePoint { xyz: DVec3::from_array(raw.xyz), rgb: raw.rgb, error: raw.error, views: track },
        ));
    }
    points.sort_by_key(|(id, _)| *id);

    Ok(InputScene { views, points: points.into_iter().map(|(_, p)| p).collect() })
}

fn duplicate(path: &Path, at: Location, what: &'static str, id: u64) -> InputError {
    InputError::DuplicateId { path: path.to_path_buf(), at, what, id }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn model_ids_and_names_are_unique_and_consistent() {
        for (i, m) in CAMERA_MODELS.iter().enumerate() {
            assert_eq!(m.id, i as i32);
            assert_eq!(CameraModel::from_name(m.name), Some(m));
            assert_eq!(CameraModel::from_id(m.id), Some(m));
        }
        assert_eq!(CameraModel::from_id(18), None);
        assert_eq!(CameraModel::from_name("pinhole"), None);
    }

    #[test]
    fn zero_distortion_reduces_to_a_pinhole_and_any_distortion_does_not() {
        let opencv = CameraModel::from_name("OPENCV").unwrap();
        let k = opencv.pinhole(&[500.0, 480.0, 320.0, 240.0, 0.0, 0.0, 0.0, 0.0]).unwrap();
        assert_eq!(k, Intrinsics { fx: 500.0, fy: 480.0, cx: 320.0, cy: 240.0 });
        assert!(opencv.pinhole(&[500.0, 480.0, 320.0, 240.0, 0.0, 0.0, 1e-9, 0.0]).is_none());
        let radial = CameraModel::from_name("SIMPLE_RADIAL").unwrap();
        assert_eq!(radial.pinhole(&[500.0, 320.0, 240.0, 0.0]).unwrap().fy, 500.0);
        assert!(radial.pinhole(&[500.0, 320.0, 240.0, -0.02]).is_none());
        let fisheye = CameraModel::from_name("SIMPLE_FISHEYE").unwrap();
        assert!(fisheye.pinhole(&[500.0, 320.0, 240.0]).is_none());
    }
}

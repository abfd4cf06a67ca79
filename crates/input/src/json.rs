//! The camera JSON file, for cameras that come from somewhere other than COLMAP:
//!
//! ```json
//! {"images": [{"path": "img/0.png", "K": [[fx,0,cx],[0,fy,cy],[0,0,1]],
//!              "R": [[r00,r01,r02],[r10,r11,r12],[r20,r21,r22]], "t": [x,y,z],
//!              "width": 640, "height": 480}],
//!  "points": [[x,y,z]]}
//! ```
//!
//! `R` (rows) and `t` are world-to-camera, `x_cam = R X + t`; `K` is in the continuous
//! pixel convention of MODEL.md §0. Relative paths resolve against the JSON file's
//! folder (absolute paths and `..` are allowed: the user wrote them). `width` and
//! `height` are optional together; without them the image header gives them. Unknown
//! keys are refused so that a misspelt optional key is not silently ignored.
//!
//! The file is walked as a `serde_json::Value` rather than derived into structs so that
//! every error can name its JSON path (`images[3].K[0][1]`).

use crate::error::InputError;
use crate::image_io::image_size;
use crate::stems::unique_stems;
use crate::{InputScene, InputView, SparsePoint};
use glam::{DMat3, DQuat, DVec3};
use s2smvs_geometry::{Camera, Intrinsics};
use serde_json::{Map, Value};
use std::path::{Path, PathBuf};

/// How far a given `R` may be from orthonormal: rotations written with 5-6 decimals
/// are off by ~1e-5; anything worse is not a rotation matrix.
const ROTATION_TOLERANCE: f64 = 1e-4;

/// Gives the width and height of the image at a path, from its header.
pub type ImageSize<'a> = &'a dyn Fn(&Path) -> Result<(u32, u32), InputError>;

struct Json<'a> {
    path: &'a Path,
    /// Where the width and height of an image without them come from.
    image_size: ImageSize<'a>,
}

impl Json<'_> {
    fn error(&self, field: &str, reason: impl Into<String>) -> InputError {
        InputError::Json { path: self.path.to_path_buf(), field: field.to_string(), reason: reason.into() }
    }

    fn object<'v>(
        &self,
        value: &'v Value,
        field: &str,
        keys: &[&str],
    ) -> Result<&'v Map<String, Value>, InputError> {
        let map = value.as_object().ok_or_else(|| self.error(field, "must be an object"))?;
        if let Some(key) = map.keys().find(|k| !keys.contains(&k.as_str())) {
            return Err(
                self.error(field, format!("unknown key {key:?} (expected one of {})", keys.join(", ")))
            );
        }
        Ok(map)
    }

    fn array<'v>(
        &self,
        value: &'v Value,
        field: &str,
        len: Option<usize>,
    ) -> Result<&'v [Value], InputError> {
        let items = value.as_array().ok_or_else(|| self.error(field, "must be an array"))?;
        match len {
            Some(n) if items.len() != n => {
                Err(self.error(field, format!("must have {n} entries, not {}", items.len())))
            }
            _ => Ok(items),
        }
    }

    fn number(&self, value: &Value, field: &str) -> Result<f64, InputError> {
        value.as_f64().filter(|v| v.is_finite()).ok_or_else(|| self.error(field, "must be a finite number"))
    }

    fn vec3(&self, value: &Value, field: &str) -> Result<[f64; 3], InputError> {
        let items = self.array(value, field, Some(3))?;
        let mut out = [0.0; 3];
        for (i, item) in items.iter().enumerate() {
            out[i] = self.number(item, &format!("{field}[{i}]"))?;
        }
        Ok(out)
    }

    /// A 3x3 matrix given as a list of rows.
    fn mat3(&self, value: &Value, field: &str) -> Result<[[f64; 3]; 3], InputError> {
        let rows = self.array(value, field, Some(3))?;
        let mut out = [[0.0; 3]; 3];
        for (i, row) in rows.iter().enumerate() {
            out[i] = self.vec3(row, &format!("{field}[{i}]"))?;
        }
        Ok(out)
    }

    fn size(&self, value: &Value, field: &str) -> Result<u32, InputError> {
        value
            .as_u64()
            .and_then(|v| u32::try_from(v).ok())
            .filter(|&v| v > 0)
            .ok_or_else(|| self.error(field, format!("must be an integer in 1..={}", u32::MAX)))
    }

    fn intrinsics(&self, value: &Value, field: &str) -> Result<Intrinsics, InputError> {
        let k = self.mat3(value, field)?;
        if k[0][1] != 0.0 {
            return Err(
                self.error(field, format!("has skew K[0][1] = {}; only zero skew is supported", k[0][1]))
            );
        }
        if k[1][0] != 0.0 || k[2] != [0.0, 0.0, 1.0] {
            return Err(self.error(field, "must have the form [[fx,0,cx],[0,fy,cy],[0,0,1]]"));
        }
        if k[0][0] <= 0.0 || k[1][1] <= 0.0 {
            return Err(self.error(field, "focal lengths K[0][0] and K[1][1] must be positive"));
        }
        Ok(Intrinsics { fx: k[0][0], fy: k[1][1], cx: k[0][2], cy: k[1][2] })
    }

    /// The rotation, re-orthonormalised: later stages check orthonormality to 1e-6.
    fn rotation(&self, value: &Value, field: &str) -> Result<DMat3, InputError> {
        let r = DMat3::from_cols_array_2d(&self.mat3(value, field)?).transpose();
        let deviation =
            (r * r.transpose() - DMat3::IDENTITY).to_cols_array().iter().fold(0.0f64, |m, v| m.max(v.abs()));
        if deviation > ROTATION_TOLERANCE || r.determinant() <= 0.0 {
            return Err(self.error(
                field,
                format!(
                    "is not a rotation matrix (R Rᵀ deviates from I by {deviation:.2e}, det R = {:.6})",
                    r.determinant()
                ),
            ));
        }
        Ok(DMat3::from_quat(DQuat::from_mat3(&r).normalize()))
    }

    fn view(&self, value: &Value, index: usize, dir: &Path, stem: String) -> Result<InputView, InputError> {
        let field = format!("images[{index}]");
        let entry = self.object(value, &field, &["path", "K", "R", "t", "width", "height"])?;
        let get =
            |key: &str| entry.get(key).ok_or_else(|| self.error(&format!("{field}.{key}"), "is missing"));
        let name = get("path")?
            .as_str()
            .filter(|p| !p.is_empty())
            .ok_or_else(|| self.error(&format!("{field}.path"), "must be a non-empty string"))?;
        if name.contains(char::is_control) {
            // No file system takes a NUL, and a newline or escape garbles every message.
            return Err(self.error(&format!("{field}.path"), "must not contain control characters"));
        }
        let image_path = dir.join(name);
        let intrinsics = self.intrinsics(get("K")?, &format!("{field}.K"))?;
        let rotation = self.rotation(get("R")?, &format!("{field}.R"))?;
        let translation = DVec3::from_array(self.vec3(get("t")?, &format!("{field}.t"))?);
        let (width, height) = match (entry.get("width"), entry.get("height")) {
            (Some(w), Some(h)) => {
                (self.size(w, &format!("{field}.width"))?, self.size(h, &format!("{field}.height"))?)
            }
            (None, None) => (self.image_size)(&image_path).map_err(|e| {
                self.error(
                    &format!("{field}.path"),
                    format!("no width and height given, and reading them failed: {e}"),
                )
            })?,
            _ => return Err(self.error(&field, "width and height must be given together or not at all")),
        };
        Ok(InputView {
            image_id: u32::try_from(index).map_err(|_| self.error(&field, "too many images"))?,
            name: name.to_string(),
            stem,
            image_path,
            camera: Camera { intrinsics, rotation, translation, width, height },
        })
    }
}

/// Views in list order; `points` become [`SparsePoint`]s with no colour (black), no
/// error (0) and no views, since the file gives only positions.
pub fn read_camera_json(path: &Path) -> Result<InputScene, InputError> {
    let bytes = std::fs::read(path).map_err(|source| InputError::Io { path: path.to_path_buf(), source })?;
    parse_camera_json(path, &bytes, &image_size)
}

/// [`read_camera_json`] on the file's bytes, held in memory: `path` names the file in
/// errors and is the folder relative image paths resolve against; `image_size` gives
/// the width and height of an image the file gives none for ([`read_camera_json`]
/// reads the image's header; a caller without the images, such as a fuzz target,
/// may answer anything).
pub fn parse_camera_json(
    path: &Path,
    bytes: &[u8],
    image_size: ImageSize<'_>,
) -> Result<InputScene, InputError> {
    let json = Json { path, image_size };
    let root: Value = serde_json::from_slice(bytes).map_err(|e| {
        json.error(&format!("line {} column {}", e.line(), e.column()), format!("not valid JSON: {e}"))
    })?;
    let root = json.object(&root, "(top level)", &["images", "points"])?;
    let images =
        json.array(root.get("images").ok_or_else(|| json.error("images", "is missing"))?, "images", None)?;
    if images.is_empty() {
        return Err(json.error("images", "is empty"));
    }
    let dir: PathBuf = path.parent().map(Path::to_path_buf).unwrap_or_default();
    let names: Vec<&str> =
        images.iter().map(|v| v.get("path").and_then(Value::as_str).unwrap_or("")).collect();
    let views = images
        .iter()
        .zip(unique_stems(&names))
        .enumerate()
        .map(|(i, (value, stem))| json.view(value, i, &dir, stem))
        .collect::<Result<Vec<_>, _>>()?;
    let points = match root.get("points") {
        None => Vec::new(),
        Some(value) => json
            .array(value, "points", None)?
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let xyz = DVec3::from_array(json.vec3(p, &format!("points[{i}]"))?);
                Ok(SparsePoint { xyz, rgb: [0; 3], error: 0.0, views: Vec::new() })
            })
            .collect::<Result<Vec<_>, InputError>>()?,
    };
    Ok(InputScene { views, points })
}

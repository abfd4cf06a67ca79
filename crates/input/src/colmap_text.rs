//! COLMAP's text model (`cameras.txt`, `images.txt`, `points3D.txt`), as
//! `src/colmap/scene/reconstruction_io_text.cc` writes it. Fields are split on any run
//! of whitespace rather than single spaces, and an image name is the rest of its line,
//! so names with spaces survive (COLMAP writes them unquoted).

use crate::colmap_model::{CameraModel, RawCamera, RawImage, RawPoint};
use crate::error::{InputError, Location};
use std::path::Path;
use std::str::FromStr;

/// The whitespace-separated fields of one line.
struct Fields<'a> {
    rest: &'a str,
    path: &'a Path,
    at: Location,
}

impl<'a> Fields<'a> {
    fn new(line: &'a str, path: &'a Path, number: usize) -> Self {
        Fields { rest: line, path, at: Location::Line(number) }
    }

    fn malformed(&self, reason: String) -> InputError {
        InputError::Malformed { path: self.path.to_path_buf(), at: self.at, reason }
    }

    fn token(&mut self) -> Option<&'a str> {
        let rest = self.rest.trim_start();
        if rest.is_empty() {
            return None;
        }
        let end = rest.find(char::is_whitespace).unwrap_or(rest.len());
        self.rest = &rest[end..];
        Some(&rest[..end])
    }

    fn next<T: Field>(&mut self, what: &str) -> Result<T, InputError> {
        let token = self.token().ok_or_else(|| self.malformed(format!("{what} is missing")))?;
        self.parse(token, what)
    }

    fn parse<T: Field>(&self, token: &str, what: &str) -> Result<T, InputError> {
        token.parse().map_err(|_| self.malformed(format!("{what} {token:?} is not {}", T::KIND)))
    }

    fn array<T: Field + Copy + Default, const N: usize>(&mut self, what: &str) -> Result<[T; N], InputError> {
        let mut values = [T::default(); N];
        for (i, v) in values.iter_mut().enumerate() {
            *v = self.next(&format!("{what} value {}", i + 1))?;
        }
        Ok(values)
    }

    /// Every remaining token; `group` values make one entry (track pairs, keypoints).
    fn remaining(&mut self, what: &str, group: usize) -> Result<Vec<&'a str>, InputError> {
        let tokens: Vec<&str> = std::iter::from_fn(|| self.token()).collect();
        if !tokens.len().is_multiple_of(group) {
            return Err(self.malformed(format!(
                "{what} has {} values, not a multiple of {group}; the line may be cut short",
                tokens.len()
            )));
        }
        Ok(tokens)
    }
}

/// A field type and how a parse failure describes what was expected.
trait Field: FromStr {
    const KIND: &'static str;
}

impl Field for f64 {
    const KIND: &'static str = "a number";
}

impl Field for u8 {
    const KIND: &'static str = "an integer in 0..=255";
}

impl Field for u32 {
    const KIND: &'static str = "an integer in 0..=4294967295";
}

impl Field for u64 {
    const KIND: &'static str = "a non-negative integer";
}

impl Field for String {
    const KIND: &'static str = "text";
}

fn text<'a>(path: &Path, bytes: &'a [u8]) -> Result<&'a str, InputError> {
    std::str::from_utf8(bytes).map_err(|e| {
        let line = 1 + bytes[..e.valid_up_to()].iter().filter(|&&b| b == b'\n').count();
        InputError::Malformed {
            path: path.to_path_buf(),
            at: Location::Line(line),
            reason: "not valid UTF-8".into(),
        }
    })
}

/// Numbered lines (1-based) that hold data: comments and blank lines dropped.
fn data_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

pub(crate) fn parse_cameras(path: &Path, bytes: &[u8]) -> Result<Vec<RawCamera>, InputError> {
    let text = text(path, bytes)?;
    let mut cameras = Vec::new();
    for (number, line) in data_lines(text) {
        let mut f = Fields::new(line, path, number);
        let id = f.next("CAMERA_ID")?;
        let name: String = f.next("MODEL")?;
        let model = CameraModel::from_name(&name)
            .ok_or_else(|| f.malformed(format!("camera {id} has the unknown camera model {name:?}")))?;
        let width = f.next("WIDTH")?;
        let height = f.next("HEIGHT")?;
        let params = f
            .remaining("PARAMS", 1)?
            .into_iter()
            .enumerate()
            .map(|(i, token)| f.parse(token, &format!("parameter {}", i + 1)))
            .collect::<Result<Vec<f64>, _>>()?;
        if params.len() != model.num_params {
            return Err(f.malformed(format!(
                "camera {id}: the {} model takes {} parameters, the line has {}",
                model.name,
                model.num_params,
                params.len()
            )));
        }
        cameras.push(RawCamera { at: f.at, id, model, width, height, params });
    }
    Ok(cameras)
}

pub(crate) fn parse_images(path: &Path, bytes: &[u8]) -> Result<Vec<RawImage>, InputError> {
    let text = text(path, bytes)?;
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim()));
    let mut images = Vec::new();
    while let Some((number, line)) = lines.next() {
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut f = Fields::new(line, path, number);
        let id = f.next("IMAGE_ID")?;
        let qvec = f.array("quaternion")?;
        let tvec = f.array("translation")?;
        let camera_id = f.next("CAMERA_ID")?;
        let name = f.rest.trim().to_string();
        if name.is_empty() {
            return Err(f.malformed(format!("image {id}: NAME is missing")));
        }
        // The POINTS2D line always follows, empty when the image has no keypoints.
        let Some((number, points)) = lines.next() else {
            return Err(f.malformed(format!(
                "image {id}: the file ends before its POINTS2D line; it may be cut short"
            )));
        };
        Fields::new(points, path, number).remaining("POINTS2D", 3)?;
        images.push(RawImage { at: f.at, id, qvec, tvec, camera_id, name });
    }
    Ok(images)
}

pub(crate) fn parse_points(path: &Path, bytes: &[u8]) -> Result<Vec<RawPoint>, InputError> {
    let text = text(path, bytes)?;
    let mut points = Vec::new();
    for (number, line) in data_lines(text) {
        let mut f = Fields::new(line, path, number);
        let id = f.next("POINT3D_ID")?;
        let xyz = f.array("position")?;
        let rgb = f.array("colour")?;
        let error = f.next("ERROR")?;
        let track = f
            .remaining("TRACK", 2)?
            .chunks(2)
            .map(|pair| {
                f.parse::<u32>(pair[1], "track POINT2D_IDX")?;
                f.parse(pair[0], "track IMAGE_ID")
            })
            .collect::<Result<Vec<u32>, InputError>>()?;
        points.push(RawPoint { at: f.at, id, xyz, rgb, error, track });
    }
    Ok(points)
}

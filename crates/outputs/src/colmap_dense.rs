//! COLMAP's dense depth and normal maps (`stereo/depth_maps/*.bin`, `stereo/normal_maps/*.bin`),
//! and normals estimated from a depth map.
//!
//! The format, as `colmap::mvs::Mat<float>::Write`/`Read` (src/colmap/mvs/mat.cc, mat.h)
//! and `scripts/python/read_write_dense.py` define it: the ASCII text `{W}&{H}&{C}&`
//! (decimal width, height, channel count, each followed by `&`, no newline), then
//! `W·H·C` little-endian `f32` in planar order, element `(row, col, channel)` at index
//! `channel·W·H + row·W + col` (`Mat::Get`). A depth map has `C = 1`; a normal map `C = 3`,
//! unit camera-frame normals facing the camera. COLMAP's reader demands `W, H, C > 0`.

use crate::{write_atomic_with, OutputError};
use glam::DVec3;
use s2smvs_geometry::Camera;
use std::io::Write;
use std::path::Path;

/// A map as stored: planar channels, `data[c·W·H + y·W + x]`.
#[derive(Debug, Clone, PartialEq)]
pub struct DenseMap {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    pub data: Vec<f32>,
}

/// The longest header COLMAP can write: three 20-digit `size_t`s and their `&`s.
const MAX_HEADER: usize = 3 * 21;

pub fn write_depth_map(path: &Path, width: usize, height: usize, depth: &[f32]) -> Result<(), OutputError> {
    check_len(path, width, height, 1, depth.len())?;
    write_planar(path, width, height, 1, depth.iter().copied())
}

/// Writes `[H, W, 3]` interleaved normals, transposing them to COLMAP's planar order.
pub fn write_normal_map(
    path: &Path,
    width: usize,
    height: usize,
    normals: &[[f32; 3]],
) -> Result<(), OutputError> {
    check_len(path, width, height, 1, normals.len())?;
    write_planar(path, width, height, 3, (0..3).flat_map(|c| normals.iter().map(move |n| n[c])))
}

fn check_len(
    path: &Path,
    width: usize,
    height: usize,
    per_pixel: usize,
    got: usize,
) -> Result<(), OutputError> {
    if width == 0 || height == 0 {
        return Err(OutputError::refused(path, "COLMAP cannot read a map with a zero dimension"));
    }
    match width.checked_mul(height).and_then(|n| n.checked_mul(per_pixel)) {
        Some(n) if n == got => Ok(()),
        _ => Err(OutputError::refused(path, format!("a {width}x{height} map does not hold {got} pixels"))),
    }
}

fn write_planar(
    path: &Path,
    width: usize,
    height: usize,
    channels: usize,
    values: impl Iterator<Item = f32>,
) -> Result<(), OutputError> {
    write_atomic_with(path, |w| {
        write!(w, "{width}&{height}&{channels}&")?;
        values.into_iter().try_for_each(|v| w.write_all(&v.to_le_bytes()))
    })
}

/// Reads any COLMAP dense map.
pub fn read_dense_map(path: &Path) -> Result<DenseMap, OutputError> {
    let bytes = std::fs::read(path).map_err(|e| OutputError::io(path, e))?;
    let bad = |reason: String| OutputError::format(path, reason);
    let mut dims = [0usize; 3];
    let mut at = 0;
    for dim in &mut dims {
        let field_len = bytes[at..]
            .iter()
            .take(MAX_HEADER)
            .position(|&b| b == b'&')
            .ok_or_else(|| bad("not a COLMAP dense map (no 'W&H&C&' header)".into()))?;
        let field = std::str::from_utf8(&bytes[at..at + field_len]).unwrap_or("");
        *dim = field
            .trim()
            .parse::<usize>()
            .ok()
            .filter(|&d| d > 0)
            .ok_or_else(|| bad(format!("bad dimension {field:?} in the COLMAP header")))?;
        at += field_len + 1;
    }
    let [width, height, channels] = dims;
    let data = &bytes[at..];
    let expected =
        width.checked_mul(height).and_then(|n| n.checked_mul(channels)).and_then(|n| n.checked_mul(4));
    if expected != Some(data.len()) {
        return Err(bad(format!(
            "header says {width}x{height}x{channels} floats but {} data bytes follow",
            data.len()
        )));
    }
    let data = data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    Ok(DenseMap { width, height, channels, data })
}

/// Reads a depth map: `(width, height, depth [H, W])`.
pub fn read_depth_map(path: &Path) -> Result<(usize, usize, Vec<f32>), OutputError> {
    let map = read_channels(path, 1)?;
    Ok((map.width, map.height, map.data))
}

/// Reads a normal map: `(width, height, normals [H, W] interleaved)`.
pub fn read_normal_map(path: &Path) -> Result<(usize, usize, Vec<[f32; 3]>), OutputError> {
    let map = read_channels(path, 3)?;
    let plane = map.width * map.height;
    let normals = (0..plane).map(|i| [map.data[i], map.data[plane + i], map.data[2 * plane + i]]).collect();
    Ok((map.width, map.height, normals))
}

fn read_channels(path: &Path, channels: usize) -> Result<DenseMap, OutputError> {
    let map = read_dense_map(path)?;
    if map.channels != channels {
        return Err(OutputError::format(
            path,
            format!("expected a {channels}-channel map, the file has {} channels", map.channels),
        ));
    }
    Ok(map)
}

/// Per-pixel unit normals in the camera frame of `camera`, from a depth map at the
/// camera's resolution (`[H, W]`, 0 or non-finite = invalid).
///
/// Each pixel is back-projected to `p = D · K⁻¹ (x+0.5, y+0.5, 1)`; the tangents are
/// central differences of neighbouring points, one-sided where a neighbour is missing or
/// invalid, and the normal is their cross product, flipped to face the camera (`n·p < 0`,
/// COLMAP's convention). Pixels that are invalid or have no valid neighbour along an axis
/// get the zero vector.
///
/// # Panics
/// If `depth.len()` is not `width · height` of the camera: that is a caller bug, not data.
pub fn normals_from_depth(camera: &Camera, depth: &[f32]) -> Vec<[f32; 3]> {
    let (w, h) = (camera.width as usize, camera.height as usize);
    assert_eq!(depth.len(), w * h, "normals_from_depth: depth map size does not match the camera");
    let k_inv = camera.intrinsics.inverse_matrix();
    let point = |x: usize, y: usize| {
        let d = depth[y * w + x];
        (d.is_finite() && d > 0.0)
            .then(|| d as f64 * (k_inv * DVec3::new(x as f64 + 0.5, y as f64 + 0.5, 1.0)))
    };
    // The difference across `centre` along one axis, from the neighbours `before` and `after`.
    let tangent = |before: Option<DVec3>, centre: DVec3, after: Option<DVec3>| match (before, after) {
        (Some(b), Some(a)) => Some(a - b),
        (None, Some(a)) => Some(a - centre),
        (Some(b), None) => Some(centre - b),
        (None, None) => None,
    };
    let mut normals = vec![[0.0f32; 3]; w * h];
    for y in 0..h {
        for x in 0..w {
            let Some(p) = point(x, y) else { continue };
            let left = x.checked_sub(1).and_then(|x| point(x, y));
            let right = (x + 1 < w).then(|| point(x + 1, y)).flatten();
            let up = y.checked_sub(1).and_then(|y| point(x, y));
            let down = (y + 1 < h).then(|| point(x, y + 1)).flatten();
            let (Some(du), Some(dv)) = (tangent(left, p, right), tangent(up, p, down)) else { continue };
            let n = du.cross(dv);
            let length = n.length();
            if !(length > 0.0 && length.is_finite()) {
                continue;
            }
            let facing = if n.dot(p) > 0.0 { -1.0 } else { 1.0 };
            let n = n * (facing / length);
            normals[y * w + x] = [n.x as f32, n.y as f32, n.z as f32];
        }
    }
    normals
}

/// Rotates camera-frame normals of `camera` into the world frame (`n_world = Rᵀ n_cam`);
/// zero normals stay zero.
pub fn normals_to_world(camera: &Camera, normals: &[[f32; 3]]) -> Vec<[f32; 3]> {
    let to_world = camera.rotation.transpose();
    normals
        .iter()
        .map(|n| {
            let v = to_world * DVec3::new(n[0] as f64, n[1] as f64, n[2] as f64);
            [v.x as f32, v.y as f32, v.z as f32]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::TempDir;
    use glam::DMat3;
    use s2smvs_geometry::Intrinsics;

    #[test]
    fn depth_map_round_trips_with_colmaps_header() {
        let tmp = TempDir::new("colmap-depth");
        let path = tmp.join("view.png.geometric.bin");
        let depth: Vec<f32> = (0..6).map(|i| 1.0 + i as f32).collect();
        write_depth_map(&path, 3, 2, &depth).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[..6], b"3&2&1&");
        assert_eq!(bytes.len(), 6 + 6 * 4);
        assert_eq!(&bytes[6..10], &1f32.to_le_bytes());
        assert_eq!(read_depth_map(&path).unwrap(), (3, 2, depth));
    }

    #[test]
    fn normal_map_is_planar_on_disk_and_round_trips() {
        let tmp = TempDir::new("colmap-normal");
        let path = tmp.join("n.bin");
        let normals: Vec<[f32; 3]> = (0..6).map(|i| [i as f32, 10.0 + i as f32, 20.0 + i as f32]).collect();
        write_normal_map(&path, 3, 2, &normals).unwrap();
        let map = read_dense_map(&path).unwrap();
        assert_eq!((map.width, map.height, map.channels), (3, 2, 3));
        // Mat::Get(row 1, col 2, slice 1) = data[1·W·H + 1·W + 2]: pixel 5's y component.
        assert_eq!(map.data[6 + 3 + 2], 15.0);
        assert_eq!(read_normal_map(&path).unwrap(), (3, 2, normals));
        assert!(read_depth_map(&path).unwrap_err().to_string().contains("channels"));
    }

    #[test]
    fn refuses_bad_headers_and_lengths() {
        let tmp = TempDir::new("colmap-bad");
        let path = tmp.join("d.bin");
        for (bytes, reason) in [
            (b"3&2&".to_vec(), "header"),
            (b"3&0&1&".to_vec(), "dimension"),
            (b"3&x&1&".to_vec(), "dimension"),
            ([b"2&1&1&".as_slice(), &[0u8; 7]].concat(), "data bytes"),
            (b"99999999999&99999999999&99999999999&".to_vec(), "data bytes"),
        ] {
            std::fs::write(&path, bytes).unwrap();
            let err = read_dense_map(&path).unwrap_err().to_string();
            assert!(err.contains("d.bin") && err.contains(reason), "{err}");
        }
        assert!(write_depth_map(&path, 3, 3, &[1.0; 8]).is_err());
    }

    fn camera(w: u32, h: u32) -> Camera {
        Camera {
            intrinsics: Intrinsics { fx: 60.0, fy: 55.0, cx: w as f64 / 2.0 + 1.5, cy: h as f64 / 2.0 - 2.0 },
            rotation: DMat3::from_rotation_y(0.3) * DMat3::from_rotation_x(-0.2),
            translation: DVec3::new(0.1, -0.2, 0.5),
            width: w,
            height: h,
        }
    }

    /// Depth of the plane `n·X = c` (camera frame) along each pixel's ray.
    fn plane_depth(cam: &Camera, n: DVec3, c: f64) -> Vec<f32> {
        let k_inv = cam.intrinsics.inverse_matrix();
        let (w, h) = (cam.width as usize, cam.height as usize);
        (0..w * h)
            .map(|i| {
                let ray = k_inv * DVec3::new((i % w) as f64 + 0.5, (i / w) as f64 + 0.5, 1.0);
                (c / n.dot(ray)) as f32
            })
            .collect()
    }

    #[test]
    fn normals_of_a_tilted_plane_are_the_plane_normal_facing_the_camera() {
        let cam = camera(40, 30);
        // The plane's normal points away from the camera; the estimate must flip it.
        let n = DVec3::new(0.3, -0.4, 1.0).normalize();
        let mut depth = plane_depth(&cam, n, 5.0);
        depth[7 * 40 + 9] = 0.0;
        depth[0] = f32::NAN;
        let normals = normals_from_depth(&cam, &depth);
        for (i, got) in normals.iter().enumerate() {
            if i == 7 * 40 + 9 || i == 0 {
                assert_eq!(*got, [0.0; 3]);
                continue;
            }
            let got = DVec3::new(got[0] as f64, got[1] as f64, got[2] as f64);
            assert!((got + n).length() < 1e-4, "pixel {i}: {got:?} vs {:?}", -n);
        }
        let world = normals_to_world(&cam, &normals);
        let expected = cam.rotation.transpose() * -n;
        let w = world[5 * 40 + 5];
        assert!((DVec3::new(w[0] as f64, w[1] as f64, w[2] as f64) - expected).length() < 1e-4);
    }

    #[test]
    fn isolated_pixels_have_no_normal() {
        let cam = camera(3, 3);
        let mut depth = vec![0.0; 9];
        depth[4] = 2.0;
        assert!(normals_from_depth(&cam, &depth).iter().all(|n| *n == [0.0; 3]));
    }
}

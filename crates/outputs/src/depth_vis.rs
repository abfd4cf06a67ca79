//! Depth previews: inverse depth through the turbo colour map.
//!
//! Inverse depth spreads near detail over more colours than depth does, and stretching
//! between the 2nd and 98th percentile keeps a few stray far or near pixels from washing
//! the rest out. Near is warm (red), far is cold (blue); invalid pixels are black, which
//! turbo itself never produces.

use crate::{write_atomic_with, OutputError};
use image::codecs::png::PngEncoder;
use image::{ExtendedColorType, ImageEncoder};
use std::io;
use std::path::Path;

const LOW_PERCENTILE: f64 = 0.02;
const HIGH_PERCENTILE: f64 = 0.98;

/// Writes a `width x height` depth map (row-major; 0 or non-finite = invalid) as an 8-bit
/// RGB PNG preview.
pub fn depth_to_turbo_png(path: &Path, width: u32, height: u32, depth: &[f32]) -> Result<(), OutputError> {
    if width as usize * height as usize != depth.len() {
        return Err(OutputError::refused(
            path,
            format!(
                "a {width}x{height} depth map needs {} values, got {}",
                width as u64 * height as u64,
                depth.len()
            ),
        ));
    }
    let rgb = colorize(depth);
    write_atomic_with(path, |w| {
        PngEncoder::new(w).write_image(&rgb, width, height, ExtendedColorType::Rgb8).map_err(io::Error::other)
    })
}

fn is_valid(d: f32) -> bool {
    d.is_finite() && d > 0.0
}

/// Interleaved RGB bytes for `depth`.
fn colorize(depth: &[f32]) -> Vec<u8> {
    let mut inverse: Vec<f32> = depth.iter().filter(|&&d| is_valid(d)).map(|&d| 1.0 / d).collect();
    let range = (percentile(&mut inverse, LOW_PERCENTILE), percentile(&mut inverse, HIGH_PERCENTILE));
    depth
        .iter()
        .flat_map(|&d| match range {
            (Some(lo), Some(hi)) if is_valid(d) => {
                // A constant map has no spread to stretch; show it mid-scale.
                let t = if hi > lo { (1.0 / d - lo) / (hi - lo) } else { 0.5 };
                turbo(t as f64)
            }
            _ => [0, 0, 0],
        })
        .collect()
}

/// Nearest-rank percentile `q` in [0, 1]; reorders `values`.
fn percentile(values: &mut [f32], q: f64) -> Option<f32> {
    if values.is_empty() {
        return None;
    }
    let k = ((values.len() - 1) as f64 * q).round() as usize;
    Some(*values.select_nth_unstable_by(k, f32::total_cmp).1)
}

/// Turbo colour map (Anton Mikhailov, Google, 2019,
/// <https://ai.googleblog.com/2019/08/turbo-improved-rainbow-colormap-for.html>) via the
/// published degree-5 polynomial fit by Ruofei Du
/// (<https://gist.github.com/mikhailov-work/0d177465a8151eb6ede1768d51d476c7>, Apache-2.0);
/// coefficients in increasing powers of `t`, `t` clamped to [0, 1].
fn turbo(t: f64) -> [u8; 3] {
    const COEFFICIENTS: [[f64; 6]; 3] = [
        [0.13572138, 4.61539260, -42.66032258, 132.13108234, -152.94239396, 59.28637943],
        [0.09140261, 2.19418839, 4.84296658, -14.18503333, 4.27729857, 2.82956604],
        [0.10667330, 12.64194608, -60.58204836, 110.36276771, -89.90310912, 27.34824973],
    ];
    let t = t.clamp(0.0, 1.0);
    COEFFICIENTS.map(|c| {
        let value = c.iter().rev().fold(0.0, |acc, &k| acc * t + k);
        (value.clamp(0.0, 1.0) * 255.0).round() as u8
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::TempDir;

    #[test]
    fn turbo_runs_from_blue_through_green_to_red() {
        let [r, g, b] = turbo(0.15);
        assert!(b > g && g > r, "{:?}", [r, g, b]);
        let [r, g, b] = turbo(0.5);
        assert!(g > 240 && g > r && r > b, "{:?}", [r, g, b]);
        let [r, g, b] = turbo(1.0);
        assert!(r > 100 && g < 30 && b < 30, "{:?}", [r, g, b]);
    }

    #[test]
    fn near_is_warm_far_is_cold_invalid_is_black() {
        let tmp = TempDir::new("depth-vis");
        let path = tmp.join("depth.png");
        // A ramp of depths with the far and near extremes placed first and last, plus holes.
        let mut depth: Vec<f32> = (0..100).map(|i| 10.0 - i as f32 * 0.09).collect();
        depth[10] = 0.0;
        depth[11] = f32::NAN;
        depth[12] = f32::INFINITY;
        depth_to_turbo_png(&path, 20, 5, &depth).unwrap();
        let img = image::open(&path).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (20, 5));
        // Depth 5.05 of a 1.09-10 ramp sits at about 0.15 of the inverse-depth range.
        let far = img.get_pixel(15, 2).0;
        let near = img.get_pixel(19, 4).0;
        assert!(far[2] > far[0], "far should be blue: {far:?}");
        assert!(near[0] > near[2], "near should be red: {near:?}");
        for x in 10..13 {
            assert_eq!(img.get_pixel(x, 0).0, [0, 0, 0]);
        }
    }

    #[test]
    fn all_invalid_is_black_and_wrong_size_is_refused() {
        let tmp = TempDir::new("depth-vis-empty");
        let path = tmp.join("d.png");
        depth_to_turbo_png(&path, 2, 2, &[0.0; 4]).unwrap();
        assert!(image::open(&path).unwrap().to_rgb8().pixels().all(|p| p.0 == [0, 0, 0]));
        let err = depth_to_turbo_png(&tmp.join("e.png"), 3, 2, &[1.0; 4]).unwrap_err();
        assert!(err.to_string().contains("e.png"));
    }
}

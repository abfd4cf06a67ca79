//! Depth and confidence from the processing size to each image's own size.
//!
//! Depth: bilinear in log depth over the valid taps, relative to the tap nearest to the
//! output pixel: the output is invalid where that nearest pixel is invalid (so holes
//! keep their shape instead of being filled from their borders), and a tap whose depth
//! differs from the nearest tap's by more than 5% is left out like an invalid one. Such
//! a jump between neighbouring pixels is a depth edge (a smooth surface, even at 80° to
//! the view, changes by about 1% per pixel); interpolating across it would invent points
//! floating between foreground and background. Confidence: bilinear over the same taps,
//! 0 where the depth is invalid. At equal sizes both maps come out exactly as they went
//! in. Sample positions follow MODEL.md §0: output pixel `x` has its centre at
//! `(x + 0.5) · W_in / W_out` in input coordinates, the same mapping as
//! `Camera::resized`, so a depth stays attached to the ray it was measured on.

/// Neighbouring processing pixels whose log depths differ by more than this are not
/// interpolated between.
const EDGE_LOG_DEPTH: f64 = 0.05;

/// A map of `width x height` pixels, row-major.
#[derive(Debug, Clone, Copy)]
pub struct Size {
    pub width: u32,
    pub height: u32,
}

/// One output coordinate along an axis: the nearest input index and the two bilinear
/// taps with their weights.
struct AxisSample {
    nearest: usize,
    taps: [(usize, f64); 2],
}

fn axis(input: u32, output: u32) -> Vec<AxisSample> {
    let scale = input as f64 / output as f64;
    let last = input as usize - 1;
    (0..output)
        .map(|i| {
            let centre = (i as f64 + 0.5) * scale;
            let position = centre - 0.5;
            let low = position.floor();
            let t = position - low;
            let clamp = |v: f64| (v.max(0.0) as usize).min(last);
            AxisSample {
                nearest: clamp(centre.floor()),
                taps: [(clamp(low), 1.0 - t), (clamp(low + 1.0), t)],
            }
        })
        .collect()
}

fn valid(d: f32) -> bool {
    d.is_finite() && d > 0.0
}

/// `(depth, confidence)` of one view resampled from `from` to `to`; inputs are
/// `from.width · from.height` values, depth 0 (or non-finite) where invalid.
pub fn resample(depth: &[f32], confidence: &[f32], from: Size, to: Size) -> (Vec<f32>, Vec<f32>) {
    let n = from.width as usize * from.height as usize;
    assert!(depth.len() == n && confidence.len() == n, "resample: maps do not match {from:?}");
    let (xs, ys) = (axis(from.width, to.width), axis(from.height, to.height));
    let w = from.width as usize;
    let pixels = to.width as usize * to.height as usize;
    let (mut out_depth, mut out_confidence) = (vec![0.0f32; pixels], vec![0.0f32; pixels]);
    for (y, sy) in ys.iter().enumerate() {
        for (x, sx) in xs.iter().enumerate() {
            let nearest = depth[sy.nearest * w + sx.nearest];
            if !valid(nearest) {
                continue;
            }
            let reference = (nearest as f64).ln();
            let (mut log_sum, mut confidence_sum, mut weights) = (0.0, 0.0, 0.0);
            for &(ty, wy) in &sy.taps {
                for &(tx, wx) in &sx.taps {
                    let weight = wx * wy;
                    let d = depth[ty * w + tx];
                    if weight == 0.0 || !valid(d) {
                        continue;
                    }
                    let offset = (d as f64).ln() - reference;
                    if offset.abs() > EDGE_LOG_DEPTH {
                        continue;
                    }
                    log_sum += weight * offset;
                    confidence_sum += weight * confidence[ty * w + tx] as f64;
                    weights += weight;
                }
            }
            // The nearest tap always has weight ≥ 1/4 and offset 0, so `weights` > 0.
            let i = y * to.width as usize + x;
            out_depth[i] = (nearest as f64 * (log_sum / weights).exp()) as f32;
            out_confidence[i] = (confidence_sum / weights) as f32;
        }
    }
    (out_depth, out_confidence)
}

/// Plain bilinear resampling of `[H, W, C]` maps (the network's point map), with the
/// same pixel-centre taps as the depth.
pub fn resample_channels(values: &[f32], channels: usize, from: Size, to: Size) -> Vec<f32> {
    let (xs, ys) = (axis(from.width, to.width), axis(from.height, to.height));
    let w = from.width as usize;
    let mut out = vec![0.0f32; to.width as usize * to.height as usize * channels];
    for (y, sy) in ys.iter().enumerate() {
        for (x, sx) in xs.iter().enumerate() {
            let o = (y * to.width as usize + x) * channels;
            for &(ty, wy) in &sy.taps {
                for &(tx, wx) in &sx.taps {
                    let i = (ty * w + tx) * channels;
                    for c in 0..channels {
                        out[o + c] += (wx * wy) as f32 * values[i + c];
                    }
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const SMALL: Size = Size { width: 4, height: 3 };

    #[test]
    fn equal_sizes_copy_exactly() {
        let depth: Vec<f32> = (0..12).map(|i| if i == 5 { 0.0 } else { 1.0 + i as f32 * 0.37 }).collect();
        let confidence: Vec<f32> = (0..12).map(|i| i as f32 * 0.1).collect();
        let (d, c) = resample(&depth, &confidence, SMALL, SMALL);
        assert_eq!(d, depth);
        let expected: Vec<f32> =
            confidence.iter().zip(&depth).map(|(c, d)| if *d > 0.0 { *c } else { 0.0 }).collect();
        assert_eq!(c, expected);
    }

    #[test]
    fn enlarging_interpolates_log_depth_and_keeps_holes_and_edges() {
        // A plane whose depth grows by 1% per column, a hole at (3, 0), a far
        // background in the bottom row.
        let mut depth: Vec<f32> = (0..12).map(|i| 2.0 * 1.01f32.powi(i % 4)).collect();
        depth[3] = 0.0;
        depth[8..12].fill(20.0);
        let confidence = vec![0.5; 12];
        let to = Size { width: 8, height: 6 };
        let (d, c) = resample(&depth, &confidence, SMALL, to);
        // Output (1, 2) sits between input columns 0 and 1 (centre at input x 0.75):
        // the geometric mean in between, exactly log-linear.
        let expected = 2.0 * 1.01f64.powf(0.25);
        assert!((d[2 * 8 + 1] as f64 - expected).abs() < 1e-6, "{}", d[2 * 8 + 1]);
        // The hole keeps its footprint: outputs whose nearest input is (3, 0) are invalid.
        for (x, y) in [(6, 0), (7, 0), (6, 1), (7, 1)] {
            assert_eq!((d[y * 8 + x], c[y * 8 + x]), (0.0, 0.0), "({x}, {y})");
        }
        // Across the foreground/background edge nothing in between appears.
        for v in d.iter().filter(|v| **v > 0.0) {
            assert!(*v < 2.1 || *v == 20.0, "flying depth {v}");
        }
        assert!(c.iter().zip(&d).all(|(c, d)| (*d > 0.0) == (*c == 0.5)));
    }

    #[test]
    fn shrinking_samples_the_nearest_taps() {
        let depth: Vec<f32> = (0..12).map(|i| 3.0 + (i % 4) as f32 * 0.01).collect();
        let (d, _) = resample(&depth, &[1.0; 12], SMALL, Size { width: 2, height: 1 });
        // Output x 0 is centred at input x 1.0, between columns 0 and 1.
        let expected = ((3.0f64.ln() + 3.01f64.ln()) / 2.0).exp();
        assert!((d[0] as f64 - expected).abs() < 1e-6, "{d:?}");
    }
}

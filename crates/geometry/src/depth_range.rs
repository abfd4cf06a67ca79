use crate::{Camera, GeometryError};

/// Depth interval `[min, max]` of the log-spaced hypotheses (MODEL.md §1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthRange {
    pub min: f64,
    pub max: f64,
}

/// Camera-centre distances to view 0 below this fraction of the scene's extent count as
/// zero: they are what a duplicated pose or rounding leaves, not a baseline.
const BASELINE_EPSILON: f64 = 1e-9;

/// Baselines `b_i = ‖c_i − c_0‖`, i = 1..V−1, and the length they are compared with to
/// decide whether any is real: the largest camera-centre distance from the origin, or 1.
fn baselines(cameras: &[Camera]) -> (Vec<f64>, f64) {
    let c0 = cameras[0].centre();
    let extent = cameras.iter().map(|c| c.centre().length()).fold(1.0f64, f64::max);
    (cameras[1..].iter().map(|c| (c.centre() - c0).length()).collect(), extent)
}

fn real_baselines(cameras: &[Camera]) -> Result<Vec<f64>, GeometryError> {
    if cameras.len() < 2 {
        return Err(GeometryError::NoBaseline { views: cameras.len(), max_baseline: 0.0 });
    }
    let (all, extent) = baselines(cameras);
    let max_baseline = all.iter().cloned().fold(0.0, f64::max);
    let real: Vec<f64> = all.into_iter().filter(|b| *b > BASELINE_EPSILON * extent).collect();
    if real.is_empty() {
        return Err(GeometryError::NoBaseline { views: cameras.len(), max_baseline });
    }
    Ok(real)
}

/// Scene scale `s = mean_i b_i` (MODEL.md §1), the unit of ray origins in the ray map.
/// Views at view 0's position contribute no baseline and are left out of the mean.
pub fn scene_scale(cameras: &[Camera]) -> Result<f64, GeometryError> {
    let b = real_baselines(cameras)?;
    Ok(b.iter().sum::<f64>() / b.len() as f64)
}

impl DepthRange {
    pub fn new(min: f64, max: f64) -> Result<Self, GeometryError> {
        if !(min.is_finite() && max.is_finite() && min > 0.0 && max > min) {
            return Err(GeometryError::BadDepthRange { min, max });
        }
        Ok(DepthRange { min, max })
    }

    /// MVSAnywhere's heuristic anchored on view 0 at processing size:
    /// `d_min = min b_i fx_0 / W`, `d_max = max b_i fx_0 / (0.01 W)`.
    pub fn from_baselines(cameras: &[Camera]) -> Result<Self, GeometryError> {
        let b = real_baselines(cameras)?;
        let per_pixel = cameras[0].intrinsics.fx / cameras[0].width as f64;
        let min_b = b.iter().cloned().fold(f64::INFINITY, f64::min);
        let max_b = b.iter().cloned().fold(0.0, f64::max);
        DepthRange::new(min_b * per_pixel, max_b * per_pixel / 0.01)
    }

    pub fn log_span(&self) -> f64 {
        (self.max / self.min).ln()
    }

    /// Depth at continuous hypothesis index `j` of `count`: `exp(log d_min + log(d_max/d_min) j/(T−1))`.
    pub fn depth_at(&self, j: f64, count: usize) -> f64 {
        let t = if count > 1 { j / (count - 1) as f64 } else { 0.0 };
        (self.min.ln() + self.log_span() * t).exp()
    }

    /// The `count` log-spaced hypotheses `d_0 = min … d_{T−1} = max`.
    pub fn hypotheses(&self, count: usize) -> Vec<f64> {
        (0..count).map(|j| self.depth_at(j as f64, count)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Intrinsics;
    use glam::{DMat3, DVec3};

    fn at(x: f64) -> Camera {
        Camera {
            intrinsics: Intrinsics { fx: 400.0, fy: 400.0, cx: 200.0, cy: 150.0 },
            rotation: DMat3::IDENTITY,
            translation: DVec3::new(-x, 0.0, 0.0),
            width: 400,
            height: 300,
        }
    }

    #[test]
    fn range_follows_the_baseline_heuristic() {
        let r = DepthRange::from_baselines(&[at(0.0), at(0.5), at(2.0)]).unwrap();
        assert!((r.min - 0.5).abs() < 1e-12, "{r:?}");
        assert!((r.max - 200.0).abs() < 1e-9, "{r:?}");
        assert!((scene_scale(&[at(0.0), at(0.5), at(2.0)]).unwrap() - 1.25).abs() < 1e-12);
        let h = r.hypotheses(128);
        assert!((h[0] - r.min).abs() < 1e-12 && (h[127] - r.max).abs() < 1e-9);
        let ratio = h[1] / h[0];
        assert!(h.windows(2).all(|w| ((w[1] / w[0]) - ratio).abs() < 1e-9));
    }

    #[test]
    fn no_baseline_is_an_error_not_a_guess() {
        assert!(matches!(DepthRange::from_baselines(&[at(0.0)]), Err(GeometryError::NoBaseline { .. })));
        assert!(matches!(
            DepthRange::from_baselines(&[at(1.0), at(1.0)]),
            Err(GeometryError::NoBaseline { .. })
        ));
        // A duplicated view 0 does not drag d_min to zero.
        let r = DepthRange::from_baselines(&[at(0.0), at(0.0), at(1.0)]).unwrap();
        assert!(r.min > 0.0);
        assert!(DepthRange::new(2.0, 1.0).is_err() && DepthRange::new(0.0, 1.0).is_err());
    }
}

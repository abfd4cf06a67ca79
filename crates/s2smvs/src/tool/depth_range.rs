//! Each chunk's depth range (the span of its depth hypotheses).
//!
//! In order of precedence:
//! 1. `--depth-range MIN MAX`, for every chunk;
//! 2. classical mode with a sparse model: the depths of the sparse points the chunk's
//!    views observe, each measured in the view that observes it (camera-frame z), from
//!    their 1st to 99th percentile, then divided and multiplied by 1.5. The percentiles
//!    drop stray triangulations; the widening keeps surfaces just beyond the
//!    sparse points (walls behind, the ground in front), which SfM covers unevenly. At
//!    least 20 such observations are needed, else rule 3 applies;
//! 3. MODEL.md §1: `DepthRange::from_baselines` on the chunk's rebased processing-size
//!    cameras (the network always uses this or rule 1: it was trained on it).
//!
//! A COLMAP point is observed by the views of its track. Points from a camera JSON file
//! have no tracks; they count as observed by every view they project into (in front of
//! the camera, inside the image), which ignores occlusion: occluded points lie farther
//! away, so they can only widen the range.

use s2smvs_geometry::{Camera, DepthRange, GeometryError};
use s2smvs_input::InputScene;
use serde::{Deserialize, Serialize};

const PERCENTILES: (f64, f64) = (0.01, 0.99);
const WIDENING: f64 = 1.5;
const MIN_OBSERVATIONS: usize = 20;

/// Where a chunk's range came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RangeSource {
    User,
    /// From this many point observations in the chunk's views.
    SparsePoints {
        observations: usize,
    },
    Baselines,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ChosenRange {
    pub min: f64,
    pub max: f64,
    pub source: RangeSource,
}

impl ChosenRange {
    pub fn range(&self) -> DepthRange {
        DepthRange { min: self.min, max: self.max }
    }
}

/// The camera-frame depths of the sparse points each view observes.
pub struct SparseDepths {
    per_view: Vec<Vec<f64>>,
}

impl SparseDepths {
    pub fn new(scene: &InputScene) -> SparseDepths {
        let mut per_view = vec![Vec::new(); scene.views.len()];
        for point in &scene.points {
            let mut record = |view: usize| {
                let camera = &scene.views[view].camera;
                let z = camera.world_to_camera(point.xyz).z;
                if z > 0.0 && z.is_finite() && (!point.views.is_empty() || inside(camera, point.xyz)) {
                    per_view[view].push(z);
                }
            };
            if point.views.is_empty() {
                (0..scene.views.len()).for_each(&mut record);
            } else {
                point.views.iter().copied().for_each(&mut record);
            }
        }
        SparseDepths { per_view }
    }

    /// Rule 2 for the views of one chunk, or None when they observe too few points.
    fn range_of(&self, views: &[usize]) -> Option<ChosenRange> {
        let mut depths: Vec<f64> = views.iter().flat_map(|&v| self.per_view[v].iter().copied()).collect();
        if depths.len() < MIN_OBSERVATIONS {
            return None;
        }
        depths.sort_by(f64::total_cmp);
        let at = |q: f64| depths[((depths.len() - 1) as f64 * q).round() as usize];
        let (lo, hi) = (at(PERCENTILES.0) / WIDENING, at(PERCENTILES.1) * WIDENING);
        let source = RangeSource::SparsePoints { observations: depths.len() };
        DepthRange::new(lo, hi).ok().map(|_| ChosenRange { min: lo, max: hi, source })
    }
}

fn inside(camera: &Camera, world: glam::DVec3) -> bool {
    let p = camera.camera_to_image(camera.world_to_camera(world));
    p.x >= 0.0 && p.y >= 0.0 && p.x <= camera.width as f64 && p.y <= camera.height as f64
}

/// The range of one chunk: `views` index the scene, `rebased` are their processing-size
/// cameras rebased on the chunk's view 0. `sparse` is None where rule 2 is not allowed.
pub fn choose(
    user: Option<DepthRange>,
    sparse: Option<&SparseDepths>,
    views: &[usize],
    rebased: &[Camera],
) -> Result<ChosenRange, GeometryError> {
    if let Some(r) = user {
        return Ok(ChosenRange { min: r.min, max: r.max, source: RangeSource::User });
    }
    if let Some(r) = sparse.and_then(|s| s.range_of(views)) {
        return Ok(r);
    }
    let r = DepthRange::from_baselines(rebased)?;
    Ok(ChosenRange { min: r.min, max: r.max, source: RangeSource::Baselines })
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::{DMat3, DVec3};
    use s2smvs_geometry::Intrinsics;
    use s2smvs_input::{InputView, SparsePoint};

    fn camera(x: f64) -> Camera {
        Camera {
            intrinsics: Intrinsics { fx: 100.0, fy: 100.0, cx: 50.0, cy: 50.0 },
            rotation: DMat3::IDENTITY,
            translation: DVec3::new(-x, 0.0, 0.0),
            width: 100,
            height: 100,
        }
    }

    fn scene(points: Vec<SparsePoint>) -> InputScene {
        let views = (0..3)
            .map(|i| InputView {
                image_id: i + 1,
                name: format!("{i}.png"),
                stem: format!("{i}"),
                image_path: format!("{i}.png").into(),
                camera: camera(i as f64 * 0.5),
            })
            .collect();
        InputScene { views, points }
    }

    fn point(z: f64, views: Vec<usize>) -> SparsePoint {
        SparsePoint { xyz: DVec3::new(0.5, 0.0, z), rgb: [0; 3], error: 0.0, views }
    }

    #[test]
    fn sparse_points_give_widened_percentiles_of_the_chunks_observations() {
        // Depths 2..=11 seen by views 0 and 1; a far outlier seen only by view 2.
        let mut points: Vec<SparsePoint> =
            (0..100).map(|i| point(2.0 + i as f64 * 0.09, vec![0, 1])).collect();
        points.push(point(1000.0, vec![2]));
        let s = scene(points);
        let sparse = SparseDepths::new(&s);
        let cams: Vec<Camera> = s.cameras();
        let r = choose(None, Some(&sparse), &[0, 1], &cams[..2]).unwrap();
        assert_eq!(r.source, RangeSource::SparsePoints { observations: 200 });
        assert!((r.min - 2.0 / 1.5).abs() < 0.1 && (r.max - 10.91 * 1.5).abs() < 0.2, "{r:?}");
        // The user's range wins; without points (or without rule 2) the baselines decide.
        let user = DepthRange::new(1.0, 2.0).unwrap();
        assert_eq!(choose(Some(user), Some(&sparse), &[0, 1], &cams).unwrap().source, RangeSource::User);
        let fallback = choose(None, None, &[0, 1], &cams[..2]).unwrap();
        assert_eq!(fallback.source, RangeSource::Baselines);
        assert_eq!(fallback.range(), DepthRange::from_baselines(&cams[..2]).unwrap());
        let too_few = choose(None, Some(&sparse), &[2], &cams[..2]).unwrap();
        assert_eq!(too_few.source, RangeSource::Baselines);
    }

    #[test]
    fn trackless_points_count_where_they_are_visible() {
        // 30 points at depth 4 in front of every camera, 30 behind them: only the former count.
        let mut points: Vec<SparsePoint> = (0..30).map(|_| point(4.0, vec![])).collect();
        points.extend((0..30).map(|_| point(-4.0, vec![])));
        let s = scene(points);
        let sparse = SparseDepths::new(&s);
        let r = choose(None, Some(&sparse), &[0], &s.cameras()).unwrap();
        assert_eq!(r.source, RangeSource::SparsePoints { observations: 30 });
        assert!((r.min - 4.0 / 1.5).abs() < 1e-9 && (r.max - 6.0).abs() < 1e-9);
    }
}

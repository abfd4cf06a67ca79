//! Which views are reconstructed together.
//!
//! The engine reconstructs a chunk of views at once, in the frame of the chunk's view 0.
//! Rules:
//! - no more views than `per_chunk`: one chunk of all views in input order (COLMAP
//!   IMAGE_ID ascending, camera-JSON list order), so view 0 is the first image;
//! - otherwise chunks are built greedily: the first view (in input order) that no chunk
//!   has reconstructed yet is the anchor (the chunk's view 0), joined by its
//!   `per_chunk − 1` best-overlapping other views, reconstructed or not, since they are
//!   its best matching partners either way. Each view's outputs come from the FIRST
//!   chunk that contains it (its anchor chunk or an earlier one).
//!
//! Why not one chunk per view, each view the anchor of its own best partners? On the 19
//! monstree photos (8 views per chunk, 224x168) that takes 19 chunks for 90.2% of the
//! sparse-point observations within 5% of our depth; this rule takes 7 chunks for
//! 89.8%. Picking instead the anchors whose chunks would cover the most views not yet
//! done takes 4 chunks but falls to 86.8%: those anchors sit at the edge of the capture,
//! and the views they cover on the far side of their chunk come out worst (the engine
//! builds its global volume in the anchor's frustum).
//!
//! Overlap: with a sparse model, the number of points two views both observe whose
//! triangulation angle (between the rays from the two camera centres) is at least 1°,
//! as COLMAP picks source images for its dense stereo: points seen from (almost) the
//! same place give no parallax. Views sharing no point with the anchor are left out of
//! its chunk (the chunk is smaller), since they cannot help it. Without tracks, and to
//! order views with equal counts, a geometric score ranks views that look the same way
//! from nearby first: `max(0, cos ∠(axes)) / (1 + distance / typical spacing)`, with the
//! typical spacing the median distance between a camera and its nearest neighbour.

use glam::DVec3;
use s2smvs_input::InputScene;
use std::cmp::Ordering;
use std::collections::HashMap;

/// Points seen at a smaller angle from two views do not count towards their overlap.
const MIN_TRIANGULATION_ANGLE_DEG: f64 = 1.0;

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Chunk {
    /// Indices into the scene's views; the first is the anchor (the chunk's view 0).
    pub views: Vec<usize>,
    /// The views whose outputs come from this chunk, ascending.
    pub outputs: Vec<usize>,
}

/// Splits the scene's views into chunks of at most `per_chunk` (at least 2) views.
pub fn plan(scene: &InputScene, per_chunk: usize) -> Vec<Chunk> {
    let n = scene.views.len();
    if n <= per_chunk {
        let all: Vec<usize> = (0..n).collect();
        return vec![Chunk { views: all.clone(), outputs: all }];
    }
    let overlap = Overlap::new(scene);
    let mut done = vec![false; n];
    let mut chunks = Vec::new();
    while let Some(anchor) = done.iter().position(|d| !d) {
        let mut views = vec![anchor];
        views.extend(overlap.best_partners(anchor, per_chunk - 1));
        let mut outputs: Vec<usize> = views.iter().copied().filter(|&v| !done[v]).collect();
        outputs.sort_unstable();
        outputs.iter().for_each(|&v| done[v] = true);
        chunks.push(Chunk { views, outputs });
    }
    chunks
}

/// Each view's `count` best partners by the same ranking, ascending: the views fusion
/// checks its pixels against (`s2smvs_outputs::fuse_streaming`). With no more views than
/// `count + 1`, every other view.
pub fn neighbours(scene: &InputScene, count: usize) -> Vec<Vec<usize>> {
    let n = scene.views.len();
    if n <= count + 1 {
        return (0..n).map(|v| (0..n).filter(|&j| j != v).collect()).collect();
    }
    let overlap = Overlap::new(scene);
    (0..n)
        .map(|v| {
            let mut partners = overlap.best_partners(v, count);
            partners.sort_unstable();
            partners
        })
        .collect()
}

/// Pairwise overlap scores, kept sparse (memory linear in the views and tracks): shared
/// points only for the pairs that share any, the geometric score computed when asked.
struct Overlap {
    /// `shared[i]`: `(j, points seen by i and j at a useful angle)`, for the j with any.
    shared: Vec<HashMap<usize, u32>>,
    /// Whether the scene has tracks at all (else only the geometric score ranks).
    tracks: bool,
    centres: Vec<DVec3>,
    /// Optical axes in the world.
    axes: Vec<DVec3>,
    /// The median distance between a camera and its nearest neighbour.
    spacing: f64,
}

impl Overlap {
    fn new(scene: &InputScene) -> Overlap {
        let n = scene.views.len();
        let centres: Vec<DVec3> = scene.views.iter().map(|v| v.camera.centre()).collect();
        let min_cos = MIN_TRIANGULATION_ANGLE_DEG.to_radians().cos();
        let mut shared = vec![HashMap::new(); n];
        for point in &scene.points {
            let rays: Vec<DVec3> =
                point.views.iter().map(|&v| (point.xyz - centres[v]).normalize()).collect();
            for (a, &i) in point.views.iter().enumerate() {
                for (b, &j) in point.views.iter().enumerate().skip(a + 1) {
                    if rays[a].dot(rays[b]) <= min_cos {
                        *shared[i].entry(j).or_insert(0) += 1;
                        *shared[j].entry(i).or_insert(0) += 1;
                    }
                }
            }
        }
        let tracks = scene.points.iter().any(|p| !p.views.is_empty());
        // The optical axis in the world is the third row of R (R maps world to camera).
        let axes = scene.views.iter().map(|v| v.camera.rotation.row(2).normalize()).collect();
        let mut nearest: Vec<f64> = (0..n)
            .map(|i| {
                (0..n)
                    .filter(|&j| j != i)
                    .map(|j| centres[i].distance(centres[j]))
                    .fold(f64::INFINITY, f64::min)
            })
            .filter(|d| d.is_finite() && *d > 0.0)
            .collect();
        nearest.sort_by(f64::total_cmp);
        let spacing = nearest.get(nearest.len() / 2).copied().unwrap_or(1.0);
        Overlap { shared, tracks, centres, axes, spacing }
    }

    fn shared(&self, i: usize, j: usize) -> u32 {
        self.shared[i].get(&j).copied().unwrap_or(0)
    }

    fn geometric(&self, i: usize, j: usize) -> f64 {
        self.axes[i].dot(self.axes[j]).max(0.0)
            / (1.0 + self.centres[i].distance(self.centres[j]) / self.spacing)
    }

    /// At most `count` other views, best partner first; with tracks, only those sharing a
    /// point (any of them if none does, so that the anchor is never alone).
    fn best_partners(&self, anchor: usize, count: usize) -> Vec<usize> {
        let mut others: Vec<usize> = if self.tracks && !self.shared[anchor].is_empty() {
            self.shared[anchor].keys().copied().collect()
        } else {
            (0..self.centres.len()).filter(|&j| j != anchor).collect()
        };
        let order = |&a: &usize, &b: &usize| {
            let (sa, sb) = (self.shared(anchor, a), self.shared(anchor, b));
            let (ga, gb) = (self.geometric(anchor, a), self.geometric(anchor, b));
            sb.cmp(&sa).then(gb.partial_cmp(&ga).unwrap_or(Ordering::Equal)).then(a.cmp(&b))
        };
        // The best `count` without sorting them all: ranking every view for every view
        // would be quadratic in the views times their logarithm.
        if others.len() > count && count > 0 {
            others.select_nth_unstable_by(count - 1, order);
        }
        others.truncate(count);
        others.sort_by(order);
        others
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DMat3;
    use s2smvs_geometry::{Camera, Intrinsics};
    use s2smvs_input::{InputView, SparsePoint};

    /// Cameras on a line along x, all looking down +z, 1 apart.
    fn line_scene(n: usize, points: Vec<SparsePoint>) -> InputScene {
        let views = (0..n)
            .map(|i| InputView {
                image_id: i as u32 + 1,
                name: format!("{i}.png"),
                stem: format!("{i}"),
                image_path: format!("{i}.png").into(),
                camera: Camera {
                    intrinsics: Intrinsics { fx: 100.0, fy: 100.0, cx: 50.0, cy: 50.0 },
                    rotation: DMat3::IDENTITY,
                    translation: DVec3::new(-(i as f64), 0.0, 0.0),
                    width: 100,
                    height: 100,
                },
            })
            .collect();
        InputScene { views, points }
    }

    fn covered_once_each(chunks: &[Chunk], n: usize) {
        let mut outputs: Vec<usize> = chunks.iter().flat_map(|c| c.outputs.clone()).collect();
        outputs.sort_unstable();
        assert_eq!(outputs, (0..n).collect::<Vec<_>>(), "{chunks:?}");
        for c in chunks {
            assert!(c.outputs.iter().all(|v| c.views.contains(v)), "{c:?}");
        }
    }

    #[test]
    fn few_views_make_one_chunk_in_input_order() {
        let scene = line_scene(5, vec![]);
        assert_eq!(plan(&scene, 8), vec![Chunk { views: vec![0, 1, 2, 3, 4], outputs: vec![0, 1, 2, 3, 4] }]);
        assert_eq!(plan(&scene, 5).len(), 1);
    }

    #[test]
    fn without_tracks_the_nearest_views_join_the_anchor() {
        let chunks = plan(&line_scene(10, vec![]), 4);
        assert_eq!(chunks[0].views, vec![0, 1, 2, 3]);
        // View 4 is the first one left; its nearest neighbours are 3 and 5, then 2 and 6.
        assert_eq!(chunks[1].views[0], 4);
        assert_eq!(chunks[1].views[1..3].iter().copied().collect::<std::collections::HashSet<_>>().len(), 2);
        assert!(chunks[1].views.iter().all(|v| (2..=6).contains(v)), "{:?}", chunks[1]);
        covered_once_each(&chunks, 10);
        assert!(chunks.iter().all(|c| c.views.len() == 4));
    }

    #[test]
    fn shared_points_rank_partners_and_exclude_strangers() {
        // Views 0..6; view 0 shares many points with 5, a few with 3, none with the others.
        let at = |x: f64| DVec3::new(x, 0.0, 10.0);
        let mut points: Vec<SparsePoint> = (0..10)
            .map(|_| SparsePoint { xyz: at(2.5), rgb: [0; 3], error: 0.0, views: vec![0, 5] })
            .collect();
        points.extend((0..2).map(|_| SparsePoint {
            xyz: at(1.5),
            rgb: [0; 3],
            error: 0.0,
            views: vec![0, 3],
        }));
        // The other views share a point among themselves only.
        points.push(SparsePoint { xyz: at(1.5), rgb: [0; 3], error: 0.0, views: vec![1, 2, 4, 6] });
        let chunks = plan(&line_scene(7, points), 4);
        assert_eq!(chunks[0].views, vec![0, 5, 3]);
        covered_once_each(&chunks, 7);
    }

    #[test]
    fn points_without_parallax_do_not_count() {
        // Views 0 and 1 at the same place (a duplicated pose) see a point; 0 and 2 see another.
        let mut scene = line_scene(4, vec![]);
        scene.views[1].camera = scene.views[0].camera;
        let point = |views: Vec<usize>| SparsePoint {
            xyz: DVec3::new(1.0, 0.0, 10.0),
            rgb: [0; 3],
            error: 0.0,
            views,
        };
        scene.points = vec![point(vec![0, 1]), point(vec![0, 1]), point(vec![0, 2])];
        let overlap = Overlap::new(&scene);
        assert_eq!(overlap.shared(0, 1), 0);
        assert_eq!(overlap.shared(0, 2), 1);
        assert_eq!(overlap.best_partners(0, 3), vec![2]);
    }

    #[test]
    fn neighbours_are_the_best_partners_ascending() {
        let scene = line_scene(10, vec![]);
        let n = neighbours(&scene, 4);
        assert_eq!(n[0], vec![1, 2, 3, 4]);
        assert_eq!(n[5], vec![3, 4, 6, 7]);
        assert!(n.iter().enumerate().all(|(v, list)| list.len() == 4 && !list.contains(&v)));
        // Few views: every other one.
        assert_eq!(neighbours(&line_scene(3, vec![]), 4), vec![vec![1, 2], vec![0, 2], vec![0, 1]]);
        // The partial selection ranks like a full sort.
        let overlap = Overlap::new(&scene);
        for anchor in 0..10 {
            let all = overlap.best_partners(anchor, 9);
            assert_eq!(overlap.best_partners(anchor, 3), all[..3]);
        }
    }
}

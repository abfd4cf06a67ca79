//! Multi-view consistency fusion of per-view depth maps into one coloured point cloud.
//!
//! Like COLMAP's `stereo_fusion`, a pixel survives only if other views agree on its
//! surface point, and pixels already merged into a point are not used as seeds again
//! (COLMAP's fused-pixel masks), so each surface patch is emitted about once. Simpler than
//! COLMAP: instead of a transitive traversal of the consistency graph, each seed is checked
//! once against each of its view's neighbours (forward-backward), and normals are not
//! compared (ours come from the depth maps themselves, so they carry no independent
//! evidence).
//!
//! [`fuse_streaming`] holds only a bounded number of views at once: seeds are taken view
//! by view in index order, a view's maps are loaded from a [`FusionSource`] when its own
//! turn or a neighbour's comes and dropped once the cache ([`FusionGraph::cache_views`])
//! needs the room (the view used farthest in the future goes first), and points go to a
//! sink as they are made. What persists between views is one bit a pixel for each view
//! that an earlier seed has reached but whose own turn has not come (its fused-pixel
//! mask). [`fuse`] is the same on views in memory, each the neighbour of every other.

use crate::colmap_dense::{normals_from_depth, normals_to_world};
use crate::{OutputError, PlyPoint};
use glam::{DMat3, DVec2, DVec3};
use s2smvs_geometry::Camera;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::ops::Range;

/// One view's inputs, at the camera's full resolution (`[H, W]` maps).
#[derive(Debug, Clone, Copy)]
pub struct FusionView<'a> {
    /// In the world frame shared by all views.
    pub camera: Camera,
    /// Camera-frame z per pixel; 0 or non-finite = invalid.
    pub depth: &'a [f32],
    pub confidence: &'a [f32],
    /// Planar `[3, H, W]` RGB in [0, 1].
    pub colors: &'a [f32],
}

/// One view's maps as a [`FusionSource`] hands them over: [`FusionView`]'s, owned.
#[derive(Debug, Clone, PartialEq)]
pub struct FusionMaps {
    pub depth: Vec<f32>,
    pub confidence: Vec<f32>,
    pub colors: Vec<f32>,
}

/// Where [`fuse_streaming`] gets a view's maps when it needs them (possibly more than
/// once, when the cache dropped them in between). Errors should name what was read.
pub trait FusionSource: Sync {
    fn load(&self, view: usize) -> Result<FusionMaps, OutputError>;
}

/// Which views fusion compares, and how many it may hold at once.
#[derive(Debug, Clone, Copy)]
pub struct FusionGraph<'a> {
    /// Every view's camera, in the world frame shared by all views.
    pub cameras: &'a [Camera],
    /// `neighbours[v]`: the views a seed of `v` is checked against, ascending, without `v`.
    pub neighbours: &'a [Vec<usize>],
    /// Views whose maps may be held at once; raised to one more than the largest
    /// neighbourhood where it is smaller, since a seed view needs all of its neighbours.
    pub cache_views: usize,
}

/// Consistency thresholds.
///
/// Defaults against COLMAP's `StereoFusionOptions`: `max_reprojection_px = 2.0` and
/// `max_relative_depth = 0.01` are COLMAP's `max_reproj_error` and `max_depth_error`.
/// COLMAP's `min_num_pixels = 5` counts all fused pixels, the seed included, over a
/// traversal of typically dozens of source images; the inputs here are a handful of views
/// (often 2 to 8) of which each pixel sees only some, so requiring 4 other views would drop
/// most of the surface. `min_consistent_views = 2` (a seed plus two independent
/// confirmations) is the smallest count that still rejects a depth confirmed by a single,
/// possibly equally wrong, neighbour. `stride = 1` keeps full density.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FusionParams {
    /// Other views (the seed's own view not counted) that must agree.
    pub min_consistent_views: usize,
    /// Forward-backward reprojection tolerance in the seed view, pixels.
    pub max_reprojection_px: f64,
    /// `|D_other − z_projected| / D_other` tolerance.
    pub max_relative_depth: f64,
    /// Only every `stride`-th pixel in x and y is a seed.
    pub stride: u32,
}

impl Default for FusionParams {
    fn default() -> Self {
        Self { min_consistent_views: 2, max_reprojection_px: 2.0, max_relative_depth: 0.01, stride: 1 }
    }
}

/// What happened to the seeds of one view (or all views).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct FusionCounts {
    /// Seed pixels with a valid depth that no earlier view had already fused.
    pub candidates: usize,
    /// Candidates that became a point.
    pub kept: usize,
    /// Candidates with too few consistent views.
    pub inconsistent: usize,
    /// Seed pixels with a valid depth skipped because an earlier view's point absorbed them.
    pub already_fused: usize,
}

impl FusionCounts {
    fn add(&mut self, other: &FusionCounts) {
        self.candidates += other.candidates;
        self.kept += other.kept;
        self.inconsistent += other.inconsistent;
        self.already_fused += other.already_fused;
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Fused {
    pub points: Vec<PlyPoint>,
    pub per_view: Vec<FusionCounts>,
    pub total: FusionCounts,
}

/// What [`fuse_streaming`] did, besides the points it handed to its sink.
#[derive(Debug, Clone, PartialEq)]
pub struct FusionSummary {
    pub per_view: Vec<FusionCounts>,
    pub total: FusionCounts,
    /// Views' maps loaded from the source: the number of views when none had to be
    /// loaded twice.
    pub loads: usize,
    /// The most views' maps held at once.
    pub peak_views: usize,
}

/// A view's camera in the form the inner loop wants, its maps and its world-frame normals.
struct Prepared {
    camera: Camera,
    rotation: DMat3,
    translation: DVec3,
    centre: DVec3,
    ray_matrix: DMat3,
    width: usize,
    height: usize,
    maps: FusionMaps,
    normals: Vec<[f32; 3]>,
}

impl Prepared {
    fn new(view: usize, camera: Camera, maps: FusionMaps) -> Result<Prepared, OutputError> {
        let pixels = camera.width as usize * camera.height as usize;
        let sizes = [
            (maps.depth.len(), 1, "depth"),
            (maps.confidence.len(), 1, "confidence"),
            (maps.colors.len(), 3, "colors"),
        ];
        for (len, per_pixel, name) in sizes {
            if len != per_pixel * pixels {
                return Err(OutputError::input(format!(
                    "fusion view {view}: {name} has {len} values, the {}x{} camera needs {}",
                    camera.width,
                    camera.height,
                    per_pixel * pixels
                )));
            }
        }
        let normals = normals_to_world(&camera, &normals_from_depth(&camera, &maps.depth));
        Ok(Prepared {
            camera,
            rotation: camera.rotation,
            translation: camera.translation,
            centre: camera.centre(),
            ray_matrix: camera.ray_matrix(),
            width: camera.width as usize,
            height: camera.height as usize,
            maps,
            normals,
        })
    }

    fn depth_at(&self, index: usize) -> Option<f64> {
        let d = self.maps.depth[index];
        (d.is_finite() && d > 0.0).then_some(d as f64)
    }

    fn world_point(&self, x: usize, y: usize, depth: f64) -> DVec3 {
        self.centre + depth * (self.ray_matrix * DVec3::new(x as f64 + 0.5, y as f64 + 0.5, 1.0))
    }

    /// The camera-frame point and its continuous image position, if in front.
    fn project(&self, world: DVec3) -> Option<(DVec3, DVec2)> {
        let cam = self.rotation * world + self.translation;
        (cam.z > 0.0).then(|| (cam, self.camera.camera_to_image(cam)))
    }

    fn color(&self, index: usize) -> DVec3 {
        let plane = self.width * self.height;
        let c = &self.maps.colors;
        DVec3::new(c[index] as f64, c[plane + index] as f64, c[2 * plane + index] as f64)
    }

    fn normal(&self, index: usize) -> DVec3 {
        let n = self.normals[index];
        DVec3::new(n[0] as f64, n[1] as f64, n[2] as f64)
    }
}

/// One bit a pixel: the pixels of a view that an earlier view's point absorbed.
#[derive(Clone)]
struct PixelMask(Vec<u64>);

impl PixelMask {
    fn new(pixels: usize) -> PixelMask {
        PixelMask(vec![0; pixels.div_ceil(64)])
    }

    fn get(&self, pixel: usize) -> bool {
        self.0[pixel / 64] >> (pixel % 64) & 1 == 1
    }

    fn set(&mut self, pixel: usize) {
        self.0[pixel / 64] |= 1 << (pixel % 64);
    }
}

/// Running sums of the pixels merged into one point.
#[derive(Default)]
struct Merge {
    position: DVec3,
    color: DVec3,
    normal: DVec3,
    confidence: f64,
    pixels: usize,
}

impl Merge {
    fn add(&mut self, view: &Prepared, index: usize, position: DVec3) {
        self.position += position;
        self.color += view.color(index);
        self.normal += view.normal(index);
        self.confidence += view.maps.confidence[index] as f64;
        self.pixels += 1;
    }

    fn point(&self) -> PlyPoint {
        let n = self.pixels as f64;
        let (p, c) = (self.position / n, self.color / n);
        // Normals are unit or zero (undefined); the mean direction is what survives.
        let normal = self.normal.try_normalize().unwrap_or(DVec3::ZERO);
        let byte = |v: f64| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
        PlyPoint {
            position: [p.x as f32, p.y as f32, p.z as f32],
            color: [byte(c.x), byte(c.y), byte(c.z)],
            normal: [normal.x as f32, normal.y as f32, normal.z as f32],
            confidence: (self.confidence / n) as f32,
        }
    }
}

/// What the seeds of a block of rows produced.
#[derive(Default)]
struct RowsResult {
    points: Vec<PlyPoint>,
    /// `(view, pixel)` of every non-seed pixel merged into a point.
    absorbed: Vec<(usize, usize)>,
    counts: FusionCounts,
}

/// Fuses views held in memory into one cloud, every view the neighbour of every other.
/// Views are processed in order; a pixel absorbed into an earlier view's point is not a
/// seed again, but still confirms later seeds (its depth is still evidence). Refuses
/// inconsistent inputs rather than guessing.
pub fn fuse(views: &[FusionView], params: &FusionParams) -> Result<Fused, OutputError> {
    struct InMemory<'a>(&'a [FusionView<'a>]);
    impl FusionSource for InMemory<'_> {
        fn load(&self, view: usize) -> Result<FusionMaps, OutputError> {
            let v = &self.0[view];
            Ok(FusionMaps {
                depth: v.depth.to_vec(),
                confidence: v.confidence.to_vec(),
                colors: v.colors.to_vec(),
            })
        }
    }
    let cameras: Vec<Camera> = views.iter().map(|v| v.camera).collect();
    let neighbours: Vec<Vec<usize>> =
        (0..views.len()).map(|v| (0..views.len()).filter(|&j| j != v).collect()).collect();
    let graph = FusionGraph { cameras: &cameras, neighbours: &neighbours, cache_views: views.len() };
    let mut points = Vec::new();
    let summary = fuse_streaming(&graph, &InMemory(views), params, &mut |block| {
        points.extend_from_slice(block);
        Ok(())
    })?;
    Ok(Fused { points, per_view: summary.per_view, total: summary.total })
}

/// Fuses the views of `graph` with maps from `source`, handing the points to `sink` in
/// order as they are made (see the module doc). The points, their order and the counts
/// depend only on the maps, the graph's cameras and neighbours and `params`: not on the
/// cache size, nor on the core count.
pub fn fuse_streaming(
    graph: &FusionGraph,
    source: &dyn FusionSource,
    params: &FusionParams,
    sink: &mut dyn FnMut(&[PlyPoint]) -> Result<(), OutputError>,
) -> Result<FusionSummary, OutputError> {
    validate(graph, params)?;
    let n = graph.cameras.len();
    // uses[v]: the seed views whose turn needs v's maps, ascending.
    let mut uses: Vec<Vec<usize>> = vec![Vec::new(); n];
    for (seed, neighbours) in graph.neighbours.iter().enumerate() {
        uses[seed].push(seed);
        neighbours.iter().for_each(|&j| uses[j].push(seed));
    }
    uses.iter_mut().for_each(|u| u.sort_unstable());
    let next_use = |view: usize, after: usize| -> Option<usize> {
        let u = &uses[view];
        u.get(u.partition_point(|&s| s <= after)).copied()
    };
    let largest = graph.neighbours.iter().map(Vec::len).max().unwrap_or(0);
    let capacity = graph.cache_views.max(largest + 1);

    let mut cache: BTreeMap<usize, Prepared> = BTreeMap::new();
    let mut pending: BTreeMap<usize, PixelMask> = BTreeMap::new();
    let (mut loads, mut peak_views) = (0, 0);
    let mut per_view = Vec::with_capacity(n);
    for seed in 0..n {
        let needed: Vec<usize> =
            std::iter::once(seed).chain(graph.neighbours[seed].iter().copied()).collect();
        let missing: Vec<usize> = needed.iter().copied().filter(|v| !cache.contains_key(v)).collect();
        // Room first: drop the views used farthest ahead (never again counts as farthest).
        while cache.len() + missing.len() > capacity {
            let victim = cache
                .keys()
                .copied()
                .filter(|v| !needed.contains(v))
                .max_by_key(|&v| (next_use(v, seed).unwrap_or(usize::MAX), v))
                .expect("the capacity holds every needed view");
            cache.remove(&victim);
        }
        let loaded = parallel_ranges(missing.len(), |range| {
            range.map(|i| (missing[i], load(graph, source, missing[i]))).collect()
        });
        for (view, prepared) in loaded {
            cache.insert(view, prepared?);
            loads += 1;
        }
        peak_views = peak_views.max(cache.len());

        let mask = pending.remove(&seed).unwrap_or_else(|| PixelMask::new(cache[&seed].maps.depth.len()));
        let seed_view = &cache[&seed];
        let others: Vec<(usize, &Prepared)> =
            graph.neighbours[seed].iter().map(|&j| (j, &cache[&j])).collect();
        let blocks = parallel_ranges(seed_view.height, |range| {
            vec![fuse_rows(seed_view, &others, &mask, range, params)]
        });
        let mut counts = FusionCounts::default();
        for block in blocks {
            sink(&block.points)?;
            counts.add(&block.counts);
            // Only views whose turn is still to come read their mask.
            for (view, pixel) in block.absorbed.into_iter().filter(|(view, _)| *view > seed) {
                let pixels = cache[&view].maps.depth.len();
                pending.entry(view).or_insert_with(|| PixelMask::new(pixels)).set(pixel);
            }
        }
        per_view.push(counts);
        cache.retain(|&v, _| next_use(v, seed).is_some());
    }
    let mut total = FusionCounts::default();
    per_view.iter().for_each(|c| total.add(c));
    Ok(FusionSummary { per_view, total, loads, peak_views })
}

fn load(graph: &FusionGraph, source: &dyn FusionSource, view: usize) -> Result<Prepared, OutputError> {
    Prepared::new(view, graph.cameras[view], source.load(view)?)
}

fn validate(graph: &FusionGraph, params: &FusionParams) -> Result<(), OutputError> {
    if params.stride == 0 {
        return Err(OutputError::input("fusion stride must be at least 1"));
    }
    let positive = |v: f64| v.is_finite() && v > 0.0;
    if !positive(params.max_reprojection_px) || !positive(params.max_relative_depth) {
        return Err(OutputError::input("fusion tolerances must be positive and finite"));
    }
    let n = graph.cameras.len();
    if n <= params.min_consistent_views {
        return Err(OutputError::input(format!(
            "fusion needs more than min_consistent_views = {} views, got {n}",
            params.min_consistent_views,
        )));
    }
    if graph.neighbours.len() != n {
        return Err(OutputError::input(format!(
            "fusion: {} neighbour lists for {n} views",
            graph.neighbours.len()
        )));
    }
    for (i, c) in graph.cameras.iter().enumerate() {
        c.validate(i).map_err(|e| OutputError::input(format!("fusion: {e}")))?;
    }
    for (i, list) in graph.neighbours.iter().enumerate() {
        let ascending = list.windows(2).all(|w| w[0] < w[1]);
        if !ascending || list.iter().any(|&j| j >= n || j == i) {
            return Err(OutputError::input(format!(
                "fusion view {i}: neighbours {list:?} are not ascending views other than {i} below {n}"
            )));
        }
    }
    Ok(())
}

fn fuse_rows(
    seed: &Prepared,
    others: &[(usize, &Prepared)],
    fused: &PixelMask,
    rows: Range<usize>,
    params: &FusionParams,
) -> RowsResult {
    let stride = params.stride as usize;
    let mut out = RowsResult::default();
    let mut absorbed = Vec::with_capacity(others.len());
    for y in rows.filter(|y| y % stride == 0) {
        for x in (0..seed.width).step_by(stride) {
            let index = y * seed.width + x;
            let Some(depth) = seed.depth_at(index) else { continue };
            if fused.get(index) {
                out.counts.already_fused += 1;
                continue;
            }
            out.counts.candidates += 1;
            let position = seed.world_point(x, y, depth);
            let mut merge = Merge::default();
            merge.add(seed, index, position);
            absorbed.clear();
            let centre = DVec2::new(x as f64 + 0.5, y as f64 + 0.5);
            for &(other_index, other) in others {
                if let Some((pixel, point)) = confirm(seed, other, position, centre, params) {
                    merge.add(other, pixel, point);
                    absorbed.push((other_index, pixel));
                }
            }
            if absorbed.len() >= params.min_consistent_views {
                out.points.push(merge.point());
                out.absorbed.extend_from_slice(&absorbed);
                out.counts.kept += 1;
            } else {
                out.counts.inconsistent += 1;
            }
        }
    }
    out
}

/// Checks `position` (seen by `seed` at pixel centre `centre`) against `other`: the pixel it
/// lands on must hold a depth within the relative tolerance of the projected depth, and that
/// pixel's own point must land back within the reprojection tolerance of `centre`. Returns
/// the pixel index and its point.
fn confirm(
    seed: &Prepared,
    other: &Prepared,
    position: DVec3,
    centre: DVec2,
    params: &FusionParams,
) -> Option<(usize, DVec3)> {
    let (cam, image) = other.project(position)?;
    // Written so NaN coordinates fail too.
    if !(image.x >= 0.0 && image.y >= 0.0 && image.x < other.width as f64 && image.y < other.height as f64) {
        return None;
    }
    let (px, py) = (image.x as usize, image.y as usize);
    let pixel = py * other.width + px;
    let depth = other.depth_at(pixel)?;
    if (depth - cam.z).abs() > params.max_relative_depth * depth {
        return None;
    }
    let point = other.world_point(px, py, depth);
    let (_, back) = seed.project(point)?;
    (back.distance(centre) <= params.max_reprojection_px).then_some((pixel, point))
}

/// Splits `0..count` into one contiguous block per core, runs `work` on each in parallel and
/// concatenates the results in order, so the output does not depend on the core count.
fn parallel_ranges<T: Send>(count: usize, work: impl Fn(Range<usize>) -> Vec<T> + Sync) -> Vec<T> {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).clamp(1, count.max(1));
    let block = count.div_ceil(threads);
    std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let work = &work;
                scope.spawn(move || work(t * block..((t + 1) * block).min(count)))
            })
            .collect();
        handles.into_iter().flat_map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e))).collect()
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use s2smvs_geometry::Intrinsics;

    const W: u32 = 64;
    const H: u32 = 48;

    fn look_at(eye: DVec3, target: DVec3) -> Camera {
        let z = (target - eye).normalize();
        let x = DVec3::Y.cross(z).normalize();
        let y = z.cross(x);
        let rotation = DMat3::from_cols(x, y, z).transpose();
        let intrinsics = Intrinsics { fx: 60.0, fy: 60.0, cx: W as f64 / 2.0, cy: H as f64 / 2.0 };
        Camera { intrinsics, rotation, translation: -(rotation * eye), width: W, height: H }
    }

    /// The plane `n·X = c` in world coordinates.
    fn plane() -> (DVec3, f64) {
        (DVec3::new(0.1, -0.2, 1.0).normalize(), 5.0)
    }

    struct Maps {
        camera: Camera,
        depth: Vec<f32>,
        confidence: Vec<f32>,
        colors: Vec<f32>,
    }

    fn render(camera: Camera) -> Maps {
        let (n, c) = plane();
        let pixels = (W * H) as usize;
        let centre = camera.centre();
        let depth: Vec<f32> = (0..pixels)
            .map(|i| {
                let ray =
                    camera.ray(DVec2::new((i % W as usize) as f64 + 0.5, (i / W as usize) as f64 + 0.5));
                ((c - n.dot(centre)) / n.dot(ray)) as f32
            })
            .collect();
        let colors = (0..3 * pixels).map(|i| (i % 7) as f32 / 7.0).collect();
        Maps { camera, depth, confidence: vec![2.0; pixels], colors }
    }

    fn scene() -> Vec<Maps> {
        [-0.6, 0.0, 0.6].map(|x| render(look_at(DVec3::new(x, 0.1, 0.0), DVec3::new(0.0, 0.0, 5.0)))).into()
    }

    fn views(maps: &[Maps]) -> Vec<FusionView<'_>> {
        maps.iter()
            .map(|m| FusionView {
                camera: m.camera,
                depth: &m.depth,
                confidence: &m.confidence,
                colors: &m.colors,
            })
            .collect()
    }

    fn on_plane(p: &PlyPoint) -> bool {
        let (n, c) = plane();
        let x = DVec3::new(p.position[0] as f64, p.position[1] as f64, p.position[2] as f64);
        (n.dot(x) - c).abs() < 1e-4 * c
    }

    #[test]
    fn keeps_a_consistent_plane_once_and_drops_a_corrupted_pixel() {
        let mut maps = scene();
        let bad = (20 * W + 30) as usize;
        maps[1].depth[bad] *= 1.2;
        let corrupted =
            maps[1].camera.centre() + maps[1].depth[bad] as f64 * maps[1].camera.ray(DVec2::new(30.5, 20.5));
        let fused = fuse(&views(&maps), &FusionParams::default()).unwrap();

        assert!(fused.points.iter().all(on_plane), "every fused point lies on the plane");
        let near_corrupted = |p: &PlyPoint| {
            (DVec3::new(p.position[0] as f64, p.position[1] as f64, p.position[2] as f64) - corrupted)
                .length()
                < 0.1
        };
        assert!(!fused.points.iter().any(near_corrupted));
        assert!(fused.per_view[1].inconsistent >= 1, "{:?}", fused.per_view);

        // The three views overlap over most of view 0, which yields most points; the
        // absorbed-pixel masks keep the other views from emitting the same surface again.
        let pixels = (W * H) as usize;
        assert!(fused.per_view[0].kept > pixels / 2, "{:?}", fused.per_view);
        assert!(fused.points.len() < pixels * 3 / 2, "{} points", fused.points.len());
        assert!(fused.per_view[1].already_fused > pixels / 3, "{:?}", fused.per_view);
        assert_eq!(fused.total.kept, fused.points.len());
        assert_eq!(fused.total.candidates, fused.total.kept + fused.total.inconsistent);

        let p = fused.points[0];
        assert_eq!(p.confidence, 2.0);
        // Normals face the cameras, which all sit on the origin side of the plane.
        let (n, _) = plane();
        let normal = DVec3::new(p.normal[0] as f64, p.normal[1] as f64, p.normal[2] as f64);
        assert!((normal + n).length() < 1e-3, "{normal:?}");
    }

    #[test]
    fn stride_subsamples_seeds_and_the_result_is_deterministic() {
        let maps = scene();
        let params = FusionParams { stride: 4, ..FusionParams::default() };
        let a = fuse(&views(&maps), &params).unwrap();
        let b = fuse(&views(&maps), &params).unwrap();
        assert_eq!(a, b);
        assert!(a.per_view[0].candidates <= ((W / 4) * (H / 4)) as usize);
        assert!(a.points.iter().all(on_plane));
    }

    #[test]
    fn refuses_inconsistent_inputs() {
        let maps = scene();
        let mut v = views(&maps);
        let strict = FusionParams { min_consistent_views: 3, ..FusionParams::default() };
        assert!(fuse(&v, &strict).unwrap_err().to_string().contains("min_consistent_views"));
        assert!(fuse(&v, &FusionParams { stride: 0, ..FusionParams::default() }).is_err());
        v[2].colors = &maps[2].colors[1..];
        assert!(fuse(&v, &FusionParams::default()).unwrap_err().to_string().contains("view 2: colors"));
    }

    /// Six views along a line, each the neighbour of the two on either side, served from
    /// memory while counting loads.
    struct Counting<'a> {
        maps: &'a [Maps],
        loads: std::sync::atomic::AtomicUsize,
    }

    impl FusionSource for Counting<'_> {
        fn load(&self, view: usize) -> Result<FusionMaps, OutputError> {
            self.loads.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let m = &self.maps[view];
            Ok(FusionMaps {
                depth: m.depth.clone(),
                confidence: m.confidence.clone(),
                colors: m.colors.clone(),
            })
        }
    }

    fn line() -> (Vec<Maps>, Vec<Vec<usize>>) {
        let maps: Vec<Maps> = (0..6)
            .map(|i| {
                let x = -0.75 + 0.3 * i as f64;
                render(look_at(DVec3::new(x, 0.1, 0.0), DVec3::new(x, 0.0, 5.0)))
            })
            .collect();
        let neighbours = (0..6usize)
            .map(|v| (v.saturating_sub(2)..(v + 3).min(6)).filter(|&j| j != v).collect())
            .collect();
        (maps, neighbours)
    }

    fn stream(
        maps: &[Maps],
        neighbours: &[Vec<usize>],
        cache_views: usize,
    ) -> (Vec<PlyPoint>, FusionSummary, usize) {
        let cameras: Vec<Camera> = maps.iter().map(|m| m.camera).collect();
        let source = Counting { maps, loads: Default::default() };
        let graph = FusionGraph { cameras: &cameras, neighbours, cache_views };
        let mut points = Vec::new();
        let summary = fuse_streaming(&graph, &source, &FusionParams::default(), &mut |p| {
            points.extend_from_slice(p);
            Ok(())
        })
        .unwrap();
        (points, summary, source.loads.into_inner())
    }

    #[test]
    fn streaming_holds_a_bounded_window_and_its_result_does_not_depend_on_it() {
        let (maps, neighbours) = line();
        let (all, all_summary, all_loads) = stream(&maps, &neighbours, 6);
        assert_eq!((all_loads, all_summary.loads), (6, 6), "a cache of every view loads each once");
        // A view and its 4 neighbours are the least a seed needs; asking for less gets that.
        for cache in [0, 5, 6] {
            let (points, summary, loads) = stream(&maps, &neighbours, cache);
            assert_eq!(points, all, "cache {cache}");
            assert_eq!(summary.per_view, all_summary.per_view);
            assert!(summary.peak_views <= cache.max(5), "{summary:?}");
            assert_eq!(loads, summary.loads);
        }
        // Each view is used by the seeds within 2 of it, in order: a window of 5 never reloads.
        assert_eq!(stream(&maps, &neighbours, 5).2, 6);
        assert!(all.iter().all(on_plane) && all.len() > (W * H) as usize);
        // Neighbours are the only views compared: without them, nothing is confirmed.
        let lonely: Vec<Vec<usize>> = (0..6).map(|v| vec![(v + 3) % 6]).collect();
        let (points, summary, _) = stream(&maps, &lonely, 2);
        assert!(points.len() < all.len() / 4, "{} of {}", points.len(), all.len());
        assert_eq!(summary.total.kept, 0, "one neighbour cannot give two confirmations");
    }

    #[test]
    fn streaming_refuses_bad_neighbour_lists_and_passes_on_source_errors() {
        let (maps, _) = line();
        let cameras: Vec<Camera> = maps.iter().map(|m| m.camera).collect();
        let params = FusionParams::default();
        let source = Counting { maps: &maps, loads: Default::default() };
        let mut sink = |_: &[PlyPoint]| Ok(());
        for (bad, says) in [
            (vec![vec![1, 2]; 5], "5 neighbour lists for 6 views"),
            ((0..6).map(|v| vec![v]).collect(), "view 0: neighbours [0]"),
            ((0..6).map(|v| vec![(v + 2) % 6, (v + 1) % 6]).collect(), "not ascending"),
            ((0..6).map(|_| vec![6]).collect(), "below 6"),
        ] {
            let graph = FusionGraph { cameras: &cameras, neighbours: &bad, cache_views: 6 };
            let e = fuse_streaming(&graph, &source, &params, &mut sink).unwrap_err().to_string();
            assert!(e.contains(says), "{e}");
        }
        struct Failing;
        impl FusionSource for Failing {
            fn load(&self, view: usize) -> Result<FusionMaps, OutputError> {
                Err(OutputError::format(format!("fusion/{view}.npy"), "truncated"))
            }
        }
        let all: Vec<Vec<usize>> = (0..6).map(|v| (0..6).filter(|&j| j != v).collect()).collect();
        let graph = FusionGraph { cameras: &cameras, neighbours: &all, cache_views: 6 };
        let e = fuse_streaming(&graph, &Failing, &params, &mut sink).unwrap_err().to_string();
        assert!(e.contains(".npy: truncated"), "{e}");
    }
}

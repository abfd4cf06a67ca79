//! Multi-view consistency fusion of per-view depth maps into one coloured point cloud.
//!
//! Like COLMAP's `stereo_fusion`, a pixel survives only if other views agree on its
//! surface point, and pixels already merged into a point are not used as seeds again
//! (COLMAP's fused-pixel masks), so each surface patch is emitted about once. Simpler than
//! COLMAP: instead of a transitive traversal of the consistency graph, each seed is checked
//! once against every other view (forward-backward), and normals are not compared (ours
//! come from the depth maps themselves, so they carry no independent evidence).

use crate::colmap_dense::{normals_from_depth, normals_to_world};
use crate::{OutputError, PlyPoint};
use glam::{DMat3, DVec2, DVec3};
use s2smvs_geometry::Camera;
use serde::Serialize;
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
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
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
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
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

/// A view's camera in the form the inner loop wants, and its world-frame normals.
struct Prepared<'a> {
    view: &'a FusionView<'a>,
    rotation: DMat3,
    translation: DVec3,
    centre: DVec3,
    ray_matrix: DMat3,
    width: usize,
    height: usize,
    normals: Vec<[f32; 3]>,
}

impl Prepared<'_> {
    fn depth_at(&self, index: usize) -> Option<f64> {
        let d = self.view.depth[index];
        (d.is_finite() && d > 0.0).then_some(d as f64)
    }

    fn world_point(&self, x: usize, y: usize, depth: f64) -> DVec3 {
        self.centre + depth * (self.ray_matrix * DVec3::new(x as f64 + 0.5, y as f64 + 0.5, 1.0))
    }

    /// The camera-frame point and its continuous image position, if in front.
    fn project(&self, world: DVec3) -> Option<(DVec3, DVec2)> {
        let cam = self.rotation * world + self.translation;
        (cam.z > 0.0).then(|| (cam, self.view.camera.camera_to_image(cam)))
    }

    fn color(&self, index: usize) -> DVec3 {
        let plane = self.width * self.height;
        let c = self.view.colors;
        DVec3::new(c[index] as f64, c[plane + index] as f64, c[2 * plane + index] as f64)
    }

    fn normal(&self, index: usize) -> DVec3 {
        let n = self.normals[index];
        DVec3::new(n[0] as f64, n[1] as f64, n[2] as f64)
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
        self.confidence += view.view.confidence[index] as f64;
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

/// Fuses the views into one cloud. Views are processed in order; a pixel absorbed into an
/// earlier view's point is not a seed again, but still confirms later seeds (its depth is
/// still evidence). Refuses inconsistent inputs rather than guessing.
pub fn fuse(views: &[FusionView], params: &FusionParams) -> Result<Fused, OutputError> {
    validate(views, params)?;
    let prepared: Vec<Prepared> =
        parallel_ranges(views.len(), |range| range.map(|i| prepare(&views[i])).collect());
    let mut fused: Vec<Vec<bool>> = prepared.iter().map(|p| vec![false; p.width * p.height]).collect();
    let mut points = Vec::new();
    let mut per_view = Vec::with_capacity(views.len());
    for seed_view in 0..prepared.len() {
        let mask = &fused[seed_view];
        let rows = prepared[seed_view].height;
        let blocks =
            parallel_ranges(rows, |range| vec![fuse_rows(&prepared, seed_view, mask, range, params)]);
        let mut counts = FusionCounts::default();
        for block in blocks {
            points.extend(block.points);
            counts.add(&block.counts);
            for (view, pixel) in block.absorbed {
                fused[view][pixel] = true;
            }
        }
        per_view.push(counts);
    }
    let mut total = FusionCounts::default();
    per_view.iter().for_each(|c| total.add(c));
    Ok(Fused { points, per_view, total })
}

fn validate(views: &[FusionView], params: &FusionParams) -> Result<(), OutputError> {
    if params.stride == 0 {
        return Err(OutputError::input("fusion stride must be at least 1"));
    }
    let positive = |v: f64| v.is_finite() && v > 0.0;
    if !positive(params.max_reprojection_px) || !positive(params.max_relative_depth) {
        return Err(OutputError::input("fusion tolerances must be positive and finite"));
    }
    if views.len() <= params.min_consistent_views {
        return Err(OutputError::input(format!(
            "fusion needs more than min_consistent_views = {} views, got {}",
            params.min_consistent_views,
            views.len()
        )));
    }
    for (i, v) in views.iter().enumerate() {
        v.camera.validate(i).map_err(|e| OutputError::input(format!("fusion: {e}")))?;
        let pixels = v.camera.width as usize * v.camera.height as usize;
        let sizes = [
            (v.depth.len(), 1, "depth"),
            (v.confidence.len(), 1, "confidence"),
            (v.colors.len(), 3, "colors"),
        ];
        for (len, per_pixel, name) in sizes {
            if len != per_pixel * pixels {
                return Err(OutputError::input(format!(
                    "fusion view {i}: {name} has {len} values, the {}x{} camera needs {}",
                    v.camera.width,
                    v.camera.height,
                    per_pixel * pixels
                )));
            }
        }
    }
    Ok(())
}

fn prepare<'a>(view: &'a FusionView<'a>) -> Prepared<'a> {
    let camera = &view.camera;
    Prepared {
        view,
        rotation: camera.rotation,
        translation: camera.translation,
        centre: camera.centre(),
        ray_matrix: camera.ray_matrix(),
        width: camera.width as usize,
        height: camera.height as usize,
        normals: normals_to_world(camera, &normals_from_depth(camera, view.depth)),
    }
}

fn fuse_rows(
    views: &[Prepared],
    seed_view: usize,
    fused: &[bool],
    rows: Range<usize>,
    params: &FusionParams,
) -> RowsResult {
    let seed = &views[seed_view];
    let stride = params.stride as usize;
    let mut out = RowsResult::default();
    let mut absorbed = Vec::with_capacity(views.len());
    for y in rows.filter(|y| y % stride == 0) {
        for x in (0..seed.width).step_by(stride) {
            let index = y * seed.width + x;
            let Some(depth) = seed.depth_at(index) else { continue };
            if fused[index] {
                out.counts.already_fused += 1;
                continue;
            }
            out.counts.candidates += 1;
            let position = seed.world_point(x, y, depth);
            let mut merge = Merge::default();
            merge.add(seed, index, position);
            absorbed.clear();
            let centre = DVec2::new(x as f64 + 0.5, y as f64 + 0.5);
            for (other_index, other) in views.iter().enumerate().filter(|(j, _)| *j != seed_view) {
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
}

//! Ray-traced images, ground-truth depth and the sparse point cloud.

use crate::material::srgb8;
use crate::noise::{derive, mix, unit, Stream};
use crate::world::World;
use glam::{DVec2, DVec3};
use s2smvs_geometry::Camera;
use std::sync::Mutex;

/// Anti-aliasing samples, offsets from the pixel centre: a 2x2 grid rotated by about
/// 27 degrees, so that near-horizontal and near-vertical edges (walls, boxes) get four
/// coverage levels where an axis-aligned 2x2 grid gives two. A 3x3 grid would cost 2.25
/// times the texture evaluations, which dominate the render time.
const SAMPLES: [(f64, f64); 4] = [(-0.125, -0.375), (0.375, -0.125), (0.125, 0.375), (-0.375, 0.125)];

/// The sparse cloud aims at about this many sampled points before the visibility filter.
pub(crate) const SPARSE_SAMPLES: usize = 1200;
/// Along a path, the cloud grows with the views instead.
pub(crate) const PATH_SPARSE_SAMPLES_PER_VIEW: usize = 120;

/// Relative slack with which a re-cast ray still counts as reaching a sampled point:
/// far above rounding (1e-15), far below any gap between surfaces.
const VISIBILITY_SLACK: f64 = 1e-7;

/// How a view's camera turns radiance into pixel values: the demo's is exact
/// ([`Exposure::NONE`]); real cameras differ from view to view in gain, white balance
/// and response, darken towards the corners and add noise.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Exposure {
    /// Per-channel gain on linear radiance (exposure time times white balance).
    pub(crate) gain: DVec3,
    /// Exponent on linear radiance (a tone curve).
    pub(crate) gamma: f64,
    /// Radiance falls by this share at the image corners, quadratically in the radius.
    pub(crate) vignette: f64,
    /// Standard deviation of the sensor noise added to each 8-bit value.
    pub(crate) noise: f64,
    /// Key of the view's noise.
    pub(crate) noise_key: u32,
}

impl Exposure {
    pub(crate) const NONE: Exposure =
        Exposure { gain: DVec3::ONE, gamma: 1.0, vignette: 0.0, noise: 0.0, noise_key: 0 };

    /// The 8-bit value of linear radiance `linear` at pixel `(x, y)` of a `w x h` image.
    fn encode(&self, linear: DVec3, x: usize, y: usize, w: usize, h: usize) -> [u8; 3] {
        if *self == Exposure::NONE {
            return srgb8(linear);
        }
        let (dx, dy) = ((x as f64 + 0.5) / w as f64 - 0.5, (y as f64 + 0.5) / h as f64 - 0.5);
        let falloff = 1.0 - self.vignette * (dx * dx + dy * dy) / 0.5;
        let exposed = self.gain * linear.max(DVec3::ZERO).powf(self.gamma) * falloff;
        let mut rgb = srgb8(exposed);
        if self.noise > 0.0 {
            let pixel = (y * w + x) as u32;
            for (c, value) in rgb.iter_mut().enumerate() {
                let h = mix(self.noise_key ^ mix(pixel.wrapping_mul(3).wrapping_add(c as u32)));
                let noisy = *value as f64 + self.noise * gaussian(h);
                *value = noisy.round().clamp(0.0, 255.0) as u8;
            }
        }
        rgb
    }
}

/// A standard normal deviate from one hash (Box-Muller on its two 16-bit halves).
fn gaussian(h: u32) -> f64 {
    let u1 = ((h >> 16) as f64 + 0.5) / 65536.0;
    let u2 = (h & 0xffff) as f64 / 65536.0;
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Image (8-bit, anti-aliased, through `exposure`) and depth at pixel centres (0 where
/// no surface) of one view, rows split dynamically across `threads` threads.
pub(crate) fn render_view(
    world: &World,
    camera: &Camera,
    exposure: &Exposure,
    threads: usize,
) -> (Vec<u8>, Vec<f32>) {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let mut rgb = vec![0u8; w * h * 3];
    let mut depth = vec![0f32; w * h];
    let rows = Mutex::new(rgb.chunks_mut(w * 3).zip(depth.chunks_mut(w)).enumerate());
    std::thread::scope(|scope| {
        for _ in 0..threads {
            scope.spawn(|| loop {
                // Bind first so the lock is released before the row is rendered.
                let next = rows.lock().unwrap().next();
                let Some((y, (rgb_row, depth_row))) = next else { break };
                render_row(world, camera, exposure, y, rgb_row, depth_row);
            });
        }
    });
    (rgb, depth)
}

fn render_row(
    world: &World,
    camera: &Camera,
    exposure: &Exposure,
    y: usize,
    rgb: &mut [u8],
    depth: &mut [f32],
) {
    let (centre, to_ray) = (camera.centre(), camera.ray_matrix());
    let ray = |x: f64, y: f64| to_ray * DVec3::new(x, y, 1.0);
    for (x, (pixel, d)) in rgb.chunks_exact_mut(3).zip(depth.iter_mut()).enumerate() {
        let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
        *d = world.cast(centre, ray(px, py)).map_or(0.0, |hit| hit.t as f32);
        let mut sum = DVec3::ZERO;
        for (dx, dy) in SAMPLES {
            let dir = ray(px + dx, py + dy);
            if let Some(hit) = world.cast(centre, dir) {
                sum += world.radiance(centre + hit.t * dir, &hit);
            }
        }
        let (w, h) = (camera.width as usize, camera.height as usize);
        pixel.copy_from_slice(&exposure.encode(sum / SAMPLES.len() as f64, x, y, w, h));
    }
}

/// Whether `camera` sees surface point `point`: in front of it, inside the image and
/// not hidden behind another surface.
fn sees(world: &World, camera: &Camera, point: DVec3) -> bool {
    let cam = camera.world_to_camera(point);
    let xy = camera.camera_to_image(cam);
    let in_frame = xy.x >= 0.0 && xy.y >= 0.0 && xy.x < camera.width as f64 && xy.y < camera.height as f64;
    // The point sits at t = 1 of this ray; anything clearly nearer hides it.
    let centre = camera.centre();
    cam.z > 0.0
        && in_frame
        && world.cast(centre, point - centre).is_some_and(|hit| hit.t > 1.0 - VISIBILITY_SLACK)
}

/// Surface points under a jittered pixel grid of about `per_view` points in every view,
/// each with its colour and the views that see it; points seen by fewer than two views
/// carry no triangulation and are dropped, as a structure-from-motion model would.
pub(crate) fn sparse_points(
    world: &World,
    cameras: &[Camera],
    seed_key: u32,
    per_view: usize,
) -> Vec<(DVec3, [u8; 3], Vec<usize>)> {
    let mut jitter = Stream::new(derive(seed_key, 3));
    let per_view = per_view as f64;
    let mut points = Vec::new();
    for camera in cameras {
        let (w, h, centre) = (camera.width as f64, camera.height as f64, camera.centre());
        let cols = (per_view * w / h).sqrt().ceil().max(1.0);
        let rows = (per_view / cols).ceil();
        for r in 0..rows as usize {
            for c in 0..cols as usize {
                let u = (c as f64 + 0.1 + 0.8 * unit(jitter.next_u32())) / cols * w;
                let v = (r as f64 + 0.1 + 0.8 * unit(jitter.next_u32())) / rows * h;
                let dir = camera.ray(DVec2::new(u, v));
                let Some(hit) = world.cast(centre, dir) else { continue };
                let point = centre + hit.t * dir;
                let seen: Vec<usize> =
                    (0..cameras.len()).filter(|&i| sees(world, &cameras[i], point)).collect();
                if seen.len() >= 2 {
                    points.push((point, srgb8(world.radiance(point, &hit)), seen));
                }
            }
        }
    }
    points
}

/// Detection of the COLMAP-like sparse points: image cells of this many pixels hold
/// at most one keypoint each (SIFT's grid-free detector gives about as many).
const KEYPOINT_CELL: usize = 12;
/// A keypoint's corner score (the smaller eigenvalue of the structure tensor's mean
/// over a 5x5 window, in squared 8-bit grey levels per pixel) must reach this: about
/// 2 levels a pixel of gradient in its weakest direction, well above the noise of
/// the noisiest family. Where it is lower, a descriptor would not match.
const MIN_CORNER_SCORE: f32 = 4.0;
/// A keypoint is matched in another view that sees its surface point when that view
/// has a corner there of at least this share of the threshold (within a pixel).
const MATCH_SCORE_SHARE: f32 = 0.5;
/// COLMAP's mapper keeps a triangulation when some pair of its rays meets at this
/// angle or more (its `min_tri_angle`, 1.5°).
const MIN_TRIANGULATION_DEG: f64 = 1.5;

/// The corner score of every pixel of an 8-bit RGB image (see `MIN_CORNER_SCORE`),
/// 0 at the border.
pub(crate) fn corner_scores(rgb: &[u8], w: usize, h: usize) -> Vec<f32> {
    let grey: Vec<f32> = rgb
        .chunks_exact(3)
        .map(|p| 0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32)
        .collect();
    let mut tensor = vec![[0f32; 3]; w * h];
    for y in 1..h.saturating_sub(1) {
        for x in 1..w.saturating_sub(1) {
            let gx = 0.5 * (grey[y * w + x + 1] - grey[y * w + x - 1]);
            let gy = 0.5 * (grey[(y + 1) * w + x] - grey[(y - 1) * w + x]);
            tensor[y * w + x] = [gx * gx, gx * gy, gy * gy];
        }
    }
    let mut scores = vec![0f32; w * h];
    for y in 3..h.saturating_sub(3) {
        for x in 3..w.saturating_sub(3) {
            let mut s = [0f32; 3];
            for dy in 0..5 {
                for t in &tensor[(y + dy - 2) * w + x - 2..(y + dy - 2) * w + x + 3] {
                    s = [s[0] + t[0], s[1] + t[1], s[2] + t[2]];
                }
            }
            let [a, b, c] = s.map(|v| v / 25.0);
            scores[y * w + x] = 0.5 * (a + c) - (0.25 * (a - c) * (a - c) + b * b).sqrt();
        }
    }
    scores
}

/// Sparse points as COLMAP makes them: keypoints where a view's image is well
/// textured (the best corner of each cell, if strong enough), each triangulated (here:
/// its exact surface point) and kept with the views that see it and have a corner
/// there too, when at least two do at a triangulation angle of 1.5° or more. A point
/// already observed near a keypoint's pixel is not made twice. `images` and `scores`
/// are the views' 8-bit images and [`corner_scores`]; the colour is the first
/// observing view's pixel.
pub(crate) fn detected_points(
    world: &World,
    cameras: &[Camera],
    images: &[&[u8]],
    scores: &[Vec<f32>],
) -> Vec<(DVec3, [u8; 3], Vec<usize>)> {
    let min_cos = MIN_TRIANGULATION_DEG.to_radians().cos();
    let grid = |c: &Camera| {
        ((c.width as usize).div_ceil(KEYPOINT_CELL), (c.height as usize).div_ceil(KEYPOINT_CELL))
    };
    // Cells of each view that already hold an observation.
    let mut taken: Vec<Vec<bool>> = cameras.iter().map(|c| vec![false; grid(c).0 * grid(c).1]).collect();
    let cell_of = |c: &Camera, p: DVec2| {
        let (gw, _) = grid(c);
        (p.y as usize / KEYPOINT_CELL) * gw + p.x as usize / KEYPOINT_CELL
    };
    let mut points = Vec::new();
    for (r, camera) in cameras.iter().enumerate() {
        let (w, h) = (camera.width as usize, camera.height as usize);
        let (gw, gh) = grid(camera);
        for cell in 0..gw * gh {
            if taken[r][cell] {
                continue;
            }
            let (cx, cy) = ((cell % gw) * KEYPOINT_CELL, (cell / gw) * KEYPOINT_CELL);
            let best = (cy..(cy + KEYPOINT_CELL).min(h))
                .flat_map(|y| (cx..(cx + KEYPOINT_CELL).min(w)).map(move |x| (x, y)))
                .max_by(|a, b| scores[r][a.1 * w + a.0].total_cmp(&scores[r][b.1 * w + b.0]));
            let Some((x, y)) = best.filter(|&(x, y)| scores[r][y * w + x] >= MIN_CORNER_SCORE) else {
                continue;
            };
            let centre = camera.centre();
            let dir = camera.ray(DVec2::new(x as f64 + 0.5, y as f64 + 0.5));
            let Some(hit) = world.cast(centre, dir) else { continue };
            let point = centre + hit.t * dir;
            let track: Vec<usize> = (0..cameras.len())
                .filter(|&j| {
                    j == r || (sees(world, &cameras[j], point) && has_corner(&cameras[j], &scores[j], point))
                })
                .collect();
            let rays: Vec<DVec3> = track.iter().map(|&j| (point - cameras[j].centre()).normalize()).collect();
            let parallax =
                rays.iter().enumerate().any(|(a, ra)| rays[a + 1..].iter().any(|rb| ra.dot(*rb) <= min_cos));
            if track.len() < 2 || !parallax {
                continue;
            }
            for &j in &track {
                let p = cameras[j].camera_to_image(cameras[j].world_to_camera(point));
                let index = cell_of(&cameras[j], p);
                taken[j][index] = true;
            }
            let first = &images[track[0]];
            let q = cameras[track[0]].camera_to_image(cameras[track[0]].world_to_camera(point));
            let at = 3 * ((q.y as usize).min(h - 1) * w + (q.x as usize).min(w - 1));
            points.push((point, [first[at], first[at + 1], first[at + 2]], track));
        }
    }
    points
}

/// Whether view `camera` has a corner of `MATCH_SCORE_SHARE` of the threshold within
/// a pixel of `point`'s projection.
fn has_corner(camera: &Camera, scores: &[f32], point: DVec3) -> bool {
    let p = camera.camera_to_image(camera.world_to_camera(point));
    let (w, h) = (camera.width as i64, camera.height as i64);
    let (x, y) = (p.x.floor() as i64, p.y.floor() as i64);
    (-1..=1).any(|dy| {
        (-1..=1).any(|dx| {
            let (sx, sy) = (x + dx, y + dy);
            sx >= 0
                && sy >= 0
                && sx < w
                && sy < h
                && scores[(sy * w + sx) as usize] >= MATCH_SCORE_SHARE * MIN_CORNER_SCORE
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::noise::seed_key;
    use crate::rig::cameras;
    use crate::world::BACK_WALL_Z;

    const W: usize = 168;
    const H: usize = 112;

    fn scene() -> (World, Vec<Camera>) {
        (World::build(seed_key(1)), cameras(4, W as u32, H as u32))
    }

    #[test]
    fn wall_and_floor_pixels_have_their_analytic_depth() {
        let (world, cams) = scene();
        let cam = &cams[0];
        let (_, depth) = render_view(&world, cam, &Exposure::NONE, 2);
        // Nothing stands in front of the top-right (back wall) or bottom-right (floor)
        // corners of view 0. Depth is camera-frame z, the ray parameter of `Camera::ray`.
        let top_right = cam.ray(DVec2::new(W as f64 - 0.5, 0.5));
        let wall = (BACK_WALL_Z - cam.centre().z) / top_right.z;
        let bottom_right = cam.ray(DVec2::new(W as f64 - 0.5, H as f64 - 0.5));
        let floor = -cam.centre().y / bottom_right.y;
        for (got, want) in [(depth[W - 1], wall), (depth[H * W - 1], floor)] {
            assert!((got as f64 - want).abs() < 1e-6 * want, "depth {got}, plane says {want}");
        }
    }

    #[test]
    fn depth_of_one_view_lands_on_the_surfaces_another_view_sees() {
        let (world, cams) = scene();
        let (_, depth) = render_view(&world, &cams[1], &Exposure::NONE, 2);
        let mut draw = Stream::new(99);
        let (mut tried, mut matched) = (0, 0);
        while tried < 400 {
            let (x, y) = ((draw.next_u32() as usize) % W, (draw.next_u32() as usize) % H);
            let d = depth[y * W + x] as f64;
            assert!(d > 0.0, "pixel ({x}, {y}) of view 1 has no depth");
            let point = cams[1].centre() + d * cams[1].ray(DVec2::new(x as f64 + 0.5, y as f64 + 0.5));
            let in_0 = cams[0].world_to_camera(point);
            let q = cams[0].camera_to_image(in_0);
            if !(q.x >= 0.0 && q.y >= 0.0 && q.x < W as f64 && q.y < H as f64) {
                continue;
            }
            tried += 1;
            // The point is on a surface, so view 0's ray towards it ends at the point
            // (mutually visible) or before it (occluded), never beyond.
            let t0 = world.cast(cams[0].centre(), cams[0].ray(q)).unwrap().t;
            assert!(t0 <= in_0.z * (1.0 + 1e-5), "view 0 sees through ({x}, {y}): {t0} > {}", in_0.z);
            matched += ((t0 - in_0.z).abs() < 1e-5 * in_0.z) as usize;
        }
        // Occlusion at a 12% baseline hides a few percent of the pixels, not a quarter.
        assert!(matched >= 300, "only {matched} of {tried} points are where view 0 sees them");
    }

    #[test]
    fn rendering_does_not_depend_on_the_thread_count() {
        let (world, cams) = scene();
        assert!(
            render_view(&world, &cams[2], &Exposure::NONE, 1)
                == render_view(&world, &cams[2], &Exposure::NONE, 3)
        );
    }
}

//! Ray-traced images, ground-truth depth and the sparse point cloud.

use crate::material::srgb8;
use crate::noise::{derive, unit, Stream};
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
const SPARSE_SAMPLES: usize = 1200;

/// Relative slack with which a re-cast ray still counts as reaching a sampled point:
/// far above rounding (1e-15), far below any gap between surfaces.
const VISIBILITY_SLACK: f64 = 1e-7;

/// Image (8-bit sRGB, anti-aliased) and depth at pixel centres (0 where no surface)
/// of one view, rows split dynamically across `threads` threads.
pub(crate) fn render_view(world: &World, camera: &Camera, threads: usize) -> (Vec<u8>, Vec<f32>) {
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
                render_row(world, camera, y, rgb_row, depth_row);
            });
        }
    });
    (rgb, depth)
}

fn render_row(world: &World, camera: &Camera, y: usize, rgb: &mut [u8], depth: &mut [f32]) {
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
        pixel.copy_from_slice(&srgb8(sum / SAMPLES.len() as f64));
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

/// Surface points under a jittered pixel grid of every view, each with its colour and
/// the views that see it; points seen by fewer than two views carry no triangulation
/// and are dropped, as a structure-from-motion model would.
pub(crate) fn sparse_points(
    world: &World,
    cameras: &[Camera],
    seed_key: u32,
) -> Vec<(DVec3, [u8; 3], Vec<usize>)> {
    let mut jitter = Stream::new(derive(seed_key, 3));
    let per_view = SPARSE_SAMPLES.div_ceil(cameras.len()) as f64;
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
        let (_, depth) = render_view(&world, cam, 2);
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
        let (_, depth) = render_view(&world, &cams[1], 2);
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
        assert!(render_view(&world, &cams[2], 1) == render_view(&world, &cams[2], 3));
    }
}

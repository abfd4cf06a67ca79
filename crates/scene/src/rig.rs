//! Camera placement. The demo's rig: view 0 looks at the scene centre from the front
//! right and above; the other views stand on an ellipse around it in view 0's image
//! plane and look at the same point, as a hand-held MVS capture around a reference view
//! would. The generated families place views by [`Rig`] around any [`Stage`].

use crate::noise::Stream;
use crate::world::{Stage, BACK_WALL_Z};
use glam::{DMat3, DVec3};
use s2smvs_geometry::{Camera, Intrinsics};
use std::f64::consts::TAU;

/// The point every camera looks at: above the floor in the middle of the furniture.
pub(crate) const TARGET: DVec3 = DVec3::new(0.0, 0.45, -0.6);
/// Distance from view 0 to `TARGET`; the scene's working distance.
pub(crate) const DISTANCE: f64 = 5.0;
const AZIMUTH_DEG: f64 = 12.0;
const ELEVATION_DEG: f64 = 24.0;
/// Baselines to view 0 as fractions of `DISTANCE`, alternating around the ellipse so
/// that both short (easy matching) and long (precise depth) pairs exist.
const BASELINES: [f64; 2] = [0.12, 0.08];
/// Vertical squash of the ellipse: captures spread more sideways than up and down.
const VERTICAL_SPREAD: f64 = 0.7;
/// Focal length as a fraction of the image width: a horizontal field of view of 58°.
const FOCAL_PER_WIDTH: f64 = 0.9;

/// How the views of a generated scene stand around view 0, which stands at the
/// stage's eye. Lengths are fractions of the stage's distance, angles in radians.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Rig {
    /// The demo's ellipse in view 0's image plane at alternating `baselines`, every
    /// view looking at the target.
    Ellipse { baselines: [f64; 2] },
    /// On a horizontal arc of `arc` about the target, view 0 in its middle, looking at it.
    Orbit { arc: f64 },
    /// Along view 0's horizontal heading, `step` apart (behind and ahead of view 0), all
    /// looking the same way: the epipoles lie inside the images.
    Forward { step: f64 },
    /// Along view 0's image x axis, `step` apart, all looking the same way: the image
    /// borders across the motion are seen by no other view.
    Sideways { step: f64 },
    /// Anywhere within `spread` of view 0, each looking at a point near the target and
    /// rolled a little: a mix of every motion.
    Scattered { spread: f64 },
    /// On an ellipse at `baseline`, each turned up to `pan` to the side (and a little up
    /// or down): the views see different parts of the scene.
    LookAround { baseline: f64, pan: f64 },
}

/// A camera at `eye` looking at `target` with world-up towards the top of the image,
/// then turned by `roll` radians about its optical axis.
fn look_at(eye: DVec3, target: DVec3, roll: f64, intrinsics: Intrinsics, width: u32, height: u32) -> Camera {
    let z = (target - eye).normalize();
    // Image y points down, so "down" in the world fixes it; x = y × z keeps det R = +1.
    let x = (-DVec3::Y).cross(z).normalize();
    let y = z.cross(x);
    let (sin, cos) = roll.sin_cos();
    let rotation = DMat3::from_cols(cos * x + sin * y, cos * y - sin * x, z).transpose();
    Camera { intrinsics, rotation, translation: -(rotation * eye), width, height }
}

/// A small, view-dependent roll: real captures are never perfectly level, and a roll
/// of zero everywhere would hide row/column mix-ups downstream.
fn roll(i: usize) -> f64 {
    0.03 * (1.9 * i as f64 + 0.5).sin()
}

fn intrinsics(focal_per_width: f64, width: u32, height: u32) -> Intrinsics {
    let focal = focal_per_width * width as f64;
    Intrinsics { fx: focal, fy: focal, cx: width as f64 / 2.0, cy: height as f64 / 2.0 }
}

/// The demo's cameras.
pub(crate) fn cameras(views: usize, width: u32, height: u32) -> Vec<Camera> {
    let (az, el) = (AZIMUTH_DEG.to_radians(), ELEVATION_DEG.to_radians());
    let stage = Stage {
        eye: TARGET + DISTANCE * DVec3::new(az.sin() * el.cos(), el.sin(), az.cos() * el.cos()),
        target: TARGET,
        distance: DISTANCE,
    };
    let k = intrinsics(FOCAL_PER_WIDTH, width, height);
    ellipse(&stage, BASELINES, views, k, width, height)
}

fn ellipse(
    stage: &Stage,
    baselines: [f64; 2],
    views: usize,
    k: Intrinsics,
    width: u32,
    height: u32,
) -> Vec<Camera> {
    let reference = look_at(stage.eye, stage.target, 0.0, k, width, height);
    let (right, down) = (reference.rotation.row(0), reference.rotation.row(1));
    let ring = views.saturating_sub(1).max(1) as f64;
    (0..views)
        .map(|i| {
            if i == 0 {
                return look_at(stage.eye, stage.target, roll(i), k, width, height);
            }
            let angle = TAU * (i - 1) as f64 / ring;
            let offset = baselines[(i - 1) % 2]
                * stage.distance
                * (angle.cos() * right + VERTICAL_SPREAD * angle.sin() * down);
            look_at(stage.eye + offset, stage.target, roll(i), k, width, height)
        })
        .collect()
}

/// Position of view `i` along a line through view 0: 0, then -1, +1, -2, +2, ...
fn line_position(i: usize) -> f64 {
    let m = i.div_ceil(2) as f64;
    if i % 2 == 1 {
        -m
    } else {
        m
    }
}

/// `v` turned about the world's vertical by `yaw`.
fn yawed(v: DVec3, yaw: f64) -> DVec3 {
    DMat3::from_rotation_y(yaw) * v
}

/// Cameras of `rig` on `stage`, with focal length `focal_per_width` times the width;
/// `draw` gives the jitter of the rigs that have one.
pub(crate) fn rig_cameras(
    rig: Rig,
    stage: &Stage,
    views: usize,
    focal_per_width: f64,
    width: u32,
    height: u32,
    draw: &mut Stream,
) -> Vec<Camera> {
    let k = intrinsics(focal_per_width, width, height);
    let d = stage.distance;
    let reference = look_at(stage.eye, stage.target, 0.0, k, width, height);
    let (right, down) = (reference.rotation.row(0), reference.rotation.row(1));
    let heading = stage.target - stage.eye;
    let flat = DVec3::new(heading.x, 0.0, heading.z).normalize();
    // A degree or so of aim jitter for the rigs whose views look the same way.
    let aim = |draw: &mut Stream| {
        let jitter = DVec3::new(draw.uniform(-1.0, 1.0), draw.uniform(-1.0, 1.0), draw.uniform(-1.0, 1.0));
        heading + 0.015 * d * jitter
    };
    match rig {
        Rig::Ellipse { baselines } => ellipse(stage, baselines, views, k, width, height),
        Rig::Orbit { arc } => {
            let half = views.saturating_sub(1).div_ceil(2).max(1) as f64;
            (0..views)
                .map(|i| {
                    let yaw = 0.5 * arc * line_position(i) / half;
                    let lift = 0.02 * d * (2.3 * i as f64).sin();
                    let eye = stage.target + yawed(stage.eye - stage.target, yaw) + lift * DVec3::Y;
                    look_at(eye, stage.target, roll(i), k, width, height)
                })
                .collect()
        }
        Rig::Forward { step } | Rig::Sideways { step } => {
            let axis = if matches!(rig, Rig::Forward { .. }) { flat } else { right };
            (0..views)
                .map(|i| {
                    let eye = stage.eye + line_position(i) * step * d * axis;
                    let target = if i == 0 { stage.target } else { eye + aim(draw) };
                    look_at(eye, target, roll(i), k, width, height)
                })
                .collect()
        }
        Rig::Scattered { spread } => (0..views)
            .map(|i| {
                if i == 0 {
                    return look_at(stage.eye, stage.target, roll(i), k, width, height);
                }
                let offset = loop {
                    let v =
                        DVec3::new(draw.uniform(-1.0, 1.0), draw.uniform(-1.0, 1.0), draw.uniform(-1.0, 1.0));
                    if v.length_squared() <= 1.0 && v.length_squared() > 0.09 {
                        break v;
                    }
                };
                let target = stage.target
                    + 0.08
                        * d
                        * DVec3::new(
                            draw.uniform(-1.0, 1.0),
                            draw.uniform(-1.0, 1.0),
                            draw.uniform(-1.0, 1.0),
                        );
                look_at(stage.eye + spread * d * offset, target, draw.uniform(-0.05, 0.05), k, width, height)
            })
            .collect(),
        Rig::LookAround { baseline, pan } => {
            let ring = views.saturating_sub(1).max(1) as f64;
            let half = views.saturating_sub(1).div_ceil(2).max(1) as f64;
            (0..views)
                .map(|i| {
                    if i == 0 {
                        return look_at(stage.eye, stage.target, roll(i), k, width, height);
                    }
                    let angle = TAU * (i - 1) as f64 / ring;
                    let eye = stage.eye
                        + baseline * d * (angle.cos() * right + VERTICAL_SPREAD * angle.sin() * down);
                    let yaw = pan * line_position(i) / half;
                    let pitch = draw.uniform(-0.1, 0.1);
                    let direction = yawed(heading, yaw) + pitch * heading.length() * DVec3::Y;
                    look_at(eye, eye + direction, roll(i), k, width, height)
                })
                .collect()
        }
    }
}

/// Along a long path: the cameras walk sideways (+x) past the demo's room, `PATH_STEP`
/// apart, about `PATH_DISTANCE` in front of the back wall, looking at it and down at the
/// floor with slow swings of height, distance and heading, so that each view overlaps
/// its ten or so nearest and none of the far ones. Beyond the furniture the path sees the
/// wall and the floor (unbounded and textured everywhere).
pub(crate) fn path_cameras(views: usize, width: u32, height: u32) -> Vec<Camera> {
    let k = intrinsics(FOCAL_PER_WIDTH, width, height);
    (0..views)
        .map(|i| {
            let t = i as f64;
            let eye = DVec3::new(
                PATH_START_X + PATH_STEP * t,
                1.5 + 0.15 * (0.41 * t).sin(),
                BACK_WALL_Z + PATH_DISTANCE + 0.25 * (0.17 * t).sin(),
            );
            // At the wall, below eye height, a little ahead or behind along the path.
            let target = DVec3::new(eye.x + 0.6 * (0.13 * t).sin(), 0.7, BACK_WALL_Z);
            look_at(eye, target, roll(i), k, width, height)
        })
        .collect()
}

/// Where the path starts: in front of the furniture, right of the left wall.
const PATH_START_X: f64 = -1.2;
/// Between neighbouring views: 5% of the distance to the wall.
const PATH_STEP: f64 = 0.25;
const PATH_DISTANCE: f64 = 5.0;
#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec2;

    #[test]
    fn cameras_are_valid_look_at_the_target_and_have_mvs_baselines() {
        for views in [1, 2, 4, 8, 13] {
            let cams = cameras(views, 168, 112);
            assert_eq!(cams.len(), views);
            assert!((cams[0].centre().distance(TARGET) - DISTANCE).abs() < 1e-12);
            for (i, c) in cams.iter().enumerate() {
                c.validate(i).unwrap();
                let target = c.camera_to_image(c.world_to_camera(TARGET));
                assert!((target - DVec2::new(84.0, 56.0)).length() < 1e-9, "view {i} looks at {target}");
                // Upright up to the small roll: world up points to the top of the image.
                assert!(c.rotation.row(1).dot(DVec3::Y) < -0.8);
                let baseline = c.centre().distance(cams[0].centre()) / DISTANCE;
                assert!(i == 0 || (0.05..=0.15).contains(&baseline), "view {i}: baseline {baseline}");
            }
        }
    }

    #[test]
    fn the_path_is_long_and_each_view_sees_its_neighbours_only() {
        let cams = path_cameras(40, 112, 84);
        for (i, c) in cams.iter().enumerate() {
            c.validate(i).unwrap();
        }
        // The wall point in the middle of view 0 is seen by the views near it, not by far ones.
        let c0 = &cams[0];
        let ray = c0.ray(DVec2::new(56.0, 42.0));
        let t = (BACK_WALL_Z - c0.centre().z) / ray.z;
        let point = c0.centre() + t * ray;
        let sees = |c: &Camera| {
            let q = c.camera_to_image(c.world_to_camera(point));
            q.x >= 0.0 && q.x < 112.0 && q.y >= 0.0 && q.y < 84.0
        };
        assert!(cams[1..6].iter().all(sees));
        assert!(!cams[30..].iter().any(sees));
    }
}

//! Camera placement: view 0 looks at the scene centre from the front right and above;
//! the other views stand on an ellipse around it in view 0's image plane and look at
//! the same point, as a hand-held MVS capture around a reference view would.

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

/// A camera at `eye` looking at `TARGET` with world-up towards the top of the image,
/// then turned by `roll` radians about its optical axis.
fn look_at(eye: DVec3, roll: f64, intrinsics: Intrinsics, width: u32, height: u32) -> Camera {
    let z = (TARGET - eye).normalize();
    // Image y points down, so "down" in the world fixes it; x = y × z keeps det R = +1.
    let x = (-DVec3::Y).cross(z).normalize();
    let y = z.cross(x);
    let (sin, cos) = roll.sin_cos();
    let rotation = DMat3::from_cols(cos * x + sin * y, cos * y - sin * x, z).transpose();
    Camera { intrinsics, rotation, translation: -(rotation * eye), width, height }
}

pub(crate) fn cameras(views: usize, width: u32, height: u32) -> Vec<Camera> {
    let focal = FOCAL_PER_WIDTH * width as f64;
    let intrinsics = Intrinsics { fx: focal, fy: focal, cx: width as f64 / 2.0, cy: height as f64 / 2.0 };
    let (az, el) = (AZIMUTH_DEG.to_radians(), ELEVATION_DEG.to_radians());
    let reference_eye = TARGET + DISTANCE * DVec3::new(az.sin() * el.cos(), el.sin(), az.cos() * el.cos());
    let reference = look_at(reference_eye, 0.0, intrinsics, width, height);
    let (right, down) = (reference.rotation.row(0), reference.rotation.row(1));
    let ring = views.saturating_sub(1).max(1) as f64;
    (0..views)
        .map(|i| {
            // A small, view-dependent roll: real captures are never perfectly level,
            // and a roll of zero everywhere would hide row/column mix-ups downstream.
            let roll = 0.03 * (1.9 * i as f64 + 0.5).sin();
            if i == 0 {
                return look_at(reference_eye, roll, intrinsics, width, height);
            }
            let angle = TAU * (i - 1) as f64 / ring;
            let offset = BASELINES[(i - 1) % 2]
                * DISTANCE
                * (angle.cos() * right + VERTICAL_SPREAD * angle.sin() * down);
            look_at(reference_eye + offset, roll, intrinsics, width, height)
        })
        .collect()
}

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
}

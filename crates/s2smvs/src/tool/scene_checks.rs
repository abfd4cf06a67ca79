//! What the cameras and every chunk of a scene must offer before anything is written. A
//! refusal names the views at fault and why; the engine would otherwise fail half way
//! through the run or return depth maps of noise.
//!
//! - **Usable cameras**: finite intrinsics with positive focal lengths, a proper rotation
//!   (`Camera::validate`). The readers refuse what they can see is wrong; the engine
//!   validates again, but only once the run has begun writing, so the tool asks first.
//! - **A baseline.** Cameras at one centre see the scene from one point: no depth can be
//!   triangulated, however they are turned. A chunk whose camera centres are all within
//!   `s2smvs_geometry`'s rounding threshold of its anchor's is refused.
//! - **Something in common.** Every view of a chunk must see something that another view
//!   of the chunk sees: a sparse point both observe (a COLMAP track lists both; a point
//!   without a track, from a camera JSON file, lies in front of both and inside both
//!   images), or a sample of either view's frustum within the chunk's depth range that
//!   lies in front of the other camera and inside its image. The samples are a grid of
//!   `FRUSTUM_GRID²` pixels (corners and edges included) at `FRUSTUM_DEPTHS`
//!   log-spaced depths. A view that meets neither (a camera turned away from the others,
//!   say) has nothing to match; it is refused rather than reconstructed from nothing.
//!
//! Both tests are lenient on purpose: a real capture must never be refused, and a view
//! that overlaps another only a little is still reconstructed where it does.

use super::chunks::Chunk;
use super::ToolError;
use glam::DVec2;
use s2smvs_geometry::{scene_scale, Camera, DepthRange};
use s2smvs_input::InputScene;

const FRUSTUM_GRID: u32 = 17;
const FRUSTUM_DEPTHS: usize = 32;

/// Refuses the first view whose camera cannot be used, naming it.
pub fn check_cameras(scene: &InputScene) -> Result<(), ToolError> {
    for (i, view) in scene.views.iter().enumerate() {
        view.camera.validate(i).map_err(|e| ToolError::Invalid(format!("{}: {e}", view.name)))?;
    }
    Ok(())
}

/// The names of `chunk`'s members `ks`, comma-separated.
fn names(scene: &InputScene, chunk: &Chunk, ks: impl Iterator<Item = usize>) -> String {
    ks.map(|k| scene.views[chunk.views[k]].name.as_str()).collect::<Vec<_>>().join(", ")
}

/// Refuses `chunk` (`context` names it in messages) if its cameras, `rebased` on its
/// anchor, are all at one centre.
pub fn check_baseline(
    scene: &InputScene,
    context: &str,
    chunk: &Chunk,
    rebased: &[Camera],
) -> Result<(), ToolError> {
    if scene_scale(rebased).is_err() {
        let spread = rebased.iter().map(|c| c.centre().length()).fold(0.0, f64::max);
        return Err(ToolError::Invalid(format!(
            "{context}: the cameras of {} are all at the same centre (at most {spread:.1e} from {}'s): \
             with no baseline no depth can be triangulated, however they are turned; use views \
             taken from different places",
            names(scene, chunk, 0..rebased.len()),
            scene.views[chunk.views[0]].name
        )));
    }
    Ok(())
}

/// Refuses `chunk` if one of its views sees nothing another sees; `rebased` are its
/// processing-size cameras rebased on its anchor and `range` its depth range.
pub fn check_overlap(
    scene: &InputScene,
    context: &str,
    chunk: &Chunk,
    rebased: &[Camera],
    range: &DepthRange,
) -> Result<(), ToolError> {
    let shared = shared_points(scene, chunk);
    for k in 0..rebased.len() {
        let meets = |l: usize| {
            shared[k][l]
                || frustum_meets(&rebased[k], &rebased[l], range)
                || frustum_meets(&rebased[l], &rebased[k], range)
        };
        if !(0..rebased.len()).any(|l| l != k && meets(l)) {
            return Err(ToolError::Invalid(format!(
                "{context}: {} sees nothing that the other views of its chunk ({}) see: no sparse \
                 point is observed by both, and its viewing frustum between depths {:.4} and {:.4} \
                 meets none of theirs (is the camera turned away from them?); remove it from the \
                 input or add views that overlap it",
                scene.views[chunk.views[k]].name,
                names(scene, chunk, (0..rebased.len()).filter(|&l| l != k)),
                range.min,
                range.max
            )));
        }
    }
    Ok(())
}

/// `shared[k][l]`: chunk members `k` and `l` observe a common sparse point.
fn shared_points(scene: &InputScene, chunk: &Chunk) -> Vec<Vec<bool>> {
    let n = chunk.views.len();
    let mut member = vec![None; scene.views.len()];
    for (k, &v) in chunk.views.iter().enumerate() {
        member[v] = Some(k);
    }
    let mut shared = vec![vec![false; n]; n];
    for point in &scene.points {
        let seen: Vec<usize> = if point.views.is_empty() {
            (0..n).filter(|&k| in_view(&scene.views[chunk.views[k]].camera, point.xyz)).collect()
        } else {
            point.views.iter().filter_map(|&v| member[v]).collect()
        };
        for &k in &seen {
            for &l in &seen {
                shared[k][l] |= k != l;
            }
        }
    }
    shared
}

/// In front of `camera` and inside its image.
fn in_view(camera: &Camera, world: glam::DVec3) -> bool {
    let cam = camera.world_to_camera(world);
    let p = camera.camera_to_image(cam);
    cam.z > 0.0 && p.x >= 0.0 && p.y >= 0.0 && p.x <= camera.width as f64 && p.y <= camera.height as f64
}

/// Whether a sample of `a`'s frustum within `range` is in view of `b`.
fn frustum_meets(a: &Camera, b: &Camera, range: &DepthRange) -> bool {
    let depths = range.hypotheses(FRUSTUM_DEPTHS);
    let step = |size: u32, i: u32| size as f64 * i as f64 / (FRUSTUM_GRID - 1) as f64;
    (0..FRUSTUM_GRID * FRUSTUM_GRID).any(|s| {
        let ray = a.ray(DVec2::new(step(a.width, s % FRUSTUM_GRID), step(a.height, s / FRUSTUM_GRID)));
        depths.iter().any(|&d| in_view(b, a.centre() + d * ray))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::{DMat3, DVec3};
    use s2smvs_geometry::{rebase_to_first_view, Intrinsics};
    use s2smvs_input::InputView;

    fn camera(x: f64, rotation: DMat3) -> Camera {
        Camera {
            intrinsics: Intrinsics { fx: 100.0, fy: 100.0, cx: 50.0, cy: 50.0 },
            rotation,
            translation: -(rotation * DVec3::new(x, 0.0, 0.0)),
            width: 100,
            height: 100,
        }
    }

    fn check(cameras: &[Camera]) -> Result<(), ToolError> {
        let views = cameras
            .iter()
            .enumerate()
            .map(|(i, c)| InputView {
                image_id: i as u32 + 1,
                name: format!("{i}.png"),
                stem: format!("{i}"),
                image_path: format!("{i}.png").into(),
                camera: *c,
            })
            .collect();
        let scene = InputScene { views, points: vec![] };
        let all: Vec<usize> = (0..cameras.len()).collect();
        let chunk = Chunk { views: all.clone(), outputs: all };
        let rebased = rebase_to_first_view(cameras);
        check_cameras(&scene)?;
        check_baseline(&scene, "chunk 1/1", &chunk, &rebased)?;
        check_overlap(&scene, "chunk 1/1", &chunk, &rebased, &DepthRange::new(1.0, 10.0).unwrap())
    }

    #[test]
    fn side_by_side_views_pass_and_a_turned_one_is_named() {
        let turned = DMat3::from_rotation_y(std::f64::consts::PI);
        assert!(check(&[camera(0.0, DMat3::IDENTITY), camera(0.5, DMat3::IDENTITY)]).is_ok());
        let err = check(&[camera(0.0, DMat3::IDENTITY), camera(0.5, turned), camera(1.0, DMat3::IDENTITY)])
            .unwrap_err()
            .to_string();
        assert!(err.contains("1.png sees nothing") && err.contains("(0.png, 2.png)"), "{err}");
    }

    #[test]
    fn a_camera_that_is_not_a_rotation_is_named() {
        let scaled = camera(0.5, DMat3::from_diagonal(DVec3::splat(2.0)));
        let err = check(&[camera(0.0, DMat3::IDENTITY), scaled]).unwrap_err().to_string();
        assert!(err.contains("1.png: camera of view 1") && err.contains("rotation"), "{err}");
    }

    #[test]
    fn one_centre_is_no_baseline() {
        let turned = DMat3::from_rotation_y(0.2);
        let err = check(&[camera(1.0, DMat3::IDENTITY), camera(1.0, turned)]).unwrap_err().to_string();
        assert!(err.contains("0.png, 1.png are all at the same centre"), "{err}");
    }
}

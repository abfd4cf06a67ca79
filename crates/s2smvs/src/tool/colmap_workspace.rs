//! `colmap/`: a COLMAP dense workspace that `colmap stereo_fusion --workspace_path
//! OUT/colmap --input_type geometric` consumes as it is:
//! - `images/NAME`: byte copies of the input images (fusion takes colours from them),
//!   each copied by the chunk that outputs the view;
//! - `sparse/{cameras,images,points3D}.txt`: the input's cameras as PINHOLE at the
//!   images' own size and their world poses (no points: fusion needs none);
//! - `stereo/depth_maps/NAME.geometric.bin`, `stereo/normal_maps/NAME.geometric.bin`
//!   (written per view by `outputs`), `stereo/fusion.cfg` and `stereo/patch-match.cfg`
//!   listing every image.
//!
//! NAME is the image's name in the model (it may hold folders) when every name is a plain
//! relative path; otherwise (a camera JSON file may name `../photos/a.jpg` or an
//! absolute path) every view uses its stem plus the name's extension, so no name can
//! leave the workspace and the workspace stays self-consistent.

use super::plan::Plan;
use super::ToolError;
use glam::DQuat;
use s2smvs_input::InputScene;
use s2smvs_outputs::{write_atomic, OutputDir};
use std::fmt::Write;
use std::path::Path;

/// Whether `name` is '/'-separated plain components (what `OutputDir::path` accepts).
fn is_plain_relative(name: &str) -> bool {
    !name.contains(['\\', '\0', ':'])
        && name.split('/').all(|part| !part.is_empty() && part != "." && part != "..")
}

/// The workspace name of every view, in view order.
pub fn names(scene: &InputScene) -> Vec<String> {
    if scene.views.iter().all(|v| is_plain_relative(&v.name)) {
        return scene.views.iter().map(|v| v.name.clone()).collect();
    }
    scene
        .views
        .iter()
        .map(|v| match Path::new(&v.name).extension().and_then(|e| e.to_str()) {
            Some(ext) if ext.chars().all(|c| c.is_ascii_alphanumeric()) => format!("{}.{ext}", v.stem),
            _ => v.stem.clone(),
        })
        .collect()
}

/// Copies a view's image into the workspace as `images/NAME` (each chunk copies the
/// images of the views it outputs).
pub fn copy_image(out: &OutputDir, image: &Path, name: &str) -> Result<(), ToolError> {
    let bytes = std::fs::read(image)
        .map_err(|source| s2smvs_input::InputError::Io { path: image.to_path_buf(), source })?;
    write_atomic(&out.path(&format!("colmap/images/{name}"))?, &bytes)?;
    Ok(())
}

/// Writes the model and the configuration files (everything but the per-view maps and
/// images).
pub fn write_model(out: &OutputDir, plan: &Plan) -> Result<(), ToolError> {
    let (mut cameras, mut images) = (String::new(), String::new());
    let (mut fusion, mut patch_match) = (String::new(), String::new());
    cameras.push_str("# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[] (written by s2smvs)\n");
    images.push_str("# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME; then an empty POINTS2D line\n");
    for (i, view) in plan.views.iter().enumerate() {
        let Some(name) = &view.colmap_name else { continue };
        let id = i + 1;
        let c = view.camera.camera();
        let k = &c.intrinsics;
        let _ =
            writeln!(cameras, "{id} PINHOLE {} {} {} {} {} {}", c.width, c.height, k.fx, k.fy, k.cx, k.cy);
        let q = DQuat::from_mat3(&c.rotation).normalize();
        let t = c.translation;
        let _ =
            writeln!(images, "{id} {} {} {} {} {} {} {} {id} {name}\n", q.w, q.x, q.y, q.z, t.x, t.y, t.z);
        let _ = writeln!(fusion, "{name}");
        let _ = writeln!(patch_match, "{name}\n__auto__, 20");
    }
    write_atomic(&out.path("colmap/sparse/cameras.txt")?, cameras.as_bytes())?;
    write_atomic(&out.path("colmap/sparse/images.txt")?, images.as_bytes())?;
    write_atomic(&out.path("colmap/sparse/points3D.txt")?, b"# no points: stereo_fusion needs none\n")?;
    write_atomic(&out.path("colmap/stereo/fusion.cfg")?, fusion.as_bytes())?;
    write_atomic(&out.path("colmap/stereo/patch-match.cfg")?, patch_match.as_bytes())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use s2smvs_geometry::{Camera, Intrinsics};
    use s2smvs_input::InputView;

    fn scene(names: &[&str]) -> InputScene {
        let camera = Camera {
            intrinsics: Intrinsics { fx: 1.0, fy: 1.0, cx: 0.5, cy: 0.5 },
            rotation: glam::DMat3::IDENTITY,
            translation: glam::DVec3::ZERO,
            width: 1,
            height: 1,
        };
        let views = names
            .iter()
            .enumerate()
            .map(|(i, n)| InputView {
                image_id: i as u32,
                name: n.to_string(),
                stem: format!("s{i}"),
                image_path: n.into(),
                camera,
            })
            .collect();
        InputScene { views, points: vec![] }
    }

    #[test]
    fn plain_names_are_kept_and_escaping_ones_replace_all_by_stems() {
        assert_eq!(names(&scene(&["a.jpg", "sub/b.png"])), ["a.jpg", "sub/b.png"]);
        assert_eq!(names(&scene(&["a.jpg", "../evil.png"])), ["s0.jpg", "s1.png"]);
        assert_eq!(names(&scene(&["/abs/x.JPG", "C:\\y", "./z"])), ["s0.JPG", "s1", "s2"]);
    }
}

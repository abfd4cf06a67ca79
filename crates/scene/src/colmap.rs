//! Storing a scene: PNG images, `.npy` ground truth and a COLMAP text model, laid out
//! as `s2smvs` reads a real capture (`images/`, `sparse/`) plus `gt/` for evaluation.

use crate::SyntheticScene;
use glam::{DMat3, DVec2};
use image::ImageFormat;
use s2smvs_geometry::Camera;
use s2smvs_outputs::{npy, write_atomic, OutputDir, OutputError};
use std::fmt::{self, Write as _};
use std::io::Cursor;
use std::path::Path;

#[derive(Debug)]
pub enum WriteError {
    /// Creating a folder or writing a file failed, or a view name is not a plain file name.
    Output(OutputError),
    /// A view's image could not be PNG-encoded.
    Encode { name: String, source: image::ImageError },
}

impl fmt::Display for WriteError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Output(e) => e.fmt(f),
            Self::Encode { name, source } => write!(f, "encoding {name} as PNG: {source}"),
        }
    }
}

impl std::error::Error for WriteError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Self::Output(e) => Some(e),
            Self::Encode { source, .. } => Some(source),
        }
    }
}

impl From<OutputError> for WriteError {
    fn from(e: OutputError) -> Self {
        WriteError::Output(e)
    }
}

/// Writes `dir/images/<name>` (PNG), `dir/gt/<stem>.npy` (`f32 [H, W]` depth), the
/// COLMAP text model `dir/sparse/{cameras,images,points3D}.txt` and `dir/scene.json`
/// (family, seed, split, views, size and sparse point count). `dir` is created if
/// needed; files of the same names are replaced, each atomically.
pub fn write_scene(scene: &SyntheticScene, dir: &Path) -> Result<(), WriteError> {
    let out = OutputDir::create(dir, true)?;
    for view in &scene.views {
        let mut png = Vec::new();
        view.image
            .write_to(&mut Cursor::new(&mut png), ImageFormat::Png)
            .map_err(|source| WriteError::Encode { name: view.name.clone(), source })?;
        write_atomic(&out.path(&format!("images/{}", view.name))?, &png)?;
        let stem =
            Path::new(&view.name).file_stem().map_or(view.name.clone(), |s| s.to_string_lossy().into());
        let shape = [view.image.height() as usize, view.image.width() as usize];
        npy::write_f32(&out.path(&format!("gt/{stem}.npy"))?, &shape, &view.depth)?;
    }
    write_model(scene, &out.root().join("sparse"))?;
    write_atomic(&out.path("scene.json")?, description(scene).as_bytes())?;
    Ok(())
}

/// Writes the scene's COLMAP text model alone, `{cameras,images,points3D}.txt` in
/// `dir` (created if needed): with `scene.points` cleared, the model of a calibrated
/// rig without sparse points, beside the images [`write_scene`] wrote.
pub fn write_model(scene: &SyntheticScene, dir: &Path) -> Result<(), WriteError> {
    let out = OutputDir::create(dir, true)?;
    let model = TextModel::new(scene);
    write_atomic(&out.path("cameras.txt")?, model.cameras.as_bytes())?;
    write_atomic(&out.path("images.txt")?, model.images.as_bytes())?;
    write_atomic(&out.path("points3D.txt")?, model.points.as_bytes())?;
    Ok(())
}

/// `scene.json`: what the scene is, for people and for tools that group scenes.
fn description(scene: &SyntheticScene) -> String {
    let s = &scene.spec;
    format!(
        "{{\n  \"family\": \"{}\",\n  \"seed\": {},\n  \"split\": \"{}\",\n  \"views\": {},\n  \
         \"width\": {},\n  \"height\": {},\n  \"sparse_points\": {}\n}}\n",
        s.family.name(),
        s.seed,
        crate::Split::of(s.seed),
        scene.views.len(),
        s.width,
        s.height,
        scene.points.len()
    )
}

/// The three files of a COLMAP text model. Numbers are written with Rust's shortest
/// round-trip formatting, so a reader recovers the exact `f64` poses.
struct TextModel {
    cameras: String,
    images: String,
    points: String,
}

impl TextModel {
    fn new(scene: &SyntheticScene) -> Self {
        // Views with identical intrinsics and size share a COLMAP camera, as COLMAP
        // itself does for a single-camera capture.
        let mut unique: Vec<&Camera> = Vec::new();
        let camera_ids: Vec<usize> = scene
            .views
            .iter()
            .map(|v| {
                let same = |c: &&Camera| {
                    c.intrinsics == v.camera.intrinsics
                        && (c.width, c.height) == (v.camera.width, v.camera.height)
                };
                unique.iter().position(same).unwrap_or_else(|| {
                    unique.push(&v.camera);
                    unique.len() - 1
                }) + 1
            })
            .collect();

        // Each image lists its observations in point order; a track entry is the image
        // id and the observation's index in that list.
        let mut observations: Vec<Vec<(DVec2, usize)>> = vec![Vec::new(); scene.views.len()];
        let mut tracks: Vec<Vec<(usize, usize)>> = Vec::with_capacity(scene.points.len());
        for (i, (point, _, seen)) in scene.points.iter().enumerate() {
            let track = seen
                .iter()
                .map(|&v| {
                    let camera = &scene.views[v].camera;
                    observations[v].push((camera.camera_to_image(camera.world_to_camera(*point)), i + 1));
                    (v + 1, observations[v].len() - 1)
                })
                .collect();
            tracks.push(track);
        }
        let total_observations: usize = observations.iter().map(Vec::len).sum();

        let mut cameras = format!(
            "# Camera list with one line of data per camera:\n\
             #   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n\
             # Number of cameras: {}\n",
            unique.len()
        );
        for (id, c) in unique.iter().enumerate() {
            let k = &c.intrinsics;
            writeln!(
                cameras,
                "{} PINHOLE {} {} {} {} {} {}",
                id + 1,
                c.width,
                c.height,
                k.fx,
                k.fy,
                k.cx,
                k.cy
            )
            .unwrap();
        }

        let mut images = format!(
            "# Image list with two lines of data per image:\n\
             #   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n\
             #   POINTS2D[] as (X, Y, POINT3D_ID)\n\
             # Number of images: {}, mean observations per image: {}\n",
            scene.views.len(),
            total_observations as f64 / scene.views.len().max(1) as f64
        );
        for (i, view) in scene.views.iter().enumerate() {
            let [qw, qx, qy, qz] = quaternion_wxyz(view.camera.rotation);
            let t = view.camera.translation;
            writeln!(
                images,
                "{} {qw} {qx} {qy} {qz} {} {} {} {} {}",
                i + 1,
                t.x,
                t.y,
                t.z,
                camera_ids[i],
                view.name
            )
            .unwrap();
            let line: Vec<String> =
                observations[i].iter().map(|(xy, id)| format!("{} {} {id}", xy.x, xy.y)).collect();
            writeln!(images, "{}", line.join(" ")).unwrap();
        }

        let mut points = format!(
            "# 3D point list with one line of data per point:\n\
             #   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n\
             # Number of points: {}, mean track length: {}\n",
            scene.points.len(),
            total_observations as f64 / scene.points.len().max(1) as f64
        );
        for (i, ((p, [r, g, b], _), track)) in scene.points.iter().zip(&tracks).enumerate() {
            write!(points, "{} {} {} {} {r} {g} {b} 0", i + 1, p.x, p.y, p.z).unwrap();
            for (image, index) in track {
                write!(points, " {image} {index}").unwrap();
            }
            points.push('\n');
        }
        TextModel { cameras, images, points }
    }
}

/// Unit quaternion `[w, x, y, z]` (Hamilton, `w >= 0`) of rotation matrix `m`, by
/// Shepperd's method: it takes the square root of the largest of `4w², 4x², 4y², 4z²`,
/// so the division that follows is never by a small number, for any rotation angle.
fn quaternion_wxyz(m: DMat3) -> [f64; 4] {
    let a = m.to_cols_array_2d();
    let r = |row: usize, col: usize| a[col][row];
    let trace = r(0, 0) + r(1, 1) + r(2, 2);
    let q = if trace >= r(0, 0).max(r(1, 1)).max(r(2, 2)) {
        let s = 2.0 * (1.0 + trace).sqrt(); // 4w
        [s / 4.0, (r(2, 1) - r(1, 2)) / s, (r(0, 2) - r(2, 0)) / s, (r(1, 0) - r(0, 1)) / s]
    } else if r(0, 0) >= r(1, 1) && r(0, 0) >= r(2, 2) {
        let s = 2.0 * (1.0 + r(0, 0) - r(1, 1) - r(2, 2)).sqrt(); // 4x
        [(r(2, 1) - r(1, 2)) / s, s / 4.0, (r(0, 1) + r(1, 0)) / s, (r(0, 2) + r(2, 0)) / s]
    } else if r(1, 1) >= r(2, 2) {
        let s = 2.0 * (1.0 - r(0, 0) + r(1, 1) - r(2, 2)).sqrt(); // 4y
        [(r(0, 2) - r(2, 0)) / s, (r(0, 1) + r(1, 0)) / s, s / 4.0, (r(1, 2) + r(2, 1)) / s]
    } else {
        let s = 2.0 * (1.0 - r(0, 0) - r(1, 1) + r(2, 2)).sqrt(); // 4z
        [(r(1, 0) - r(0, 1)) / s, (r(0, 2) + r(2, 0)) / s, (r(1, 2) + r(2, 1)) / s, s / 4.0]
    };
    // Renormalising absorbs the last bits of non-orthonormality; q and -q are the same
    // rotation and COLMAP conventionally stores w >= 0.
    let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    let sign = if q[0] < 0.0 { -1.0 } else { 1.0 };
    q.map(|v| sign * v / norm)
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::{DQuat, DVec3};

    #[test]
    fn quaternion_reproduces_the_matrix_for_every_branch() {
        let axes = [DVec3::X, DVec3::Y, DVec3::Z, DVec3::new(1.0, -2.0, 0.5).normalize()];
        // Angles near 0 take the trace branch, near pi the axis branches; -0.3 checks
        // the sign convention.
        for axis in axes {
            for angle in [0.0, 0.3, -0.3, 1.5, 2.9, std::f64::consts::PI, 3.1] {
                let m = DMat3::from_axis_angle(axis, angle);
                let [w, x, y, z] = quaternion_wxyz(m);
                assert!(w >= 0.0);
                let back = DMat3::from_quat(DQuat::from_xyzw(x, y, z, w));
                let err = (back - m).to_cols_array().iter().fold(0.0f64, |e, v| e.max(v.abs()));
                assert!(err < 1e-14, "axis {axis} angle {angle}: error {err}");
            }
        }
    }
}

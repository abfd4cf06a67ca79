//! Scenes with known answers for the end-to-end tests.

pub mod torch_fixture;

use glam::{DMat3, DVec2, DVec3};
use s2smvs_geometry::{rebase_to_first_view, Camera, Intrinsics};

/// Multi-scale procedural grey texture on the plane, in [0, 1]: plane waves in many
/// directions (a sum, so no nodal lines of zero contrast), wavelengths from about 80
/// down to 10 pixels at the test's scale (36 px per unit). Finer texture would
/// decorrelate within the 4 pixels between stride-4 blocks; coarser would leave 8x8
/// blocks without contrast.
pub fn plane_texture(p: DVec2) -> f64 {
    let mut value = 0.5;
    for k in 0..12 {
        let angle = k as f64 * 2.399963; // golden angle: directions never repeat
        let frequency = 2.8 * 1.25f64.powi(k);
        let phase = k as f64 * 1.3;
        value += 0.09 * (frequency * (angle.cos() * p.x + angle.sin() * p.y) + phase).sin();
    }
    value.clamp(0.0, 1.0)
}

/// `views` cameras with `R = I` looking down +z from laterally offset centres (all
/// fronto-parallel to the plane z = const), at `width x height`.
pub fn fronto_parallel_rig(views: usize, width: u32, height: u32) -> Vec<Camera> {
    let offsets = [(0.0, 0.0), (0.35, 0.05), (-0.1, 0.3), (0.25, -0.25), (-0.3, -0.1), (0.1, 0.2)];
    let cams: Vec<Camera> = offsets[..views]
        .iter()
        .map(|(x, y)| Camera {
            intrinsics: Intrinsics {
                fx: 0.9 * width as f64,
                fy: 0.9 * width as f64,
                cx: 0.5 * width as f64,
                cy: 0.5 * height as f64,
            },
            rotation: DMat3::IDENTITY,
            translation: -DVec3::new(*x, *y, 0.0),
            width,
            height,
        })
        .collect();
    rebase_to_first_view(&cams)
}

/// Planar RGB images `[V, 3, H, W]` of the textured plane z = `depth`, 3x3 supersampled.
pub fn render_plane(cameras: &[Camera], depth: f64) -> Vec<f32> {
    let mut out = Vec::new();
    for cam in cameras {
        let (w, h) = (cam.width, cam.height);
        let mut grey = Vec::with_capacity((w * h) as usize);
        for y in 0..h {
            for x in 0..w {
                let mut sum = 0.0;
                for s in 0..9 {
                    let sub = DVec2::new(
                        x as f64 + (s % 3) as f64 / 3.0 + 1.0 / 6.0,
                        y as f64 + (s / 3) as f64 / 3.0 + 1.0 / 6.0,
                    );
                    let ray = cam.ray(sub);
                    let p = cam.centre() + (depth - cam.centre().z) / ray.z * ray;
                    sum += plane_texture(DVec2::new(p.x, p.y));
                }
                grey.push((sum / 9.0) as f32);
            }
        }
        for _ in 0..3 {
            out.extend_from_slice(&grey);
        }
    }
    out
}

/// Planar RGB `[V, 3, H, W]` in [0, 1] and the rebased cameras of a synthetic scene.
pub fn scene_views(scene: &s2smvs_scene::SyntheticScene) -> (Vec<f32>, Vec<Camera>) {
    let mut images = Vec::new();
    for view in &scene.views {
        for c in 0..3 {
            images.extend(view.image.pixels().map(|p| p.0[c] as f32 / 255.0));
        }
    }
    let cameras: Vec<Camera> = scene.views.iter().map(|v| v.camera).collect();
    (images, rebase_to_first_view(&cameras))
}

//! Shared inputs and checks of the kernel tests.

use glam::{DMat3, DVec3};
use s2smvs_geometry::{rebase_to_first_view, Camera, Intrinsics};
use s2smvs_reference::cost_volume::Sample;
use s2smvs_runtime::Gpu;
use std::sync::OnceLock;

/// One device for all tests of the process (lavapipe in CI).
pub fn gpu() -> &'static Gpu {
    static GPU: OnceLock<Gpu> = OnceLock::new();
    GPU.get_or_init(|| Gpu::new().expect("a GPU adapter (install mesa-vulkan-drivers for lavapipe)"))
}

/// Whether `variant` runs on `gpu`, saying so where it does not (its tests then have
/// nothing to test).
fn runs(variant: impl crate::KernelVariants, gpu: &Gpu) -> bool {
    let runs = variant.runs_on(gpu);
    if !runs {
        eprintln!("{variant:?} does not run on {}: nothing to test", gpu.report.name);
    }
    runs
}

/// The shared device, or None, saying so, where `variant` does not run on it.
pub fn gpu_running(variant: impl crate::KernelVariants) -> Option<&'static Gpu> {
    Some(gpu()).filter(|gpu| runs(variant, gpu))
}

/// A device of its own whose textures are at most `side` texels on a side (to exercise
/// what splits a texture's worth at a time), or None, saying so, where `variant` does
/// not run on it.
pub fn gpu_with_texture_side(variant: impl crate::KernelVariants, side: u32) -> Option<Gpu> {
    let mut gpu = Gpu::new().expect("a GPU adapter (install mesa-vulkan-drivers for lavapipe)");
    if !runs(variant, &gpu) {
        return None;
    }
    gpu.limit_texture_side(side);
    Some(gpu)
}

/// Records `f` into one compute pass, submits it and waits, failing on any GPU error.
pub fn run(gpu: &Gpu, f: impl FnOnce(&mut wgpu::ComputePass<'_>)) {
    let mut schedule = s2smvs_runtime::Schedule::new(gpu, true);
    schedule
        .stage("test", |pass| {
            f(pass);
            Ok::<_, s2smvs_runtime::GpuError>(())
        })
        .unwrap();
}

pub fn look_at(eye: DVec3, target: DVec3, up: DVec3, w: u32, h: u32) -> Camera {
    let z = (target - eye).normalize();
    let x = up.cross(z).normalize();
    let y = z.cross(x);
    let rotation = DMat3::from_cols(x, y, z).transpose();
    let f = 0.8 * w as f64;
    Camera {
        intrinsics: Intrinsics { fx: f, fy: f * 1.02, cx: 0.5 * w as f64 + 0.3, cy: 0.5 * h as f64 - 0.2 },
        rotation,
        translation: -(rotation * eye),
        width: w,
        height: h,
    }
}

/// `views` cameras rebased on view 0: most look at a common target from around it,
/// but view 2 looks sideways and view 3 sits in front of view 0 looking back at it,
/// so sample points fall behind cameras and outside images.
pub fn diverse_cameras(views: usize, w: u32, h: u32) -> Vec<Camera> {
    let target = DVec3::new(0.0, 0.0, 5.0);
    let cams: Vec<Camera> = (0..views)
        .map(|i| {
            let a = i as f64 * 0.7;
            let eye = DVec3::new(1.2 * a.sin(), 0.3 * a.cos() - 0.3, 0.4 * a.sin());
            match i {
                2 => look_at(eye, eye + DVec3::new(1.0, 0.1, 0.3), DVec3::Y, w, h),
                3 => look_at(DVec3::new(0.3, 0.2, 9.0), DVec3::new(0.0, 0.0, 0.0), DVec3::Y, w, h),
                _ => {
                    look_at(eye, target + DVec3::new(0.1 * a, 0.0, 0.0), DVec3::new(0.05 * a, 1.0, 0.0), w, h)
                }
            }
        })
        .collect();
    rebase_to_first_view(&cams)
}

/// Two cameras back to back: nothing is seen by both.
pub fn opposed_cameras(w: u32, h: u32) -> Vec<Camera> {
    rebase_to_first_view(&[
        look_at(DVec3::ZERO, DVec3::new(0.0, 0.0, 1.0), DVec3::Y, w, h),
        look_at(DVec3::new(0.5, 0.0, 0.0), DVec3::new(0.5, 0.0, -1.0), DVec3::Y, w, h),
    ])
}

/// Planar RGB images `[V, 3, H, W]` with texture at several scales (not a consistent
/// scene: kernel tests compare GPU against CPU on the same inputs).
pub fn textured_images(views: usize, w: u32, h: u32, seed: u32) -> Vec<f32> {
    let mut out = Vec::with_capacity(views * 3 * (w * h) as usize);
    for v in 0..views {
        for c in 0..3 {
            for y in 0..h {
                for x in 0..w {
                    let (fx, fy) = (x as f32, y as f32);
                    let k = (v as u32 * 3 + c) as f32 + seed as f32;
                    let hash = ((x.wrapping_mul(73856093)
                        ^ y.wrapping_mul(19349663)
                        ^ (k as u32).wrapping_mul(83492791))
                        % 1000) as f32
                        / 1000.0;
                    let value = 0.5
                        + 0.2 * (0.37 * fx + 0.11 * k).sin() * (0.23 * fy - 0.07 * k).cos()
                        + 0.15 * (0.05 * fx + 0.08 * fy + k).sin()
                        + 0.1 * (hash - 0.5);
                    out.push(value.clamp(0.0, 1.0));
                }
            }
        }
    }
    out
}

/// Element-wise `|got − expected| ≤ abs + rel·|expected|`, reporting the worst element.
pub fn assert_close(what: &str, got: &[f32], expected: &[f32], abs: f32, rel: f32) {
    assert_eq!(got.len(), expected.len(), "{what}: length");
    let mut worst = (0usize, 0.0f32);
    for (i, (g, e)) in got.iter().zip(expected).enumerate() {
        let excess = (g - e).abs() - (abs + rel * e.abs());
        // Negated so that a NaN (which compares false) counts as the worst element.
        #[allow(clippy::neg_cmp_op_on_partial_ord)]
        if !(excess <= worst.1) {
            worst = (i, excess);
        }
    }
    assert!(
        worst.1 <= 0.0,
        "{what}: element {} is {} but the reference says {} (tolerance {abs} + {rel}·|x|)",
        worst.0,
        got[worst.0],
        expected[worst.0]
    );
}

/// Compares costs except where the reference flags a near-tie visibility decision, and
/// requires that such samples are rare (so the comparison is not vacuous).
pub fn assert_samples_close(what: &str, got: &[f32], expected: &[Sample], abs: f32) {
    assert_eq!(got.len(), expected.len(), "{what}: length");
    let mut skipped = 0;
    let mut nonzero = 0;
    for (i, (g, e)) in got.iter().zip(expected).enumerate() {
        if e.near_decision {
            skipped += 1;
            continue;
        }
        if e.value != 0.0 {
            nonzero += 1;
        }
        assert!(
            (*g as f64 - e.value).abs() <= abs as f64,
            "{what}: sample {i} is {g} but the reference says {}",
            e.value
        );
    }
    assert!(
        skipped * 100 <= expected.len(),
        "{what}: {skipped} of {} samples near a decision",
        expected.len()
    );
    // Cameras facing away from each other leave most of a wide box unseen; at least
    // 1% (and 100) of the compared samples must still carry a real cost.
    assert!(
        nonzero * 100 >= expected.len() && nonzero >= 100,
        "{what}: only {nonzero} of {} samples are non-zero",
        expected.len()
    );
}

use crate::GeometryError;
use glam::{DMat3, DVec2, DVec3};

/// Pinhole intrinsics in the continuous pixel convention of MODEL.md §0: the top-left
/// image corner is (0, 0) and pixel (x, y) has its centre at (x + 0.5, y + 0.5).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    pub fn matrix(&self) -> DMat3 {
        DMat3::from_cols(
            DVec3::new(self.fx, 0.0, 0.0),
            DVec3::new(0.0, self.fy, 0.0),
            DVec3::new(self.cx, self.cy, 1.0),
        )
    }

    pub fn inverse_matrix(&self) -> DMat3 {
        self.matrix().inverse()
    }
}

/// One view's camera: intrinsics, world-to-camera pose `x_cam = R X + t` (COLMAP) and
/// the image size the intrinsics refer to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub intrinsics: Intrinsics,
    pub rotation: DMat3,
    pub translation: DVec3,
    pub width: u32,
    pub height: u32,
}

impl Camera {
    /// Checks what later stages divide by or take logs of; `view` only labels the error.
    pub fn validate(&self, view: usize) -> Result<(), GeometryError> {
        let k = &self.intrinsics;
        let bad = |reason: &str| Err(GeometryError::BadCamera { view, reason: reason.to_string() });
        if ![k.fx, k.fy, k.cx, k.cy].iter().all(|v| v.is_finite()) || k.fx <= 0.0 || k.fy <= 0.0 {
            return bad("focal lengths must be positive and intrinsics finite");
        }
        if self.width == 0 || self.height == 0 {
            return bad("image size is zero");
        }
        if !self.rotation.is_finite() || !self.translation.is_finite() {
            return bad("pose is not finite");
        }
        let orthonormality = (self.rotation * self.rotation.transpose() - DMat3::IDENTITY)
            .to_cols_array()
            .iter()
            .fold(0.0f64, |m, v| m.max(v.abs()));
        if orthonormality > 1e-6 || self.rotation.determinant() < 0.0 {
            return bad("rotation is not a proper rotation matrix");
        }
        Ok(())
    }

    /// Camera centre in world coordinates, `c = -Rᵀ t`.
    pub fn centre(&self) -> DVec3 {
        -(self.rotation.transpose() * self.translation)
    }

    pub fn world_to_camera(&self, world: DVec3) -> DVec3 {
        self.rotation * world + self.translation
    }

    /// Continuous image coordinates of a camera-frame point (no visibility test).
    pub fn camera_to_image(&self, cam: DVec3) -> DVec2 {
        let k = &self.intrinsics;
        DVec2::new(k.fx * cam.x / cam.z + k.cx, k.fy * cam.y / cam.z + k.cy)
    }

    /// World direction `Rᵀ K⁻¹ (x, y, 1)ᵀ` through continuous image point (x, y); its
    /// camera-frame z is 1, so `centre + D · ray` is the point at depth D (MODEL.md §2).
    pub fn ray(&self, image_point: DVec2) -> DVec3 {
        self.ray_matrix() * DVec3::new(image_point.x, image_point.y, 1.0)
    }

    /// `Rᵀ K⁻¹`, the matrix that maps homogeneous image points to world ray directions.
    pub fn ray_matrix(&self) -> DMat3 {
        self.rotation.transpose() * self.intrinsics.inverse_matrix()
    }

    /// The same camera for the image resized to `width x height`: `fx' = sx fx`,
    /// `cx' = sx cx` (and likewise in y), exact in the continuous convention.
    pub fn resized(&self, width: u32, height: u32) -> Camera {
        let sx = width as f64 / self.width as f64;
        let sy = height as f64 / self.height as f64;
        let k = &self.intrinsics;
        Camera {
            intrinsics: Intrinsics { fx: k.fx * sx, fy: k.fy * sy, cx: k.cx * sx, cy: k.cy * sy },
            width,
            height,
            ..*self
        }
    }

    /// This pose re-expressed in the frame of `reference`'s camera: a world point `X`
    /// becomes `X' = R_ref X + t_ref`, so `R' = R R_refᵀ`, `t' = t − R' t_ref`.
    pub fn relative_to(&self, reference: &Camera) -> Camera {
        let rotation = self.rotation * reference.rotation.transpose();
        Camera { rotation, translation: self.translation - rotation * reference.translation, ..*self }
    }

    /// `f32` matrices for the kernels (see `GpuCamera`).
    pub fn gpu(&self) -> GpuCamera {
        GpuCamera::from_camera(self)
    }
}

/// Re-expresses every pose in view 0's camera frame (MODEL.md §0), so view 0 becomes
/// `R = I, t = 0`.
pub fn rebase_to_first_view(cameras: &[Camera]) -> Vec<Camera> {
    let Some(first) = cameras.first() else { return Vec::new() };
    let mut rebased: Vec<Camera> = cameras.iter().map(|c| c.relative_to(first)).collect();
    // R R_refᵀ of view 0 is the identity only up to rounding; make it exact, since
    // consumers check for it.
    rebased[0].rotation = DMat3::IDENTITY;
    rebased[0].translation = DVec3::ZERO;
    rebased
}

/// A camera as the kernels read it: column-major 3x3 matrices padded to vec4 columns
/// (WGSL `mat3x3<f32>` layout) plus the intrinsics and image size: the
/// layout of `struct Camera` in `shaders/common.wgsl` (160 bytes).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct GpuCamera {
    /// World-to-camera rotation R, columns padded to 4 floats.
    pub rotation: [[f32; 4]; 3],
    /// `Rᵀ K⁻¹`, columns padded.
    pub ray_matrix: [[f32; 4]; 3],
    /// Translation t (xyz) and a pad.
    pub translation: [f32; 4],
    /// Camera centre c (xyz) and a pad.
    pub centre: [f32; 4],
    /// fx, fy, cx, cy.
    pub intrinsics: [f32; 4],
    /// Image width and height (as floats) the intrinsics refer to, and two pads.
    pub size: [f32; 4],
}

impl GpuCamera {
    pub fn from_camera(c: &Camera) -> Self {
        let pad = |m: DMat3| {
            let a = m.to_cols_array_2d();
            [0, 1, 2].map(|i| [a[i][0] as f32, a[i][1] as f32, a[i][2] as f32, 0.0])
        };
        let v4 = |v: DVec3| [v.x as f32, v.y as f32, v.z as f32, 0.0];
        let k = &c.intrinsics;
        GpuCamera {
            rotation: pad(c.rotation),
            ray_matrix: pad(c.ray_matrix()),
            translation: v4(c.translation),
            centre: v4(c.centre()),
            intrinsics: [k.fx as f32, k.fy as f32, k.cx as f32, k.cy as f32],
            size: [c.width as f32, c.height as f32, 0.0, 0.0],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn look_at(eye: DVec3, target: DVec3, k: Intrinsics, w: u32, h: u32) -> Camera {
        let z = (target - eye).normalize();
        let x = DVec3::Y.cross(z).normalize();
        let y = z.cross(x);
        let rotation = DMat3::from_cols(x, y, z).transpose();
        Camera { intrinsics: k, rotation, translation: -(rotation * eye), width: w, height: h }
    }

    fn k() -> Intrinsics {
        Intrinsics { fx: 500.0, fy: 480.0, cx: 320.0, cy: 240.0 }
    }

    #[test]
    fn ray_reaches_the_point_it_was_cast_through() {
        let cam = look_at(DVec3::new(1.0, 2.0, -3.0), DVec3::ZERO, k(), 640, 480);
        let px = DVec2::new(100.5, 400.5);
        let p = cam.centre() + 7.0 * cam.ray(px);
        let back = cam.world_to_camera(p);
        assert!((back.z - 7.0).abs() < 1e-9);
        assert!((cam.camera_to_image(back) - px).length() < 1e-9);
    }

    #[test]
    fn rebasing_makes_view_zero_the_identity_and_keeps_relative_geometry() {
        let a = look_at(DVec3::new(1.0, 2.0, -3.0), DVec3::ZERO, k(), 640, 480);
        let b = look_at(DVec3::new(-2.0, 0.5, -3.0), DVec3::ZERO, k(), 640, 480);
        let r = rebase_to_first_view(&[a, b]);
        assert!((r[0].rotation - DMat3::IDENTITY).to_cols_array().iter().all(|v| v.abs() < 1e-12));
        assert!(r[0].translation.length() < 1e-12);
        let world = DVec3::new(0.3, -0.2, 0.4);
        let in_a = a.world_to_camera(world);
        assert!((r[1].world_to_camera(in_a) - b.world_to_camera(world)).length() < 1e-12);
        assert!(
            ((r[1].centre() - r[0].centre()).length() - (b.centre() - a.centre()).length()).abs() < 1e-12
        );
    }

    #[test]
    fn resizing_keeps_the_projection_of_every_point_in_proportion() {
        let cam = look_at(DVec3::new(0.0, 0.0, -5.0), DVec3::ZERO, k(), 640, 480);
        let small = cam.resized(320, 120);
        let p = cam.world_to_camera(DVec3::new(0.4, -0.3, 0.2));
        let a = cam.camera_to_image(p);
        let b = small.camera_to_image(p);
        assert!((b.x - a.x * 0.5).abs() < 1e-9 && (b.y - a.y * 0.25).abs() < 1e-9);
    }

    #[test]
    fn validation_names_the_view_and_refuses_non_rotations() {
        let mut cam = look_at(DVec3::new(0.0, 0.0, -5.0), DVec3::ZERO, k(), 640, 480);
        assert!(cam.validate(0).is_ok());
        cam.rotation *= 2.0;
        match cam.validate(3) {
            Err(GeometryError::BadCamera { view: 3, .. }) => {}
            other => panic!("expected BadCamera for view 3, got {other:?}"),
        }
    }
}

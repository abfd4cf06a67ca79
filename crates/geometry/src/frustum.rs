use crate::{Camera, DepthRange, GeometryError};
use glam::{DVec2, DVec3};

/// `u = x/z` and `v = y/z` of the frustum box are clamped to `[−UV_CLAMP, UV_CLAMP]`.
pub const UV_CLAMP: f64 = 3.0;
/// Sample points with `z ≤ Z_FLOOR_FRACTION · d_min` in view 0 are left out of the box.
pub const Z_FLOOR_FRACTION: f64 = 0.05;

/// A regular `width x height` grid of cells over an image of `image_width x image_height`
/// pixels; cell (x, y) is centred at `((x+0.5)·W/w, (y+0.5)·H/h)` (MODEL.md §3).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CellGrid {
    pub width: u32,
    pub height: u32,
    pub image_width: u32,
    pub image_height: u32,
}

impl CellGrid {
    /// The stride-`stride` grid of an image (stride 4: the matching-feature grid).
    pub fn strided(image_width: u32, image_height: u32, stride: u32) -> Self {
        CellGrid { width: image_width / stride, height: image_height / stride, image_width, image_height }
    }

    pub fn cells(&self) -> usize {
        self.width as usize * self.height as usize
    }

    pub fn centre(&self, x: u32, y: u32) -> DVec2 {
        DVec2::new(
            (x as f64 + 0.5) * self.image_width as f64 / self.width as f64,
            (y as f64 + 0.5) * self.image_height as f64 / self.height as f64,
        )
    }
}

/// The frustum box in view-0 coordinates `(u, v, log z)` with `p = (u z, v z, z)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrustumBox {
    pub lo: DVec3,
    pub hi: DVec3,
}

impl FrustumBox {
    /// `(u, v, log z)` of a view-0-frame point, or `None` when `z ≤ 0`.
    pub fn coordinates(p: DVec3) -> Option<DVec3> {
        (p.z > 0.0).then(|| DVec3::new(p.x / p.z, p.y / p.z, p.z.ln()))
    }

    /// Box around every view's stride-`stride` samples at every hypothesis (MODEL.md §3),
    /// the same points the GPU reduction visits. `cameras` are rebased on view 0.
    pub fn from_samples(
        cameras: &[Camera],
        range: &DepthRange,
        hypotheses: usize,
        stride: u32,
    ) -> Result<Self, GeometryError> {
        let floor = Z_FLOOR_FRACTION * range.min;
        let depths = range.hypotheses(hypotheses);
        let mut lo = DVec3::splat(f64::INFINITY);
        let mut hi = DVec3::splat(f64::NEG_INFINITY);
        for cam in cameras {
            let grid = CellGrid::strided(cam.width, cam.height, stride);
            let c = cam.centre();
            for y in 0..grid.height {
                for x in 0..grid.width {
                    let ray = cam.ray(grid.centre(x, y));
                    for d in &depths {
                        let p = c + *d * ray;
                        if p.z <= floor {
                            continue;
                        }
                        let q = Self::clamped(p);
                        lo = lo.min(q);
                        hi = hi.max(q);
                    }
                }
            }
        }
        if lo.x > hi.x || !lo.is_finite() || !hi.is_finite() {
            return Err(GeometryError::EmptyFrustum);
        }
        Ok(FrustumBox { lo, hi })
    }

    /// Box coordinates of a point in front of view 0 with `u, v` clamped.
    pub fn clamped(p: DVec3) -> DVec3 {
        DVec3::new((p.x / p.z).clamp(-UV_CLAMP, UV_CLAMP), (p.y / p.z).clamp(-UV_CLAMP, UV_CLAMP), p.z.ln())
    }
}

/// The global cost grid: `cells = (G_u, G_v, G_z)` cells spanning the frustum box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GlobalGrid {
    pub frustum: FrustumBox,
    pub cells: [u32; 3],
}

impl GlobalGrid {
    /// `G_z = T`, `G_u = clamp(ceil((u_hi − u_lo) fx_0 / 4), 1, 2 W/4)`, `G_v` likewise with
    /// `fy_0` and `2 H/4`; `view0` is view 0's camera at processing size.
    pub fn new(frustum: FrustumBox, view0: &Camera, hypotheses: usize) -> Self {
        let axis = |span: f64, focal: f64, size: u32| {
            let limit = (2 * (size / 4)).max(1);
            ((span * focal / 4.0).ceil().max(1.0) as u64).min(limit as u64) as u32
        };
        let span = frustum.hi - frustum.lo;
        let k = &view0.intrinsics;
        GlobalGrid {
            frustum,
            cells: [
                axis(span.x, k.fx, view0.width),
                axis(span.y, k.fy, view0.height),
                hypotheses.max(1) as u32,
            ],
        }
    }

    pub fn cell_count(&self) -> usize {
        self.cells.iter().map(|c| *c as usize).product()
    }

    /// Cell size along each axis of `(u, v, log z)`.
    pub fn cell_size(&self) -> DVec3 {
        let n = DVec3::new(self.cells[0] as f64, self.cells[1] as f64, self.cells[2] as f64);
        (self.frustum.hi - self.frustum.lo) / n
    }

    /// View-0-frame point at the centre of cell `(iu, iv, iz)`: `(u z, v z, z)`.
    pub fn cell_centre(&self, iu: u32, iv: u32, iz: u32) -> DVec3 {
        let index = DVec3::new(iu as f64, iv as f64, iz as f64) + 0.5;
        let q = self.frustum.lo + index * self.cell_size();
        let z = q.z.exp();
        DVec3::new(q.x * z, q.y * z, z)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Intrinsics;
    use glam::DMat3;

    fn camera(x: f64) -> Camera {
        Camera {
            intrinsics: Intrinsics { fx: 100.0, fy: 100.0, cx: 40.0, cy: 30.0 },
            rotation: DMat3::IDENTITY,
            translation: DVec3::new(-x, 0.0, 0.0),
            width: 80,
            height: 60,
        }
    }

    #[test]
    fn a_single_forward_view_spans_its_own_field_of_view() {
        let cams = [camera(0.0), camera(0.5)];
        let range = DepthRange::new(1.0, 10.0).unwrap();
        let b = FrustumBox::from_samples(&cams[..1], &range, 4, 4).unwrap();
        // Stride-4 centres run from x = 2 to 78: u from -0.38 to 0.38.
        assert!((b.lo.x + 0.38).abs() < 1e-12 && (b.hi.x - 0.38).abs() < 1e-12, "{b:?}");
        assert!(b.lo.z.abs() < 1e-12 && (b.hi.z - 10f64.ln()).abs() < 1e-12);
        let g = GlobalGrid::new(b, &cams[0], 4);
        assert_eq!(g.cells, [19, 14, 4]);
        let q = FrustumBox::coordinates(g.cell_centre(0, 0, 0)).unwrap();
        assert!((q - (b.lo + 0.5 * g.cell_size())).length() < 1e-12);
    }

    #[test]
    fn grid_size_is_clamped_to_twice_the_feature_grid() {
        let cams = [camera(0.0)];
        let b = FrustumBox { lo: DVec3::new(-3.0, -3.0, 0.0), hi: DVec3::new(3.0, 3.0, 1.0) };
        assert_eq!(GlobalGrid::new(b, &cams[0], 8).cells, [40, 30, 8]);
    }
}

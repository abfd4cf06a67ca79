//! Global cost volume (MODEL.md §3) and the conventional per-view (sequence-to-one)
//! volume it replaces, both from the same per-point cost.

use crate::features::{block_at, FeatureMaps};
use glam::{DVec2, DVec3};
use s2smvs_geometry::{Camera, CellGrid, DepthRange, FrustumBox, GeometryError, GlobalGrid};

/// A visibility decision or box-face test closer than this (pixels, or cells) to its
/// threshold may go either way in `f32` on the GPU; such samples are flagged, not
/// compared, in the kernel tests.
pub const DECISION_MARGIN: f64 = 1e-3;
/// Points this far (in cells) outside a face of the frustum box still count as inside:
/// the box is built from the very points later sampled against it, and rounding must
/// not zero the ones that lie on its faces.
pub const BOX_FACE_TOLERANCE: f64 = 1e-4;

/// A cost with a flag telling whether some discrete decision behind it was close.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    pub value: f64,
    pub near_decision: bool,
}

/// Bilinear sample of one view's feature vector at continuous feature coordinates, taps
/// clamped to the border.
fn sample_features(features: &FeatureMaps, view: usize, fx: f64, fy: f64, out: &mut [f64]) {
    let x0 = fx.floor();
    let y0 = fy.floor();
    let (wx, wy) = (fx - x0, fy - y0);
    let clamp_x = |x: f64| x.clamp(0.0, features.width as f64 - 1.0) as u32;
    let clamp_y = |y: f64| y.clamp(0.0, features.height as f64 - 1.0) as u32;
    out.iter_mut().for_each(|o| *o = 0.0);
    for (tx, ty, w) in [
        (x0, y0, (1.0 - wx) * (1.0 - wy)),
        (x0 + 1.0, y0, wx * (1.0 - wy)),
        (x0, y0 + 1.0, (1.0 - wx) * wy),
        (x0 + 1.0, y0 + 1.0, wx * wy),
    ] {
        for (o, f) in out.iter_mut().zip(features.vector(view, clamp_x(tx), clamp_y(ty))) {
            *o += w * *f as f64;
        }
    }
}

/// How a view's feature at its projection of a point is obtained.
#[derive(Debug, Clone, Copy)]
pub enum Matching<'a> {
    /// Bilinear between the stored blocks of the stride grid (MODEL.md §3).
    Interpolated(&'a FeatureMaps),
    /// The 8x8 block built at the projection itself from grey images `[V, H, W]`.
    ExactBlocks { grey: &'a [f32] },
}

/// Visibility-aware multi-view cost of a view-0-frame point: the mean of `⟨F_i, F_j⟩`
/// over ordered pairs of distinct views that see it, `(‖S‖² − Q) / (n (n − 1))`.
pub fn point_cost(features: &FeatureMaps, cameras: &[Camera], p: DVec3) -> Sample {
    matching_cost(Matching::Interpolated(features), cameras, p)
}

/// [`point_cost`] with the features obtained as `matching` says.
pub fn matching_cost(matching: Matching<'_>, cameras: &[Camera], p: DVec3) -> Sample {
    let channels = match matching {
        Matching::Interpolated(features) => features.channels,
        Matching::ExactBlocks { .. } => (crate::features::NCC_BLOCK * crate::features::NCC_BLOCK) as usize,
    };
    let mut sum = vec![0.0f64; channels];
    let mut f = vec![0.0f64; channels];
    let (mut squares, mut seeing, mut near_decision) = (0.0, 0usize, false);
    for (view, cam) in cameras.iter().enumerate() {
        let x = cam.world_to_camera(p);
        let (w, h) = (cam.width as f64, cam.height as f64);
        if x.z.abs() < 1e-6 * p.length().max(1e-12) {
            near_decision = true;
        }
        if x.z <= 0.0 {
            continue;
        }
        let pix = cam.camera_to_image(x);
        let margin = pix.x.min(w - pix.x).min(pix.y).min(h - pix.y);
        if margin.abs() < DECISION_MARGIN {
            near_decision = true;
        }
        if margin < 0.0 {
            continue;
        }
        match matching {
            Matching::Interpolated(features) => {
                let scale = DVec2::new(features.width as f64 / w, features.height as f64 / h);
                sample_features(features, view, pix.x * scale.x - 0.5, pix.y * scale.y - 0.5, &mut f);
            }
            Matching::ExactBlocks { grey } => f = block_at(grey, view, cam.width, cam.height, pix),
        }
        for (s, v) in sum.iter_mut().zip(&f) {
            *s += v;
        }
        squares += f.iter().map(|v| v * v).sum::<f64>();
        seeing += 1;
    }
    let value = if seeing < 2 {
        0.0
    } else {
        (sum.iter().map(|s| s * s).sum::<f64>() - squares) / (seeing * (seeing - 1)) as f64
    };
    Sample { value, near_decision }
}

/// The global cost volume: the grid over the frustum box and its costs `[G_z, G_v, G_u]`.
#[derive(Debug, Clone)]
pub struct GlobalVolume {
    pub grid: GlobalGrid,
    pub values: Vec<Sample>,
}

impl GlobalVolume {
    pub fn values_f32(&self) -> Vec<f32> {
        self.values.iter().map(|s| s.value as f32).collect()
    }
}

/// Builds the frustum box from every view's feature-grid samples at every hypothesis,
/// then evaluates the cost at every cell centre. `cameras` are rebased on view 0 and at
/// processing size; `features` are on the stride-4 grid of those images.
pub fn global_cost_volume(
    features: &FeatureMaps,
    cameras: &[Camera],
    range: &DepthRange,
    hypotheses: usize,
) -> Result<GlobalVolume, GeometryError> {
    let stride = cameras[0].width / features.width;
    let frustum = FrustumBox::from_samples(cameras, range, hypotheses, stride)?;
    let grid = GlobalGrid::new(frustum, &cameras[0], hypotheses);
    let [gu, gv, gz] = grid.cells;
    let mut values = Vec::with_capacity(grid.cell_count());
    for iz in 0..gz {
        for iv in 0..gv {
            for iu in 0..gu {
                values.push(point_cost(features, cameras, grid.cell_centre(iu, iv, iz)));
            }
        }
    }
    Ok(GlobalVolume { grid, values })
}

/// Trilinear sample of the global volume at a view-0-frame point, 0 outside the box.
pub fn sample_global(volume: &GlobalVolume, p: DVec3) -> Sample {
    let grid = &volume.grid;
    let Some(q) = FrustumBox::coordinates(p) else {
        return Sample { value: 0.0, near_decision: p.z.abs() < 1e-9 };
    };
    let cell = grid.cell_size();
    let (lo, hi) = (grid.frustum.lo, grid.frustum.hi);
    let tolerance = BOX_FACE_TOLERANCE * cell;
    let outside = (lo - tolerance - q).max(q - hi - tolerance);
    let margin = outside.x.max(outside.y).max(outside.z);
    let near_decision = (margin / cell.min_element().max(1e-300)).abs() < DECISION_MARGIN;
    if margin > 0.0 {
        return Sample { value: 0.0, near_decision };
    }
    let index = (q - lo) / cell - 0.5;
    let [gu, gv, gz] = grid.cells;
    let base = index.floor();
    let frac = index - base;
    let at = |iu: f64, iv: f64, iz: f64| {
        let u = iu.clamp(0.0, gu as f64 - 1.0) as usize;
        let v = iv.clamp(0.0, gv as f64 - 1.0) as usize;
        let z = iz.clamp(0.0, gz as f64 - 1.0) as usize;
        volume.values[(z * gv as usize + v) * gu as usize + u].value
    };
    let mut value = 0.0;
    for corner in 0..8 {
        let (du, dv, dz) = ((corner & 1) as f64, ((corner >> 1) & 1) as f64, ((corner >> 2) & 1) as f64);
        let w = (if du > 0.0 { frac.x } else { 1.0 - frac.x })
            * (if dv > 0.0 { frac.y } else { 1.0 - frac.y })
            * (if dz > 0.0 { frac.z } else { 1.0 - frac.z });
        value += w * at(base.x + du, base.y + dv, base.z + dz);
    }
    Sample { value, near_decision }
}

/// Visits every `(view, hypothesis, y, x)` of per-view volumes `[V, T, h_c, w_c]` in
/// memory order; `depth(view, cell, j)` gives the hypothesis (None: value 0) and `cost`
/// what the world point `c + d · ray` scores.
fn per_view(
    cameras: &[Camera],
    hypotheses: usize,
    grid_width: u32,
    grid_height: u32,
    depth: impl Fn(usize, usize, usize) -> Option<f64>,
    mut cost: impl FnMut(DVec3) -> Sample,
) -> Vec<Sample> {
    let mut out = Vec::with_capacity(cameras.len() * hypotheses * (grid_width * grid_height) as usize);
    for (view, cam) in cameras.iter().enumerate() {
        let grid = CellGrid {
            width: grid_width,
            height: grid_height,
            image_width: cam.width,
            image_height: cam.height,
        };
        for j in 0..hypotheses {
            for y in 0..grid_height {
                for x in 0..grid_width {
                    let cell = (y * grid_width + x) as usize;
                    out.push(match depth(view, cell, j) {
                        Some(d) => cost(cam.centre() + d * cam.ray(grid.centre(x, y))),
                        None => Sample { value: 0.0, near_decision: false },
                    });
                }
            }
        }
    }
    out
}

/// Per-view volumes `C_i` `[V, T, h_c, w_c]` interpolated from the global volume.
pub fn view_volumes(
    volume: &GlobalVolume,
    cameras: &[Camera],
    range: &DepthRange,
    hypotheses: usize,
    grid_width: u32,
    grid_height: u32,
) -> Vec<Sample> {
    let depths = range.hypotheses(hypotheses);
    per_view(
        cameras,
        hypotheses,
        grid_width,
        grid_height,
        |_, _, j| Some(depths[j]),
        |p| sample_global(volume, p),
    )
}

/// The conventional sequence-to-one volumes: for each reference view, every hypothesis
/// of every cell is projected into all views and scored with the same cost. The
/// baseline the global volume is measured against.
pub fn sequence_to_one_volumes(
    features: &FeatureMaps,
    cameras: &[Camera],
    range: &DepthRange,
    hypotheses: usize,
    grid_width: u32,
    grid_height: u32,
) -> Vec<Sample> {
    let depths = range.hypotheses(hypotheses);
    per_view(
        cameras,
        hypotheses,
        grid_width,
        grid_height,
        |_, _, j| Some(depths[j]),
        |p| point_cost(features, cameras, p),
    )
}

/// Per-view sweep volumes around a prior depth map `[V, h_c, w_c]` (0 = none):
/// hypothesis j of a cell lies at `prior · exp(step (j − (T−1)/2))`.
pub fn sweep_volumes(
    matching: Matching<'_>,
    cameras: &[Camera],
    prior: &[f32],
    hypotheses: usize,
    step: f64,
    grid_width: u32,
    grid_height: u32,
) -> Vec<Sample> {
    let cells = (grid_width * grid_height) as usize;
    let middle = 0.5 * (hypotheses as f64 - 1.0);
    let depth = |view: usize, cell: usize, j: usize| {
        let p = prior[view * cells + cell] as f64;
        (p > 0.0).then(|| p * (step * (j as f64 - middle)).exp())
    };
    per_view(cameras, hypotheses, grid_width, grid_height, depth, |p| matching_cost(matching, cameras, p))
}

pub fn values_f32(samples: &[Sample]) -> Vec<f32> {
    samples.iter().map(|s| s.value as f32).collect()
}

//! Weight-free depth from per-view cost volumes (MODEL.md §4).

use s2smvs_geometry::DepthRange;

/// Low-resolution depth and confidence of each cell of per-view volumes.
#[derive(Debug, Clone, PartialEq)]
pub struct CellDepth {
    /// Depth, 0 where the confidence is below the threshold.
    pub depth: Vec<f32>,
    pub confidence: Vec<f32>,
}

/// Continuous hypothesis index of the best cost in one column: `j*` (the first maximum),
/// refined by the vertex of the parabola through `C[j*−1..j*+1]` when all three exist
/// and are strictly concave.
pub fn best_hypothesis(column: &[f32]) -> (f64, f32) {
    let mut best = 0;
    for (j, c) in column.iter().enumerate() {
        if *c > column[best] {
            best = j;
        }
    }
    let mut index = best as f64;
    if best > 0 && best + 1 < column.len() {
        let (a, b, c) = (column[best - 1] as f64, column[best] as f64, column[best + 1] as f64);
        let curvature = a - 2.0 * b + c;
        if curvature < 0.0 {
            index += 0.5 * (a - c) / curvature;
        }
    }
    (index, column[best])
}

/// Where the hypotheses of a volume lie.
#[derive(Debug, Clone, Copy)]
pub enum Hypotheses<'a> {
    /// The log-spaced hypotheses of a depth range, the same for every cell.
    Range(&'a DepthRange),
    /// A sweep around a prior depth per cell `[V, h, w]` (0 = none): hypothesis j at
    /// `prior · exp(step (j − (T−1)/2))`; with `keep_prior` a cell below the confidence
    /// threshold keeps the prior's depth.
    Sweep { prior: &'a [f32], step: f64, keep_prior: bool },
}

/// Winner-take-all over volumes `[V, T, h, w]`: depth at the refined index ĵ (for a
/// range, `exp(log d_min + log(d_max/d_min) ĵ/(T−1))`) and confidence `C[j*]`, with
/// cells below `min_confidence` (or without a prior) invalid (depth 0).
pub fn winner_take_all(
    volumes: &[f32],
    views: usize,
    hypotheses: usize,
    cells: usize,
    placement: Hypotheses<'_>,
    min_confidence: f32,
) -> CellDepth {
    let mut depth = Vec::with_capacity(views * cells);
    let mut confidence = Vec::with_capacity(views * cells);
    let mut column = vec![0.0f32; hypotheses];
    for v in 0..views {
        for cell in 0..cells {
            for (j, c) in column.iter_mut().enumerate() {
                *c = volumes[(v * hypotheses + j) * cells + cell];
            }
            let (index, conf) = best_hypothesis(&column);
            let (d, fallback) = match placement {
                Hypotheses::Range(range) => (range.depth_at(index, hypotheses), 0.0),
                Hypotheses::Sweep { prior, step, keep_prior } => {
                    let p = prior[v * cells + cell];
                    let d = p as f64 * (step * (index - 0.5 * (hypotheses as f64 - 1.0))).exp();
                    (d, if keep_prior { p } else { 0.0 })
                }
            };
            depth.push(if conf >= min_confidence && d > 0.0 { d as f32 } else { fallback });
            confidence.push(conf);
        }
    }
    CellDepth { depth, confidence }
}

/// Upsamples low-resolution maps `[V, h, w]` to `[V, H, W]` on pixel centres
/// (align_corners = false, taps clamped): depth bilinearly in log depth over the valid
/// taps (weights renormalised) — with `edge_log_threshold`, only over those within that
/// log-depth distance of the nearest tap —, invalid where the nearest tap is invalid;
/// confidence plainly bilinear.
pub fn upsample(
    cells: &CellDepth,
    views: usize,
    (w, h): (u32, u32),
    (width, height): (u32, u32),
    edge_log_threshold: Option<f64>,
) -> CellDepth {
    let mut depth = Vec::with_capacity(views * (width * height) as usize);
    let mut confidence = Vec::with_capacity(depth.capacity());
    let axis = |i: u32, from: u32, to: u32| {
        let f = (i as f64 + 0.5) * from as f64 / to as f64 - 0.5;
        let i0 = f.floor();
        let t = f - i0;
        let clamp = |k: f64| k.clamp(0.0, from as f64 - 1.0) as usize;
        (clamp(i0), clamp(i0 + 1.0), t)
    };
    for v in 0..views {
        let base = v * (w * h) as usize;
        for y in 0..height {
            let (y0, y1, ty) = axis(y, h, height);
            for x in 0..width {
                let (x0, x1, tx) = axis(x, w, width);
                let taps = [
                    (y0, x0, (1.0 - tx) * (1.0 - ty)),
                    (y0, x1, tx * (1.0 - ty)),
                    (y1, x0, (1.0 - tx) * ty),
                    (y1, x1, tx * ty),
                ];
                let at = |yy: usize, xx: usize| base + yy * w as usize + xx;
                let nearest = at(if ty < 0.5 { y0 } else { y1 }, if tx < 0.5 { x0 } else { x1 });
                let log_nearest = (cells.depth[nearest] as f64).max(1e-30).ln();
                let (mut log_sum, mut weight, mut conf) = (0.0f64, 0.0f64, 0.0f64);
                for (yy, xx, wgt) in taps {
                    let d = cells.depth[at(yy, xx)] as f64;
                    let same_surface =
                        edge_log_threshold.is_none_or(|t| (d.max(1e-30).ln() - log_nearest).abs() <= t);
                    if d > 0.0 && same_surface {
                        log_sum += wgt * d.ln();
                        weight += wgt;
                    }
                    conf += wgt * cells.confidence[at(yy, xx)] as f64;
                }
                let valid = cells.depth[nearest] > 0.0;
                depth.push(if valid { (log_sum / weight).exp() as f32 } else { 0.0 });
                confidence.push(conf as f32);
            }
        }
    }
    CellDepth { depth, confidence }
}

/// Geometric consistency between views' depth maps (forward-backward check).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Consistency {
    /// Other views that must agree for a pixel to stay.
    pub min_views: u32,
    /// Largest distance in pixels between a pixel and its round trip through another view.
    pub max_reprojection: f64,
    /// Largest relative difference between a depth and its round trip's depth.
    pub max_relative_depth: f64,
}

/// Keeps pixels of full-size depth maps `[V, H, W]` that at least `min_views` other
/// views confirm: the pixel's point lands in view j on a pixel whose own point, brought
/// back, is within `max_reprojection` px and `max_relative_depth` of the original.
/// Returns the filtered depth and, per pixel, whether a threshold or pixel-boundary
/// decision was within rounding (for comparing against `f32` GPU results).
pub fn consistency_filter(
    cameras: &[s2smvs_geometry::Camera],
    depth: &[f32],
    check: &Consistency,
) -> (Vec<f32>, Vec<bool>) {
    use glam::DVec2;
    let (w, h) = (cameras[0].width as usize, cameras[0].height as usize);
    let plane = w * h;
    let mut out = depth.to_vec();
    let mut near = vec![false; depth.len()];
    for (i, cam) in cameras.iter().enumerate() {
        for p in 0..plane {
            let d = depth[i * plane + p] as f64;
            if d <= 0.0 {
                continue;
            }
            let pixel = DVec2::new((p % w) as f64 + 0.5, (p / w) as f64 + 0.5);
            let point = cam.centre() + d * cam.ray(pixel);
            let mut agreeing = 0;
            for (j, other) in cameras.iter().enumerate() {
                if j == i {
                    continue;
                }
                let x = other.world_to_camera(point);
                if x.z <= 0.0 {
                    continue;
                }
                let q = other.camera_to_image(x);
                let fraction = (q - q.floor()).min(q.ceil() - q);
                if fraction.min_element() < 1e-4 {
                    near[i * plane + p] = true;
                }
                if q.x < 0.0 || q.y < 0.0 || q.x >= w as f64 || q.y >= h as f64 {
                    continue;
                }
                let (qx, qy) = (q.x as usize, q.y as usize);
                let dj = depth[j * plane + qy * w + qx] as f64;
                if dj <= 0.0 {
                    continue;
                }
                let back = cam.world_to_camera(
                    other.centre() + dj * other.ray(DVec2::new(qx as f64 + 0.5, qy as f64 + 0.5)),
                );
                if back.z <= 0.0 {
                    continue;
                }
                let error = (cam.camera_to_image(back) - pixel).length();
                let relative = (back.z - d).abs() / d;
                if (error - check.max_reprojection).abs() < 1e-3
                    || (relative - check.max_relative_depth).abs() < 1e-5
                {
                    near[i * plane + p] = true;
                }
                if error <= check.max_reprojection && relative <= check.max_relative_depth {
                    agreeing += 1;
                }
            }
            if agreeing < check.min_views {
                out[i * plane + p] = 0.0;
            }
        }
    }
    (out, near)
}

/// Median of the valid values (> 0) of cell maps `[V, h, w]` in each
/// `(2 radius + 1)²` window (the upper median for even counts), 0 where none is valid.
pub fn median_filter(depth: &[f32], views: usize, w: usize, h: usize, radius: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(depth.len());
    for v in 0..views {
        for y in 0..h {
            for x in 0..w {
                let mut window: Vec<f32> = (y.saturating_sub(radius)..(y + radius + 1).min(h))
                    .flat_map(|yy| {
                        (x.saturating_sub(radius)..(x + radius + 1).min(w)).map(move |xx| (yy, xx))
                    })
                    .map(|(yy, xx)| depth[(v * h + yy) * w + xx])
                    .filter(|d| *d > 0.0)
                    .collect();
                window.sort_by(f32::total_cmp);
                out.push(window.get(window.len() / 2).copied().unwrap_or(0.0));
            }
        }
    }
    out
}

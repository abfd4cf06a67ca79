//! The evaluation of MODEL.md §7: scale-normalised point-map accuracy (AUC of the relative
//! point error), coverage, the Robust-MVD depth metrics (over all scored pixels and over
//! the pixels the prediction kept) and, given a confidence map, AUSE.
//!
//! Point maps are `P = c + D · ray(pixel centre)` in the view-0 frame, so every camera must
//! already be re-expressed relative to view 0 ([`rebase_to_first_view`]). Each of the
//! predicted and the ground-truth point maps is divided by its own mean distance to the
//! origin, and both means are taken over the pixels valid in both, pooled over all views of
//! the scene: one scale per scene, as in VGGT-style evaluation, so a prediction whose views
//! disagree in scale is penalised rather than normalised view by view.
//!
//! Because the cameras are given, a prediction is a depth map; multiplying all predicted
//! depths by `k` scales the point cloud by `k` only for cameras centred at the origin, so
//! only there is the point error blind to a depth scale (AbsRel and the inlier ratio never
//! are).

use crate::OutputError;
use glam::DVec3;
pub use s2smvs_geometry::rebase_to_first_view;
use s2smvs_geometry::Camera;
use serde::Serialize;
use std::fmt::Write;

const INLIER_RATIO: f64 = 1.03;

/// One view to score: its camera (rebased to view 0), depth maps at the camera's size
/// and, optionally, the prediction's confidence (higher is surer).
#[derive(Debug, Clone, Copy)]
pub struct EvalView<'a> {
    camera: Camera,
    predicted: &'a [f32],
    ground_truth: &'a [f32],
    confidence: Option<&'a [f32]>,
}

impl<'a> EvalView<'a> {
    /// `predicted` and `ground_truth` are `[H, W]` depth maps; 0 or non-finite = invalid.
    /// `view` only labels errors.
    pub fn new(
        view: usize,
        camera: Camera,
        predicted: &'a [f32],
        ground_truth: &'a [f32],
    ) -> Result<Self, OutputError> {
        camera.validate(view).map_err(|e| OutputError::input(format!("evaluation: {e}")))?;
        let pixels = camera.width as usize * camera.height as usize;
        for (name, len) in [("predicted", predicted.len()), ("ground-truth", ground_truth.len())] {
            if len != pixels {
                let (w, h) = (camera.width, camera.height);
                return Err(OutputError::input(format!(
                    "evaluation view {view}: the {name} depth map has {len} values, \
                     the {w}x{h} camera needs {pixels}"
                )));
            }
        }
        Ok(Self { camera, predicted, ground_truth, confidence: None })
    }

    /// The same view with the prediction's confidence map (`[H, W]`), which AUSE ranks
    /// pixels by; a non-finite confidence counts as the lowest.
    pub fn with_confidence(self, view: usize, confidence: &'a [f32]) -> Result<Self, OutputError> {
        if confidence.len() != self.predicted.len() {
            return Err(OutputError::input(format!(
                "evaluation view {view}: the confidence map has {} values, the depth map {}",
                confidence.len(),
                self.predicted.len()
            )));
        }
        Ok(Self { confidence: Some(confidence), ..self })
    }

    /// `(predicted, ground truth)` world points of every pixel with valid ground truth, the
    /// prediction `None` where invalid, with the ground-truth depth.
    fn scored_pixels(&self) -> impl Iterator<Item = (Option<(DVec3, f64)>, DVec3, f64)> + '_ {
        self.scored_pixels_indexed().map(|(_, pred, gt, depth)| (pred, gt, depth))
    }

    /// The same with each pixel's index.
    fn scored_pixels_indexed(&self) -> impl Iterator<Item = (usize, Option<(DVec3, f64)>, DVec3, f64)> + '_ {
        let w = self.camera.width as usize;
        let centre = self.camera.centre();
        let ray_matrix = self.camera.ray_matrix();
        self.ground_truth.iter().zip(self.predicted).enumerate().filter_map(move |(i, (&gt, &pred))| {
            let gt = valid(gt)?;
            let ray = ray_matrix * DVec3::new((i % w) as f64 + 0.5, (i / w) as f64 + 0.5, 1.0);
            let predicted = valid(pred).map(|d| (centre + d * ray, d));
            Some((i, predicted, centre + gt * ray, gt))
        })
    }

    /// `(confidence, AbsRel error)` of the pixels valid in both, in pixel order; None
    /// without a confidence map.
    fn ranked_errors(&self) -> Option<Vec<(f32, f64)>> {
        let confidence = self.confidence?;
        Some(
            self.scored_pixels_indexed()
                .filter_map(|(i, pred, _, gt)| {
                    let (_, d) = pred?;
                    let c = confidence[i];
                    Some((if c.is_finite() { c } else { f32::NEG_INFINITY }, (d - gt).abs() / gt))
                })
                .collect(),
        )
    }
}

fn valid(d: f32) -> Option<f64> {
    (d.is_finite() && d > 0.0).then_some(d as f64)
}

/// Scores over the pixels with valid ground truth. With no such pixel every rate is NaN
/// (serialised as `null`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Metrics {
    /// Mean of `max(0, 1 − err/0.05)` over scored pixels.
    pub auc_05: f64,
    /// Mean of `max(0, 1 − err/0.10)`.
    pub auc_10: f64,
    /// Share of scored pixels with a valid prediction.
    pub coverage: f64,
    /// Mean `|D̂ − D| / D`, an invalid prediction counting 1.
    pub abs_rel: f64,
    /// Share of scored pixels with `max(D/D̂, D̂/D) < 1.03`.
    pub inlier_103: f64,
    /// AbsRel and the inlier ratio over the pixels with a prediction only (MODEL.md §7:
    /// what a filtered output claims; NaN where it kept none).
    pub abs_rel_kept: f64,
    pub inlier_103_kept: f64,
    /// AUSE of AbsRel over the pixels valid in both ([`ause`]), and that of a random
    /// order; NaN without a confidence map.
    pub ause: f64,
    pub ause_random: f64,
    /// Pixels with valid ground truth.
    pub scored_pixels: u64,
}

/// Sums from which [`Metrics`] are means; pooled over pixels, so "overall" weighs every
/// scored pixel of the scene equally rather than every view.
#[derive(Debug, Clone, Copy, Default)]
struct Tally {
    scored: u64,
    covered: u64,
    auc_05: f64,
    auc_10: f64,
    abs_rel: f64,
    inliers: u64,
}

impl Tally {
    fn add(&mut self, other: &Tally) {
        self.scored += other.scored;
        self.covered += other.covered;
        self.auc_05 += other.auc_05;
        self.auc_10 += other.auc_10;
        self.abs_rel += other.abs_rel;
        self.inliers += other.inliers;
    }

    fn metrics(&self, ranked: Option<Vec<(f32, f64)>>) -> Metrics {
        let n = self.scored as f64;
        let kept = self.covered as f64;
        let missed = (self.scored - self.covered) as f64;
        let (ause, ause_random) = ranked.map_or((f64::NAN, f64::NAN), ause);
        // 0/0 is NaN: an empty view has no score, not a perfect or a zero one.
        Metrics {
            auc_05: self.auc_05 / n,
            auc_10: self.auc_10 / n,
            coverage: self.covered as f64 / n,
            abs_rel: self.abs_rel / n,
            inlier_103: self.inliers as f64 / n,
            // Every missed pixel added exactly 1 to the AbsRel sum.
            abs_rel_kept: (self.abs_rel - missed) / kept,
            inlier_103_kept: self.inliers as f64 / kept,
            ause,
            ause_random,
            scored_pixels: self.scored,
        }
    }
}

/// Fractions of the pixels removed, 0, 0.02, …, 0.98, as `k / AUSE_STEPS`.
const AUSE_STEPS: usize = 50;

/// AUSE (MODEL.md §7) of `(confidence, error)` pairs in pixel order, and the AUSE of a
/// random order (`∫ (E(0) − E_o(f)) df`). `E(f)` is the mean error of the pixels left
/// after removing the first `⌊f N⌋` of an order: for the confidence, ascending
/// confidence with ties in pixel order (a stable sort); for the oracle, descending
/// error. The integral runs over `f = 0, 0.02, …, 0.98` by the trapezoid rule. NaN
/// for no pixels.
pub fn ause(mut pairs: Vec<(f32, f64)>) -> (f64, f64) {
    let n = pairs.len();
    if n == 0 {
        return (f64::NAN, f64::NAN);
    }
    // Mean of the last n − m values of `errors` for each m removed, from suffix sums.
    let curve = |errors: &[f64]| -> Vec<f64> {
        let mut suffix = vec![0.0; n + 1];
        for i in (0..n).rev() {
            suffix[i] = suffix[i + 1] + errors[i];
        }
        (0..AUSE_STEPS).map(|k| k * n / AUSE_STEPS).map(|m| suffix[m] / (n - m) as f64).collect()
    };
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let by_confidence = curve(&pairs.iter().map(|p| p.1).collect::<Vec<_>>());
    let mut errors: Vec<f64> = pairs.iter().map(|p| p.1).collect();
    errors.sort_by(|a, b| b.total_cmp(a));
    let oracle = curve(&errors);
    let trapezoid = |g: &dyn Fn(usize) -> f64| {
        let h = 1.0 / AUSE_STEPS as f64;
        (0..AUSE_STEPS - 1).map(|k| 0.5 * h * (g(k) + g(k + 1))).sum::<f64>()
    };
    let ause = trapezoid(&|k| by_confidence[k] - oracle[k]);
    let random = trapezoid(&|k| oracle[0] - oracle[k]);
    (ause, random)
}

/// Per-view metrics and the scene's pooled metrics.
pub fn evaluate(views: &[EvalView]) -> (Vec<Metrics>, Metrics) {
    // Scene-level normalisation: mean distances to the origin over pixels valid in both.
    let (mut pred_sum, mut gt_sum, mut both) = (0.0, 0.0, 0u64);
    for (pred, gt, _) in views.iter().flat_map(EvalView::scored_pixels) {
        if let Some((p, _)) = pred {
            pred_sum += p.length();
            gt_sum += gt.length();
            both += 1;
        }
    }
    let (pred_scale, gt_scale) = (pred_sum / both as f64, gt_sum / both as f64);
    // With an empty or degenerate normaliser there is nothing to compare: treat every
    // point as infinitely wrong rather than divide by zero.
    let comparable = pred_scale > 0.0 && gt_scale > 0.0 && pred_scale.is_finite() && gt_scale.is_finite();
    let mut overall = Tally::default();
    let mut overall_ranked = views.iter().all(|v| v.confidence.is_some()).then(Vec::new);
    let per_view = views
        .iter()
        .map(|view| {
            let mut t = Tally::default();
            for (pred, gt, gt_depth) in view.scored_pixels() {
                t.scored += 1;
                let Some((p, depth)) = pred else {
                    t.abs_rel += 1.0;
                    continue;
                };
                t.covered += 1;
                let err = if comparable {
                    (p / pred_scale - gt / gt_scale).length() / (gt_depth / gt_scale)
                } else {
                    f64::INFINITY
                };
                t.auc_05 += (1.0 - err / 0.05).max(0.0);
                t.auc_10 += (1.0 - err / 0.10).max(0.0);
                t.abs_rel += (depth - gt_depth).abs() / gt_depth;
                t.inliers += ((gt_depth / depth).max(depth / gt_depth) < INLIER_RATIO) as u64;
            }
            overall.add(&t);
            let ranked = view.ranked_errors();
            if let (Some(all), Some(r)) = (overall_ranked.as_mut(), ranked.as_ref()) {
                all.extend_from_slice(r);
            }
            t.metrics(ranked)
        })
        .collect();
    (per_view, overall.metrics(overall_ranked))
}

/// A plain-text table, one row per view and an `all` row; empty views (and AUSE without
/// a confidence) show `-`. `kept` columns score the pixels with a prediction only;
/// `AUSE/rnd` is AUSE over a random order's.
pub fn format_table(per_view: &[Metrics], overall: &Metrics) -> String {
    let mut out = format!(
        "{:<6}{:>10}{:>10}{:>10}{:>10}{:>13}{:>10}{:>10}{:>9}{:>10}{:>10}\n",
        "view",
        "AUC@0.05",
        "AUC@0.10",
        "coverage",
        "AbsRel",
        "inlier@1.03",
        "kept:rel",
        "kept:in",
        "AUSE",
        "AUSE/rnd",
        "pixels"
    );
    let rows =
        per_view.iter().enumerate().map(|(i, m)| (i.to_string(), m)).chain([("all".to_string(), overall)]);
    for (label, m) in rows {
        let cell = |v: f64, width: usize| {
            if v.is_nan() {
                format!("{:>width$}", "-")
            } else {
                format!("{v:>width$.4}")
            }
        };
        let _ = writeln!(
            out,
            "{label:<6}{}{}{}{}{}{}{}{}{}{:>10}",
            cell(m.auc_05, 10),
            cell(m.auc_10, 10),
            cell(m.coverage, 10),
            cell(m.abs_rel, 10),
            cell(m.inlier_103, 13),
            cell(m.abs_rel_kept, 10),
            cell(m.inlier_103_kept, 10),
            cell(m.ause, 9),
            cell(m.ause / m.ause_random, 10),
            m.scored_pixels
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DMat3;
    use s2smvs_geometry::Intrinsics;

    fn camera(w: u32, h: u32, rotation: DMat3, translation: DVec3) -> Camera {
        let intrinsics = Intrinsics { fx: 50.0, fy: 50.0, cx: w as f64 / 2.0, cy: h as f64 / 2.0 };
        Camera { intrinsics, rotation, translation, width: w, height: h }
    }

    /// Views 0 and 1 of a scene: a rotated second camera at a baseline, with varied depths.
    fn scene(translation: DVec3) -> (Vec<Camera>, Vec<Vec<f32>>) {
        let cams = vec![
            camera(8, 6, DMat3::IDENTITY, DVec3::ZERO),
            camera(8, 6, DMat3::from_rotation_y(0.4), translation),
        ];
        let depths =
            (0..2).map(|v| (0..48).map(|i| 2.0 + ((i * 7 + v * 3) % 11) as f32 * 0.3).collect()).collect();
        (cams, depths)
    }

    fn run(cams: &[Camera], pred: &[Vec<f32>], gt: &[Vec<f32>]) -> (Vec<Metrics>, Metrics) {
        let views: Vec<EvalView> =
            (0..cams.len()).map(|i| EvalView::new(i, cams[i], &pred[i], &gt[i]).unwrap()).collect();
        evaluate(&views)
    }

    /// Depths are f32, so an exact scale leaves point errors of ~1e-7.
    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-5
    }

    #[test]
    fn perfect_prediction_scores_perfectly() {
        let (cams, gt) = scene(DVec3::new(0.5, 0.1, -0.2));
        let (per_view, all) = run(&cams, &gt, &gt);
        for m in per_view.iter().chain([&all]) {
            assert!(close(m.auc_05, 1.0) && close(m.auc_10, 1.0) && close(m.coverage, 1.0));
            assert!(close(m.abs_rel, 0.0) && close(m.inlier_103, 1.0));
        }
        assert_eq!(all.scored_pixels, 96);
    }

    #[test]
    fn a_global_depth_scale_is_normalised_away_but_not_by_abs_rel() {
        // Camera centres at the origin: scaling every depth scales the whole point cloud.
        let (cams, gt) = scene(DVec3::ZERO);
        let pred: Vec<Vec<f32>> = gt.iter().map(|d| d.iter().map(|v| v * 1.25).collect()).collect();
        let (_, all) = run(&cams, &pred, &gt);
        assert!(close(all.auc_05, 1.0) && close(all.auc_10, 1.0) && close(all.coverage, 1.0));
        assert!(close(all.abs_rel, 0.25), "{}", all.abs_rel);
        assert_eq!(all.inlier_103, 0.0);
    }

    #[test]
    fn invalid_predictions_lower_coverage_and_count_as_errors() {
        let (cams, gt) = scene(DVec3::new(0.5, 0.0, 0.0));
        let mut pred = gt.clone();
        for d in &mut pred {
            d.iter_mut().step_by(2).for_each(|v| *v = 0.0);
        }
        pred[1][1] = f32::NAN;
        pred[1][0] = 3.0; // stays invalid in the ground truth below: not scored
        let mut gt = gt;
        gt[1][0] = f32::INFINITY;
        gt[1][1] = 0.0;
        let (per_view, all) = run(&cams, &pred, &gt);
        assert!(close(per_view[0].coverage, 0.5) && close(per_view[0].auc_10, 0.5));
        assert!(close(per_view[0].abs_rel, 0.5) && close(per_view[0].inlier_103, 0.5));
        assert!(close(per_view[0].abs_rel_kept, 0.0) && close(per_view[0].inlier_103_kept, 1.0));
        assert_eq!(per_view[1].scored_pixels, 46);
        assert!(close(per_view[1].coverage, 23.0 / 46.0));
        assert!(close(all.coverage, 47.0 / 94.0));
    }

    #[test]
    fn scales_are_pooled_over_the_scene() {
        // One pixel per view straight down the optical axis, depth 1 in the ground truth.
        let one = |rotation| Camera {
            intrinsics: Intrinsics { fx: 1.0, fy: 1.0, cx: 0.5, cy: 0.5 },
            ..camera(1, 1, rotation, DVec3::ZERO)
        };
        let cams = [one(DMat3::IDENTITY), one(DMat3::from_rotation_x(1.0))];
        let gt = vec![vec![1.0], vec![1.0]];
        let pred = vec![vec![1.0], vec![1.1]];
        let (per_view, all) = run(&cams, &pred, &gt);
        // Pooled predicted scale 1.05: view 0 is off by 1/1.05 − 1, view 1 by 1.1/1.05 − 1.
        let err = 0.05 / 1.05;
        for m in &per_view {
            assert!(close(m.auc_10, 1.0 - err / 0.10), "{m:?}");
            assert!(close(m.auc_05, 1.0 - err / 0.05), "{m:?}");
        }
        assert!(close(per_view[0].abs_rel, 0.0) && close(per_view[1].abs_rel, 0.1));
        assert!(close(all.inlier_103, 0.5));
    }

    #[test]
    fn no_valid_prediction_gives_zero_auc_and_empty_views_give_nan() {
        let (cams, gt) = scene(DVec3::ZERO);
        let none = vec![vec![0.0; 48]; 2];
        let (_, all) = run(&cams, &none, &gt);
        assert_eq!((all.auc_05, all.coverage, all.abs_rel, all.inlier_103), (0.0, 0.0, 1.0, 0.0));
        assert!(all.abs_rel_kept.is_nan() && all.inlier_103_kept.is_nan());
        let (per_view, all) = run(&cams, &gt, &none);
        assert!(per_view[0].auc_05.is_nan() && all.coverage.is_nan());
        let table = format_table(&per_view, &all);
        assert!(table.lines().nth(1).unwrap().contains(" -"), "{table}");
        assert_eq!(serde_json::to_value(all).unwrap()["auc_05"], serde_json::Value::Null);
    }

    #[test]
    fn table_has_a_row_per_view_and_an_overall_row() {
        let (cams, gt) = scene(DVec3::new(0.5, 0.0, 0.0));
        let (per_view, all) = run(&cams, &gt, &gt);
        let table = format_table(&per_view, &all);
        let lines: Vec<&str> = table.lines().collect();
        assert_eq!(lines.len(), 4);
        assert!(lines[0].starts_with("view") && lines[0].contains("AUC@0.05"));
        assert!(lines[3].starts_with("all") && lines[3].contains("1.0000") && lines[3].ends_with("96"));
    }

    #[test]
    fn kept_pixel_scores_leave_out_what_the_prediction_dropped() {
        let (cams, gt) = scene(DVec3::new(0.5, 0.0, 0.0));
        // Half the pixels 10% too far, the other half dropped.
        let pred: Vec<Vec<f32>> = gt
            .iter()
            .map(|d| d.iter().enumerate().map(|(i, v)| if i % 2 == 0 { v * 1.1 } else { 0.0 }).collect())
            .collect();
        let (_, all) = run(&cams, &pred, &gt);
        assert!(close(all.coverage, 0.5) && close(all.abs_rel, 0.5 * 0.1 + 0.5), "{all:?}");
        assert!(close(all.abs_rel_kept, 0.1) && all.inlier_103_kept == 0.0, "{all:?}");
        assert!(all.ause.is_nan() && all.ause_random.is_nan(), "no confidence, no AUSE");
        // 2% too far: every kept pixel is an inlier.
        let pred: Vec<Vec<f32>> = pred.iter().map(|d| d.iter().map(|v| v / 1.1 * 1.02).collect()).collect();
        let (_, all) = run(&cams, &pred, &gt);
        assert!(
            close(all.abs_rel_kept, 0.02) && close(all.inlier_103_kept, 1.0) && close(all.inlier_103, 0.5)
        );
        let none = vec![vec![0.0; 48]; 2];
        assert!(run(&cams, &none, &gt).1.abs_rel_kept.is_nan());
    }

    #[test]
    fn ause_matches_a_hand_computation_and_breaks_ties_by_pixel() {
        // Errors 0.1, 0.4, 0.2, 0.3 with confidences 0.9, 0.1, 0.5, 0.5. With N = 4, f = k/50
        // removes ⌊4k/50⌋ pixels: none for k ≤ 12, one for 13..24, two for 25..37, three
        // from 38. By confidence (pixel 2 before pixel 3 at the tie) the means left are
        // 0.25, 0.2, 0.2, 0.1; the oracle's 0.25, 0.2, 0.15, 0.1. The gap of 0.05 for
        // k = 25..37 (13 samples, 12 whole intervals and two halves at 0.02) integrates to
        // 0.013. The random order's gaps 0, 0.05, 0.1, 0.15 give 0.01 · (2 · 3.7 − 0.15).
        let pairs = vec![(0.9, 0.1), (0.1, 0.4), (0.5, 0.2), (0.5, 0.3)];
        let (a, random) = ause(pairs.clone());
        assert!((a - 0.013).abs() < 1e-12, "{a}");
        assert!((random - 0.0725).abs() < 1e-12, "{random}");
        // With the tie the other way round, confidence sorts as well as the oracle.
        let swapped = vec![pairs[0], pairs[1], pairs[3], pairs[2]];
        assert!(ause(swapped).0.abs() < 1e-12);
        // Confidence exactly opposite to the error is worse than random; no pixels: NaN.
        let inverse: Vec<(f32, f64)> = (0..100).map(|i| (i as f32, i as f64 / 100.0)).collect();
        let (bad, random) = ause(inverse);
        assert!(bad > random && random > 0.0, "{bad} {random}");
        assert!(ause(vec![]).0.is_nan());
    }

    #[test]
    fn evaluate_ranks_pooled_pixels_by_the_confidence_maps() {
        let (cams, gt) = scene(DVec3::new(0.5, 0.0, 0.0));
        // Errors grow with the pixel index of each view; a confidence that falls with it
        // sorts them perfectly, one that rises sorts them worst.
        let pred: Vec<Vec<f32>> = gt
            .iter()
            .map(|d| d.iter().enumerate().map(|(i, v)| v * (1.0 + 0.001 * i as f32)).collect())
            .collect();
        let falling: Vec<f32> = (0..48).map(|i| 1.0 - i as f32 / 48.0).collect();
        let rising: Vec<f32> = falling.iter().rev().copied().collect();
        for (confidence, perfect) in [(&falling, true), (&rising, false)] {
            let views: Vec<EvalView> = (0..2)
                .map(|i| {
                    EvalView::new(i, cams[i], &pred[i], &gt[i])
                        .unwrap()
                        .with_confidence(i, confidence)
                        .unwrap()
                })
                .collect();
            let (per_view, all) = evaluate(&views);
            for m in per_view.iter().chain([&all]) {
                assert!(m.ause_random > 0.0);
                if perfect {
                    assert!(m.ause.abs() < 1e-7, "{m:?}");
                } else {
                    assert!(m.ause > m.ause_random, "{m:?}");
                }
            }
        }
        let err = EvalView::new(0, cams[0], &pred[0], &gt[0]).unwrap().with_confidence(0, &falling[1..]);
        assert!(err.unwrap_err().to_string().contains("confidence"));
    }

    #[test]
    fn refuses_maps_that_do_not_fit_the_camera() {
        let (cams, gt) = scene(DVec3::ZERO);
        let err = EvalView::new(1, cams[1], &gt[1][1..], &gt[1]).unwrap_err().to_string();
        assert!(err.contains("view 1") && err.contains("predicted"), "{err}");
    }
}

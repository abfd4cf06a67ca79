use super::*;
use glam::DVec3;
use s2smvs_geometry::{rebase_to_first_view, Intrinsics};
use s2smvs_network::{init_weights, stage_multiply_adds, Config};

const W: u32 = 84;
const H: u32 = 56;

fn look_at(eye: DVec3, target: DVec3) -> Camera {
    let z = (target - eye).normalize();
    let x = DVec3::Y.cross(z).normalize();
    let y = z.cross(x);
    let rotation = DMat3::from_cols(x, y, z).transpose();
    Camera {
        intrinsics: Intrinsics { fx: 80.0, fy: 78.0, cx: 42.5, cy: 27.0 },
        rotation,
        translation: -(rotation * eye),
        width: W,
        height: H,
    }
}

fn scene() -> (Vec<f32>, Vec<Camera>, DepthRange) {
    let target = DVec3::new(0.0, 0.0, 4.0);
    let eyes = [DVec3::new(0.1, 0.05, 0.0), DVec3::new(0.45, 0.0, 0.1), DVec3::new(-0.3, 0.1, -0.05)];
    let cameras = rebase_to_first_view(&eyes.map(|e| look_at(e, target)));
    let (w, h) = (W as usize, H as usize);
    let mut images = Vec::with_capacity(3 * 3 * w * h);
    for v in 0..3 {
        for c in 0..3 {
            for y in 0..h {
                for x in 0..w {
                    let s = (x as f32 * 0.31 + v as f32 * 1.7 + c as f32).sin()
                        * (y as f32 * 0.23 - c as f32).cos();
                    images.push(0.5 + 0.45 * s);
                }
            }
        }
    }
    let range = DepthRange::from_baselines(&cameras).unwrap();
    (images, cameras, range)
}

fn tiny_model(seed: u64) -> Model {
    let c = Config::tiny();
    Model::from_tensors(c.clone(), init_weights(&c, seed)).unwrap()
}

#[test]
fn tiny_forward_runs_with_finite_outputs_in_range_and_within_the_time_budget() {
    let model = tiny_model(42);
    let (images, cameras, range) = scene();
    let _ = forward(&model, &images, &cameras, &range).unwrap(); // warm-up
    let start = std::time::Instant::now();
    let (out, inter) = forward_with_intermediates(&model, &images, &cameras, &range).unwrap();
    let elapsed = start.elapsed();
    eprintln!("tiny forward, 3 views at {W}x{H}: {elapsed:?}");
    if !cfg!(debug_assertions) {
        assert!(elapsed.as_secs_f64() < 2.0, "tiny forward took {elapsed:?}");
    }
    let (v, hw) = (3, (W * H) as usize);
    assert_eq!((out.views, out.height, out.width), (3, H as usize, W as usize));
    assert_eq!(out.depth.len(), v * hw);
    assert_eq!(out.points.len(), 3 * v * hw);
    assert_eq!(out.points_head.len(), 3 * v * hw);
    assert_eq!(out.confidence.len(), v * hw);
    for x in out.depth.iter().chain(&out.points).chain(&out.points_head).chain(&out.confidence) {
        assert!(x.is_finite());
    }
    let (lo, hi) = (range.min as f32 * (1.0 - 1e-6), range.max as f32 * (1.0 + 1e-6));
    assert!(out.depth.iter().all(|d| *d >= lo && *d <= hi));
    assert!(out.confidence.iter().all(|c| *c > 1.0));
    // Not a constant map: the random head still varies across pixels.
    let (dmin, dmax) = out.depth.iter().fold((f32::MAX, 0f32), |(a, b), d| (a.min(*d), b.max(*d)));
    assert!(dmax > dmin * 1.001, "{dmin} {dmax}");
    // points = c + D·ray.
    for (view, cam) in cameras.iter().enumerate() {
        for p in [0usize, 17 * W as usize + 40, hw - 1] {
            let d = out.depth[view * hw + p] as f64;
            let px = DVec2::new((p % W as usize) as f64 + 0.5, (p / W as usize) as f64 + 0.5);
            let want = cam.centre() + d * cam.ray(px);
            let got = &out.points[(view * hw + p) * 3..(view * hw + p) * 3 + 3];
            for k in 0..3 {
                assert!((got[k] as f64 - want[k]).abs() < 1e-5 * (1.0 + want[k].abs()));
            }
            // and the point's depth in its own camera is D.
            let back = cam.world_to_camera(DVec3::new(got[0] as f64, got[1] as f64, got[2] as f64));
            assert!((back.z - d).abs() < 1e-4 * d);
        }
    }
    // Intermediate shapes.
    let c = Config::tiny();
    let n = (H as usize / 14) * (W as usize / 14);
    assert_eq!(inter.encoder_tokens.shape, vec![3, n, c.dim]);
    assert_eq!(inter.matcher_features.shape, vec![3, 64, H as usize / 4, W as usize / 4]);
    assert_eq!(inter.cost_volumes.shape, vec![3, c.hypotheses, 2 * H as usize / 14, 2 * W as usize / 14]);
    assert_eq!(inter.ray_tokens.shape, vec![3, n, c.dim]);
    assert_eq!(inter.cost_tokens.shape, vec![3, n, c.dim]);
    assert_eq!(inter.trunk_steps.len(), c.steps);
    assert!(inter.trunk_steps.iter().all(|t| t.shape == vec![3, n, 2 * c.dim]));
    assert_eq!(inter.head_output.shape, vec![3, 5, H as usize, W as usize]);
    // The cost volume is not all zeros: the views overlap.
    assert!(inter.cost_volumes.data.iter().any(|x| x.abs() > 1e-3));
    // Activations stay O(1) with the init.
    for t in [&inter.encoder_tokens, &inter.cost_tokens, &inter.trunk_steps[1], &inter.head_output] {
        let rms = (t.data.iter().map(|x| (*x as f64).powi(2)).sum::<f64>() / t.numel() as f64).sqrt();
        assert!((0.05..20.0).contains(&rms), "rms {rms} of {:?}", t.shape);
    }
    // Deterministic.
    assert_eq!(forward(&model, &images, &cameras, &range).unwrap(), out);
}

/// The multiply-adds the benchmarks divide by (`stage_multiply_adds`) are those the
/// reference computes, stage by stage and over the whole forward.
#[test]
fn the_architecture_count_of_multiply_adds_is_what_the_reference_computes() {
    let model = tiny_model(5);
    let (images, cameras, range) = scene();
    let (h, w) = (H as usize, W as usize);
    let (_, inter) = forward_with_intermediates(&model, &images, &cameras, &range).unwrap();
    let normalised = normalise_images(&HostTensor::new([3, 3, h, w], images.clone()));
    let rays = HostTensor::new([3, 6, h, w], ray_map(&cameras, inter.scene_scale));
    let grid = PatchGrid { height: h / 14, width: w / 14 };
    let counted = |f: &dyn Fn()| {
        let before = multiply_adds();
        f();
        multiply_adds() - before
    };
    let m = &model;
    let stages = [
        ("encoder", counted(&|| drop(encoder(&m.encoder, &normalised)))),
        ("matcher", counted(&|| drop(matcher(&m.matcher, &normalised)))),
        (
            "ray tokens",
            counted(&|| drop(merge(&m.ray_merge, &inter.encoder_tokens, &embed(&rays, &m.ray_embed)))),
        ),
        (
            "cost tokens",
            counted(&|| {
                drop(merge(&m.cost_merge, &inter.ray_tokens, &embed(&inter.cost_volumes, &m.cost_embed)))
            }),
        ),
        ("trunk", counted(&|| drop(trunk(&m.trunk, &inter.cost_tokens, grid)))),
        ("head", counted(&|| drop(dpt_head(&m.head, &inter.trunk_steps, grid, h, w)))),
    ];
    assert_eq!(stage_multiply_adds(&m.config, 3, h, w), stages);
    let whole = counted(&|| drop(forward(m, &images, &cameras, &range).unwrap()));
    assert_eq!(whole, stages.iter().map(|(_, n)| n).sum::<u64>());
}

#[test]
fn the_trunk_alternates_frame_and_global_blocks_and_feeds_the_global_output_forward() {
    let model = tiny_model(3);
    let c = &model.config;
    let grid = PatchGrid { height: 2, width: 3 };
    let x = HostTensor::new(
        [2, 6, c.dim],
        (0..2 * 6 * c.dim).map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0).collect(),
    );
    let steps = trunk(&model.trunk, &x, grid);
    assert_eq!(steps.len(), 2);
    let halves = |t: &HostTensor| {
        let (mut a, mut b) = (Vec::new(), Vec::new());
        for row in t.data.chunks(2 * c.dim) {
            a.extend_from_slice(&row[..c.dim]);
            b.extend_from_slice(&row[c.dim..]);
        }
        (HostTensor::new([2, 6, c.dim], a), HostTensor::new([2, 6, c.dim], b))
    };
    let mut input = x.clone();
    for step in &steps {
        let frame = block(&input, &model.trunk.frame, Some(grid));
        let global =
            block(&frame.clone().reshape([1, 12, c.dim]), &model.trunk.global, None).reshape([2, 6, c.dim]);
        let (f, g) = halves(step);
        assert_eq!(f, frame);
        assert_eq!(g, global);
        input = g;
    }
    // Frame attention stays within a view; global attention mixes views.
    let mut y = x.clone();
    for v in &mut y.data[6 * c.dim..] {
        *v *= -0.5;
    }
    let frame_x = block(&x, &model.trunk.frame, Some(grid));
    let frame_y = block(&y, &model.trunk.frame, Some(grid));
    assert_eq!(frame_x.data[..6 * c.dim], frame_y.data[..6 * c.dim]);
    let (_, gx) = halves(&trunk(&model.trunk, &x, grid)[0]);
    let (_, gy) = halves(&trunk(&model.trunk, &y, grid)[0]);
    assert_ne!(gx.data[..6 * c.dim], gy.data[..6 * c.dim]);
}

#[test]
fn the_head_reads_the_configured_steps() {
    let model = tiny_model(8);
    let c = &model.config; // head_steps [1, 1, 2, 2]
    let grid = PatchGrid { height: 2, width: 4 };
    let mk = |s: usize| {
        HostTensor::new(
            [1, 8, 2 * c.dim],
            (0..8 * 2 * c.dim).map(|i| (((i + 97 * s) * 31) % 101) as f32 / 50.0 - 1.0).collect(),
        )
    };
    let (a, b, z) = (mk(0), mk(1), mk(2));
    let out = dpt_head(&model.head, &[a.clone(), b.clone()], grid, 28, 56);
    assert_eq!(out.shape, vec![1, 5, 28, 56]);
    assert!(out.data.iter().all(|v| v.is_finite()));
    // A third step output that the head does not read changes nothing.
    assert_eq!(dpt_head(&model.head, &[a.clone(), b.clone(), z.clone()], grid, 28, 56), out);
    assert_ne!(dpt_head(&model.head, &[a, z], grid, 28, 56), out);
}

#[test]
fn matching_features_are_unit_vectors_and_zero_stays_zero() {
    let mut f = HostTensor::new([1, 3, 1, 2], vec![3.0, 0.0, 0.0, 0.0, 4.0, 0.0]);
    let m = matching_features(&f);
    assert_eq!((m.views, m.width, m.height, m.channels), (1, 2, 1, 3));
    assert_eq!(m.data, vec![0.6, 0.0, 0.8, 0.0, 0.0, 0.0]);
    f.data[1] = 2.0;
    assert_eq!(&matching_features(&f).data[3..], &[1.0, 0.0, 0.0]);
}

#[test]
fn outputs_follow_the_formulas() {
    let (_, cameras, range) = scene();
    let cams = &cameras[..1];
    let mut cams = cams.to_vec();
    cams[0].width = 2;
    cams[0].height = 1;
    // x = 0 → σ = 1/2 → D = √(d_min d_max); x = −∞-ish → d_min.
    let head = HostTensor::new([1, 5, 1, 2], vec![0.0, -40.0, 1.0, 2.0, 3.0, 4.0, 0.0, -1.0, 0.5, 1.0]);
    let o = outputs(&head, &cams, &range);
    assert!(((o.depth[0] as f64) / (range.min * range.max).sqrt() - 1.0).abs() < 1e-6);
    assert!(((o.depth[1] as f64) / range.min - 1.0).abs() < 1e-6);
    assert_eq!(o.points_head, vec![1.0, 3.0, 0.0, 2.0, 4.0, -1.0]);
    assert!((o.confidence[0] - (1.0 + 0.5f32.exp())).abs() < 1e-6);
    assert!((o.confidence[1] - (1.0 + 1.0f32.exp())).abs() < 1e-6);
}

#[test]
fn bad_inputs_are_refused() {
    let model = tiny_model(1);
    let (images, cameras, range) = scene();
    let e = forward(&model, &images[1..], &cameras, &range).unwrap_err();
    assert!(matches!(e, ForwardError::Input(_)), "{e}");
    let mut odd = cameras.clone();
    for c in &mut odd {
        *c = c.resized(70, 56);
    }
    assert!(matches!(forward(&model, &images, &odd, &range), Err(ForwardError::Input(_))));
    let not_rebased: Vec<_> = cameras.iter().map(|c| c.relative_to(&cameras[1])).collect();
    assert!(matches!(forward(&model, &images, &not_rebased, &range), Err(ForwardError::Input(_))));
}

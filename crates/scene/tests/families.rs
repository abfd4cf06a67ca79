//! The generated scene families: each is deterministic, has dense ground truth and
//! COLMAP-like sparse points, and is hard in the way its name says. The demo's scene
//! stays exactly what it was.

use s2smvs_scene::{render, write_scene, Family, SceneSpec, Split, SyntheticScene};
use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

const VIEWS: usize = 6;

fn spec(family: Family, seed: u64) -> SceneSpec {
    SceneSpec { family, views: VIEWS, width: 168, height: 112, seed }
}

type Rendered = Mutex<HashMap<(Family, u64), Arc<SyntheticScene>>>;

/// The scene of `family` and `seed`, rendered once for all tests.
fn scene(family: Family, seed: u64) -> Arc<SyntheticScene> {
    static SCENES: OnceLock<Rendered> = OnceLock::new();
    let mut scenes = SCENES.get_or_init(Default::default).lock().unwrap();
    scenes.entry((family, seed)).or_insert_with(|| Arc::new(render(&spec(family, seed)))).clone()
}

/// FNV-1a over everything a scene holds.
fn fingerprint(scene: &SyntheticScene) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    let mut eat = |bytes: &[u8]| {
        for b in bytes {
            h = (h ^ *b as u64).wrapping_mul(0x0100_0000_01b3);
        }
    };
    for v in &scene.views {
        eat(v.image.as_raw());
        v.depth.iter().for_each(|d| eat(&d.to_le_bytes()));
        for x in v.camera.rotation.to_cols_array().iter().chain(&v.camera.translation.to_array()) {
            eat(&x.to_le_bytes());
        }
    }
    for (p, rgb, seen) in &scene.points {
        p.to_array().iter().for_each(|x| eat(&x.to_le_bytes()));
        eat(rgb);
        seen.iter().for_each(|v| eat(&(*v as u64).to_le_bytes()));
    }
    h
}

#[test]
fn the_demo_scene_is_unchanged() {
    // Recorded when the families were added, after checking that the full-size
    // default demo's files were byte-identical to those of the renderer before them.
    let demo = render(&SceneSpec::demo(4, 168, 112, 1));
    assert_eq!(fingerprint(&demo), 0x995e_97ce_10d3_880e, "the demo's scene changed");
}

#[test]
fn every_family_is_deterministic_and_differs_from_the_others() {
    let mut prints = Vec::new();
    for family in Family::GENERATED {
        let (a, b) = (scene(family, 3), render(&spec(family, 3)));
        assert_eq!(fingerprint(&a), fingerprint(&b), "{family:?}");
        assert_ne!(fingerprint(&a), fingerprint(&scene(family, 1)), "{family:?}: seeds 3 and 1 agree");
        prints.push(fingerprint(&a));
    }
    prints.sort_unstable();
    prints.dedup();
    assert_eq!(prints.len(), Family::GENERATED.len());
}

/// Share of pixels of `scene`'s views with ground-truth depth.
fn coverage(scene: &SyntheticScene) -> f64 {
    let valid: usize = scene.views.iter().map(|v| v.depth.iter().filter(|d| **d > 0.0).count()).sum();
    valid as f64 / scene.views.iter().map(|v| v.depth.len()).sum::<usize>() as f64
}

#[test]
fn families_have_dense_truth_valid_cameras_and_colmap_like_points() {
    for family in Family::GENERATED {
        for seed in [1, 2] {
            let s = scene(family, seed);
            let label = format!("{family:?} seed {seed}");
            assert!(coverage(&s) > 0.97, "{label}: ground truth covers {:.3}", coverage(&s));
            for (i, v) in s.views.iter().enumerate() {
                v.camera.validate(i).unwrap();
            }
            // Narrow baselines keep few: most of their rays meet at under COLMAP's 1.5°.
            assert!(s.points.len() >= 30, "{label}: {} sparse points", s.points.len());
            let (mut observations, mut agreeing) = (0, 0);
            for (point, _, seen) in &s.points {
                assert!(seen.len() >= 2 && seen.windows(2).all(|w| w[0] < w[1]), "{label}: track {seen:?}");
                for &v in seen {
                    let camera = &s.views[v].camera;
                    let cam = camera.world_to_camera(*point);
                    let xy = camera.camera_to_image(cam);
                    assert!(cam.z > 0.0 && xy.x >= 0.0 && xy.y >= 0.0 && xy.x < 168.0 && xy.y < 112.0);
                    let gt = s.views[v].depth[xy.y as usize * 168 + xy.x as usize] as f64;
                    observations += 1;
                    agreeing += ((gt - cam.z).abs() < 0.03 * cam.z) as usize;
                }
            }
            // Keypoints sit on corners, and corners often on depth edges: the nearest
            // pixel's depth may be the other surface's.
            assert!(agreeing as f64 >= 0.8 * observations as f64, "{label}: {agreeing} of {observations}");
        }
    }
}

/// Largest baseline to view 0 as a fraction of the distance from view 0 to the
/// scene's median depth, and the median angle between view 0's optical axis and the
/// baselines.
fn baselines(s: &SyntheticScene) -> (f64, f64) {
    let mut depths: Vec<f32> = s.views[0].depth.iter().copied().filter(|d| *d > 0.0).collect();
    depths.sort_by(f32::total_cmp);
    let median = depths[depths.len() / 2] as f64;
    let c0 = s.views[0].camera.centre();
    let axis = s.views[0].camera.rotation.row(2);
    let mut angles: Vec<f64> = s.views[1..]
        .iter()
        .map(|v| (v.camera.centre() - c0).normalize().dot(axis).abs().acos().to_degrees())
        .collect();
    angles.sort_by(f64::total_cmp);
    let widest = s.views[1..].iter().map(|v| v.camera.centre().distance(c0)).fold(0.0, f64::max);
    (widest / median, angles[angles.len() / 2])
}

#[test]
fn rigs_move_the_cameras_as_their_names_say() {
    for seed in [1, 2] {
        let (narrow, _) = baselines(&scene(Family::NarrowBaseline, seed));
        let (orbit, _) = baselines(&scene(Family::Orbit, seed));
        let (wide, _) = baselines(&scene(Family::WideBaseline, seed));
        assert!(narrow < 0.03 && orbit > 0.1 && wide > 0.4, "seed {seed}: {narrow} {orbit} {wide}");
        // Forward motion runs along the optical axis (up to the camera's tilt), sideways
        // motion across it.
        let (_, forward) = baselines(&scene(Family::Forward, seed));
        let (_, sideways) = baselines(&scene(Family::Sideways, seed));
        assert!(forward < 40.0 && sideways > 85.0, "seed {seed}: {forward}° {sideways}°");
        // Looking around turns the views: their axes part by more than 10°.
        let s = scene(Family::LookAround, seed);
        let axis = |i: usize| s.views[i].camera.rotation.row(2);
        let turned = (1..VIEWS).filter(|&i| axis(i).dot(axis(0)).acos().to_degrees() > 10.0).count();
        assert!(turned >= VIEWS / 2, "seed {seed}: {turned} views turned");
    }
}

/// Share of horizontally adjacent pixel pairs whose depths differ by more than 10%.
fn depth_edges(s: &SyntheticScene) -> f64 {
    let (mut edges, mut pairs) = (0, 0);
    for v in &s.views {
        for row in v.depth.chunks(168) {
            for w in row.windows(2) {
                pairs += 1;
                edges += (w[0].max(w[1]) > 1.1 * w[0].min(w[1])) as usize;
            }
        }
    }
    edges as f64 / pairs as f64
}

/// Mean over a view's 8x8 blocks of the grey standard deviation (8-bit levels).
fn contrast(image: &image::RgbImage) -> f64 {
    let grey = |x, y| {
        let p = image.get_pixel(x, y).0;
        0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64
    };
    let (bw, bh) = (image.width() / 8, image.height() / 8);
    let mut total = 0.0;
    for by in 0..bh {
        for bx in 0..bw {
            let values: Vec<f64> = (0..64).map(|i| grey(bx * 8 + i % 8, by * 8 + i / 8)).collect();
            let mean = values.iter().sum::<f64>() / 64.0;
            total += (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 64.0).sqrt();
        }
    }
    total / (bw * bh) as f64
}

#[test]
fn scene_content_is_hard_as_the_family_says() {
    for seed in [1, 2] {
        let (orbit, clutter) = (scene(Family::Orbit, seed), scene(Family::Occlusion, seed));
        assert!(depth_edges(&clutter) > 1.5 * depth_edges(&orbit), "seed {seed}: occlusion edges");

        let weak = scene(Family::WeakTexture, seed);
        let (c_weak, c_strong) = (contrast(&weak.views[0].image), contrast(&orbit.views[0].image));
        assert!(c_weak < 0.4 * c_strong, "seed {seed}: contrast {c_weak} vs {c_strong}");
        assert!(weak.points.len() < orbit.points.len(), "seed {seed}: weak texture has as many keypoints");

        let extent = scene(Family::DepthExtent, seed);
        let mut d: Vec<f32> = extent.views[0].depth.clone();
        d.sort_by(f32::total_cmp);
        let (near, far) = (d[d.len() / 50], d[d.len() - 1 - d.len() / 50]);
        assert!(near < 2.6 && far / near > 8.0, "seed {seed}: depth {near}..{far}");

        // Gains differ: view means spread by more than a quarter.
        let exposure = scene(Family::Exposure, seed);
        let mean = |v: &s2smvs_scene::SyntheticView| {
            v.image.as_raw().iter().map(|b| *b as f64).sum::<f64>() / v.image.as_raw().len() as f64
        };
        let means: Vec<f64> = exposure.views.iter().map(mean).collect();
        let (lo, hi) = means.iter().fold((f64::MAX, 0.0f64), |(lo, hi), m| (lo.min(*m), hi.max(*m)));
        assert!(hi > 1.25 * lo, "seed {seed}: view means {means:?}");
    }
}

#[test]
fn a_written_scene_says_what_it_is() {
    let mut s = (*scene(Family::RepetitiveTexture, 2)).clone();
    s.points.clear();
    let dir = std::env::temp_dir().join(format!("s2smvs-families-{}", std::process::id()));
    write_scene(&s, &dir).unwrap();
    let json = std::fs::read_to_string(dir.join("scene.json")).unwrap();
    for field in
        ["\"family\": \"repetitive_texture\"", "\"seed\": 2", "\"split\": \"tune\"", "\"sparse_points\": 0"]
    {
        assert!(json.contains(field), "{json}");
    }
    // Without points the model still reads, with cameras only.
    let read = s2smvs_input::read_colmap(&dir.join("sparse"), &dir.join("images")).unwrap();
    assert_eq!((read.views.len(), read.points.len()), (VIEWS, 0));
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(Split::of(s.spec.seed), Split::Tune);
    assert_eq!(Family::from_name("repetitive_texture"), Some(Family::RepetitiveTexture));
}

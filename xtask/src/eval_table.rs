//! The paper's Table 2 in miniature: MODEL.md §7 metrics of the classical mode's first
//! stage, the full classical mode, the network through the engine and any depth maps
//! written elsewhere (the trainer's ablations), on the same scenes.
//!
//! Scenes are folders in `s2smvs_scene::write_scene`'s layout (`sparse/`, `images/`,
//! `gt/S.npy`) at the size they are evaluated at (no resizing: the images are the
//! network's input as they are). Every view of a scene is one chunk. Ranges are the
//! tool's: the classical mode's from the sparse points its views observe, the
//! network's from MODEL.md §1. An extra method `NAME=DIR` reads `DIR/<scene>/<stem>.npy`.
//! Figures per method are means over scenes of each scene's pooled metrics, with AbsRel
//! and inlier over the pixels it kept (§7) for a method that leaves pixels out.
//! With `--split tune|heldout` the split's suite (`split::suite`, `--per-family N`
//! scenes of every generated family, `--views V` at `--size HxW`) is first rendered
//! into `--scenes DIR`, where it is missing. `--monstree DIR` (real photos) also runs the
//! tool there, classical and with `--weights`, at `--monstree-size` (default: the
//! tool's), scored by sparse-point agreement (`eval::sparse_agreement`, as eval-suite).

use crate::eval_suite::agreement_on_monstree;
use crate::flag;
use s2smvs::classical::{Classical, ClassicalSettings, Views};
use s2smvs::network::NetworkGpu;
use s2smvs::tool::depth_range::{self, SparseDepths};
use s2smvs::tool::processing_size::ProcessingSize;
use s2smvs::Gpu;
use s2smvs_geometry::{rebase_to_first_view, Camera, DepthRange};
use s2smvs_input::{load_view_image, read_colmap};
use s2smvs_outputs::{evaluate, npy, EvalView, Metrics};
use s2smvs_scene::split::{suite, Split};
use s2smvs_scene::{render, write_scene};
use std::path::{Path, PathBuf};

fn score(cameras: &[Camera], pred: &[Vec<f32>], gt: &[Vec<f32>]) -> Result<Metrics, String> {
    let views = cameras
        .iter()
        .zip(pred.iter().zip(gt))
        .enumerate()
        .map(|(i, (c, (p, g)))| EvalView::new(i, *c, p, g))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| e.to_string())?;
    Ok(evaluate(&views).1)
}

fn split(flat: Vec<f32>, views: usize) -> Vec<Vec<f32>> {
    let n = flat.len() / views;
    flat.chunks(n).map(<[f32]>::to_vec).collect()
}

fn read_map(path: &Path, camera: &Camera) -> Result<Vec<f32>, String> {
    let (shape, data) = npy::read_f32(path).map_err(|e| e.to_string())?;
    if shape != [camera.height as usize, camera.width as usize] {
        return Err(format!(
            "{}: shape {shape:?}, the camera is {}x{}",
            path.display(),
            camera.height,
            camera.width
        ));
    }
    Ok(data)
}

pub fn run(args: &[String]) -> Result<(), String> {
    let scenes_dir = PathBuf::from(flag(args, "--scenes")?.ok_or("--scenes DIR is required")?);
    let weights = flag(args, "--weights")?.map(PathBuf::from);
    let mut extra = Vec::new();
    for (i, a) in args.iter().enumerate() {
        if a == "--pred" {
            let v = args.get(i + 1).ok_or("--pred needs NAME=DIR")?;
            let (name, dir) = v.split_once('=').ok_or_else(|| format!("--pred {v}: expected NAME=DIR"))?;
            extra.push((name.to_string(), PathBuf::from(dir)));
        }
    }
    let json_out = flag(args, "--json")?.map(PathBuf::from);
    if let Some(name) = flag(args, "--split")? {
        let split =
            Split::from_name(name).ok_or_else(|| format!("--split {name}: expected tune or heldout"))?;
        let (height, width) = crate::size(flag(args, "--size")?.unwrap_or("84x112"))?;
        let number = |flag_name: &str, default: usize| -> Result<usize, String> {
            flag(args, flag_name)?
                .map_or(Ok(default), |v| v.parse().map_err(|e| format!("{flag_name} {v}: {e}")))
        };
        let (views, per_family) = (number("--views", 4)?, number("--per-family", 1)?);
        for spec in suite(split, per_family, views, width, height) {
            let dir = scenes_dir.join(format!("s{}_{}", spec.seed, spec.family.name()));
            if !dir.join("gt").is_dir() {
                write_scene(&render(&spec), &dir).map_err(|e| format!("{}: {e}", dir.display()))?;
            }
        }
    }
    let mut scenes: Vec<PathBuf> = std::fs::read_dir(&scenes_dir)
        .map_err(|e| format!("{}: {e}", scenes_dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("sparse").is_dir() && p.join("gt").is_dir())
        .collect();
    scenes.sort();
    if scenes.is_empty() {
        return Err(format!("{}: no scene folders (sparse/ and gt/)", scenes_dir.display()));
    }

    let gpu = Gpu::new().map_err(|e| e.to_string())?;
    println!("adapter: {}", gpu.report);
    let classical = Classical::new(&gpu).map_err(|e| e.to_string())?;
    let network = match &weights {
        Some(path) => {
            let model = s2smvs_network::Model::open(path).map_err(|e| e.to_string())?;
            Some(NetworkGpu::new(&gpu, &model).map_err(|e| e.to_string())?)
        }
        None => None,
    };
    let mut methods: Vec<String> = vec!["(a) classical, first stage".into(), "(b) classical, full".into()];
    if network.is_some() {
        methods.push("(c) network (engine)".into());
    }
    methods.extend(extra.iter().map(|(n, _)| n.clone()));

    let mut per_scene: Vec<(String, Vec<Metrics>)> = Vec::new();
    for dir in &scenes {
        let name = dir.file_name().unwrap().to_string_lossy().to_string();
        let input = read_colmap(&dir.join("sparse"), &dir.join("images")).map_err(|e| e.to_string())?;
        let cameras = rebase_to_first_view(&input.cameras());
        let mut images = Vec::new();
        for v in &input.views {
            images.extend(load_view_image(v).map_err(|e| e.to_string())?.data);
        }
        let gt = input
            .views
            .iter()
            .zip(&cameras)
            .map(|(v, c)| read_map(&dir.join("gt").join(format!("{}.npy", v.stem)), c))
            .collect::<Result<Vec<_>, _>>()?;
        let all: Vec<usize> = (0..input.views.len()).collect();
        let sparse = SparseDepths::new(&input);
        let classical_range =
            depth_range::choose(None, Some(&sparse), &all, &cameras).map_err(|e| e.to_string())?.range();
        let views = Views { images: &images, cameras: &cameras };
        let mut rows = Vec::new();
        for settings in [ClassicalSettings::first_stage_only(), ClassicalSettings::default()] {
            let maps =
                classical.reconstruct(&gpu, &views, classical_range, &settings).map_err(|e| e.to_string())?;
            let depth = split(maps.read(&gpu).map_err(|e| e.to_string())?.depth, cameras.len());
            rows.push(score(&cameras, &depth, &gt)?);
        }
        if let Some(net) = &network {
            let range = DepthRange::from_baselines(&cameras).map_err(|e| e.to_string())?;
            let maps = net.forward(&gpu, &images, &cameras, &range, false).map_err(|e| e.to_string())?;
            let depth = split(maps.read(&gpu).map_err(|e| e.to_string())?.depth, cameras.len());
            rows.push(score(&cameras, &depth, &gt)?);
        }
        for (_, root) in &extra {
            let depth = input
                .views
                .iter()
                .zip(&cameras)
                .map(|(v, c)| read_map(&root.join(&name).join(format!("{}.npy", v.stem)), c))
                .collect::<Result<Vec<_>, _>>()?;
            rows.push(score(&cameras, &depth, &gt)?);
        }
        let line: Vec<String> =
            rows.iter().map(|r| format!("{:.3}/{:.3}", r.abs_rel, r.inlier_103)).collect();
        println!("{name}: AbsRel/inlier {}", line.join("  "));
        per_scene.push((name, rows));
    }

    let mut monstree = Vec::new();
    if let Some(dir) = flag(args, "--monstree")? {
        let size =
            flag(args, "--monstree-size")?.map(|v| v.parse::<ProcessingSize>().map_err(|e| e.to_string()));
        let size = size.transpose()?;
        let runs = scenes_dir.join("monstree-runs");
        for w in [None, weights.as_deref()].into_iter().take(if weights.is_some() { 2 } else { 1 }) {
            let m = agreement_on_monstree(&gpu, Path::new(dir), size, w, &runs, false)?;
            monstree.push(serde_json::json!({
                "method": if w.is_some() { "network" } else { "classical" },
                "size": m.size.to_string(),
                "within_5_percent": m.total.share(),
                "observations": m.total.observations,
                "coverage": m.coverage,
                "seconds": m.seconds,
            }));
        }
    }

    let n = per_scene.len() as f64;
    let mean =
        |m: usize, f: &dyn Fn(&Metrics) -> f64| per_scene.iter().map(|(_, r)| f(&r[m])).sum::<f64>() / n;
    println!(
        "\nmeans over {} scenes ({}):\n{:<34}{:>9}{:>9}{:>9}{:>9}{:>9}{:>11}{:>11}",
        per_scene.len(),
        scenes_dir.display(),
        "method",
        "AUC@.05",
        "AUC@.10",
        "AbsRel",
        "inlier",
        "cover",
        "AbsRel(k)",
        "inlier(k)"
    );
    let mut summary = serde_json::Map::new();
    for (m, name) in methods.iter().enumerate() {
        let cols = [
            mean(m, &|r| r.auc_05),
            mean(m, &|r| r.auc_10),
            mean(m, &|r| r.abs_rel),
            mean(m, &|r| r.inlier_103),
            mean(m, &|r| r.coverage),
            mean(m, &|r| r.abs_rel_kept),
            mean(m, &|r| r.inlier_103_kept),
        ];
        println!(
            "{name:<34}{:>9.4}{:>9.4}{:>9.4}{:>9.4}{:>9.4}{:>11.4}{:>11.4}",
            cols[0], cols[1], cols[2], cols[3], cols[4], cols[5], cols[6]
        );
        let keys =
            ["auc_05", "auc_10", "abs_rel", "inlier_103", "coverage", "kept_abs_rel", "kept_inlier_103"];
        let figures: serde_json::Map<String, serde_json::Value> =
            keys.iter().zip(cols).map(|(k, v)| (k.to_string(), serde_json::Value::from(v))).collect();
        summary.insert(name.clone(), figures.into());
    }
    if let Some(path) = json_out {
        let scenes_json: serde_json::Map<String, serde_json::Value> = per_scene
            .iter()
            .map(|(s, rows)| {
                let by_method =
                    methods.iter().zip(rows).map(|(m, r)| (m.clone(), serde_json::json!(r))).collect();
                (s.clone(), serde_json::Value::Object(by_method))
            })
            .collect();
        let doc = serde_json::json!({ "means": summary, "scenes": scenes_json, "monstree": monstree });
        std::fs::write(&path, serde_json::to_vec_pretty(&doc).unwrap())
            .map_err(|e| format!("{}: {e}", path.display()))?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

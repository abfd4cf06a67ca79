//! `cargo xtask eval-suite`: the classical mode on scenes nobody tuned it for.
//!
//! One split's suite (`s2smvs_scene::split::suite`: every generated family, the
//! split's own seeds), each scene reconstructed twice by the real tool
//! (`reconstruct::run_on`, classical mode, its defaults): once from a COLMAP model with
//! the scene's COLMAP-like sparse points and once from one without any (a calibrated
//! rig's), then scored by `s2smvs eval` (MODEL.md §7, AUSE included). Then
//! `../shared/data/monstree` (real photos; `--monstree DIR` elsewhere) at its default
//! size (or `--monstree-size`), scored by the share of
//! its sparse-point observations within 5% of our depth (`eval::sparse_agreement`, as
//! `tool.rs`' monstree test measures it).
//!
//! It prints a row per run, the median per family and variant, the median over all
//! scenes per variant, and monstree's agreement, and writes them to `OUT/suite.md` and
//! `OUT/suite.json`. Rendered scenes are kept in `OUT/scenes/` and reused by later runs
//! of the same split, size and views; reconstructions are removed once scored unless
//! `--keep`.

use crate::{flag, size};
use s2smvs::tool::eval::{self, EvalArgs, SparseAgreement};
use s2smvs::tool::processing_size::ProcessingSize;
use s2smvs::tool::reconstruct::{self, Input, ReconstructArgs};
use s2smvs::Gpu;
use s2smvs_outputs::Metrics;
use s2smvs_scene::split::{suite, Split};
use s2smvs_scene::{render, write_model, write_scene, Family, SceneSpec};
use serde_json::{json, Value};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The sparse model without points, beside `sparse/` in a suite scene's folder.
const SPARSE_NONE: &str = "sparse-no-points";

struct Run {
    scene: String,
    family: Family,
    seed: u64,
    sparse: bool,
    metrics: Metrics,
    /// The first chunk's depth range and where it came from.
    range: (f64, f64, String),
    seconds: f64,
}

pub fn run(args: &[String]) -> Result<(), String> {
    let name = flag(args, "--split")?.unwrap_or("tune");
    let split = Split::from_name(name).ok_or_else(|| format!("--split {name}: expected tune or heldout"))?;
    let (height, width) = size(flag(args, "--size")?.unwrap_or("476x644"))?;
    let views: usize = number(args, "--views", 8)?;
    let per_family: usize = number(args, "--per-family", 1)?;
    let families: Option<Vec<Family>> = flag(args, "--families")?
        .map(|list| {
            list.split(',')
                .map(|n| Family::from_name(n).ok_or_else(|| format!("--families: no family {n:?}")))
                .collect()
        })
        .transpose()?;
    let variants: Vec<bool> = match flag(args, "--sparse")?.unwrap_or("both") {
        "both" => vec![true, false],
        "with" => vec![true],
        "without" => vec![false],
        other => return Err(format!("--sparse {other}: expected both, with or without")),
    };
    let monstree_dir = flag(args, "--monstree")?.map_or_else(
        || Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/monstree"),
        PathBuf::from,
    );
    let monstree_size = flag(args, "--monstree-size")?
        .map(|s| s.parse::<ProcessingSize>().map_err(|e| e.to_string()))
        .transpose()?;
    let monstree = !args.iter().any(|a| a == "--no-monstree");
    let keep = args.iter().any(|a| a == "--keep");
    let out = PathBuf::from(flag(args, "--out")?.unwrap_or("target/eval-suite"));
    let label = format!("{}-{height}x{width}-v{views}", split.name());

    let gpu = Gpu::new().map_err(|e| e.to_string())?;
    println!("adapter: {}", gpu.report);
    let scenes: Vec<SceneSpec> = suite(split, per_family, views, width, height)
        .into_iter()
        .filter(|s| families.as_ref().is_none_or(|f| f.contains(&s.family)))
        .collect();
    let started = Instant::now();
    let mut runs = Vec::new();
    for spec in &scenes {
        let name = format!("s{}_{}", spec.seed, spec.family.name());
        let dir = out.join("scenes").join(&label).join(&name);
        ensure_rendered(spec, &dir)?;
        for &sparse in &variants {
            let run = reconstruct_and_score(&gpu, &name, spec, sparse, &dir, &out.join("runs"), keep)?;
            println!("{}", row(&run));
            runs.push(run);
        }
    }
    let monstree = match (monstree, monstree_dir.join("sparse").is_dir()) {
        (true, true) => {
            Some(agreement_on_monstree(&gpu, &monstree_dir, monstree_size, None, &out.join("runs"), keep)?)
        }
        (true, false) => {
            println!("monstree skipped: {} is absent (--monstree DIR)", monstree_dir.display());
            None
        }
        (false, _) => None,
    };

    let report = tables(split, &label, &runs, monstree.as_ref(), &gpu, started.elapsed().as_secs_f64());
    print!("\n{report}");
    std::fs::create_dir_all(&out).map_err(|e| format!("{}: {e}", out.display()))?;
    std::fs::write(out.join(format!("suite-{label}.md")), &report).map_err(|e| e.to_string())?;
    let rows: Vec<Value> = runs.iter().map(run_json).collect();
    let document = json!({ "split": split.name(), "size": [height, width], "views": views, "runs": rows,
        "monstree": monstree.as_ref().map(|m| json!({ "size": m.size.to_string(), "observations": m.total.observations,
            "within_5_percent": m.total.share(), "coverage": m.coverage, "seconds": m.seconds })) });
    std::fs::write(out.join(format!("suite-{label}.json")), serde_json::to_vec_pretty(&document).unwrap())
        .map_err(|e| e.to_string())?;
    println!("written to {}", out.join(format!("suite-{label}.{{md,json}}")).display());
    Ok(())
}

fn number(args: &[String], name: &str, default: usize) -> Result<usize, String> {
    flag(args, name)?.map_or(Ok(default), |v| v.parse().map_err(|e| format!("{name} {v}: {e}")))
}

/// Renders `spec` into `dir` (with both sparse models) unless an earlier run did.
fn ensure_rendered(spec: &SceneSpec, dir: &Path) -> Result<(), String> {
    let described = std::fs::read_to_string(dir.join("scene.json")).unwrap_or_default();
    let fields = [
        format!("\"family\": \"{}\"", spec.family.name()),
        format!("\"seed\": {}", spec.seed),
        format!("\"views\": {}", spec.views),
        format!("\"width\": {}", spec.width),
        format!("\"height\": {}", spec.height),
    ];
    if fields.iter().all(|f| described.contains(f.as_str())) && dir.join(SPARSE_NONE).is_dir() {
        return Ok(());
    }
    let mut scene = render(spec);
    write_scene(&scene, dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    scene.points.clear();
    write_model(&scene, &dir.join(SPARSE_NONE)).map_err(|e| format!("{}: {e}", dir.display()))
}

fn reconstruct_and_score(
    gpu: &Gpu,
    name: &str,
    spec: &SceneSpec,
    sparse: bool,
    scene: &Path,
    runs: &Path,
    keep: bool,
) -> Result<Run, String> {
    let model = scene.join(if sparse { "sparse" } else { SPARSE_NONE });
    let out = runs.join(format!("{name}-{}", if sparse { "sparse" } else { "none" }));
    let input = Input::Colmap { sparse: model, images: scene.join("images") };
    let args = ReconstructArgs { overwrite: true, colmap: false, ..ReconstructArgs::new(input, out.clone()) };
    let start = Instant::now();
    let summary = reconstruct::run_on(gpu, &args).map_err(|e| format!("{name}: {e}"))?;
    let seconds = start.elapsed().as_secs_f64();
    let evaluation = eval::run(&EvalArgs { pred: out.clone(), gt: scene.to_path_buf(), json: None })
        .map_err(|e| format!("{name}: {e}"))?;
    if !keep {
        std::fs::remove_dir_all(&out).map_err(|e| format!("{}: {e}", out.display()))?;
    }
    let chunk = &summary.report.chunks[0].depth_range;
    let source = serde_json::to_value(chunk.source).map(|v| compact(&v)).unwrap_or_default();
    Ok(Run {
        scene: name.to_string(),
        family: spec.family,
        seed: spec.seed,
        sparse,
        metrics: evaluation.overall,
        range: (chunk.min, chunk.max, source),
        seconds,
    })
}

/// A JSON value on one line without quotes: `baselines`, `{sparse_points:{observations:512}}`.
fn compact(v: &Value) -> String {
    v.to_string().replace('"', "")
}

pub(crate) struct Monstree {
    pub size: ProcessingSize,
    pub total: SparseAgreement,
    pub coverage: f64,
    pub seconds: f64,
}

/// The tool on monstree (classical, or the network with `weights`), scored by the share
/// of sparse-point observations within 5% of its depth.
pub(crate) fn agreement_on_monstree(
    gpu: &Gpu,
    data: &Path,
    size: Option<ProcessingSize>,
    weights: Option<&Path>,
    runs: &Path,
    keep: bool,
) -> Result<Monstree, String> {
    let input = Input::Colmap { sparse: data.join("sparse"), images: data.join("images") };
    let out = runs.join("monstree");
    let args = ReconstructArgs {
        size,
        weights: weights.map(Path::to_path_buf),
        overwrite: true,
        colmap: false,
        ..ReconstructArgs::new(input.clone(), out.clone())
    };
    let start = Instant::now();
    let report = reconstruct::run_on(gpu, &args).map_err(|e| format!("monstree: {e}"))?.report;
    let seconds = start.elapsed().as_secs_f64();
    let scene = input.read().map_err(|e| e.to_string())?;
    let depths = scene
        .views
        .iter()
        .map(|v| {
            let path = out.join(format!("depth/{}.npy", v.stem));
            s2smvs_outputs::npy::read_f32(&path)
                .map(|(_, d)| d)
                .map_err(|e| format!("{}: {e}", path.display()))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let mut total = SparseAgreement::default();
    eval::sparse_agreement(&scene, &depths).iter().for_each(|t| total.add(t));
    let coverage = report.views.iter().map(|v| v.valid_share).sum::<f64>() / report.views.len() as f64;
    if !keep {
        std::fs::remove_dir_all(&out).map_err(|e| format!("{}: {e}", out.display()))?;
    }
    println!(
        "monstree ({}) at {}: {:.3} of {} observations within 5%, coverage {coverage:.3}, {seconds:.0} s",
        if weights.is_some() { "network" } else { "classical" },
        report.processing_size,
        total.share(),
        total.observations
    );
    Ok(Monstree { size: report.processing_size, total, coverage, seconds })
}

const HEADER: &str = "| scene | sparse | coverage | AbsRel | inlier | AbsRel kept | inlier kept | AUC@0.05 | AUSE | AUSE/random | range | s |";
const RULE: &str = "|---|---|---|---|---|---|---|---|---|---|---|---|";

fn row(r: &Run) -> String {
    let m = &r.metrics;
    format!(
        "| {} | {} | {:.3} | {:.4} | {:.3} | {:.4} | {:.3} | {:.3} | {:.4} | {:.2} | {:.2}-{:.2} {} | {:.0} |",
        r.scene,
        if r.sparse { "yes" } else { "no" },
        m.coverage,
        m.abs_rel,
        m.inlier_103,
        m.abs_rel_kept,
        m.inlier_103_kept,
        m.auc_05,
        m.ause,
        m.ause / m.ause_random,
        r.range.0,
        r.range.1,
        r.range.2,
        r.seconds
    )
}

fn run_json(r: &Run) -> Value {
    json!({ "scene": r.scene, "family": r.family.name(), "seed": r.seed, "sparse_points": r.sparse,
        "metrics": r.metrics, "depth_range": [r.range.0, r.range.1], "range_source": r.range.2,
        "seconds": r.seconds })
}

/// Median of the finite values (NaN if none).
fn median(mut values: Vec<f64>) -> f64 {
    values.retain(|v| v.is_finite());
    values.sort_by(f64::total_cmp);
    match values.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => values[n / 2],
        n => 0.5 * (values[n / 2 - 1] + values[n / 2]),
    }
}

/// One row of medians over `runs`.
fn median_row(label: &str, sparse: bool, runs: &[&Run]) -> String {
    let m = |f: &dyn Fn(&Metrics) -> f64| median(runs.iter().map(|r| f(&r.metrics)).collect());
    let seconds = median(runs.iter().map(|r| r.seconds).collect());
    format!(
        "| {label} ({}) | {} | {:.3} | {:.4} | {:.3} | {:.4} | {:.3} | {:.3} | {:.4} | {:.2} | | {seconds:.0} |",
        runs.len(),
        if sparse { "yes" } else { "no" },
        m(&|m| m.coverage),
        m(&|m| m.abs_rel),
        m(&|m| m.inlier_103),
        m(&|m| m.abs_rel_kept),
        m(&|m| m.inlier_103_kept),
        m(&|m| m.auc_05),
        m(&|m| m.ause),
        m(&|m| m.ause / m.ause_random),
    )
}

fn tables(
    split: Split,
    label: &str,
    runs: &[Run],
    monstree: Option<&Monstree>,
    gpu: &Gpu,
    seconds: f64,
) -> String {
    let mut out = format!(
        "Suite {label} ({} split), classical mode, on {} ({:.0} s in all). AbsRel and inlier(1.03) over all \
         scored pixels (a dropped pixel counts as wrong) and over the kept ones; AUSE of AbsRel by the \
         confidence, and over a random order's.\n\n{HEADER}\n{RULE}\n",
        split.name(),
        gpu.report.name,
        seconds
    );
    for r in runs {
        let _ = writeln!(out, "{}", row(r));
    }
    let _ = write!(out, "\nMedians per family:\n\n{HEADER}\n{RULE}\n");
    for family in Family::GENERATED {
        for sparse in [true, false] {
            let of: Vec<&Run> = runs.iter().filter(|r| r.family == family && r.sparse == sparse).collect();
            if !of.is_empty() {
                let _ = writeln!(out, "{}", median_row(family.name(), sparse, &of));
            }
        }
    }
    let _ = write!(out, "\nMedians over all scenes:\n\n{HEADER}\n{RULE}\n");
    for sparse in [true, false] {
        let of: Vec<&Run> = runs.iter().filter(|r| r.sparse == sparse).collect();
        if !of.is_empty() {
            let _ = writeln!(out, "{}", median_row("all", sparse, &of));
        }
    }
    if let Some(m) = monstree {
        let _ = writeln!(
            out,
            "\nmonstree (19 real photos) at {}: {:.3} of {} sparse-point observations within 5% of our depth \
             ({:.3} of those with a depth), coverage {:.3}, {:.0} s",
            m.size,
            m.total.share(),
            m.total.observations,
            m.total.within_5_percent as f64 / m.total.with_depth as f64,
            m.coverage,
            m.seconds
        );
    }
    out
}

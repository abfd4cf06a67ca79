//! The `s2smvs` command line: parses the arguments, runs `s2smvs::tool` and prints.

use s2smvs::tool::args::{self, Command};
use s2smvs::tool::chunk::{self, ChunkOutcome};
use s2smvs::tool::demo::{self, DemoSummary};
use s2smvs::tool::eval::{self, Evaluation};
use s2smvs::tool::fuse;
use s2smvs::tool::plan::{self, PlanSummary};
use s2smvs::tool::reconstruct::{self, Summary};
use s2smvs::tool::ToolError;
use std::process::ExitCode;

fn main() -> ExitCode {
    match std::env::args_os().skip(1).map(|a| a.into_string()).collect::<Result<Vec<String>, _>>() {
        Err(bad) => fail(&ToolError::Usage(format!("argument {bad:?} is not valid UTF-8"))),
        Ok(arguments) => match args::parse(&arguments).and_then(run) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => fail(&e),
        },
    }
}

fn fail(e: &ToolError) -> ExitCode {
    eprintln!("s2smvs: error: {e}");
    ExitCode::from(e.exit_code() as u8)
}

fn run(command: Command) -> Result<(), ToolError> {
    match command {
        Command::Help(text) => print!("{text}"),
        Command::Version => println!("s2smvs {}", env!("CARGO_PKG_VERSION")),
        Command::Reconstruct(a) => print_reconstruction(&reconstruct::run(&a)?),
        Command::Plan(a) => print_plan(&plan::run(&a)?),
        Command::Chunk(a) => print_chunk(&chunk::run(&a)?),
        Command::Fuse(a) => print_reconstruction(&fuse::run(&a)?),
        Command::Eval(a) => print_evaluation(&eval::run(&a)?),
        Command::Demo(a) => print_demo(&demo::run(&a)?),
    }
    Ok(())
}

fn print_reconstruction(s: &Summary) {
    let r = &s.report;
    let valid: u64 = r.views.iter().map(|v| v.valid_pixels).sum();
    let pixels: u64 = r.views.iter().map(|v| v.width as u64 * v.height as u64).sum();
    println!(
        "Reconstructed {} views in {} chunk(s) at {} (H x W) on {} in {:.1} s: {:.1}% of pixels with depth, {} fused points.",
        r.views.len(),
        r.chunks.len(),
        r.processing_size,
        r.adapter.name,
        r.timings.total_seconds,
        100.0 * valid as f64 / pixels.max(1) as f64,
        r.fused_points
    );
    let colmap = if r.colmap_workspace { ", colmap/" } else { "" };
    println!(
        "Outputs in {}: depth/, confidence/, depth_vis/, points.ply{colmap}, report.json \
         (and the run's plan.json, chunks/, fusion/)",
        s.out.display()
    );
}

fn print_plan(p: &PlanSummary) {
    let file = p.file.display();
    println!(
        "Planned {} views in {} chunk(s) at {} (H x W), {} mode: {file} (SHA-256 {}).",
        p.plan.views.len(),
        p.plan.chunks.len(),
        p.plan.processing_size,
        p.plan.mode,
        p.sha256
    );
    let dir = chunk::plan_dir(&p.file);
    println!(
        "Next: `s2smvs reconstruct --plan {file} --chunk K` for K = 0 to {}, in any order, on any machine that sees {}; then `s2smvs fuse {}`.",
        p.plan.chunks.len() - 1,
        dir.display(),
        dir.display()
    );
}

fn print_chunk(c: &ChunkOutcome) {
    let r = &c.record;
    let done = if c.ran { "Reconstructed" } else { "Already complete:" };
    println!(
        "{done} chunk {} ({} views, outputs {}) in {}; marker {}",
        r.chunk,
        r.report.views.len(),
        r.report.outputs.join(", "),
        c.dir.display(),
        chunk::marker_path(r.chunk)
    );
}

fn print_evaluation(e: &Evaluation) {
    print!("{}", e.table());
    let m = &e.overall;
    println!(
        "overall: AUC@0.05 {:.4}  AUC@0.10 {:.4}  coverage {:.4}  AbsRel {:.4}  inlier(1.03) {:.4}  \
         over the kept pixels: AbsRel {:.4}  inlier(1.03) {:.4}  AUSE {:.4} (random order {:.4})",
        m.auc_05,
        m.auc_10,
        m.coverage,
        m.abs_rel,
        m.inlier_103,
        m.abs_rel_kept,
        m.inlier_103_kept,
        m.ause,
        m.ause_random
    );
    println!("Scores written to {}", e.json.display());
}

fn print_demo(d: &DemoSummary) {
    println!("Scene (synthetic, with ground truth): {}", d.scene.display());
    print_reconstruction(&d.reconstruction);
    print_evaluation(&d.evaluation);
    println!(
        "Demo finished in {:.1} s (scene {:.1} s, reconstruction {:.1} s).",
        d.total_seconds, d.render_seconds, d.reconstruction.report.timings.total_seconds
    );
}

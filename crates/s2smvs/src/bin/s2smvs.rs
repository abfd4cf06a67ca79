//! The `s2smvs` command line: parses the arguments, runs `s2smvs::tool` and prints.

use s2smvs::tool::args::{self, Command};
use s2smvs::tool::demo::{self, DemoSummary};
use s2smvs::tool::eval::{self, Evaluation};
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
        "Outputs in {}: depth/, confidence/, depth_vis/, points.ply{colmap}, report.json",
        s.out.display()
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

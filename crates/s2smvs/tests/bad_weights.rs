//! Bad weights files through the tool, one test per row of the table shared with the
//! network crate (crates/network/tests/support): `reconstruct --weights BAD --overwrite`
//! into a complete earlier run's folder must be refused with an `s2smvs:` line naming the
//! file and the row's tensor / metadata key / config key, exit 1 or 2, no panic, and leave
//! the folder exactly as it was (the weights are loaded before anything is written).

mod common;
#[macro_use]
#[path = "../../network/tests/support/mod.rs"]
mod support;

use common::*;
use std::path::{Path, PathBuf};

const TABLE: &str = "bad_weights";

/// Runs the tool with `weights` into a copy of the earlier run and checks the refusal
/// names the weights path and every culprit.
fn refused_with(label: &str, weights: &Path, culprits: &[String]) {
    let out = previous_run_copy(TABLE, label);
    let mut args = reconstruct_args(scene(TABLE), &out);
    args.extend(["--weights".to_string(), s(weights).to_string()]);
    let mut named: Vec<&str> = vec![s(weights)];
    named.extend(culprits.iter().map(String::as_str));
    assert_refused(&strs(&args), Some(&out), &named);
}

/// Writes a row's file as `<label>.safetensors` in its own folder.
fn weights_file(label: &str, bytes: &[u8]) -> PathBuf {
    let path = fresh_dir(TABLE, &format!("{label}-weights")).join(format!("{label}.safetensors"));
    std::fs::write(&path, bytes).unwrap();
    path
}

macro_rules! tool_rows {
    ($($name:ident),* $(,)?) => {
        $(
            #[test]
            fn $name() {
                let label = stringify!($name);
                let row = support::$name();
                refused_with(label, &weights_file(label, &row.bytes), &row.culprits);
            }
        )*
    };
}

for_each_row!(tool_rows);

#[test]
fn missing_weights_file() {
    let path = fresh_dir(TABLE, "missing-file-weights").join("absent.safetensors");
    refused_with("missing_weights_file", &path, &["cannot open it".into()]);
}

#[test]
fn weights_path_is_a_folder() {
    let path = fresh_dir(TABLE, "folder-weights");
    refused_with("weights_path_is_a_folder", &path, &["not a regular file".into()]);
}

/// The table's unspoiled file runs: each row's refusal comes from its spoiling, not
/// from something the tool dislikes in every file the builder writes.
#[test]
fn the_unspoiled_builder_file_reconstructs() {
    let label = "unspoiled";
    let weights = weights_file(label, &support::Builder::valid().bytes());
    let out = fresh_dir(TABLE, label).join("out");
    let mut args = reconstruct_args(scene(TABLE), &out);
    args.extend(["--weights".to_string(), s(&weights).to_string()]);
    let run = std::process::Command::new(env!("CARGO_BIN_EXE_s2smvs")).args(&args).output().unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    assert!(out.join("report.json").is_file());
}

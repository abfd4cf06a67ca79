//! Replays every input that ever crashed the `safetensors_weights` fuzz target
//! (fuzz/regressions/safetensors_weights/) through `Weights::from_bytes`: each must be
//! accepted or refused, never panic. The fuzz crate is nightly-only; this keeps its
//! findings fixed under the ordinary test suite.

use s2smvs_network::{Config, Weights};
use std::path::Path;

#[test]
fn every_recorded_fuzz_crash_is_now_accepted_or_refused() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz/regressions/safetensors_weights");
    let mut replayed = 0;
    for entry in std::fs::read_dir(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "md") {
            continue;
        }
        let bytes = std::fs::read(&path).unwrap();
        let name = path.display().to_string();
        let outcome = std::panic::catch_unwind(|| {
            let _ = Weights::from_bytes(&bytes, &name);
            if let Ok(text) = std::str::from_utf8(&bytes) {
                let _ = Config::from_json(text);
            }
        });
        assert!(outcome.is_ok(), "{name} panics the loader");
        replayed += 1;
    }
    assert!(replayed > 0, "no regression inputs in {}", dir.display());
}

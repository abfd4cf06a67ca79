//! Replays every input that ever crashed the `safetensors_weights` fuzz target
//! (fuzz/regressions/safetensors_weights/) through `Weights::from_bytes`: each must be
//! refused, never panic. The fuzz crate is nightly-only; this keeps its findings fixed
//! under the ordinary test suite. Requiring a refusal (not just no panic) keeps the test
//! able to fail in release builds too, where an arithmetic overflow wraps silently
//! instead of panicking.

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
            if let Ok(text) = std::str::from_utf8(&bytes) {
                let _ = Config::from_json(text);
            }
            Weights::from_bytes(&bytes, &name).map(|_| ())
        });
        match outcome {
            Err(_) => panic!("{name} panics the loader"),
            Ok(Ok(())) => panic!("{name} is accepted; every recorded crash input is malformed"),
            Ok(Err(e)) => eprintln!("{e}"),
        }
        replayed += 1;
    }
    assert!(replayed > 0, "no regression inputs in {}", dir.display());
}

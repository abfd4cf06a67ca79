//! The bad-weights table (tests/support) through `Weights::from_bytes`, one test per row:
//! each file is refused as the row's error kind, with a message naming the file and the
//! row's culprits. The tool's copy of the table (crates/s2smvs/tests/bad_weights.rs)
//! checks the same rows through the binary.

#[macro_use]
mod support;

use s2smvs_network::{Weights, WeightsErrorKind};
use support::*;

const SOURCE: &str = "rows/bad.safetensors";

macro_rules! library_rows {
    ($($name:ident),* $(,)?) => {
        $(
            #[test]
            fn $name() {
                let row = support::$name();
                let e = Weights::from_bytes(&row.bytes, SOURCE).expect_err("a bad file must be refused");
                assert_eq!(variant(&e.kind), row.kind, "{e}");
                let text = e.to_string();
                assert!(text.starts_with(&format!("weights file {SOURCE}: ")), "{text}");
                for c in &row.culprits {
                    assert!(text.contains(c.as_str()), "`{c}` is not in: {text}");
                }
                assert!(!text.contains('\n'), "one line: {text}");
            }
        )*
    };
}

for_each_row!(library_rows);

/// Without this the rows could all pass on a builder that never writes a valid file.
#[test]
fn the_unspoiled_builder_file_loads() {
    let w = Weights::from_bytes(&Builder::valid().bytes(), SOURCE).unwrap();
    assert_eq!(w.names().count(), Builder::valid().entries.len());
}

/// The `training` rows fail for their value, not for the key: a good entry loads, with
/// its unknown keys kept.
#[test]
fn a_valid_training_entry_is_read_and_its_unknown_keys_kept() {
    let mut b = Builder::valid();
    b.set_metadata("training", r#"{"size":"112x168","views":4,"data":"tune seeds 0-99","future":[1]}"#);
    let w = Weights::from_bytes(&b.bytes(), SOURCE).unwrap();
    let t = w.training().expect("the entry is read");
    assert_eq!((t.size, t.views), (Some((112, 168)), Some(4)));
    assert_eq!(t.entry["data"], "tune seeds 0-99");
    assert_eq!(t.entry["future"][0], 1);
    assert!(Weights::from_bytes(&Builder::valid().bytes(), SOURCE).unwrap().training().is_none());
}

#[test]
fn files_that_are_not_there_or_not_files_are_refused_by_path() {
    let dir = std::env::temp_dir().join(format!("s2smvs-network-bad-weights-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let missing = dir.join("absent.safetensors");
    let e = Weights::open(&missing).unwrap_err();
    assert!(matches!(&e.kind, WeightsErrorKind::Io(m) if m.starts_with("cannot open it")), "{e}");
    assert!(e.to_string().contains("absent.safetensors"), "{e}");
    let e = Weights::open(&dir).unwrap_err();
    assert_eq!(e.kind, WeightsErrorKind::Io("not a regular file".into()), "{e}");
    // An empty file is mapped (zero length) and refused by the format check, not by I/O.
    let empty = dir.join("empty.safetensors");
    std::fs::write(&empty, b"").unwrap();
    assert_eq!(variant(&Weights::open(&empty).unwrap_err().kind), "Format");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Zero-element tensors take no bytes and may share an offset; safetensors allows them,
/// so the tiling check must not call them overlapping.
#[test]
fn an_empty_extra_tensor_at_a_shared_offset_is_judged_by_name_not_by_offsets() {
    let mut b = Builder::valid();
    let at = b.entry("encoder.cls_token").bytes.len();
    b.entries.insert(
        1,
        Entry {
            name: "head.empty".into(),
            dtype: "F32".into(),
            shape: vec![0, 3],
            bytes: vec![],
            offsets: Some([at, at]),
        },
    );
    let e = Weights::from_bytes(&b.bytes(), SOURCE).unwrap_err();
    assert_eq!(e.kind, WeightsErrorKind::ExtraTensor { name: "head.empty".into() });
}

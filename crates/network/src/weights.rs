//! Reading, validating and writing weights files (MODEL.md §6).

use crate::config::{Config, ConfigError};
use crate::expected_tensors;
use crate::header;
use crate::names::{canonical_name, is_ignored};
use crate::training::{Training, TRAINING_KEY};
use crate::{HostTensor, FORMAT, FORMAT_VERSION};
use safetensors::tensor::TensorView;
use safetensors::Dtype;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// What is wrong with a weights file (or an in-memory tensor set).
#[derive(Debug, Clone, PartialEq)]
pub enum WeightsErrorKind {
    /// The file cannot be opened, mapped, written or renamed.
    Io(String),
    /// Not a safetensors file (bad header, offsets, ...).
    Format(String),
    /// `__metadata__` lacks `key` or holds a value this crate does not read.
    Metadata { key: String, message: String },
    /// The `config` object is unusable.
    Config(ConfigError),
    /// A tensor the config needs is absent.
    MissingTensor { name: String },
    /// A tensor the config does not know.
    ExtraTensor { name: String },
    /// The same tensor under both `encoder.` and DA2's `pretrained.` prefix.
    DuplicateTensor { name: String, alias: String },
    /// A tensor stored in a dtype other than F32, F16 or BF16.
    Dtype { name: String, dtype: String },
    /// A tensor whose shape is not the one the config implies.
    Shape { name: String, expected: Vec<usize>, found: Vec<usize> },
    /// A tensor holding `count` values the network cannot compute with (`problem` says
    /// which kind); `first` is the flat index of the first, holding `value`.
    Values { name: String, problem: &'static str, count: usize, first: usize, value: f32 },
}

/// A refused weights file: `file` names it (`<memory>` for in-memory tensors).
#[derive(Debug, Clone, PartialEq)]
pub struct WeightsError {
    pub file: String,
    pub kind: WeightsErrorKind,
}

impl std::fmt::Display for WeightsError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "weights file {}: ", self.file)?;
        match &self.kind {
            WeightsErrorKind::Io(m) => write!(f, "{m}"),
            WeightsErrorKind::Format(m) => write!(f, "not a valid safetensors file: {m}"),
            WeightsErrorKind::Metadata { key, message } => write!(f, "metadata `{key}`: {message}"),
            WeightsErrorKind::Config(e) => write!(f, "{e}"),
            WeightsErrorKind::MissingTensor { name } => write!(f, "missing tensor `{name}`"),
            WeightsErrorKind::ExtraTensor { name } => {
                write!(f, "unexpected tensor `{name}` (not part of this config's model)")
            }
            WeightsErrorKind::DuplicateTensor { name, alias } => {
                write!(f, "tensor `{name}` is present twice, also as `{alias}`")
            }
            WeightsErrorKind::Dtype { name, dtype } => {
                write!(f, "tensor `{name}` has dtype {dtype}; only F32, F16 and BF16 are read")
            }
            WeightsErrorKind::Shape { name, expected, found } => {
                write!(f, "tensor `{name}` has shape {found:?}, expected {expected:?}")
            }
            WeightsErrorKind::Values { name, problem, count, first, value } => write!(
                f,
                "tensor `{name}` holds {count} {problem} value{}; the first is {value} at flat index {first}",
                if *count == 1 { "" } else { "s" }
            ),
        }
    }
}

impl std::error::Error for WeightsError {}

/// IEEE half-precision bits to f32 (exact: every f16 is an f32).
pub fn f16_to_f32(bits: u16) -> f32 {
    let sign = ((bits as u32) & 0x8000) << 16;
    let exponent = ((bits >> 10) & 0x1f) as u32;
    let mantissa = (bits & 0x03ff) as u32;
    let magnitude = match (exponent, mantissa) {
        (0, 0) => 0,
        // Subnormal: mantissa · 2^-24, renormalised into an f32 normal.
        (0, m) => {
            let shift = m.leading_zeros() - 21; // bring the top set bit to bit 10
            let m = (m << shift) & 0x03ff;
            ((127 - 15 + 1 - shift) << 23) | (m << 13)
        }
        (0x1f, 0) => 0x7f80_0000,
        (0x1f, m) => 0x7fc0_0000 | (m << 13),
        (e, m) => ((e + 127 - 15) << 23) | (m << 13),
    };
    f32::from_bits(sign | magnitude)
}

/// bfloat16 bits to f32 (the top half of an f32).
pub fn bf16_to_f32(bits: u16) -> f32 {
    f32::from_bits((bits as u32) << 16)
}

fn decode(dtype: Dtype, bytes: &[u8]) -> Vec<f32> {
    match dtype {
        Dtype::F32 => bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect(),
        Dtype::F16 => bytes.chunks_exact(2).map(|b| f16_to_f32(u16::from_le_bytes([b[0], b[1]]))).collect(),
        Dtype::BF16 => bytes.chunks_exact(2).map(|b| bf16_to_f32(u16::from_le_bytes([b[0], b[1]]))).collect(),
        other => unreachable!("dtype {other:?} is refused before decoding"),
    }
}

/// Checks a file's tensor list against the one `config` implies. `view` gives each
/// entry's `(name in the file, dtype, shape)`; returns, for each entry the network uses,
/// its index and canonical name. Entries are examined in name order, so the first problem
/// reported does not depend on the file's layout.
fn plan<E>(
    config: &Config,
    entries: &[E],
    view: impl Fn(&E) -> (&str, Dtype, &[usize]),
) -> Result<Vec<(usize, String)>, WeightsErrorKind> {
    let list = expected_tensors(config);
    let expected: HashMap<&str, &Vec<usize>> = list.iter().map(|(n, s)| (n.as_str(), s)).collect();
    let mut order: Vec<usize> = (0..entries.len()).collect();
    // Unstable (no scratch copy) but total: equal names keep their file order.
    order.sort_unstable_by(|a, b| view(&entries[*a]).0.cmp(view(&entries[*b]).0).then(a.cmp(b)));
    let mut seen: HashMap<String, String> = HashMap::new();
    let mut used = Vec::new();
    for i in order {
        let (name, dtype, shape) = view(&entries[i]);
        let canonical = canonical_name(name);
        if is_ignored(&canonical) {
            continue;
        }
        if let Some(other) = seen.get(&canonical) {
            return Err(WeightsErrorKind::DuplicateTensor { name: other.clone(), alias: name.to_string() });
        }
        let Some(&want) = expected.get(canonical.as_str()) else {
            return Err(WeightsErrorKind::ExtraTensor { name: name.to_string() });
        };
        if !matches!(dtype, Dtype::F32 | Dtype::F16 | Dtype::BF16) {
            return Err(WeightsErrorKind::Dtype { name: name.to_string(), dtype: format!("{dtype:?}") });
        }
        if shape != want {
            return Err(WeightsErrorKind::Shape {
                name: name.to_string(),
                expected: want.clone(),
                found: shape.to_vec(),
            });
        }
        seen.insert(canonical.clone(), name.to_string());
        used.push((i, canonical));
    }
    if let Some((name, _)) = list.iter().find(|(n, _)| !seen.contains_key(n)) {
        return Err(WeightsErrorKind::MissingTensor { name: name.clone() });
    }
    Ok(used)
}

/// Refuses values no forward pass survives: a NaN or infinity anywhere poisons every
/// output it reaches, and a negative BatchNorm variance makes the folded scale
/// `γ/√(var+eps)` NaN (MODEL.md §3).
fn check_values(name: &str, tensor: &HostTensor) -> Result<(), WeightsErrorKind> {
    let refuse = |problem: &'static str, bad: &dyn Fn(f32) -> bool| {
        let count = tensor.data.iter().filter(|v| bad(**v)).count();
        match tensor.data.iter().position(|v| bad(*v)) {
            Some(first) => Err(WeightsErrorKind::Values {
                name: name.to_string(),
                problem,
                count,
                first,
                value: tensor.data[first],
            }),
            None => Ok(()),
        }
    };
    refuse("non-finite (NaN or infinite)", &|v| !v.is_finite())?;
    if name.ends_with(".running_var") {
        refuse("negative (impossible for a BatchNorm running variance)", &|v| v < 0.0)?;
    }
    Ok(())
}

/// A validated set of network weights, all widened to f32, under their canonical
/// (`encoder.`-prefixed) names.
#[derive(Debug, Clone)]
pub struct Weights {
    config: Config,
    /// The optional `training` metadata entry (MODEL.md §6).
    training: Option<Training>,
    tensors: BTreeMap<String, HostTensor>,
    source: String,
}

impl Weights {
    /// Memory-maps a safetensors file, reads its §6 metadata and config, and refuses it
    /// unless its tensors are exactly the ones the config implies (ignored extras aside).
    pub fn open(path: impl AsRef<Path>) -> Result<Weights, WeightsError> {
        let path = path.as_ref();
        let source = path.display().to_string();
        let fail = |kind: WeightsErrorKind| WeightsError { file: source.clone(), kind };
        let io = |what: &str, e: std::io::Error| fail(WeightsErrorKind::Io(format!("cannot {what} it: {e}")));
        let file = std::fs::File::open(path).map_err(|e| io("open", e))?;
        // A directory opens on Unix, and mapping it fails with an obscure "no such device".
        if !file.metadata().map_err(|e| io("inspect", e))?.is_file() {
            return Err(fail(WeightsErrorKind::Io("not a regular file".into())));
        }
        // SAFETY: the map is only read while this function runs, and every byte is
        // copied out (widened to f32) before it returns; a file truncated concurrently
        // by another process is the usual caveat of memory-mapped reading.
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| io("map", e))?;
        Weights::from_bytes(&map, &source)
    }

    /// The validation of [`Weights::open`] on the bytes of a safetensors file; `source`
    /// names it in errors. Never panics, and allocates no more than the file's size
    /// implies (the header's parse, then each used tensor widened to f32).
    pub fn from_bytes(bytes: &[u8], source: &str) -> Result<Weights, WeightsError> {
        let fail = |kind: WeightsErrorKind| WeightsError { file: source.to_string(), kind };
        let container = header::read(bytes).map_err(fail)?;
        let config = read_config(container.metadata.as_ref()).map_err(fail)?;
        let training = container
            .metadata
            .as_ref()
            .and_then(|m| m.get(TRAINING_KEY))
            .map(|text| Training::from_json(text))
            .transpose()
            .map_err(fail)?;
        let used = plan(&config, &container.tensors, |e| (&e.name, e.dtype, &e.shape)).map_err(fail)?;
        let mut tensors = BTreeMap::new();
        for (i, canonical) in used {
            let e = &container.tensors[i];
            let tensor = HostTensor::new(e.shape.clone(), decode(e.dtype, container.bytes(e)));
            check_values(&e.name, &tensor).map_err(fail)?;
            tensors.insert(canonical, tensor);
        }
        Ok(Weights { config, training, tensors, source: source.to_string() })
    }

    /// The same validation for tensors already in memory (e.g. [`crate::init_weights`]).
    pub fn from_tensors(config: Config, tensors: Vec<(String, HostTensor)>) -> Result<Weights, WeightsError> {
        let source = "<memory>".to_string();
        let fail = |kind| WeightsError { file: source.clone(), kind };
        config.validate().map_err(|e| fail(WeightsErrorKind::Config(e)))?;
        let used = plan(&config, &tensors, |(n, t)| (n, Dtype::F32, &t.shape)).map_err(fail)?;
        let mut slots: Vec<Option<HostTensor>> = tensors.into_iter().map(|(_, t)| Some(t)).collect();
        let mut out = BTreeMap::new();
        for (i, canonical) in used {
            let tensor = slots[i].take().expect("plan lists each entry once");
            check_values(&canonical, &tensor).map_err(fail)?;
            out.insert(canonical, tensor);
        }
        Ok(Weights { config, training: None, tensors: out, source })
    }

    pub fn config(&self) -> &Config {
        &self.config
    }

    /// How the weights were made, when the file says (`training` metadata).
    pub fn training(&self) -> Option<&Training> {
        self.training.as_ref()
    }

    /// Where the weights came from (a path, or `<memory>`).
    pub fn source(&self) -> &str {
        &self.source
    }

    /// A tensor by canonical name.
    pub fn get(&self, name: &str) -> Option<&HostTensor> {
        self.tensors.get(name)
    }

    /// Canonical names in sorted order.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(|k| k.as_str())
    }

    pub fn into_tensors(self) -> BTreeMap<String, HostTensor> {
        self.tensors
    }
}

fn read_config(metadata: Option<&BTreeMap<String, String>>) -> Result<Config, WeightsErrorKind> {
    let missing = |key: &str| WeightsErrorKind::Metadata { key: key.into(), message: "missing".into() };
    let Some(m) = metadata else {
        return Err(WeightsErrorKind::Metadata {
            key: "__metadata__".into(),
            message: "missing (an S2S-MVS weights file carries format, format_version and config)".into(),
        });
    };
    let format = m.get("format").ok_or_else(|| missing("format"))?;
    if format != FORMAT {
        return Err(WeightsErrorKind::Metadata {
            key: "format".into(),
            message: format!("expected \"{FORMAT}\", found \"{}\"", header::clip(format)),
        });
    }
    let version = m.get("format_version").ok_or_else(|| missing("format_version"))?;
    if version != FORMAT_VERSION {
        return Err(WeightsErrorKind::Metadata {
            key: "format_version".into(),
            message: format!(
                "this build reads version \"{FORMAT_VERSION}\", found \"{}\"",
                header::clip(version)
            ),
        });
    }
    let config = m.get("config").ok_or_else(|| missing("config"))?;
    Config::from_json(config).map_err(WeightsErrorKind::Config)
}

/// The §6 metadata for `config`.
fn metadata(config: &Config) -> HashMap<String, String> {
    HashMap::from([
        ("format".to_string(), FORMAT.to_string()),
        ("format_version".to_string(), FORMAT_VERSION.to_string()),
        ("config".to_string(), config.to_json()),
    ])
}

/// Writes raw `(name, dtype, shape, little-endian bytes)` tensors with `metadata`,
/// atomically: a temporary file beside `path`, synced, then renamed over it.
pub(crate) fn write_raw(
    path: &Path,
    metadata: Option<HashMap<String, String>>,
    tensors: &[(String, Dtype, Vec<usize>, Vec<u8>)],
) -> Result<(), WeightsError> {
    let fail = |m: String| WeightsError { file: path.display().to_string(), kind: WeightsErrorKind::Io(m) };
    let views = tensors
        .iter()
        .map(|(n, d, s, b)| TensorView::new(*d, s.clone(), b).map(|v| (n.clone(), v)))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| fail(e.to_string()))?;
    let file_name = path.file_name().ok_or_else(|| fail("path has no file name".into()))?;
    let tmp = path.with_file_name(format!(".{}.tmp-{}", file_name.to_string_lossy(), std::process::id()));
    let result = safetensors::serialize_to_file(views, metadata, &tmp)
        .map_err(|e| fail(format!("writing {}: {e}", tmp.display())))
        .and_then(|_| std::fs::File::open(&tmp).and_then(|f| f.sync_all()).map_err(|e| fail(e.to_string())))
        .and_then(|_| std::fs::rename(&tmp, path).map_err(|e| fail(format!("renaming into place: {e}"))));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Writes `tensors` as F32 with the §6 metadata for `config`, atomically (temporary file
/// and rename). The tensors are written as given; [`Weights::open`] validates them.
pub fn save_safetensors(
    path: impl AsRef<Path>,
    config: &Config,
    tensors: &[(String, HostTensor)],
) -> Result<(), WeightsError> {
    save_safetensors_with_training(path, config, None, tensors)
}

/// [`save_safetensors`] with the optional `training` metadata entry (its JSON text,
/// written as given; [`Weights::open`] validates it).
pub fn save_safetensors_with_training(
    path: impl AsRef<Path>,
    config: &Config,
    training: Option<&str>,
    tensors: &[(String, HostTensor)],
) -> Result<(), WeightsError> {
    let mut metadata = metadata(config);
    if let Some(text) = training {
        metadata.insert(TRAINING_KEY.to_string(), text.to_string());
    }
    let raw: Vec<_> = tensors
        .iter()
        .map(|(n, t)| {
            let bytes = t.data.iter().flat_map(|v| v.to_le_bytes()).collect();
            (n.clone(), Dtype::F32, t.shape.clone(), bytes)
        })
        .collect();
    write_raw(path.as_ref(), Some(metadata), &raw)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::init_weights;

    fn temp(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("s2smvs-network-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir.join(name)
    }

    fn raw_f32(tensors: &[(String, HostTensor)]) -> Vec<(String, Dtype, Vec<usize>, Vec<u8>)> {
        tensors
            .iter()
            .map(|(n, t)| {
                (
                    n.clone(),
                    Dtype::F32,
                    t.shape.clone(),
                    t.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
                )
            })
            .collect()
    }

    fn open_raw(name: &str, raw: &[(String, Dtype, Vec<usize>, Vec<u8>)]) -> Result<Weights, WeightsError> {
        let path = temp(name);
        write_raw(&path, Some(metadata(&Config::tiny())), raw).unwrap();
        let r = Weights::open(&path);
        std::fs::remove_file(&path).unwrap();
        r
    }

    #[test]
    fn half_precision_bit_patterns_widen_exactly() {
        assert_eq!(f16_to_f32(0x3c00), 1.0);
        assert_eq!(f16_to_f32(0xc000), -2.0);
        assert_eq!(f16_to_f32(0x3800), 0.5);
        assert_eq!(f16_to_f32(0x3555), 0.333_251_95);
        assert_eq!(f16_to_f32(0x7bff), 65504.0);
        assert_eq!(f16_to_f32(0x0400), 2f32.powi(-14));
        assert_eq!(f16_to_f32(0x0001), 2f32.powi(-24));
        assert_eq!(f16_to_f32(0x03ff), 1023.0 * 2f32.powi(-24));
        assert_eq!(f16_to_f32(0x8001), -(2f32.powi(-24)));
        assert_eq!(f16_to_f32(0x0000).to_bits(), 0);
        assert_eq!(f16_to_f32(0x8000).to_bits(), 0x8000_0000);
        assert_eq!(f16_to_f32(0x7c00), f32::INFINITY);
        assert_eq!(f16_to_f32(0xfc00), f32::NEG_INFINITY);
        assert!(f16_to_f32(0x7e00).is_nan());
        assert_eq!(bf16_to_f32(0x3f80), 1.0);
        assert_eq!(bf16_to_f32(0xc040), -3.0);
        assert_eq!(bf16_to_f32(0x3e80), 0.25);
        // Every f16 widens to the value its fields denote.
        for bits in 0u16..0x7c00 {
            let e = (bits >> 10) as i32;
            let m = (bits & 0x3ff) as f64;
            let want = if e == 0 { m * 2f64.powi(-24) } else { (1.0 + m / 1024.0) * 2f64.powi(e - 15) };
            assert_eq!(f16_to_f32(bits) as f64, want, "{bits:#06x}");
        }
    }

    #[test]
    fn tiny_weights_round_trip_through_a_file_exactly() {
        let config = Config::tiny();
        let tensors = init_weights(&config, 7);
        let path = temp("round-trip.safetensors");
        save_safetensors(&path, &config, &tensors).unwrap();
        let w = Weights::open(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        assert_eq!(w.config(), &config);
        assert_eq!(w.names().count(), tensors.len());
        for (name, t) in &tensors {
            assert_eq!(w.get(name), Some(t), "{name}");
        }
        // No temporary file is left behind.
        let leftovers = std::fs::read_dir(path.parent().unwrap())
            .unwrap()
            .filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().contains("round-trip"))
            .count();
        assert_eq!(leftovers, 0);
    }

    #[test]
    fn half_and_bfloat_files_are_widened() {
        let tensors = init_weights(&Config::tiny(), 3);
        // f16 by truncation (flush below the normal range) and bf16 by truncation; the
        // file must give back exactly the widened stored bits.
        let to_f16 = |x: f32| -> u16 {
            let b = x.to_bits();
            let sign = ((b >> 16) & 0x8000) as u16;
            let e = ((b >> 23) & 0xff) as i32 - 127 + 15;
            if e <= 0 {
                sign
            } else {
                assert!(e < 31, "{x} is out of f16 range");
                sign | ((e as u16) << 10) | ((b >> 13) & 0x3ff) as u16
            }
        };
        for (dtype, conv) in [
            (Dtype::F16, &to_f16 as &dyn Fn(f32) -> u16),
            (Dtype::BF16, &|x: f32| (x.to_bits() >> 16) as u16),
        ] {
            let raw: Vec<_> = tensors
                .iter()
                .map(|(n, t)| {
                    (
                        n.clone(),
                        dtype,
                        t.shape.clone(),
                        t.data.iter().flat_map(|v| conv(*v).to_le_bytes()).collect(),
                    )
                })
                .collect();
            let w = open_raw(&format!("{dtype:?}.safetensors"), &raw).unwrap();
            for (n, t) in &tensors {
                let widen =
                    |v: f32| if dtype == Dtype::F16 { f16_to_f32(conv(v)) } else { bf16_to_f32(conv(v)) };
                let want: Vec<f32> = t.data.iter().map(|v| widen(*v)).collect();
                assert_eq!(w.get(n).unwrap().data, want, "{n}");
            }
        }
    }

    #[test]
    fn da2_prefix_and_ignored_extras_are_accepted() {
        let tensors = init_weights(&Config::tiny(), 1);
        let mut raw = raw_f32(&tensors);
        for r in raw.iter_mut() {
            if let Some(rest) = r.0.strip_prefix("encoder.") {
                r.0 = format!("pretrained.{rest}");
            }
        }
        raw.push(("pretrained.mask_token".into(), Dtype::F32, vec![1, 64], vec![0; 256]));
        raw.push(("matcher.bn1.num_batches_tracked".into(), Dtype::I64, vec![], vec![0; 8]));
        raw.push(("matcher.layer1.1.bn2.num_batches_tracked".into(), Dtype::I64, vec![], vec![0; 8]));
        raw.push((
            "head.scratch.refinenet4.resConfUnit1.conv1.weight".into(),
            Dtype::F32,
            vec![16, 16, 3, 3],
            vec![0; 16 * 16 * 9 * 4],
        ));
        let w = open_raw("da2.safetensors", &raw).unwrap();
        assert_eq!(
            w.get("encoder.norm.weight"),
            tensors.iter().find(|t| t.0 == "encoder.norm.weight").map(|t| &t.1)
        );
        assert!(w.get("encoder.mask_token").is_none());
        assert_eq!(w.names().count(), tensors.len());
    }

    #[test]
    fn bad_tensor_lists_are_refused_by_name() {
        let tensors = init_weights(&Config::tiny(), 2);
        let kind = |raw: Vec<_>| open_raw("bad.safetensors", &raw).unwrap_err().kind;

        let mut raw = raw_f32(&tensors);
        raw.retain(|r| r.0 != "trunk.global.ls2.gamma");
        assert_eq!(kind(raw), WeightsErrorKind::MissingTensor { name: "trunk.global.ls2.gamma".into() });

        let mut raw = raw_f32(&tensors);
        raw.push(("head.extra.weight".into(), Dtype::F32, vec![2], vec![0; 8]));
        assert_eq!(kind(raw), WeightsErrorKind::ExtraTensor { name: "head.extra.weight".into() });

        let mut raw = raw_f32(&tensors);
        raw.push(("pretrained.norm.weight".into(), Dtype::F32, vec![64], vec![0; 256]));
        assert_eq!(
            kind(raw),
            WeightsErrorKind::DuplicateTensor {
                name: "encoder.norm.weight".into(),
                alias: "pretrained.norm.weight".into()
            }
        );

        let mut raw = raw_f32(&tensors);
        let i = raw.iter().position(|r| r.0 == "head.proj.weight").unwrap();
        raw[i] = ("head.proj.weight".into(), Dtype::I32, vec![80, 16, 1, 1], vec![0; 80 * 16 * 4]);
        assert_eq!(
            kind(raw),
            WeightsErrorKind::Dtype { name: "head.proj.weight".into(), dtype: "I32".into() }
        );

        let mut raw = raw_f32(&tensors);
        let i = raw.iter().position(|r| r.0 == "head.proj.weight").unwrap();
        raw[i].2 = vec![16, 80, 1, 1];
        let path = temp("shape.safetensors");
        write_raw(&path, Some(metadata(&Config::tiny())), &raw).unwrap();
        let e = Weights::open(&path).unwrap_err();
        std::fs::remove_file(&path).unwrap();
        let text = e.to_string();
        assert!(
            text.contains("head.proj.weight")
                && text.contains("[16, 80, 1, 1]")
                && text.contains("[80, 16, 1, 1]"),
            "{text}"
        );
        assert!(text.contains("shape.safetensors"), "{text}");

        // In-memory tensors get the same checks.
        let mut short = tensors.clone();
        short.pop();
        assert!(matches!(
            Weights::from_tensors(Config::tiny(), short).unwrap_err().kind,
            WeightsErrorKind::MissingTensor { .. }
        ));
    }

    #[test]
    fn metadata_problems_name_the_key_and_the_file() {
        let raw = raw_f32(&init_weights(&Config::tiny(), 4));
        let path = temp("meta.safetensors");
        let mut cases: Vec<(Option<HashMap<String, String>>, &str)> = vec![(None, "__metadata__")];
        for (key, value) in [("format", Some("other")), ("format_version", Some("2")), ("config", None)] {
            let mut m = metadata(&Config::tiny());
            match value {
                Some(v) => m.insert(key.into(), v.into()),
                None => m.remove(key),
            };
            cases.push((Some(m), key));
        }
        for (m, key) in cases {
            write_raw(&path, m, &raw).unwrap();
            let e = Weights::open(&path).unwrap_err();
            assert!(matches!(&e.kind, WeightsErrorKind::Metadata { key: k, .. } if k == key), "{e}");
            assert!(e.to_string().contains("meta.safetensors"), "{e}");
        }
        let mut m = metadata(&Config::tiny());
        m.insert("config".into(), Config::tiny().to_json().replace("\"heads\":2", "\"heads\":5"));
        write_raw(&path, Some(m), &raw).unwrap();
        let e = Weights::open(&path).unwrap_err();
        assert!(matches!(&e.kind, WeightsErrorKind::Config(c) if c.key == "heads"), "{e}");
        std::fs::write(&path, b"not a safetensors file").unwrap();
        assert!(matches!(Weights::open(&path).unwrap_err().kind, WeightsErrorKind::Format(_)));
        std::fs::remove_file(&path).unwrap();
        assert!(matches!(Weights::open(&path).unwrap_err().kind, WeightsErrorKind::Io(_)));
    }
}

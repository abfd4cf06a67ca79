//! The table of bad weights files, shared by this crate's tests (through
//! `Weights::from_bytes`) and the tool's (`crates/s2smvs/tests/bad_weights.rs`, through
//! the binary). Each row starts from a valid tiny file written by [`Builder`], a small
//! safetensors writer that, unlike the `safetensors` crate, can also write what that crate
//! never would: repeated names, holes, overlaps, lying length fields.

#![allow(dead_code)] // each including test uses the part it needs

use s2smvs_network::{
    init_weights, Config, WeightsErrorKind, MAX_HEADER_BYTES, MAX_JSON_BYTES, MAX_RANK, MAX_WIDTH,
};
use serde_json::Value;

/// One tensor of a [`Builder`] file. `offsets` overrides the `data_offsets` the builder
/// would write (the bytes are still laid out in order).
#[derive(Clone)]
pub struct Entry {
    pub name: String,
    pub dtype: String,
    pub shape: Vec<usize>,
    pub bytes: Vec<u8>,
    pub offsets: Option<[usize; 2]>,
}

/// A safetensors file under construction: header entries in order, repeats allowed.
#[derive(Clone)]
pub struct Builder {
    /// `__metadata__` as `(key, JSON value text)`; `None` leaves it out.
    pub metadata: Option<Vec<(String, String)>>,
    pub entries: Vec<Entry>,
    /// Bytes appended after the tensors' data.
    pub trailing: Vec<u8>,
}

fn quote(s: &str) -> String {
    Value::String(s.to_string()).to_string()
}

impl Builder {
    /// The tiny config's weights (seed 11) as F32, with the §6 metadata.
    pub fn valid() -> Builder {
        let config = Config::tiny();
        let entries = init_weights(&config, 11)
            .into_iter()
            .map(|(name, t)| Entry {
                name,
                dtype: "F32".into(),
                shape: t.shape,
                bytes: t.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
                offsets: None,
            })
            .collect();
        let metadata = vec![
            ("format".into(), quote("s2s-mvs")),
            ("format_version".into(), quote("1")),
            ("config".into(), quote(&config.to_json())),
        ];
        Builder { metadata: Some(metadata), entries, trailing: Vec::new() }
    }

    pub fn entry(&mut self, name: &str) -> &mut Entry {
        self.entries.iter_mut().find(|e| e.name == name).unwrap_or_else(|| panic!("no tensor {name}"))
    }

    pub fn remove(&mut self, name: &str) {
        self.entries.retain(|e| e.name != name);
    }

    /// Sets a metadata key to a string value, keeping its place.
    pub fn set_metadata(&mut self, key: &str, value: &str) {
        let m = self.metadata.as_mut().expect("metadata present");
        match m.iter_mut().find(|(k, _)| k == key) {
            Some(slot) => slot.1 = quote(value),
            None => m.push((key.into(), quote(value))),
        }
    }

    /// Rewrites the config JSON text (which must contain `from`).
    pub fn edit_config(&mut self, from: &str, to: &str) {
        let json = Config::tiny().to_json();
        assert!(json.contains(from), "{from} is not in {json}");
        self.set_metadata("config", &json.replace(from, to));
    }

    /// Sets float values of an F32 tensor by flat index.
    pub fn set_values(&mut self, name: &str, values: &[(usize, f32)]) {
        let e = self.entry(name);
        for (i, v) in values {
            e.bytes[4 * i..4 * i + 4].copy_from_slice(&v.to_le_bytes());
        }
    }

    pub fn header(&self) -> String {
        let mut parts = Vec::new();
        if let Some(m) = &self.metadata {
            let fields: Vec<String> = m.iter().map(|(k, v)| format!("{}:{v}", quote(k))).collect();
            parts.push(format!("\"__metadata__\":{{{}}}", fields.join(",")));
        }
        let mut at = 0;
        for e in &self.entries {
            let [begin, end] = e.offsets.unwrap_or([at, at + e.bytes.len()]);
            at += e.bytes.len();
            parts.push(format!(
                "{}:{{\"dtype\":{},\"shape\":{:?},\"data_offsets\":[{begin},{end}]}}",
                quote(&e.name),
                quote(&e.dtype),
                e.shape
            ));
        }
        format!("{{{}}}", parts.join(","))
    }

    pub fn data(&self) -> Vec<u8> {
        let mut data: Vec<u8> = self.entries.iter().flat_map(|e| e.bytes.iter().copied()).collect();
        data.extend_from_slice(&self.trailing);
        data
    }

    pub fn bytes(&self) -> Vec<u8> {
        file(self.header().as_bytes(), &self.data())
    }
}

/// A file with this header and data and a truthful length field.
pub fn file(header: &[u8], data: &[u8]) -> Vec<u8> {
    let mut out = (header.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(header);
    out.extend_from_slice(data);
    out
}

/// A bad file and what its refusal must say (besides the file's name), with the
/// [`WeightsErrorKind`] variant it must be refused as.
pub struct Row {
    pub bytes: Vec<u8>,
    pub culprits: Vec<String>,
    pub kind: &'static str,
}

fn row(bytes: Vec<u8>, kind: &'static str, culprits: &[&str]) -> Row {
    Row { bytes, culprits: culprits.iter().map(|c| c.to_string()).collect(), kind }
}

/// The variant name of `kind`, to compare with [`Row::kind`].
pub fn variant(kind: &WeightsErrorKind) -> &'static str {
    match kind {
        WeightsErrorKind::Io(_) => "Io",
        WeightsErrorKind::Format(_) => "Format",
        WeightsErrorKind::Metadata { .. } => "Metadata",
        WeightsErrorKind::Config(_) => "Config",
        WeightsErrorKind::MissingTensor { .. } => "MissingTensor",
        WeightsErrorKind::ExtraTensor { .. } => "ExtraTensor",
        WeightsErrorKind::DuplicateTensor { .. } => "DuplicateTensor",
        WeightsErrorKind::Dtype { .. } => "Dtype",
        WeightsErrorKind::Shape { .. } => "Shape",
        WeightsErrorKind::Values { .. } => "Values",
    }
}

/// Calls `$m! { row, row, ... }` with every row function of this module, so each
/// including test file makes one `#[test]` per row and none can be forgotten.
macro_rules! for_each_row {
    ($m:ident) => {
        $m! {
            empty, length_field_cut_short, header_cut_mid_json, header_longer_than_file,
            header_length_above_limit, header_length_u64_max, header_not_utf8, header_not_json,
            header_not_an_object, overlapping_offsets, gapped_offsets, offsets_past_the_end,
            bytes_after_the_last_tensor, offsets_disagree_with_shape, shape_with_too_many_dimensions, tensor_entry_missing_offsets,
            unknown_dtype_name, tensor_listed_twice_in_the_header, encoder_and_pretrained_alias,
            missing_tensor, extra_tensor, misshapen_tensor, unsupported_dtype_i64, nan_values,
            inf_values, f16_infinity, negative_running_variance, missing_metadata, wrong_format,
            unknown_format_version, metadata_listed_twice, metadata_key_listed_twice, metadata_value_not_a_string,
            missing_config, config_text_above_the_limit, config_not_json, config_not_an_object, config_key_missing,
            unknown_config_key, config_key_listed_twice, config_value_not_an_integer,
            dim_not_divisible_by_heads, head_dim_not_a_multiple_of_4, head_steps_beyond_steps,
            head_steps_zero, patch_not_14, hypotheses_below_2, dim_above_the_limit,
            training_not_json, training_not_an_object, training_key_listed_twice,
            training_size_not_multiples_of_28, training_size_not_hxw, training_views_below_2,
        }
    };
}

/// The first tensor in file order and the one after it.
const FIRST: &str = "encoder.cls_token";
const SECOND: &str = "encoder.pos_embed";

fn valid_bytes() -> Vec<u8> {
    Builder::valid().bytes()
}

fn header_len() -> usize {
    Builder::valid().header().len()
}

pub fn empty() -> Row {
    row(Vec::new(), "Format", &["0 bytes"])
}

pub fn length_field_cut_short() -> Row {
    row(valid_bytes()[..5].to_vec(), "Format", &["5 bytes", "8-byte header length"])
}

/// The length field agrees with a header that stops halfway through its JSON.
pub fn header_cut_mid_json() -> Row {
    let b = Builder::valid();
    let header = b.header();
    row(file(&header.as_bytes()[..header.len() / 2], &[]), "Format", &["not JSON", "EOF"])
}

/// A valid file cut inside its header: the length field promises more than follows.
pub fn header_longer_than_file() -> Row {
    let n = header_len();
    let cut = 8 + n - 10;
    row(
        valid_bytes()[..cut].to_vec(),
        "Format",
        &[&format!("says {n} bytes"), &format!("only {} bytes follow", n - 10)],
    )
}

/// A length just above the limit, on a small file: refused from the field alone.
pub fn header_length_above_limit() -> Row {
    let mut bytes = valid_bytes();
    bytes[..8].copy_from_slice(&(MAX_HEADER_BYTES + 1).to_le_bytes());
    row(bytes, "Format", &[&(MAX_HEADER_BYTES + 1).to_string(), "limit"])
}

pub fn header_length_u64_max() -> Row {
    let mut bytes = valid_bytes();
    bytes[..8].copy_from_slice(&u64::MAX.to_le_bytes());
    row(bytes, "Format", &[&u64::MAX.to_string(), "limit"])
}

pub fn header_not_utf8() -> Row {
    let mut header = Builder::valid().header().into_bytes();
    header[3] = 0xff;
    row(file(&header, &Builder::valid().data()), "Format", &["not UTF-8", "offset 3"])
}

pub fn header_not_json() -> Row {
    row(file(b"this is not json", &[]), "Format", &["not JSON"])
}

pub fn header_not_an_object() -> Row {
    row(file(b"[1, 2, 3]", &[]), "Format", &["not a JSON object"])
}

/// The second tensor's offsets moved 4 bytes back, into the first's.
pub fn overlapping_offsets() -> Row {
    let mut b = Builder::valid();
    let first = b.entry(FIRST).bytes.len();
    let second = b.entry(SECOND).bytes.len();
    b.entry(SECOND).offsets = Some([first - 4, first - 4 + second]);
    row(b.bytes(), "Format", &[SECOND, FIRST, "overlaps"])
}

/// 8 unused bytes between the first two tensors, every later offset shifted past them.
pub fn gapped_offsets() -> Row {
    let mut b = Builder::valid();
    let mut at = 0;
    for (i, e) in b.entries.iter_mut().enumerate() {
        if i == 1 {
            at += 8;
        }
        e.offsets = Some([at, at + e.bytes.len()]);
        at += e.bytes.len();
    }
    b.entry(FIRST).bytes.extend_from_slice(&[0; 8]);
    b.entry(FIRST).offsets = Some([0, b.entry(FIRST).bytes.len() - 8]);
    row(b.bytes(), "Format", &[SECOND, "gap of 8", FIRST])
}

/// The file ends 4 bytes before the last tensor's data does.
pub fn offsets_past_the_end() -> Row {
    let b = Builder::valid();
    let last = b.entries.last().unwrap().name.clone();
    let mut bytes = b.bytes();
    bytes.truncate(bytes.len() - 4);
    row(bytes, "Format", &[&last, "past the end"])
}

pub fn bytes_after_the_last_tensor() -> Row {
    let mut b = Builder::valid();
    b.trailing = vec![0; 12];
    row(b.bytes(), "Format", &["12 bytes follow the last tensor"])
}

/// `encoder.norm.weight` claims half its shape while its offsets still span 64 floats.
pub fn offsets_disagree_with_shape() -> Row {
    let mut b = Builder::valid();
    b.entry("encoder.norm.weight").shape = vec![32];
    row(b.bytes(), "Format", &["encoder.norm.weight", "[32]", "128 bytes", "span 256 bytes"])
}

/// Refused while parsing, before the list can cost 8 bytes of memory per 2 of text.
pub fn shape_with_too_many_dimensions() -> Row {
    let mut b = Builder::valid();
    let e = b.entry("head.norm.bias");
    e.shape = vec![1; MAX_RANK + 1];
    e.shape[0] = 16;
    row(b.bytes(), "Format", &["head.norm.bias", &format!("more than {MAX_RANK} dimensions")])
}

pub fn tensor_entry_missing_offsets() -> Row {
    let header = r#"{"head.norm.bias":{"dtype":"F32","shape":[128]}}"#;
    row(file(header.as_bytes(), &[]), "Format", &["head.norm.bias", "data_offsets"])
}

pub fn unknown_dtype_name() -> Row {
    let mut b = Builder::valid();
    b.entry("head.norm.bias").dtype = "F99".into();
    row(b.bytes(), "Format", &["head.norm.bias", "F99"])
}

/// A second `head.norm.bias` entry after the real one, with its own bytes: a serde map
/// would keep one of the two silently.
pub fn tensor_listed_twice_in_the_header() -> Row {
    let mut b = Builder::valid();
    let copy = b.entry("head.norm.bias").clone();
    b.entries.push(copy);
    row(b.bytes(), "Format", &["`head.norm.bias` is listed twice"])
}

pub fn encoder_and_pretrained_alias() -> Row {
    let mut b = Builder::valid();
    let mut alias = b.entry("encoder.norm.weight").clone();
    alias.name = "pretrained.norm.weight".into();
    b.entries.push(alias);
    row(b.bytes(), "DuplicateTensor", &["encoder.norm.weight", "pretrained.norm.weight"])
}

pub fn missing_tensor() -> Row {
    let mut b = Builder::valid();
    b.remove("trunk.global.ls2.gamma");
    row(b.bytes(), "MissingTensor", &["missing tensor `trunk.global.ls2.gamma`"])
}

pub fn extra_tensor() -> Row {
    let mut b = Builder::valid();
    b.entries.push(Entry {
        name: "head.extra.weight".into(),
        dtype: "F32".into(),
        shape: vec![2],
        bytes: vec![0; 8],
        offsets: None,
    });
    row(b.bytes(), "ExtraTensor", &["unexpected tensor `head.extra.weight`"])
}

pub fn misshapen_tensor() -> Row {
    let mut b = Builder::valid();
    b.entry("head.proj.weight").shape = vec![16, 80, 1, 1];
    row(b.bytes(), "Shape", &["head.proj.weight", "[16, 80, 1, 1]", "[80, 16, 1, 1]"])
}

/// `head.proj.weight` stored as I64 (8 bytes per element, so the offsets still agree).
pub fn unsupported_dtype_i64() -> Row {
    let mut b = Builder::valid();
    let e = b.entry("head.proj.weight");
    e.dtype = "I64".into();
    e.bytes = vec![0; 80 * 16 * 8];
    row(b.bytes(), "Dtype", &["head.proj.weight", "I64"])
}

pub fn nan_values() -> Row {
    let mut b = Builder::valid();
    b.set_values("trunk.frame.attn.qkv.weight", &[(17, f32::NAN), (18, f32::NAN), (400, -f32::NAN)]);
    row(b.bytes(), "Values", &["trunk.frame.attn.qkv.weight", "3 non-finite", "NaN at flat index 17"])
}

pub fn inf_values() -> Row {
    let mut b = Builder::valid();
    b.set_values("cost_embed.proj.weight", &[(5, f32::INFINITY), (6, f32::NEG_INFINITY)]);
    row(b.bytes(), "Values", &["cost_embed.proj.weight", "2 non-finite", "inf at flat index 5"])
}

/// An F16 tensor whose widened values include +infinity (bits 0x7c00).
pub fn f16_infinity() -> Row {
    let mut b = Builder::valid();
    let e = b.entry("head.norm.weight");
    e.dtype = "F16".into();
    e.bytes = [0x3c00u16].repeat(e.bytes.len() / 4).iter().flat_map(|h| h.to_le_bytes()).collect();
    e.bytes[2 * 9..2 * 9 + 2].copy_from_slice(&0x7c00u16.to_le_bytes());
    row(b.bytes(), "Values", &["head.norm.weight", "1 non-finite", "inf at flat index 9"])
}

pub fn negative_running_variance() -> Row {
    let mut b = Builder::valid();
    b.set_values("matcher.layer1.0.bn2.running_var", &[(3, -0.5)]);
    row(b.bytes(), "Values", &["matcher.layer1.0.bn2.running_var", "negative", "-0.5 at flat index 3"])
}

pub fn missing_metadata() -> Row {
    let mut b = Builder::valid();
    b.metadata = None;
    row(b.bytes(), "Metadata", &["__metadata__", "missing"])
}

pub fn wrong_format() -> Row {
    let mut b = Builder::valid();
    b.set_metadata("format", "gguf");
    row(b.bytes(), "Metadata", &["`format`", "\"gguf\""])
}

pub fn unknown_format_version() -> Row {
    let mut b = Builder::valid();
    b.set_metadata("format_version", "2");
    row(b.bytes(), "Metadata", &["`format_version`", "\"2\""])
}

/// A second, empty `__metadata__` object before the real one.
pub fn metadata_listed_twice() -> Row {
    let b = Builder::valid();
    let header = b.header().replacen('{', r#"{"__metadata__":{},"#, 1);
    row(file(header.as_bytes(), &b.data()), "Format", &["`__metadata__` is listed twice"])
}

pub fn metadata_key_listed_twice() -> Row {
    let mut b = Builder::valid();
    b.metadata.as_mut().unwrap().push(("format_version".into(), quote("1")));
    row(b.bytes(), "Metadata", &["`format_version`", "listed twice"])
}

pub fn metadata_value_not_a_string() -> Row {
    let mut b = Builder::valid();
    b.metadata.as_mut().unwrap()[1].1 = "1".into();
    row(b.bytes(), "Metadata", &["`format_version`", "expected a string"])
}

pub fn missing_config() -> Row {
    let mut b = Builder::valid();
    b.metadata.as_mut().unwrap().retain(|(k, _)| k != "config");
    row(b.bytes(), "Metadata", &["metadata `config`", "missing"])
}

pub fn config_text_above_the_limit() -> Row {
    let mut b = Builder::valid();
    let padded = format!("{}{}", Config::tiny().to_json(), " ".repeat(MAX_JSON_BYTES));
    b.set_metadata("config", &padded);
    row(b.bytes(), "Config", &["config key `config`", &format!("above the {MAX_JSON_BYTES}-byte limit")])
}

pub fn config_not_json() -> Row {
    let mut b = Builder::valid();
    b.set_metadata("config", "{dim: 64");
    row(b.bytes(), "Config", &["config key `config`", "not valid JSON"])
}

pub fn config_not_an_object() -> Row {
    let mut b = Builder::valid();
    b.set_metadata("config", "[64, 2]");
    row(b.bytes(), "Config", &["config key `config`", "JSON object"])
}

pub fn config_key_missing() -> Row {
    let mut b = Builder::valid();
    b.edit_config("\"pos_grid\":4,", "");
    row(b.bytes(), "Config", &["config key `pos_grid`", "missing"])
}

/// MODEL.md §6: the config holds "exactly these keys".
pub fn unknown_config_key() -> Row {
    let mut b = Builder::valid();
    b.edit_config("\"steps\":2", "\"steps\":2,\"depth\":3");
    row(b.bytes(), "Config", &["config key `depth`", "unknown key"])
}

pub fn config_key_listed_twice() -> Row {
    let mut b = Builder::valid();
    b.edit_config("\"dim\":64", "\"dim\":64,\"dim\":768");
    row(b.bytes(), "Config", &["config key `dim`", "listed twice"])
}

pub fn config_value_not_an_integer() -> Row {
    let mut b = Builder::valid();
    b.edit_config("\"mlp_ratio\":4", "\"mlp_ratio\":4.5");
    row(b.bytes(), "Config", &["config key `mlp_ratio`", "4.5"])
}

pub fn dim_not_divisible_by_heads() -> Row {
    let mut b = Builder::valid();
    b.edit_config("\"heads\":2", "\"heads\":3");
    row(b.bytes(), "Config", &["config key `heads`", "dim 64 is not divisible by heads 3"])
}

/// dim 64 / heads 32 = head_dim 2: the 2D RoPE needs a multiple of 4 (MODEL.md §5.4).
pub fn head_dim_not_a_multiple_of_4() -> Row {
    let mut b = Builder::valid();
    b.edit_config("\"heads\":2", "\"heads\":32");
    row(b.bytes(), "Config", &["config key `heads`", "head_dim = dim / heads = 2"])
}

pub fn head_steps_beyond_steps() -> Row {
    let mut b = Builder::valid();
    b.edit_config("[1,1,2,2]", "[1,1,2,3]");
    row(b.bytes(), "Config", &["config key `head_steps`", "entry 3", "1..=2"])
}

/// head_steps are 1-based (MODEL.md §5.5).
pub fn head_steps_zero() -> Row {
    let mut b = Builder::valid();
    b.edit_config("[1,1,2,2]", "[0,1,2,2]");
    row(b.bytes(), "Config", &["config key `head_steps`", "entry 0"])
}

/// MODEL.md §0: processing sizes are multiples of 28 because the patch is 14.
pub fn patch_not_14() -> Row {
    let mut b = Builder::valid();
    b.edit_config("\"patch\":14", "\"patch\":16");
    row(b.bytes(), "Config", &["config key `patch`", "must be 14, found 16", "multiples of 28"])
}

/// MODEL.md §1 spaces the hypotheses by j/(T−1).
pub fn hypotheses_below_2() -> Row {
    let mut b = Builder::valid();
    b.edit_config("\"hypotheses\":16", "\"hypotheses\":1");
    row(b.bytes(), "Config", &["config key `hypotheses`", "at least 2"])
}

pub fn dim_above_the_limit() -> Row {
    let mut b = Builder::valid();
    let dim = 2 * MAX_WIDTH;
    b.edit_config("\"dim\":64", &format!("\"dim\":{dim}"));
    row(b.bytes(), "Config", &["config key `dim`", &format!("{dim} is above"), &MAX_WIDTH.to_string()])
}

/// MODEL.md §6: the optional `training` entry is a JSON object...
pub fn training_not_json() -> Row {
    let mut b = Builder::valid();
    b.set_metadata("training", "{\"size\": \"112x168\"");
    row(b.bytes(), "Metadata", &["metadata `training`", "not valid JSON"])
}

pub fn training_not_an_object() -> Row {
    let mut b = Builder::valid();
    b.set_metadata("training", "[\"112x168\", 4]");
    row(b.bytes(), "Metadata", &["metadata `training`", "expected a JSON object"])
}

pub fn training_key_listed_twice() -> Row {
    let mut b = Builder::valid();
    b.set_metadata("training", r#"{"size":"112x168","size":"56x84"}"#);
    row(b.bytes(), "Metadata", &["metadata `training`", "`size` is listed twice"])
}

/// ...whose `size` is a processing size: multiples of 28 (§0).
pub fn training_size_not_multiples_of_28() -> Row {
    let mut b = Builder::valid();
    b.set_metadata("training", r#"{"size":"120x160","views":4}"#);
    row(b.bytes(), "Metadata", &["metadata `training`", "`size` \"120x160\"", "multiples of 28"])
}

pub fn training_size_not_hxw() -> Row {
    let mut b = Builder::valid();
    b.set_metadata("training", r#"{"size":112}"#);
    row(b.bytes(), "Metadata", &["metadata `training`", "`size` 112", "\"HxW\""])
}

pub fn training_views_below_2() -> Row {
    let mut b = Builder::valid();
    b.set_metadata("training", r#"{"size":"112x168","views":1}"#);
    row(b.bytes(), "Metadata", &["metadata `training`", "`views` 1", "at least 2"])
}

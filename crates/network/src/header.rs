//! The safetensors container: an 8-byte little-endian header length, a JSON header, the
//! tensor data. Read here rather than through `safetensors::SafeTensors` so that every
//! refusal says which tensor, key or byte count is wrong (the crate's errors often name
//! none), and so that repeated keys, which its serde maps silently collapse, are refused.
//! The rules are the crate's own: tensors tile the data section from byte 0 to its end,
//! without gaps or overlaps, each spanning exactly its dtype and shape.

use crate::json::{self, JsonError};
use crate::weights::WeightsErrorKind;
use safetensors::Dtype;
use serde::Deserialize;
use serde_json::Value;
use std::collections::BTreeMap;

/// The largest header read, as in the `safetensors` crate: a longer one is refused before
/// anything is parsed, whatever the file's size.
pub const MAX_HEADER_BYTES: u64 = 100_000_000;

/// One tensor of a container, its bytes borrowed from the file.
pub(crate) struct Entry<'a> {
    pub name: String,
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub data: &'a [u8],
}

/// A container whose structure is valid: `__metadata__` (string to string) if present,
/// and the tensors in name order.
pub(crate) struct Container<'a> {
    pub metadata: Option<BTreeMap<String, String>>,
    pub tensors: Vec<Entry<'a>>,
}

#[derive(Deserialize)]
struct Info {
    dtype: Dtype,
    shape: Vec<usize>,
    data_offsets: (usize, usize),
}

fn format(message: impl Into<String>) -> WeightsErrorKind {
    WeightsErrorKind::Format(message.into())
}

/// Splits `bytes` into header and data and checks the structure. Nothing is allocated
/// beyond what the header's own text holds.
pub(crate) fn read(bytes: &[u8]) -> Result<Container<'_>, WeightsErrorKind> {
    let len = bytes.len();
    let Some((prefix, rest)) = bytes.split_first_chunk::<8>() else {
        return Err(format(format!(
            "the file is {len} bytes long; a safetensors file starts with an 8-byte header length"
        )));
    };
    let header_len = u64::from_le_bytes(*prefix);
    if header_len > MAX_HEADER_BYTES {
        return Err(format(format!(
            "the header length field says {header_len} bytes, above the {MAX_HEADER_BYTES}-byte limit"
        )));
    }
    // At most 1e8 here, so the conversion is exact on every target this crate builds for.
    let header_len = header_len as usize;
    if header_len > rest.len() {
        return Err(format(format!(
            "the header length field says {header_len} bytes, but only {} bytes follow it \
             (the file is {len} bytes long)",
            rest.len()
        )));
    }
    let (header, data) = rest.split_at(header_len);
    let text = std::str::from_utf8(header).map_err(|e| {
        format(format!("the header is not UTF-8 (invalid byte at header offset {})", e.valid_up_to()))
    })?;
    let value = json::parse(text).map_err(|e| match e {
        JsonError::Syntax(m) => format(format!("the header is not JSON: {m}")),
        JsonError::Repeated { parent: None, key, line, column } => format(format!(
            "`{key}` is listed twice in the header (line {line}, column {column}); readers would \
             disagree on which one counts"
        )),
        JsonError::Repeated { parent: Some(parent), key, .. } if parent == "__metadata__" => {
            WeightsErrorKind::Metadata {
                key,
                message: "listed twice in `__metadata__`; readers would disagree on which one counts".into(),
            }
        }
        JsonError::Repeated { parent: Some(parent), key, line, column } => {
            format(format!("header entry `{parent}` lists `{key}` twice (line {line}, column {column})"))
        }
    })?;
    let Value::Object(object) = value else {
        return Err(format("the header is not a JSON object"));
    };
    let mut metadata = None;
    let mut infos = Vec::with_capacity(object.len());
    for (name, value) in object {
        if name == "__metadata__" {
            metadata = read_metadata(value)?;
            continue;
        }
        let info = Info::deserialize(value).map_err(|e| format(format!("tensor `{name}`: {e}")))?;
        infos.push((name, info));
    }
    let tensors = tile(infos, data)?;
    Ok(Container { metadata, tensors })
}

/// `__metadata__` maps keys to strings (safetensors' rule); `null` counts as absent.
fn read_metadata(value: Value) -> Result<Option<BTreeMap<String, String>>, WeightsErrorKind> {
    let object = match value {
        Value::Null => return Ok(None),
        Value::Object(o) => o,
        other => {
            return Err(WeightsErrorKind::Metadata {
                key: "__metadata__".into(),
                message: format!("expected an object of strings, found {}", short(&other)),
            })
        }
    };
    let mut out = BTreeMap::new();
    for (key, value) in object {
        match value {
            Value::String(s) => out.insert(key, s),
            other => {
                return Err(WeightsErrorKind::Metadata {
                    message: format!("expected a string, found {}", short(&other)),
                    key,
                })
            }
        };
    }
    Ok(Some(out))
}

/// A JSON value for a message, cut so a hostile header cannot flood the terminal.
fn short(value: &Value) -> String {
    let text = value.to_string();
    match text.char_indices().nth(80) {
        Some((cut, _)) => format!("{}...", &text[..cut]),
        None => text,
    }
}

/// Checks that the tensors tile `data` exactly and hands each its bytes.
fn tile<'a>(infos: Vec<(String, Info)>, data: &'a [u8]) -> Result<Vec<Entry<'a>>, WeightsErrorKind> {
    let mut infos = infos;
    infos.sort_by(|a, b| a.1.data_offsets.cmp(&b.1.data_offsets).then_with(|| a.0.cmp(&b.0)));
    let mut end_so_far = 0;
    let mut previous: Option<&str> = None;
    for (name, info) in &infos {
        let (begin, end) = info.data_offsets;
        let after = || match previous {
            Some(p) => format!("`{p}` (which ends at data byte {end_so_far})"),
            None => "the start of the data section".into(),
        };
        if end < begin {
            return Err(format(format!(
                "tensor `{name}` has data_offsets [{begin}, {end}]: its end is before its start"
            )));
        }
        if begin > end_so_far {
            return Err(format(format!(
                "tensor `{name}` starts at data byte {begin}, leaving a gap of {} unused bytes after {}",
                begin - end_so_far,
                after()
            )));
        }
        if begin < end_so_far {
            return Err(format(format!(
                "tensor `{name}` (data bytes {begin}..{end}) overlaps `{}`, which ends at data byte {end_so_far}",
                previous.unwrap_or_default()
            )));
        }
        let bytes = info
            .shape
            .iter()
            .try_fold(1usize, |n, d| n.checked_mul(*d))
            .and_then(|n| n.checked_mul(info.dtype.bitsize()))
            .filter(|bits| bits % 8 == 0)
            .map(|bits| bits / 8);
        let Some(bytes) = bytes else {
            return Err(format(format!(
                "tensor `{name}`: shape {:?} of {:?} is not a whole number of addressable bytes",
                info.shape, info.dtype
            )));
        };
        if end - begin != bytes {
            return Err(format(format!(
                "tensor `{name}` is {:?} {:?} ({bytes} bytes), but its data_offsets [{begin}, {end}] span {} bytes",
                info.dtype,
                info.shape,
                end - begin
            )));
        }
        if end > data.len() {
            return Err(format(format!(
                "tensor `{name}` ends at data byte {end}, past the end of the file's {} bytes of tensor data",
                data.len()
            )));
        }
        end_so_far = end;
        previous = Some(name);
    }
    if end_so_far != data.len() {
        return Err(format(format!(
            "{} bytes follow the last tensor's data (at data byte {end_so_far}); no tensor covers them",
            data.len() - end_so_far
        )));
    }
    let mut tensors: Vec<Entry<'a>> = infos
        .into_iter()
        .map(|(name, info)| {
            let (begin, end) = info.data_offsets;
            Entry { name, dtype: info.dtype, shape: info.shape, data: &data[begin..end] }
        })
        .collect();
    tensors.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(tensors)
}

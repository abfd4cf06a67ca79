//! The safetensors container: an 8-byte little-endian header length, a JSON header, the
//! tensor data. Read here rather than through `safetensors::SafeTensors` so that every
//! refusal says which tensor, key or byte count is wrong (the crate's errors often name
//! none), and so that repeated keys, which its serde maps silently collapse, are refused.
//! The rules are the crate's own: tensors tile the data section from byte 0 to its end,
//! without gaps or overlaps, each spanning exactly its dtype and shape.

use crate::weights::WeightsErrorKind;
use safetensors::Dtype;
use serde::de::{self, DeserializeSeed, MapAccess, SeqAccess, Visitor};
use serde::{Deserialize, Deserializer};
use serde_json::error::Category;
use std::cell::RefCell;
use std::collections::BTreeMap;

/// The largest header read, as in the `safetensors` crate: a longer one is refused before
/// anything is parsed, whatever the file's size.
pub const MAX_HEADER_BYTES: u64 = 100_000_000;

/// One tensor of a container; `offsets` are its bytes in the data section.
pub(crate) struct Entry {
    pub name: String,
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    offsets: (usize, usize),
}

/// A container whose structure is valid: `__metadata__` (string to string) if present,
/// and the tensors in name order, each spanning its part of `data`.
pub(crate) struct Container<'a> {
    pub metadata: Option<BTreeMap<String, String>>,
    pub tensors: Vec<Entry>,
    data: &'a [u8],
}

impl<'a> Container<'a> {
    /// The bytes of one of this container's tensors.
    pub fn bytes(&self, e: &Entry) -> &'a [u8] {
        &self.data[e.offsets.0..e.offsets.1]
    }
}

/// The most dimensions a tensor may have. The network's have at most 4; the bound keeps a
/// hostile header's shape lists from costing 8 bytes of memory per 2 bytes of text.
pub const MAX_RANK: usize = 16;

#[derive(Deserialize)]
struct Info {
    dtype: Dtype,
    shape: Shape,
    data_offsets: (usize, usize),
}

struct Shape(Vec<usize>);

impl<'de> Deserialize<'de> for Shape {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Shape, D::Error> {
        struct Dims;
        impl<'de> Visitor<'de> for Dims {
            type Value = Shape;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                write!(f, "a shape (an array of at most {MAX_RANK} sizes)")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Shape, A::Error> {
                let mut dims = Vec::new();
                while let Some(d) = seq.next_element()? {
                    if dims.len() == MAX_RANK {
                        return Err(de::Error::custom(format!("shape has more than {MAX_RANK} dimensions")));
                    }
                    dims.push(d);
                }
                Ok(Shape(dims))
            }
        }
        d.deserialize_seq(Dims)
    }
}

fn format(message: impl Into<String>) -> WeightsErrorKind {
    WeightsErrorKind::Format(message.into())
}

/// Splits `bytes` into header and data and checks the structure. The length field is
/// checked against the limit and the file before anything is read, and the parse holds
/// a small multiple of the header's length at most.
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
    let (metadata, mut tensors) = parse(text)?;
    tile(&mut tensors, data.len())?;
    Ok(Container { metadata, tensors, data })
}

/// What stopped a header's parse besides serde_json's own message: a serde error carries
/// only text, so the visitors record here which name or key was at fault.
enum Fault {
    /// `__metadata__` appears twice.
    RepeatedMetadata,
    /// The entry of this tensor is malformed.
    Tensor(String),
    /// This `__metadata__` key is malformed, or (`repeated`) appears twice.
    Metadata { key: String, repeated: bool },
}

type Parsed = (Option<BTreeMap<String, String>>, Vec<Entry>);

/// Parses the header straight into its entries (no intermediate JSON tree), so memory
/// stays within a small multiple of the header's length, and refuses repeated names and
/// keys. The tensors come back in name order.
fn parse(text: &str) -> Result<Parsed, WeightsErrorKind> {
    let fault = RefCell::new(None);
    let mut de = serde_json::Deserializer::from_str(text);
    let parsed = de.deserialize_map(HeaderVisitor { fault: &fault }).and_then(|p| {
        de.end()?;
        Ok(p)
    });
    let parsed = parsed.map_err(|e| {
        // Broken JSON is reported as such even inside an entry; the faults explain data
        // errors (wrong types, missing fields, repeats) in otherwise well-formed JSON.
        if matches!(e.classify(), Category::Syntax | Category::Eof) {
            return format(format!("the header is not JSON: {e}"));
        }
        match fault.into_inner() {
            Some(Fault::RepeatedMetadata) => format(format!(
                "`__metadata__` is listed twice in the header (line {}, column {}); {DISAGREE}",
                e.line(),
                e.column()
            )),
            Some(Fault::Tensor(name)) => format(format!("tensor `{}`: {e}", clip(&name))),
            Some(Fault::Metadata { key, repeated: true }) => WeightsErrorKind::Metadata {
                key,
                message: format!("listed twice in `__metadata__`; {DISAGREE}"),
            },
            Some(Fault::Metadata { key, repeated: false }) => {
                WeightsErrorKind::Metadata { key, message: e.to_string() }
            }
            None => format(format!("the header is not a JSON object of tensor entries: {e}")),
        }
    })?;
    let (metadata, mut tensors) = parsed;
    // Found by sorting rather than by a set of names while parsing, which would hold
    // every name twice. Unstable sorts throughout: a stable one allocates a scratch copy
    // of the entries, and equal names (the only ties) are refused anyway.
    tensors.sort_unstable_by(|a, b| a.name.cmp(&b.name));
    if let Some(pair) = tensors.windows(2).find(|w| w[0].name == w[1].name) {
        return Err(format(format!(
            "tensor `{}` is listed twice in the header; {DISAGREE}",
            clip(&pair[0].name)
        )));
    }
    Ok((metadata, tensors))
}

const DISAGREE: &str = "readers would disagree on which one counts";

struct HeaderVisitor<'a> {
    fault: &'a RefCell<Option<Fault>>,
}

impl<'de> Visitor<'de> for HeaderVisitor<'_> {
    type Value = Parsed;
    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("an object of tensor entries")
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Parsed, A::Error> {
        let mut metadata = None;
        let mut seen_metadata = false;
        let mut entries = Vec::new();
        while let Some(name) = map.next_key::<String>()? {
            if name == "__metadata__" {
                if seen_metadata {
                    *self.fault.borrow_mut() = Some(Fault::RepeatedMetadata);
                    return Err(de::Error::custom("repeated __metadata__"));
                }
                seen_metadata = true;
                metadata = map.next_value_seed(MetadataVisitor { fault: self.fault })?;
                continue;
            }
            match map.next_value::<Info>() {
                Ok(info) => entries.push(Entry {
                    name,
                    dtype: info.dtype,
                    shape: info.shape.0,
                    offsets: info.data_offsets,
                }),
                Err(e) => {
                    *self.fault.borrow_mut() = Some(Fault::Tensor(name));
                    return Err(e);
                }
            }
        }
        Ok((metadata, entries))
    }
}

/// `__metadata__`: keys to strings (safetensors' rule); `null` counts as absent.
struct MetadataVisitor<'a> {
    fault: &'a RefCell<Option<Fault>>,
}

impl<'de> DeserializeSeed<'de> for MetadataVisitor<'_> {
    type Value = Option<BTreeMap<String, String>>;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        let fault = self.fault;
        d.deserialize_any(self).inspect_err(|_| {
            fault.borrow_mut().get_or_insert(Fault::Metadata { key: "__metadata__".into(), repeated: false });
        })
    }
}

impl<'de> Visitor<'de> for MetadataVisitor<'_> {
    type Value = Option<BTreeMap<String, String>>;
    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("an object of strings")
    }
    fn visit_unit<E>(self) -> Result<Self::Value, E> {
        Ok(None)
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
        let mut out = BTreeMap::new();
        while let Some(key) = map.next_key::<String>()? {
            if out.contains_key(&key) {
                *self.fault.borrow_mut() = Some(Fault::Metadata { key, repeated: true });
                return Err(de::Error::custom("repeated key"));
            }
            match map.next_value::<String>() {
                Ok(value) => out.insert(key, value),
                Err(e) => {
                    *self.fault.borrow_mut() = Some(Fault::Metadata { key, repeated: false });
                    return Err(e);
                }
            };
        }
        Ok(Some(out))
    }
}

/// `text` cut to 80 characters (with `...` when cut), for quoting a file's values.
pub(crate) fn clip(text: &str) -> String {
    match text.char_indices().nth(80) {
        Some((cut, _)) => format!("{}...", &text[..cut]),
        None => text.to_string(),
    }
}

/// Checks that the tensors tile a data section of `len` bytes exactly; leaves them in
/// name order.
fn tile(tensors: &mut [Entry], len: usize) -> Result<(), WeightsErrorKind> {
    tensors.sort_unstable_by(|a, b| a.offsets.cmp(&b.offsets).then_with(|| a.name.cmp(&b.name)));
    let mut end_so_far = 0;
    let mut previous: Option<&str> = None;
    for Entry { name, dtype, shape, offsets } in tensors.iter() {
        let (begin, end) = *offsets;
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
        let bytes = shape
            .iter()
            .try_fold(1usize, |n, d| n.checked_mul(*d))
            .and_then(|n| n.checked_mul(dtype.bitsize()))
            .filter(|bits| bits % 8 == 0)
            .map(|bits| bits / 8);
        let Some(bytes) = bytes else {
            return Err(format(format!(
                "tensor `{name}`: shape {shape:?} of {dtype:?} is not a whole number of addressable bytes"
            )));
        };
        if end - begin != bytes {
            return Err(format(format!(
                "tensor `{name}` is {dtype:?} {shape:?} ({bytes} bytes), but its data_offsets [{begin}, {end}] span {} bytes",
                end - begin
            )));
        }
        if end > len {
            return Err(format(format!(
                "tensor `{name}` ends at data byte {end}, past the end of the file's {len} bytes of tensor data"
            )));
        }
        end_so_far = end;
        previous = Some(name);
    }
    if end_so_far != len {
        return Err(format(format!(
            "{} bytes follow the last tensor's data (at data byte {end_so_far}); no tensor covers them",
            len - end_so_far
        )));
    }
    tensors.sort_unstable_by(|a, b| a.name.cmp(&b.name));
    Ok(())
}

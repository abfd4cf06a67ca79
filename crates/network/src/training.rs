//! The optional `training` metadata entry (MODEL.md §6): a JSON object saying how the
//! weights were made. The engine reads `size` (the processing size they were trained at,
//! the default `--size` when they are loaded) and `views` (views per training sample);
//! every other key is for people and is kept as it is.

use crate::json::{self, JsonError};
use crate::weights::WeightsErrorKind;
use crate::MAX_JSON_BYTES;
use serde_json::{Map, Value};

/// The metadata key.
pub const TRAINING_KEY: &str = "training";

/// Height and width of a processing size must be multiples of this (MODEL.md §0).
const SIZE_MULTIPLE: u32 = 28;

#[derive(Debug, Clone, PartialEq)]
pub struct Training {
    /// `size` as (height, width), when given.
    pub size: Option<(u32, u32)>,
    /// `views`, when given.
    pub views: Option<u32>,
    /// The whole object, unknown keys included.
    pub entry: Map<String, Value>,
}

fn refuse(message: impl Into<String>) -> WeightsErrorKind {
    WeightsErrorKind::Metadata { key: TRAINING_KEY.into(), message: message.into() }
}

/// "HxW" with both sides positive multiples of 28.
fn parse_size(value: &Value) -> Result<(u32, u32), WeightsErrorKind> {
    let bad = |why: &str| refuse(format!("`size` {value}: {why}"));
    let text = value.as_str().ok_or_else(|| bad("expected a string \"HxW\", e.g. \"112x168\""))?;
    let (h, w) = text.split_once('x').ok_or_else(|| bad("expected \"HxW\", e.g. \"112x168\""))?;
    let side = |s: &str| s.parse::<u32>().ok().filter(|v| *v > 0 && v.is_multiple_of(SIZE_MULTIPLE));
    match (side(h), side(w)) {
        (Some(h), Some(w)) => Ok((h, w)),
        _ => Err(bad(&format!("height and width must be positive multiples of {SIZE_MULTIPLE}"))),
    }
}

fn parse_views(value: &Value) -> Result<u32, WeightsErrorKind> {
    value
        .as_u64()
        .and_then(|v| u32::try_from(v).ok())
        .filter(|v| *v >= 2)
        .ok_or_else(|| refuse(format!("`views` {value}: expected a whole number of views, at least 2")))
}

impl Training {
    /// Parses and checks the entry's text; refusals name the `training` key and, inside
    /// it, the key at fault.
    pub(crate) fn from_json(text: &str) -> Result<Training, WeightsErrorKind> {
        if text.len() > MAX_JSON_BYTES {
            return Err(refuse(format!("{} bytes, above the {MAX_JSON_BYTES}-byte limit", text.len())));
        }
        let value = json::parse(text).map_err(|e| match e {
            JsonError::Syntax(m) => refuse(format!("not valid JSON: {m}")),
            JsonError::Repeated { key, line, column } => {
                refuse(format!("key `{key}` is listed twice (line {line}, column {column})"))
            }
        })?;
        let Value::Object(entry) = value else {
            return Err(refuse(format!("expected a JSON object, found {}", crate::header::clip(text))));
        };
        let size = entry.get("size").map(parse_size).transpose()?;
        let views = entry.get("views").map(parse_views).transpose()?;
        Ok(Training { size, views, entry })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn size_and_views_are_read_and_other_keys_kept() {
        let t = Training::from_json(r#"{"size":"112x168","views":4,"data":{"seed":3},"steps":10}"#).unwrap();
        assert_eq!((t.size, t.views), (Some((112, 168)), Some(4)));
        assert_eq!(t.entry["data"]["seed"], 3);
        let t = Training::from_json("{}").unwrap();
        assert_eq!((t.size, t.views), (None, None));
    }

    #[test]
    fn bad_entries_are_refused_naming_the_key() {
        for (text, says) in [
            ("[1]", "JSON object"),
            ("{\"size\":", "not valid JSON"),
            (r#"{"size":"112x168","size":"56x84"}"#, "`size` is listed twice"),
            (r#"{"size":"100x168"}"#, "multiples of 28"),
            (r#"{"size":"112"}"#, "HxW"),
            (r#"{"size":[112,168]}"#, "a string"),
            (r#"{"size":"0x28"}"#, "positive"),
            (r#"{"views":1}"#, "at least 2"),
            (r#"{"views":"4"}"#, "`views`"),
            (r#"{"views":4.5}"#, "whole number"),
        ] {
            let e = Training::from_json(text).unwrap_err();
            let WeightsErrorKind::Metadata { key, message } = &e else { panic!("{text}: {e:?}") };
            assert_eq!(key, TRAINING_KEY, "{text}");
            assert!(message.contains(says), "{text}: {message}");
        }
    }
}

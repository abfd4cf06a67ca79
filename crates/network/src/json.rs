//! JSON parsing that refuses a key repeated within one object. serde_json, like most
//! parsers, silently keeps the last of two equal keys, so `{"dim": 64, "dim": 768}` would
//! mean one thing here and possibly the other to another reader; a weights file must mean
//! one thing to every reader. (The safetensors header has its own typed parse with the
//! same rule, in `header.rs`.)

use serde::de::{self, DeserializeSeed, MapAccess, SeqAccess, Visitor};
use serde_json::{Map, Value};
use std::cell::RefCell;

/// Why a text was refused.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum JsonError {
    /// Not JSON (serde_json's message, with line and column).
    Syntax(String),
    /// `key` appears twice in one object.
    Repeated { key: String, line: usize, column: usize },
}

/// Parses `text` as one JSON value, refusing repeated keys at any depth. Nesting is
/// bounded by serde_json's recursion limit, so hostile input cannot exhaust the stack.
pub(crate) fn parse(text: &str) -> Result<Value, JsonError> {
    let repeated = RefCell::new(None);
    let mut de = serde_json::Deserializer::from_str(text);
    let parsed = Strict { repeated: &repeated }.deserialize(&mut de).and_then(|v| {
        de.end()?;
        Ok(v)
    });
    parsed.map_err(|e| match repeated.into_inner() {
        Some(key) => JsonError::Repeated { key, line: e.line(), column: e.column() },
        None => JsonError::Syntax(e.to_string()),
    })
}

/// Builds a [`Value`] like serde_json's own, but stops at the first repeated key and
/// records it in `repeated` (a serde error can only carry text).
struct Strict<'a> {
    repeated: &'a RefCell<Option<String>>,
}

impl<'de> DeserializeSeed<'de> for Strict<'_> {
    type Value = Value;
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<Value, D::Error> {
        d.deserialize_any(self)
    }
}

impl<'de> Visitor<'de> for Strict<'_> {
    type Value = Value;

    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("any JSON value")
    }
    fn visit_bool<E>(self, v: bool) -> Result<Value, E> {
        Ok(Value::Bool(v))
    }
    fn visit_i64<E>(self, v: i64) -> Result<Value, E> {
        Ok(Value::from(v))
    }
    fn visit_u64<E>(self, v: u64) -> Result<Value, E> {
        Ok(Value::from(v))
    }
    fn visit_f64<E>(self, v: f64) -> Result<Value, E> {
        Ok(Value::from(v))
    }
    fn visit_str<E>(self, v: &str) -> Result<Value, E> {
        Ok(Value::String(v.to_string()))
    }
    fn visit_string<E>(self, v: String) -> Result<Value, E> {
        Ok(Value::String(v))
    }
    fn visit_unit<E>(self) -> Result<Value, E> {
        Ok(Value::Null)
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Value, A::Error> {
        let mut out = Vec::new();
        while let Some(v) = seq.next_element_seed(Strict { repeated: self.repeated })? {
            out.push(v);
        }
        Ok(Value::Array(out))
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Value, A::Error> {
        let mut out = Map::new();
        while let Some(key) = map.next_key::<String>()? {
            if out.contains_key(&key) {
                *self.repeated.borrow_mut() = Some(key);
                return Err(de::Error::custom("repeated key"));
            }
            let value = map.next_value_seed(Strict { repeated: self.repeated })?;
            out.insert(key, value);
        }
        Ok(Value::Object(out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn repeated_keys_are_refused_at_every_depth_with_their_place() {
        assert_eq!(parse(r#"{"a": [1, {"b": null}], "c": "x"}"#).unwrap()["a"][1]["b"], Value::Null);
        let repeated = |text: &str| match parse(text) {
            Err(JsonError::Repeated { key, line, .. }) => (key, line),
            other => panic!("{text}: {other:?}"),
        };
        assert_eq!(repeated(r#"{"a": 1, "a": 2}"#), ("a".into(), 1));
        assert_eq!(repeated("{\"t\": {\"x\": 1,\n \"x\": 1}}"), ("x".into(), 2));
        assert_eq!(repeated(r#"{"t": [{"x": 1, "x": 1}]}"#), ("x".into(), 1));
        assert!(matches!(parse("{\"a\": 1} x"), Err(JsonError::Syntax(_))));
        assert!(matches!(parse(&"[".repeat(100_000)), Err(JsonError::Syntax(m)) if m.contains("recursion")));
    }
}

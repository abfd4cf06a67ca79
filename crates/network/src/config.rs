//! The model configuration stored in the weights file's metadata (MODEL.md §6).

use crate::json::{self, JsonError};
use serde::Serialize;
use serde_json::{Map, Value};

/// The hyper-parameters of an S2S-MVS network: exactly the keys of the `config` JSON
/// object in a weights file's `__metadata__`, in the order MODEL.md §6 lists them.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Config {
    /// Token width `C`.
    pub dim: usize,
    /// Attention heads (encoder and trunk); `head_dim = dim / heads`.
    pub heads: usize,
    /// Number of encoder (ViT) blocks.
    pub encoder_depth: usize,
    /// MLP hidden width = `mlp_ratio · dim` (encoder and trunk).
    pub mlp_ratio: usize,
    /// Patch side in pixels (encoder, ray embedding).
    pub patch: usize,
    /// Side `P` of the encoder's learned position-embedding grid.
    pub pos_grid: usize,
    /// Depth hypotheses `T` of the cost volume.
    pub hypotheses: usize,
    /// Trunk steps `K`.
    pub steps: usize,
    /// The four trunk steps (1-based) whose outputs feed the head.
    pub head_steps: [usize; 4],
    /// DPT feature width.
    pub head_features: usize,
    /// DPT per-level channels after the projections.
    pub head_channels: [usize; 4],
}

/// The keys of the `config` object, in MODEL.md §6 order.
pub const CONFIG_KEYS: [&str; 11] = [
    "dim",
    "heads",
    "encoder_depth",
    "mlp_ratio",
    "patch",
    "pos_grid",
    "hypotheses",
    "steps",
    "head_steps",
    "head_features",
    "head_channels",
];

/// A configuration that cannot be used; `key` is the config key at fault.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConfigError {
    pub key: String,
    pub message: String,
}

impl std::fmt::Display for ConfigError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "config key `{}`: {}", self.key, self.message)
    }
}

impl std::error::Error for ConfigError {}

/// The only patch side MODEL.md allows (see [`Config::validate`]).
pub const PATCH: usize = 14;

// Far above any real model (base: width 768, depth 12), these bound the tensor list a
// config implies and keep its shape arithmetic (products of two values times small
// constants) from overflowing, whatever a hostile file's config says.
/// The largest width-like value (`dim`, `heads`, `mlp_ratio`, `pos_grid`, `hypotheses`,
/// `head_features`, `head_channels` entries).
pub const MAX_WIDTH: usize = 1 << 16;
/// The largest `encoder_depth` and `steps`.
pub const MAX_DEPTH: usize = 1024;
/// The longest `config` text parsed: eleven small integers need well under 1 KiB, and a
/// hostile metadata string (up to the header's 100 MB) would otherwise be parsed into a
/// JSON tree many times its size.
pub const MAX_JSON_BYTES: usize = 64 * 1024;

fn err(key: &str, message: impl Into<String>) -> ConfigError {
    ConfigError { key: key.to_string(), message: message.into() }
}

/// A non-negative integer; `4.0` (as Python's `json.dumps` writes floats) counts as 4.
fn integer(key: &str, v: &Value) -> Result<usize, ConfigError> {
    if let Some(u) = v.as_u64() {
        return Ok(u as usize);
    }
    match v.as_f64() {
        Some(f) if f >= 0.0 && f.fract() == 0.0 && f < 1e15 => Ok(f as usize),
        _ => Err(err(key, format!("expected a non-negative integer, found {v}"))),
    }
}

fn four(key: &str, v: &Value) -> Result<[usize; 4], ConfigError> {
    let Some(a) = v.as_array() else {
        return Err(err(key, format!("expected an array of 4 integers, found {v}")));
    };
    if a.len() != 4 {
        return Err(err(key, format!("expected exactly 4 entries, found {}", a.len())));
    }
    let mut out = [0; 4];
    for (o, x) in out.iter_mut().zip(a) {
        *o = integer(key, x)?;
    }
    Ok(out)
}

impl Config {
    /// S2S-MVS-Base (MODEL.md §5).
    pub fn base() -> Config {
        Config {
            dim: 768,
            heads: 12,
            encoder_depth: 12,
            mlp_ratio: 4,
            patch: PATCH,
            pos_grid: 37,
            hypotheses: 128,
            steps: 5,
            head_steps: [2, 3, 4, 5],
            head_features: 128,
            head_channels: [96, 192, 384, 768],
        }
    }

    /// The test-sized model of MODEL.md §6.
    pub fn tiny() -> Config {
        Config {
            dim: 64,
            heads: 2,
            encoder_depth: 2,
            mlp_ratio: 4,
            patch: PATCH,
            pos_grid: 4,
            hypotheses: 16,
            steps: 2,
            head_steps: [1, 1, 2, 2],
            head_features: 16,
            head_channels: [8, 16, 32, 64],
        }
    }

    /// Per-head width `dim / heads`.
    pub fn head_dim(&self) -> usize {
        self.dim / self.heads
    }

    /// MLP hidden width `mlp_ratio · dim`.
    pub fn mlp_hidden(&self) -> usize {
        self.mlp_ratio * self.dim
    }

    /// Parses the `config` JSON string of the metadata: exactly the §6 keys, then
    /// [`Config::validate`].
    pub fn from_json(text: &str) -> Result<Config, ConfigError> {
        if text.len() > MAX_JSON_BYTES {
            return Err(err(
                "config",
                format!("{} bytes of JSON, above the {MAX_JSON_BYTES}-byte limit", text.len()),
            ));
        }
        let value = json::parse(text).map_err(|e| match e {
            JsonError::Syntax(m) => err("config", format!("not valid JSON: {m}")),
            JsonError::Repeated { key, .. } => {
                err(&key, "listed twice; readers would disagree on which one counts")
            }
        })?;
        let Some(object) = value.as_object() else {
            return Err(err("config", "expected a JSON object"));
        };
        Config::from_object(object)
    }

    fn from_object(object: &Map<String, Value>) -> Result<Config, ConfigError> {
        if let Some(unknown) = object.keys().find(|k| !CONFIG_KEYS.contains(&k.as_str())) {
            return Err(err(unknown, "unknown key"));
        }
        let get = |key: &str| object.get(key).ok_or_else(|| err(key, "missing"));
        let int = |key: &str| get(key).and_then(|v| integer(key, v));
        let config = Config {
            dim: int("dim")?,
            heads: int("heads")?,
            encoder_depth: int("encoder_depth")?,
            mlp_ratio: int("mlp_ratio")?,
            patch: int("patch")?,
            pos_grid: int("pos_grid")?,
            hypotheses: int("hypotheses")?,
            steps: int("steps")?,
            head_steps: four("head_steps", get("head_steps")?)?,
            head_features: int("head_features")?,
            head_channels: four("head_channels", get("head_channels")?)?,
        };
        config.validate()?;
        Ok(config)
    }

    /// The `config` JSON string written into a weights file.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a config always serialises")
    }

    /// Refuses values the network cannot be built with, naming the key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let positive = [
            ("dim", self.dim),
            ("heads", self.heads),
            ("encoder_depth", self.encoder_depth),
            ("mlp_ratio", self.mlp_ratio),
            ("patch", self.patch),
            ("pos_grid", self.pos_grid),
            ("steps", self.steps),
            ("head_features", self.head_features),
        ];
        for (key, v) in positive {
            if v == 0 {
                return Err(err(key, "must be at least 1"));
            }
        }
        let bounded = [
            ("dim", self.dim, MAX_WIDTH),
            ("heads", self.heads, MAX_WIDTH),
            ("encoder_depth", self.encoder_depth, MAX_DEPTH),
            ("mlp_ratio", self.mlp_ratio, MAX_WIDTH),
            ("pos_grid", self.pos_grid, MAX_WIDTH),
            ("hypotheses", self.hypotheses, MAX_WIDTH),
            ("steps", self.steps, MAX_DEPTH),
            ("head_features", self.head_features, MAX_WIDTH),
        ]
        .into_iter()
        .chain(self.head_channels.iter().map(|c| ("head_channels", *c, MAX_WIDTH)));
        for (key, v, max) in bounded {
            if v > max {
                return Err(err(key, format!("{v} is above this loader's limit of {max}")));
            }
        }
        // MODEL.md ambiguity: §6 lets the config carry `patch`, but §0 fixes processing
        // sizes to multiples of 28 because the patch is 14 (and the features stride 4),
        // and §3 sizes the network's cost grid 2H/14. Another patch would need sizes the
        // tool never picks, so it is refused here rather than at the first forward.
        if self.patch != PATCH {
            return Err(err(
                "patch",
                format!(
                    "must be {PATCH}, found {}: MODEL.md fixes processing sizes to multiples of \
                     28 = 2·{PATCH}",
                    self.patch
                ),
            ));
        }
        // MODEL.md ambiguity: §1 spaces hypotheses by j/(T−1), so T ≥ 2 is required; and
        // `mlp_ratio` is read as an integer (4 or 4.0) since the hidden width must be one.
        if self.hypotheses < 2 {
            return Err(err("hypotheses", format!("must be at least 2, found {}", self.hypotheses)));
        }
        if !self.dim.is_multiple_of(self.heads) {
            return Err(err("heads", format!("dim {} is not divisible by heads {}", self.dim, self.heads)));
        }
        // "head_dim even and head_dim / 2 even" (2D RoPE rotates pairs within each half).
        let hd = self.head_dim();
        if !hd.is_multiple_of(4) {
            return Err(err(
                "heads",
                format!(
                    "head_dim = dim / heads = {hd}: 2D RoPE needs head_dim even and head_dim / 2 even \
                     (a multiple of 4)"
                ),
            ));
        }
        if let Some(s) = self.head_steps.iter().find(|s| **s == 0 || **s > self.steps) {
            return Err(err(
                "head_steps",
                format!("entry {s} is not a trunk step in 1..={} (steps)", self.steps),
            ));
        }
        if self.head_channels.contains(&0) {
            return Err(err("head_channels", "every entry must be at least 1"));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base_and_tiny_round_trip_through_json_with_the_spec_keys_in_order() {
        let base = Config::base();
        let json = base.to_json();
        assert_eq!(
            json,
            r#"{"dim":768,"heads":12,"encoder_depth":12,"mlp_ratio":4,"patch":14,"pos_grid":37,"hypotheses":128,"steps":5,"head_steps":[2,3,4,5],"head_features":128,"head_channels":[96,192,384,768]}"#
        );
        assert_eq!(Config::from_json(&json).unwrap(), base);
        assert_eq!(Config::from_json(&Config::tiny().to_json()).unwrap(), Config::tiny());
        // Python floats for integers are accepted.
        let floats = json.replace("\"mlp_ratio\":4", "\"mlp_ratio\":4.0");
        assert_eq!(Config::from_json(&floats).unwrap(), base);
    }

    fn key_of(json: &str) -> String {
        Config::from_json(json).unwrap_err().key
    }

    #[test]
    fn unknown_missing_and_inconsistent_keys_are_refused_by_name() {
        let json = Config::tiny().to_json();
        assert_eq!(key_of(&json.replace("\"steps\":2", "\"steps\":2,\"depth\":3")), "depth");
        assert_eq!(key_of(&json.replace("\"pos_grid\":4,", "")), "pos_grid");
        assert_eq!(key_of(&json.replace("\"heads\":2", "\"heads\":3")), "heads");
        // dim 64 / heads 8 = 8: fine; heads 32 gives head_dim 2, not a multiple of 4.
        assert!(Config::from_json(&json.replace("\"heads\":2", "\"heads\":8")).is_ok());
        assert_eq!(key_of(&json.replace("\"heads\":2", "\"heads\":32")), "heads");
        assert_eq!(key_of(&json.replace("[1,1,2,2]", "[1,1,2,3]")), "head_steps");
        assert_eq!(key_of(&json.replace("[1,1,2,2]", "[0,1,2,2]")), "head_steps");
        assert_eq!(key_of(&json.replace("[1,1,2,2]", "[1,2,2]")), "head_steps");
        assert_eq!(key_of(&json.replace("[8,16,32,64]", "[8,16,32]")), "head_channels");
        assert_eq!(key_of(&json.replace("\"dim\":64", "\"dim\":-64")), "dim");
        assert_eq!(key_of(&json.replace("\"hypotheses\":16", "\"hypotheses\":1")), "hypotheses");
        assert_eq!(key_of("[1]"), "config");
        let e = Config::from_json(&json.replace("\"heads\":2", "\"heads\":3")).unwrap_err();
        assert!(e.to_string().contains("`heads`"), "{e}");
    }
}

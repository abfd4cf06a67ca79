//! The size every view is reconstructed at.
//!
//! MODEL.md §0 requires multiples of 28. The default keeps the first image's aspect
//! ratio at about the area of 476 x 644 (the spec's size for 4:3 photos), so a portrait
//! photo stays portrait (644 x 476), and never enlarges: a small image is processed at
//! (about) its own size, since upsampling adds pixels but no detail to match.

use super::ToolError;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Height and width must be multiples of this (patch 14, stride-4 features).
pub const MULTIPLE: u32 = 28;
/// The default's target: 476 x 644 pixels (H x W).
const TARGET_AREA: f64 = 476.0 * 644.0;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ProcessingSize {
    pub height: u32,
    pub width: u32,
}

impl ProcessingSize {
    /// The default for images of `width x height`: the nearest multiples of 28 to the
    /// aspect-preserving size of the target area, capped at the image's own size
    /// (rounded down to a multiple of 28, at least 28).
    pub fn default_for(width: u32, height: u32) -> ProcessingSize {
        let scale = (TARGET_AREA / (width as f64 * height as f64)).sqrt().min(1.0);
        let side = |native: u32| {
            let nearest = ((native as f64 * scale / MULTIPLE as f64).round() as u32).max(1) * MULTIPLE;
            if nearest <= native {
                nearest
            } else {
                (native / MULTIPLE).max(1) * MULTIPLE
            }
        };
        ProcessingSize { height: side(height), width: side(width) }
    }
}

impl fmt::Display for ProcessingSize {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}x{}", self.height, self.width)
    }
}

impl FromStr for ProcessingSize {
    type Err = ToolError;

    /// `HxW` (or `HXW`), both positive multiples of 28; errors name the value and suggest
    /// the nearest valid size.
    fn from_str(text: &str) -> Result<Self, ToolError> {
        let bad = |reason: String| ToolError::Usage(format!("--size {text}: {reason}"));
        let (h, w) =
            text.split_once(['x', 'X']).ok_or_else(|| bad("expected HEIGHTxWIDTH, e.g. 476x644".into()))?;
        let side = |s: &str, what: &str| -> Result<u32, ToolError> {
            let v: u32 =
                s.trim().parse().map_err(|_| bad(format!("the {what} {s:?} is not a whole number")))?;
            if v == 0 || !v.is_multiple_of(MULTIPLE) {
                let nearest = ((v as f64 / MULTIPLE as f64).round() as u32).max(1) * MULTIPLE;
                return Err(bad(format!(
                    "the {what} {v} is not a positive multiple of {MULTIPLE} (nearest: {nearest})"
                )));
            }
            Ok(v)
        };
        Ok(ProcessingSize { height: side(h, "height")?, width: side(w, "width")? })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_keeps_aspect_and_orientation() {
        // 4:3 landscape at the spec's size, and the monstree photos (754x1006 portrait).
        assert_eq!(ProcessingSize::default_for(644, 476), ProcessingSize { height: 476, width: 644 });
        assert_eq!(ProcessingSize::default_for(1006, 754), ProcessingSize { height: 476, width: 644 });
        assert_eq!(ProcessingSize::default_for(754, 1006), ProcessingSize { height: 644, width: 476 });
        assert_eq!(ProcessingSize::default_for(4032, 3024), ProcessingSize { height: 476, width: 644 });
        // 16:9 keeps its aspect (1.73, each side rounded to 28 on its own), not 4:3's.
        assert_eq!(ProcessingSize::default_for(1920, 1080), ProcessingSize { height: 420, width: 728 });
    }

    #[test]
    fn default_never_enlarges() {
        assert_eq!(ProcessingSize::default_for(168, 112), ProcessingSize { height: 112, width: 168 });
        assert_eq!(ProcessingSize::default_for(170, 120), ProcessingSize { height: 112, width: 168 });
        assert_eq!(ProcessingSize::default_for(20, 10), ProcessingSize { height: 28, width: 28 });
    }

    #[test]
    fn parsing_wants_multiples_of_28() {
        assert_eq!("476x644".parse::<ProcessingSize>().unwrap(), ProcessingSize { height: 476, width: 644 });
        assert_eq!("112X168".parse::<ProcessingSize>().unwrap(), ProcessingSize { height: 112, width: 168 });
        for (bad, says) in [
            ("480x640", "nearest: 476"),
            ("476", "HEIGHTxWIDTH"),
            ("0x28", "positive multiple"),
            ("abcx28", "not a whole number"),
            ("28x", "not a whole number"),
        ] {
            let e = bad.parse::<ProcessingSize>().unwrap_err().to_string();
            assert!(e.contains("--size") && e.contains(says), "{bad}: {e}");
        }
    }
}

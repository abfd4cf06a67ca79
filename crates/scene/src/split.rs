//! The tune / held-out split of generated scenes, defined here and nowhere else.
//!
//! A scene is a pure function of its [`SceneSpec`], and its seed decides its split:
//! seeds from [`HELD_OUT_FIRST_SEED`] on are held out, every seed below it is for
//! tuning and training. Defaults are tuned, and networks trained, on tune seeds only;
//! held-out seeds are rendered to report results, never to choose anything
//! (`cargo xtask training-scenes` refuses them). The evaluation suite
//! ([`suite`]) takes the first seeds of each split, the same families in both.

use crate::{Family, SceneSpec};
use std::fmt;
use std::ops::Range;

/// The first held-out seed. Held-out seeds are `HELD_OUT_FIRST_SEED..`; tune seeds
/// `0..HELD_OUT_FIRST_SEED`.
pub const HELD_OUT_FIRST_SEED: u64 = 1_000_000_000;

/// First seed of the tune split's suite scenes: clear of the seeds the tests and the
/// demo use (below 100).
const TUNE_SUITE_FIRST_SEED: u64 = 1000;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Split {
    Tune,
    HeldOut,
}

impl Split {
    /// The split seed `seed` belongs to.
    pub fn of(seed: u64) -> Split {
        if seed >= HELD_OUT_FIRST_SEED {
            Split::HeldOut
        } else {
            Split::Tune
        }
    }

    /// Its name on command lines and in files: `tune` or `heldout`.
    pub fn name(self) -> &'static str {
        match self {
            Split::Tune => "tune",
            Split::HeldOut => "heldout",
        }
    }

    pub fn from_name(name: &str) -> Option<Split> {
        [Split::Tune, Split::HeldOut].into_iter().find(|s| s.name() == name)
    }
}

impl fmt::Display for Split {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Why a range of seeds may not be used for tuning or training.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HeldOutSeeds {
    pub seeds: Range<u64>,
}

impl fmt::Display for HeldOutSeeds {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "seeds {}..{} reach the held-out split (seeds from {HELD_OUT_FIRST_SEED} on), which is never \
             used for tuning or training: the first seed plus the count must be at most {HELD_OUT_FIRST_SEED}",
            self.seeds.start, self.seeds.end
        )
    }
}

impl std::error::Error for HeldOutSeeds {}

/// `count` seeds from `first`, all of them tune seeds, or the error that says why not
/// (a range that wraps past `u64::MAX` reaches the held-out split too).
pub fn tune_seeds(first: u64, count: u64) -> Result<Range<u64>, HeldOutSeeds> {
    match first.checked_add(count) {
        Some(end) if end <= HELD_OUT_FIRST_SEED => Ok(first..end),
        end => Err(HeldOutSeeds { seeds: first..end.unwrap_or(u64::MAX) }),
    }
}

/// The evaluation suite of `split`: `per_family` scenes of every generated family,
/// family by family in [`Family::GENERATED`]'s order, each with its own seed of the split.
pub fn suite(split: Split, per_family: usize, views: usize, width: u32, height: u32) -> Vec<SceneSpec> {
    let first = match split {
        Split::Tune => TUNE_SUITE_FIRST_SEED,
        Split::HeldOut => HELD_OUT_FIRST_SEED,
    };
    Family::GENERATED
        .iter()
        .flat_map(|&family| (0..per_family).map(move |j| (family, j)))
        .enumerate()
        .map(|(i, (family, _))| SceneSpec { family, views, width, height, seed: first + i as u64 })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_splits_are_disjoint_and_the_suites_keep_to_their_own() {
        for split in [Split::Tune, Split::HeldOut] {
            let scenes = suite(split, 2, 8, 168, 112);
            assert_eq!(scenes.len(), 24);
            assert!(scenes.iter().all(|s| Split::of(s.seed) == split), "{split}");
            for family in Family::GENERATED {
                assert_eq!(scenes.iter().filter(|s| s.family == family).count(), 2);
            }
        }
        assert_eq!(Split::of(HELD_OUT_FIRST_SEED - 1), Split::Tune);
        assert_eq!(Split::of(HELD_OUT_FIRST_SEED), Split::HeldOut);
        assert_eq!(Split::from_name("heldout"), Some(Split::HeldOut));
    }

    #[test]
    fn tune_seeds_refuse_any_held_out_seed() {
        assert_eq!(tune_seeds(0, 10), Ok(0..10));
        assert_eq!(
            tune_seeds(HELD_OUT_FIRST_SEED - 10, 10),
            Ok(HELD_OUT_FIRST_SEED - 10..HELD_OUT_FIRST_SEED)
        );
        let err = tune_seeds(HELD_OUT_FIRST_SEED - 10, 11).unwrap_err();
        assert!(err.to_string().contains("held-out"), "{err}");
        assert!(tune_seeds(HELD_OUT_FIRST_SEED, 1).is_err());
        assert!(tune_seeds(u64::MAX, 2).is_err());
    }
}

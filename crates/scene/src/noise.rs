//! Integer hashing and lattice value noise: the only source of randomness in the crate,
//! so that a scene is a pure function of its seed on every platform and thread count.

use glam::{DMat3, DVec3};

/// murmur3's 32-bit finaliser: every input bit flips about half the output bits, so
/// neighbouring lattice cells and consecutive stream indices look unrelated.
pub(crate) fn mix(mut h: u32) -> u32 {
    h ^= h >> 16;
    h = h.wrapping_mul(0x85eb_ca6b);
    h ^= h >> 13;
    h = h.wrapping_mul(0xc2b2_ae35);
    h ^ (h >> 16)
}

/// Folds a 64-bit seed into the 32-bit key the hashes take, keeping both halves.
pub(crate) fn seed_key(seed: u64) -> u32 {
    mix(seed as u32 ^ mix((seed >> 32) as u32 ^ 0x5bd1_e995))
}

/// Key of an independent sub-stream, so that e.g. textures do not change when the
/// number of values drawn for object placement does.
pub(crate) fn derive(key: u32, index: u32) -> u32 {
    mix(key ^ mix(index.wrapping_add(0x9e37_79b9)))
}

/// Uniform in [0, 1) from the top 24 bits (exact in f64).
pub(crate) fn unit(h: u32) -> f64 {
    (h >> 8) as f64 / (1u32 << 24) as f64
}

/// A counter-based stream of uniform numbers.
pub(crate) struct Stream {
    key: u32,
    counter: u32,
}

impl Stream {
    pub(crate) fn new(key: u32) -> Self {
        Stream { key, counter: 0 }
    }

    pub(crate) fn next_u32(&mut self) -> u32 {
        self.counter += 1;
        derive(self.key, self.counter)
    }

    pub(crate) fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * unit(self.next_u32())
    }
}

pub(crate) fn lattice(key: u32, x: i32, y: i32, z: i32) -> u32 {
    mix(key
        ^ (x as u32).wrapping_mul(0x8da6_b343)
        ^ (y as u32).wrapping_mul(0xd816_3841)
        ^ (z as u32).wrapping_mul(0xcb1a_b31f))
}

/// Three channels in [-1, 1) from the 10-bit fields of one hash, so colour noise costs
/// no more lattice lookups than grey noise.
fn channels(h: u32) -> DVec3 {
    DVec3::new((h & 1023) as f64, ((h >> 10) & 1023) as f64, ((h >> 20) & 1023) as f64) / 512.0 - 1.0
}

/// `floor` as an integer. `f64::floor` is a libm call on baseline x86-64, and noise
/// takes three per octave per sample; scene coordinates are far inside `i32` range.
pub(crate) fn floor_i32(v: f64) -> i32 {
    let truncated = v as i32;
    truncated - (v < truncated as f64) as i32
}

/// Trilinear value noise with a quintic fade (C2, so shading shows no lattice creases).
fn value_noise(key: u32, p: DVec3) -> DVec3 {
    let (x, y, z) = (floor_i32(p.x), floor_i32(p.y), floor_i32(p.z));
    let f = p - DVec3::new(x as f64, y as f64, z as f64);
    let w = f * f * f * (f * (f * 6.0 - 15.0) + 10.0);
    let at = |dx, dy, dz| channels(lattice(key, x + dx, y + dy, z + dz));
    let lerp = |a: DVec3, b: DVec3, t: f64| a + (b - a) * t;
    let y0 = lerp(lerp(at(0, 0, 0), at(1, 0, 0), w.x), lerp(at(0, 1, 0), at(1, 1, 0), w.x), w.y);
    let y1 = lerp(lerp(at(0, 0, 1), at(1, 0, 1), w.x), lerp(at(0, 1, 1), at(1, 1, 1), w.x), w.y);
    lerp(y0, y1, w.z)
}

/// An orthonormal matrix with no axis-aligned rows: rotating between octaves keeps the
/// lattice axes of successive octaves apart, which would otherwise line up with the
/// axis-aligned walls and boxes as visible square blocks.
const OCTAVE_ROTATION: DMat3 =
    DMat3::from_cols_array(&[0.00, 0.80, 0.60, -0.80, 0.36, -0.48, -0.60, -0.48, 0.64]);

/// Fractal sum of `octaves` value-noise layers whose lattice spacing starts at `spacing`
/// and halves each octave while the amplitude falls by `gain`. Normalised by the root
/// sum of squared amplitudes, so the spread does not depend on the octave count or gain.
pub(crate) fn fbm(key: u32, p: DVec3, spacing: f64, octaves: u32, gain: f64) -> DVec3 {
    let mut q = p / spacing;
    let (mut sum, mut amplitude, mut norm) = (DVec3::ZERO, 1.0, 0.0);
    for octave in 0..octaves {
        sum += amplitude * value_noise(derive(key, octave), q);
        norm += amplitude * amplitude;
        amplitude *= gain;
        q = OCTAVE_ROTATION * q * 2.0;
    }
    sum / f64::sqrt(norm)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn octave_rotation_is_a_rotation() {
        let m = OCTAVE_ROTATION;
        assert!((m * m.transpose() - DMat3::IDENTITY).to_cols_array().iter().all(|v| v.abs() < 1e-12));
        assert!((m.determinant() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn noise_is_continuous_and_spans_its_range() {
        let key = seed_key(7);
        let (mut lo, mut hi) = (f64::MAX, f64::MIN);
        for i in 0..4000 {
            let p = DVec3::new(i as f64 * 0.0371, i as f64 * 0.0123 - 3.0, 0.5 - i as f64 * 0.0071);
            let v = fbm(key, p, 0.5, 6, 0.7);
            let step = fbm(key, p + DVec3::splat(1e-7), 0.5, 6, 0.7);
            assert!((v - step).abs().max_element() < 1e-4, "jump at {p}");
            lo = lo.min(v.min_element());
            hi = hi.max(v.max_element());
        }
        assert!(lo < -0.4 && hi > 0.4, "range [{lo}, {hi}] too narrow");
    }
}

//! Surface appearance. Albedo is a function of the 3D surface point only and shading
//! depends only on the surface normal, so a point has the same colour in every view:
//! the photo-consistency that multi-view stereo assumes holds exactly.

use crate::noise::{fbm, floor_i32, lattice, unit, Stream};
use glam::DVec3;

/// Lattice spacing (scene units) of the coarsest noise octave. With six octaves the
/// finest is 0.0125 units: about 2 px at the default size and a typical depth of 5,
/// the coarsest about 50 px, so every patch size a matcher uses sees texture.
const NOISE_SPACING: f64 = 0.4;
const NOISE_OCTAVES: u32 = 6;
/// Slow amplitude fall-off: the fine octaves carry most of the contrast inside a small
/// matching window, so they must not be drowned by the coarse ones.
const NOISE_GAIN: f64 = 0.88;

/// Directional key light (towards the light), a weaker fill from the other side and an
/// ambient term so faces turned from both lights keep their texture contrast.
const KEY_LIGHT: DVec3 = DVec3::new(0.4226, 0.8452, 0.3273);
const FILL_LIGHT: DVec3 = DVec3::new(-0.6509, 0.3254, 0.6860);
const AMBIENT: f64 = 0.3;
const KEY: f64 = 0.65;
const FILL: f64 = 0.25;

/// What a surface's albedo pattern gives a matcher.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Texture {
    /// Colour noise at every scale from 2 to 50 px, stripes and spots: the demo's.
    Strong,
    /// Low-contrast noise at 10 px and coarser only: under 8-bit rounding and sensor
    /// noise, most 8x8 blocks hold little more than noise.
    Weak,
    /// A regular brick pattern 10-20 px a period, nearly the same in every period: the
    /// cost has a peak every period along the epipolar line.
    Repetitive,
}

/// Weak texture: the noise's spacing, octaves and gain, and its contrast.
const WEAK_SPACING: f64 = 0.6;
const WEAK_OCTAVES: u32 = 4;
const WEAK_GAIN: f64 = 0.7;
const WEAK_CONTRAST: f64 = 0.3;

pub(crate) struct Material {
    base: DVec3,
    noise_key: u32,
    spot_key: u32,
    stripe_axis: DVec3,
    stripe_frequency: f64,
    spot_cell: f64,
    texture: Texture,
    /// Brick width and height (scene units) of the repetitive pattern.
    brick: (f64, f64),
}

impl Material {
    /// A strong-texture material of colour `base` (linear RGB) whose pattern parameters
    /// come from `draw`: the demo's materials, drawn in the demo's order.
    pub(crate) fn new(base: DVec3, draw: &mut Stream) -> Self {
        Self::with_texture(base, Texture::Strong, draw)
    }

    /// A material with `texture`; the strong one draws exactly what [`Material::new`] does.
    pub(crate) fn with_texture(base: DVec3, texture: Texture, draw: &mut Stream) -> Self {
        let stripe_axis =
            DVec3::new(draw.uniform(-1.0, 1.0), draw.uniform(-1.0, 1.0), draw.uniform(-1.0, 1.0))
                .try_normalize()
                .unwrap_or(DVec3::X);
        Material {
            base: base
                * DVec3::new(draw.uniform(0.85, 1.15), draw.uniform(0.85, 1.15), draw.uniform(0.85, 1.15)),
            noise_key: draw.next_u32(),
            spot_key: draw.next_u32(),
            stripe_axis,
            stripe_frequency: draw.uniform(2.5, 5.0),
            spot_cell: draw.uniform(0.1, 0.18),
            texture,
            brick: match texture {
                Texture::Repetitive => {
                    let width = draw.uniform(0.12, 0.2);
                    (width, width * draw.uniform(0.45, 0.6))
                }
                _ => (0.0, 0.0),
            },
        }
    }

    /// Linear-RGB albedo at surface point `p` with unit normal `normal`.
    pub(crate) fn albedo(&self, p: DVec3, normal: DVec3) -> DVec3 {
        match self.texture {
            Texture::Strong => self.strong(p),
            Texture::Weak => {
                let n = fbm(self.noise_key, p, WEAK_SPACING, WEAK_OCTAVES, WEAK_GAIN);
                let tint =
                    DVec3::new(1.0 + 0.25 * WEAK_CONTRAST * n.y, 1.0, 1.0 + 0.25 * WEAK_CONTRAST * n.z);
                (self.base * tint * (1.0 + WEAK_CONTRAST * n.x)).clamp(DVec3::ZERO, DVec3::ONE)
            }
            Texture::Repetitive => self.bricks(p, normal),
        }
    }

    /// Bricks in the plane across the normal's dominant axis (a triplanar mapping), rows
    /// offset by half a brick, mortar lines dark; a faint coarse noise keeps periods from
    /// being bit-identical, as real repeated patterns are not.
    fn bricks(&self, p: DVec3, normal: DVec3) -> DVec3 {
        let a = normal.abs();
        let (u, v) = if a.y >= a.x && a.y >= a.z {
            (p.x, p.z)
        } else if a.x >= a.z {
            (p.z, p.y)
        } else {
            (p.x, p.y)
        };
        let (width, height) = self.brick;
        let row = floor_i32(v / height);
        let along = u / width + 0.5 * (row & 1) as f64;
        let (fu, fv) = (along - floor_i32(along) as f64, v / height - row as f64);
        let n = fbm(self.noise_key, p, 1.0, 2, 0.5);
        let mortar = fu < 0.08 || fv < 0.14;
        let shade = if mortar { 0.3 } else { 0.9 + 0.05 * n.x };
        (self.base * shade).clamp(DVec3::ZERO, DVec3::ONE)
    }

    /// Multi-scale colour noise, plus warped stripes and round spots for the sharp edges
    /// that smooth noise lacks.
    fn strong(&self, p: DVec3) -> DVec3 {
        let n = fbm(self.noise_key, p, NOISE_SPACING, NOISE_OCTAVES, NOISE_GAIN);
        let brightness = (0.62 + 1.1 * n.x).clamp(0.08, 1.25);
        let tint = DVec3::new(1.0 + 0.4 * n.y, 1.0 - 0.2 * (n.y + n.z), 1.0 + 0.4 * n.z);
        let mut albedo = self.base * tint * brightness;
        let phase = p.dot(self.stripe_axis) * self.stripe_frequency + 0.15 * n.x;
        if phase - (floor_i32(phase) as f64) < 0.18 {
            albedo *= 0.35;
        }
        if let Some(spot) = self.spot(p) {
            albedo = spot;
        }
        albedo.clamp(DVec3::ZERO, DVec3::ONE)
    }

    /// Colour of the spot covering `p`, if any. Each cubic cell holds at most one ball
    /// lying wholly inside it, so one cell lookup decides.
    fn spot(&self, p: DVec3) -> Option<DVec3> {
        let q = p / self.spot_cell;
        let cell = [q.x, q.y, q.z].map(floor_i32);
        let h = lattice(self.spot_key, cell[0], cell[1], cell[2]);
        if h % 8 >= 5 {
            return None;
        }
        let local = q - DVec3::new(cell[0] as f64, cell[1] as f64, cell[2] as f64);
        let centre =
            DVec3::new(unit(h.rotate_left(8)), unit(h.rotate_left(16)), unit(h.rotate_left(24))) * 0.5 + 0.25;
        let radius = 0.12 + 0.13 * unit(h.rotate_left(4));
        if local.distance_squared(centre) > radius * radius {
            return None;
        }
        Some(if h & 0x100 == 0 { DVec3::splat(0.04) } else { DVec3::ONE - 0.4 * self.base })
    }
}

/// Lambertian radiance of `albedo` on a surface with unit normal `normal`.
pub(crate) fn shade(albedo: DVec3, normal: DVec3) -> DVec3 {
    let light = AMBIENT + KEY * normal.dot(KEY_LIGHT).max(0.0) + FILL * normal.dot(FILL_LIGHT).max(0.0);
    albedo * light
}

/// sRGB encoding of a linear value, rounded to 8 bits.
pub(crate) fn srgb8(linear: DVec3) -> [u8; 3] {
    let encode = |c: f64| {
        let c = c.clamp(0.0, 1.0);
        let v = if c <= 0.003_130_8 { 12.92 * c } else { 1.055 * c.powf(1.0 / 2.4) - 0.055 };
        (v * 255.0).round() as u8
    };
    [encode(linear.x), encode(linear.y), encode(linear.z)]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lights_are_unit_vectors() {
        assert!((KEY_LIGHT.length() - 1.0).abs() < 1e-3 && (FILL_LIGHT.length() - 1.0).abs() < 1e-3);
    }
}

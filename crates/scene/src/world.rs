//! The scene's geometry and analytic ray casting.
//!
//! World frame: y is up, the ground is `y = 0`, the back wall `z = BACK_WALL_Z` and the
//! left wall `x = LEFT_WALL_X`; the cameras stand on the +z side looking towards -z.
//! The three planes are unbounded, so every ray a forward-looking camera casts that
//! misses the objects ends on a wall or the floor: ground-truth depth is dense.

use crate::material::{shade, Material};
use crate::noise::{derive, Stream};
use glam::DVec3;

pub(crate) const BACK_WALL_Z: f64 = -3.0;
pub(crate) const LEFT_WALL_X: f64 = -2.2;

/// Hits closer than this along the ray (in ray-parameter units, i.e. depth for camera
/// rays) are ignored; far below any surface spacing in the scene.
const MIN_T: f64 = 1e-9;

/// A box with half extents `half`, turned about the vertical through `centre` by the
/// yaw whose cosine and sine are `cos` and `sin`.
#[derive(Clone, Copy)]
struct Cuboid {
    centre: DVec3,
    half: DVec3,
    cos: f64,
    sin: f64,
}

impl Cuboid {
    /// World to box frame (rotation only).
    fn unyaw(&self, v: DVec3) -> DVec3 {
        DVec3::new(self.cos * v.x - self.sin * v.z, v.y, self.sin * v.x + self.cos * v.z)
    }

    fn yaw(&self, v: DVec3) -> DVec3 {
        DVec3::new(self.cos * v.x + self.sin * v.z, v.y, -self.sin * v.x + self.cos * v.z)
    }

    /// Slab test in the box frame.
    fn intersect(&self, origin: DVec3, dir: DVec3) -> Option<(f64, DVec3)> {
        let (o, d) = (self.unyaw(origin - self.centre), self.unyaw(dir));
        let (mut enter, mut leave, mut axis) = (f64::NEG_INFINITY, f64::INFINITY, 0);
        for i in 0..3 {
            if d[i] == 0.0 {
                if o[i].abs() > self.half[i] {
                    return None;
                }
                continue;
            }
            let (a, b) = ((-self.half[i] - o[i]) / d[i], (self.half[i] - o[i]) / d[i]);
            let (near, far) = if a < b { (a, b) } else { (b, a) };
            if near > enter {
                enter = near;
                axis = i;
            }
            leave = leave.min(far);
        }
        if enter > leave || enter <= MIN_T {
            return None;
        }
        let mut normal = DVec3::ZERO;
        normal[axis] = -d[axis].signum();
        Some((enter, self.yaw(normal)))
    }
}

enum Shape {
    /// Points with `normal · x = offset`; `normal` faces the cameras.
    Plane {
        normal: DVec3,
        offset: f64,
    },
    Box(Cuboid),
    Sphere {
        centre: DVec3,
        radius: f64,
    },
}

impl Shape {
    /// Nearest entry point of the ray `origin + t dir` with `t > MIN_T`, and the outward
    /// unit normal there. Rays starting inside a box or sphere are not needed (cameras
    /// stand in free space), so only entries count.
    fn intersect(&self, origin: DVec3, dir: DVec3) -> Option<(f64, DVec3)> {
        match *self {
            Shape::Plane { normal, offset } => {
                let t = (offset - normal.dot(origin)) / normal.dot(dir);
                (t > MIN_T && t.is_finite()).then_some((t, normal))
            }
            Shape::Sphere { centre, radius } => {
                let oc = origin - centre;
                let a = dir.length_squared();
                let b = oc.dot(dir);
                let disc = b * b - a * (oc.length_squared() - radius * radius);
                if disc < 0.0 {
                    return None;
                }
                let t = (-b - disc.sqrt()) / a;
                (t > MIN_T).then(|| (t, (origin + t * dir - centre) / radius))
            }
            Shape::Box(ref cuboid) => cuboid.intersect(origin, dir),
        }
    }
}

pub(crate) struct Hit {
    /// Ray parameter: the depth for rays whose camera-frame z component is 1.
    pub(crate) t: f64,
    pub(crate) normal: DVec3,
    pub(crate) object: usize,
}

struct Object {
    shape: Shape,
    material: Material,
}

pub(crate) struct World {
    objects: Vec<Object>,
}

/// A box standing on the floor: footprint centre (x, z), full size, yaw in degrees.
struct BoxSpec(f64, f64, [f64; 3], f64);

enum Support {
    /// On the floor at (x, z).
    Floor(f64, f64),
    /// Centred on top of `BOXES[i]`.
    BoxTop(usize),
}

/// A sphere: what it rests on, and its radius.
struct SphereSpec(Support, f64);

/// The furniture, before seed jitter. Sizes and positions spread depth over the whole
/// working range and give occlusion boundaries at several distances; one sphere rests
/// on the large box so that occluders also stack vertically.
const BOXES: [BoxSpec; 4] = [
    BoxSpec(-1.2, -2.2, [1.1, 0.9, 0.8], 0.0),
    BoxSpec(0.9, -1.3, [0.8, 0.7, 0.6], 35.0),
    BoxSpec(-1.85, -1.0, [0.4, 1.6, 0.5], -20.0),
    BoxSpec(0.4, 0.6, [0.7, 0.24, 0.44], 60.0),
];
const SPHERES: [SphereSpec; 5] = [
    SphereSpec(Support::Floor(-0.3, -0.7), 0.5),
    SphereSpec(Support::Floor(1.6, -2.3), 0.32),
    SphereSpec(Support::Floor(-0.9, 0.5), 0.18),
    SphereSpec(Support::Floor(1.3, 0.1), 0.22),
    SphereSpec(Support::BoxTop(0), 0.28),
];

/// Linear-RGB base colours: the walls and floor first, then the objects in order.
const PALETTE: [[f64; 3]; 12] = [
    [0.55, 0.38, 0.22],
    [0.45, 0.50, 0.62],
    [0.42, 0.56, 0.40],
    [0.72, 0.20, 0.15],
    [0.78, 0.62, 0.16],
    [0.16, 0.55, 0.56],
    [0.46, 0.26, 0.62],
    [0.85, 0.45, 0.12],
    [0.70, 0.70, 0.68],
    [0.20, 0.32, 0.72],
    [0.60, 0.75, 0.30],
    [0.80, 0.35, 0.55],
];

impl World {
    /// The room for a seed (as `noise::seed_key`): fixed walls, and furniture jittered
    /// slightly in place, size and yaw, so that seeds differ in geometry as well as in
    /// texture while the layout, and with it coverage and depth range, stays the same.
    pub(crate) fn build(seed_key: u32) -> World {
        let mut place = Stream::new(derive(seed_key, 1));
        let mut paint = Stream::new(derive(seed_key, 2));
        let planes = [(DVec3::Y, 0.0), (DVec3::Z, BACK_WALL_Z), (DVec3::X, LEFT_WALL_X)]
            .map(|(normal, offset)| Shape::Plane { normal, offset });
        let boxes: Vec<Cuboid> = BOXES
            .iter()
            .map(|&BoxSpec(x, z, size, yaw_deg)| {
                let size = DVec3::from(size) * place.uniform(0.92, 1.08);
                let (sin, cos) = (yaw_deg + place.uniform(-8.0, 8.0)).to_radians().sin_cos();
                let (dx, dz) = (place.uniform(-0.06, 0.06), place.uniform(-0.06, 0.06));
                Cuboid { centre: DVec3::new(x + dx, size.y / 2.0, z + dz), half: size / 2.0, cos, sin }
            })
            .collect();
        let spheres: Vec<_> = SPHERES
            .iter()
            .map(|SphereSpec(support, radius)| {
                let radius = radius * place.uniform(0.92, 1.08);
                // Resting on the jittered box keeps the stacked sphere from floating.
                let contact = match *support {
                    Support::Floor(x, z) => {
                        DVec3::new(x + place.uniform(-0.06, 0.06), 0.0, z + place.uniform(-0.06, 0.06))
                    }
                    Support::BoxTop(i) => boxes[i].centre + boxes[i].half.y * DVec3::Y,
                };
                Shape::Sphere { centre: contact + radius * DVec3::Y, radius }
            })
            .collect();
        let objects = planes
            .into_iter()
            .chain(boxes.into_iter().map(Shape::Box))
            .chain(spheres)
            .zip(PALETTE.iter().cycle())
            .map(|(shape, &base)| Object { shape, material: Material::new(DVec3::from(base), &mut paint) })
            .collect();
        World { objects }
    }

    /// The nearest surface along `origin + t dir`, `t > 0`.
    pub(crate) fn cast(&self, origin: DVec3, dir: DVec3) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        for (object, o) in self.objects.iter().enumerate() {
            if let Some((t, normal)) = o.shape.intersect(origin, dir) {
                if best.as_ref().is_none_or(|b| t < b.t) {
                    best = Some(Hit { t, normal, object });
                }
            }
        }
        best
    }

    /// Linear radiance leaving surface point `point` of `hit`'s object (view-independent).
    pub(crate) fn radiance(&self, point: DVec3, hit: &Hit) -> DVec3 {
        shade(self.objects[hit.object].material.albedo(point), hit.normal)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotated_box_faces_are_hit_with_outward_normals() {
        let (sin, cos) = 30f64.to_radians().sin_cos();
        let centre = DVec3::new(1.0, 0.5, -2.0);
        let b = Cuboid { centre, half: DVec3::new(0.4, 0.5, 0.2), cos, sin };
        // Along the box's own +x axis, from outside: enters the -x face 0.4 before the centre.
        let axis = b.yaw(DVec3::X);
        let (t, n) = b.intersect(centre - 3.0 * axis, axis).unwrap();
        assert!((t - 2.6).abs() < 1e-12, "t = {t}");
        assert!((n + axis).length() < 1e-12);
        // Straight down onto the top face.
        let (t, n) = b.intersect(centre + DVec3::new(0.05, 2.0, 0.05), -DVec3::Y).unwrap();
        assert!((t - 1.5).abs() < 1e-12 && (n - DVec3::Y).length() < 1e-12);
        // Beside it, 0.6 off its own z axis (half depth 0.2), and from inside: no hit.
        assert!(b.intersect(centre + 0.6 * b.yaw(DVec3::Z) - 3.0 * axis, axis).is_none());
        assert!(b.intersect(centre, axis).is_none());
    }

    #[test]
    fn sphere_hit_is_on_the_surface_with_radial_normal() {
        let s = Shape::Sphere { centre: DVec3::new(0.0, 1.0, 0.0), radius: 0.5 };
        let origin = DVec3::new(0.1, 1.2, 4.0);
        let dir = DVec3::new(0.0, 0.0, -2.0);
        let (t, n) = s.intersect(origin, dir).unwrap();
        let p = origin + t * dir;
        assert!((p.distance(DVec3::new(0.0, 1.0, 0.0)) - 0.5).abs() < 1e-12);
        assert!(p.z > 0.0 && (n - (p - DVec3::Y) / 0.5).length() < 1e-12);
    }

    #[test]
    fn nearest_surface_wins_and_the_stacked_sphere_touches_its_box() {
        for seed in [1, 2, 3] {
            let world = World::build(seed);
            let Shape::Sphere { centre, radius } = world.objects.last().unwrap().shape else {
                panic!("the last object is the stacked sphere")
            };
            // Straight down onto the stacked sphere: its top. Just beside it: the box
            // top, at the height of the sphere's lowest point.
            let top = world.cast(centre + 5.0 * DVec3::Y, -DVec3::Y).unwrap();
            assert!((top.t - (5.0 - radius)).abs() < 1e-12, "t = {}", top.t);
            let beside = centre + DVec3::new(radius + 0.01, 5.0, 0.0);
            let box_top = world.cast(beside, -DVec3::Y).unwrap();
            assert!(box_top.normal == DVec3::Y && box_top.object != world.objects.len() - 1);
            assert!((beside.y - box_top.t - (centre.y - radius)).abs() < 1e-12, "the sphere floats or sinks");
        }
        // Above everything towards the back wall: the wall.
        let hit = World::build(1).cast(DVec3::new(1.5, 3.0, 4.0), -DVec3::Z).unwrap();
        assert!((hit.t - (4.0 - BACK_WALL_Z)).abs() < 1e-12 && hit.normal == DVec3::Z);
    }
}

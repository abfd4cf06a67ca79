//! The scene's geometry and analytic ray casting.
//!
//! World frame: y is up, the ground is `y = 0`, the back wall `z = BACK_WALL_Z` and the
//! left wall `x = LEFT_WALL_X`; the cameras stand on the +z side looking towards -z.
//! The three planes are unbounded, so every ray a forward-looking camera casts that
//! misses the objects ends on a wall or the floor: ground-truth depth is dense.

use crate::material::{shade, Material, Texture};
use crate::noise::{derive, Stream};
use glam::DVec3;
use std::f64::consts::PI;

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
    /// A lower bound on the distance from `p` to the solid (for a plane, to the
    /// half-space behind it), negative inside.
    fn clearance(&self, p: DVec3) -> f64 {
        match *self {
            Shape::Plane { normal, offset } => normal.dot(p) - offset,
            Shape::Sphere { centre, radius } => p.distance(centre) - radius,
            Shape::Box(ref b) => {
                let local = b.unyaw(p - b.centre).abs() - b.half;
                local.max(DVec3::ZERO).length() + local.max_element().min(0.0)
            }
        }
    }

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

    /// A generated scene of `layout`, each surface's texture drawn from `textures`, and
    /// the stage its cameras stand on. Everything is drawn from sub-streams of `seed_key`.
    pub(crate) fn generate(layout: Layout, textures: Textures, seed_key: u32) -> (World, Stage) {
        let mut place = Stream::new(derive(seed_key, 11));
        let mut paint = Stream::new(derive(seed_key, 12));
        let (shapes, stage) = match layout {
            Layout::Room => room(&mut place),
            Layout::Clutter => clutter(&mut place),
            Layout::DepthExtent => depth_extent(&mut place),
        };
        let objects = shapes
            .into_iter()
            .map(|shape| {
                let base =
                    DVec3::new(paint.uniform(0.12, 0.8), paint.uniform(0.12, 0.8), paint.uniform(0.12, 0.8));
                let texture = textures.pick(&mut paint);
                Object { shape, material: Material::with_texture(base, texture, &mut paint) }
            })
            .collect();
        (World { objects }, stage)
    }

    /// Removes every surface a camera centre stands inside, behind or within `margin` of
    /// (a wall behind a swung-out orbit camera, a box a forward rig drives into), so
    /// that any rig can be placed in any layout.
    pub(crate) fn clear_around(&mut self, centres: &[DVec3], margin: f64) {
        self.objects.retain(|o| centres.iter().all(|&c| o.shape.clearance(c) > margin));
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
        shade(self.objects[hit.object].material.albedo(point, hit.normal), hit.normal)
    }
}

/// Where the cameras stand: view 0's eye, the point the rigs centre on and their
/// distance (the scale of every baseline).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Stage {
    pub(crate) eye: DVec3,
    pub(crate) target: DVec3,
    pub(crate) distance: f64,
}

impl Stage {
    /// The stage seen from `azimuth` and `elevation` (radians) at `distance` from `target`.
    pub(crate) fn around(target: DVec3, azimuth: f64, elevation: f64, distance: f64) -> Stage {
        let direction =
            DVec3::new(azimuth.sin() * elevation.cos(), elevation.sin(), azimuth.cos() * elevation.cos());
        Stage { eye: target + distance * direction, target, distance }
    }
}

/// The generated layouts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Layout {
    /// A room corner with a random handful of boxes and spheres, walls at random places.
    Room,
    /// Many boxes, spheres and thin poles spread through depth, hiding each other.
    Clutter,
    /// Tall objects one to two units from the cameras in front of a wall 25-40 away.
    DepthExtent,
}

/// How surfaces get their textures.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Textures {
    All(Texture),
    /// Mostly strong, a fifth weak, a fifth repetitive.
    Mixed,
}

impl Textures {
    fn pick(self, draw: &mut Stream) -> Texture {
        match self {
            Textures::All(t) => t,
            Textures::Mixed => match draw.uniform(0.0, 1.0) {
                u if u < 0.6 => Texture::Strong,
                u if u < 0.8 => Texture::Weak,
                _ => Texture::Repetitive,
            },
        }
    }
}

/// A plane through `offset · normal`'s points with `normal` facing the cameras.
fn plane(normal: DVec3, offset: f64) -> Shape {
    Shape::Plane { normal, offset }
}

/// A box standing on the floor at `(x, z)`, `size` its full extents, `yaw` in radians.
fn standing_box(x: f64, z: f64, size: DVec3, yaw: f64) -> Shape {
    let (sin, cos) = yaw.sin_cos();
    Shape::Box(Cuboid { centre: DVec3::new(x, size.y / 2.0, z), half: size / 2.0, cos, sin })
}

fn sphere_on_floor(x: f64, z: f64, radius: f64) -> Shape {
    Shape::Sphere { centre: DVec3::new(x, radius, z), radius }
}

/// Whole numbers `lo..=hi`, uniformly.
fn count(draw: &mut Stream, lo: usize, hi: usize) -> usize {
    lo + ((draw.uniform(0.0, 1.0) * (hi - lo + 1) as f64) as usize).min(hi - lo)
}

/// A right wall (near half the time, else far) and a far front wall, so that views
/// turned far to the side or swung round still see a surface in every pixel.
fn enclose(shapes: &mut Vec<Shape>, draw: &mut Stream) {
    let right = if draw.uniform(0.0, 1.0) < 0.5 { draw.uniform(2.2, 3.2) } else { draw.uniform(6.0, 10.0) };
    shapes.push(plane(-DVec3::X, -right));
    shapes.push(plane(-DVec3::Z, -draw.uniform(10.0, 14.0)));
}

/// The demo's kind of room, drawn afresh: floor and walls (`enclose`), 3-6 boxes and 2-5 spheres (some on a box), seen from in front.
fn room(draw: &mut Stream) -> (Vec<Shape>, Stage) {
    let back = draw.uniform(-4.0, -2.6);
    let left = draw.uniform(-3.2, -2.0);
    let mut shapes = vec![plane(DVec3::Y, 0.0), plane(DVec3::Z, back), plane(DVec3::X, left)];
    enclose(&mut shapes, draw);
    let mut tops = Vec::new();
    for _ in 0..count(draw, 3, 6) {
        let size = DVec3::new(draw.uniform(0.3, 1.0), draw.uniform(0.2, 1.4), draw.uniform(0.3, 1.0));
        let (x, z) = (draw.uniform(left + 0.5, 1.8), draw.uniform(back + 0.5, 0.8));
        tops.push(DVec3::new(x, size.y, z));
        shapes.push(standing_box(x, z, size, draw.uniform(0.0, PI / 2.0)));
    }
    for _ in 0..count(draw, 2, 5) {
        let radius = draw.uniform(0.15, 0.5);
        if draw.uniform(0.0, 1.0) < 0.3 {
            let top = tops[count(draw, 0, tops.len() - 1)];
            shapes.push(Shape::Sphere { centre: top + radius.min(0.2) * DVec3::Y, radius: radius.min(0.2) });
        } else {
            shapes.push(sphere_on_floor(
                draw.uniform(left + 0.5, 1.8),
                draw.uniform(back + 0.5, 0.8),
                radius,
            ));
        }
    }
    let target = DVec3::new(draw.uniform(-0.4, 0.4), draw.uniform(0.3, 0.6), draw.uniform(-1.0, -0.3));
    let stage = Stage::around(
        target,
        draw.uniform(-20.0, 25.0).to_radians(),
        draw.uniform(15.0, 32.0).to_radians(),
        draw.uniform(4.2, 5.6),
    );
    (shapes, stage)
}

/// 16-24 objects between the back wall and two units before the cameras: boxes,
/// spheres and thin poles, so that most pixels lie near an occlusion boundary.
fn clutter(draw: &mut Stream) -> (Vec<Shape>, Stage) {
    let mut shapes = vec![plane(DVec3::Y, 0.0), plane(DVec3::Z, -3.5), plane(DVec3::X, -2.6)];
    enclose(&mut shapes, draw);
    for _ in 0..count(draw, 16, 24) {
        let (x, z) = (draw.uniform(-2.2, 2.2), draw.uniform(-3.2, 1.6));
        let kind = draw.uniform(0.0, 1.0);
        shapes.push(if kind < 0.4 {
            let size = DVec3::new(draw.uniform(0.2, 0.6), draw.uniform(0.2, 1.0), draw.uniform(0.2, 0.6));
            standing_box(x, z, size, draw.uniform(0.0, PI / 2.0))
        } else if kind < 0.7 {
            sphere_on_floor(x, z, draw.uniform(0.1, 0.35))
        } else {
            let side = draw.uniform(0.05, 0.12);
            standing_box(x, z, DVec3::new(side, draw.uniform(0.8, 2.0), side), draw.uniform(0.0, PI / 2.0))
        });
    }
    let target = DVec3::new(draw.uniform(-0.3, 0.3), draw.uniform(0.4, 0.6), draw.uniform(-0.8, -0.3));
    let stage = Stage::around(
        target,
        draw.uniform(-15.0, 15.0).to_radians(),
        draw.uniform(15.0, 28.0).to_radians(),
        draw.uniform(4.6, 5.6),
    );
    (shapes, stage)
}

/// Floor and a far wall 25-40 units away; 2-3 tall objects 1.2-2.5 units in front of
/// view 0, 3-5 in the middle distance and 2-4 large ones far away.
fn depth_extent(draw: &mut Stream) -> (Vec<Shape>, Stage) {
    let eye = DVec3::new(draw.uniform(-0.3, 0.3), draw.uniform(0.9, 1.3), 3.0);
    let target = DVec3::new(draw.uniform(-1.0, 1.0), draw.uniform(0.3, 0.7), -8.0);
    let mut shapes = vec![plane(DVec3::Y, 0.0), plane(DVec3::Z, -draw.uniform(25.0, 40.0))];
    let forward = (target - eye).normalize();
    let mut place =
        |draw: &mut Stream, ahead: (f64, f64), spread: f64, size: (f64, f64), height: (f64, f64)| {
            let along = draw.uniform(ahead.0, ahead.1);
            let at = eye + along * forward;
            let (x, z) = (at.x + draw.uniform(-spread, spread) * along, at.z);
            let side = draw.uniform(size.0, size.1);
            let dims = DVec3::new(side, draw.uniform(height.0, height.1), side * draw.uniform(0.6, 1.4));
            shapes.push(if draw.uniform(0.0, 1.0) < 0.7 {
                standing_box(x, z, dims, draw.uniform(0.0, PI / 2.0))
            } else {
                sphere_on_floor(x, z, 0.5 * side)
            });
        };
    for _ in 0..count(draw, 2, 3) {
        place(draw, (1.2, 2.5), 0.35, (0.25, 0.5), (0.6, 1.4));
    }
    for _ in 0..count(draw, 3, 5) {
        place(draw, (4.0, 11.0), 0.4, (0.5, 1.5), (0.5, 2.0));
    }
    for _ in 0..count(draw, 2, 4) {
        place(draw, (14.0, 24.0), 0.45, (2.0, 5.0), (2.0, 6.0));
    }
    (shapes, Stage { eye, target, distance: eye.distance(target) })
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

//! Scene families: each differs from the demo in one thing that makes multi-view stereo
//! hard (how the cameras stand, occlusion, texture, depth extent, exposure), and every
//! seed draws its layout, cameras and materials afresh within the family.

use crate::material::Texture;
use crate::noise::Stream;
use crate::render::Exposure;
use crate::rig::Rig;
use crate::world::{Layout, Textures};
use glam::DVec3;

/// What a scene is made of. [`Family::Demo`] is the built-in demo's fixed room; the
/// others are generated ([`Family::GENERATED`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Family {
    /// The demo's room: fixed furniture jittered by the seed, an ellipse of views at
    /// 8-12% baselines around view 0, strong texture, exact exposure, sparse points on a
    /// grid of every view.
    Demo,
    /// Views on an arc of 25-40° about the scene centre.
    Orbit,
    /// Views one behind the other along the heading (forward motion): the epipoles lie
    /// inside the images, where there is no parallax.
    Forward,
    /// Views side by side with parallel axes: the image borders across the motion are
    /// seen by one view only.
    Sideways,
    /// Views anywhere around view 0, each aimed and rolled differently; materials mixed.
    MixedRig,
    /// Baselines of about 1% of the distance: a few pixels of disparity over the scene.
    NarrowBaseline,
    /// Views on an arc of 70-90°: strong foreshortening and wide occlusions.
    WideBaseline,
    /// Views turned up to 26° to the side: each sees parts of the scene others do not.
    LookAround,
    /// 16-24 objects in front of each other, thin poles among them.
    Occlusion,
    /// Low-contrast texture at 10 px and coarser only.
    WeakTexture,
    /// A regular brick pattern on every surface: ambiguous matches a period apart.
    RepetitiveTexture,
    /// Objects 1-2.5 units from the cameras in front of a wall 25-40 units away.
    DepthExtent,
    /// Gain (0.5-1.8x), white balance, tone curve and vignetting differ between views.
    Exposure,
}

/// Sensor noise of the generated families, in 8-bit levels: a clean photo's.
const SENSOR_NOISE: f64 = 1.0;

/// What `render` needs of a generated family, drawn for one seed.
pub(crate) struct Recipe {
    pub(crate) layout: Layout,
    pub(crate) textures: Textures,
    pub(crate) rig: Rig,
    pub(crate) focal_per_width: f64,
    exposure_changes: bool,
}

impl Family {
    /// The generated families, in the order the evaluation suite lists them.
    pub const GENERATED: [Family; 12] = [
        Family::Orbit,
        Family::Forward,
        Family::Sideways,
        Family::MixedRig,
        Family::NarrowBaseline,
        Family::WideBaseline,
        Family::LookAround,
        Family::Occlusion,
        Family::WeakTexture,
        Family::RepetitiveTexture,
        Family::DepthExtent,
        Family::Exposure,
    ];

    /// The family's name in files and on command lines (snake case).
    pub fn name(self) -> &'static str {
        match self {
            Family::Demo => "demo",
            Family::Orbit => "orbit",
            Family::Forward => "forward",
            Family::Sideways => "sideways",
            Family::MixedRig => "mixed_rig",
            Family::NarrowBaseline => "narrow_baseline",
            Family::WideBaseline => "wide_baseline",
            Family::LookAround => "look_around",
            Family::Occlusion => "occlusion",
            Family::WeakTexture => "weak_texture",
            Family::RepetitiveTexture => "repetitive_texture",
            Family::DepthExtent => "depth_extent",
            Family::Exposure => "exposure",
        }
    }

    /// The family named `name`, if any.
    pub fn from_name(name: &str) -> Option<Family> {
        std::iter::once(Family::Demo).chain(Family::GENERATED).find(|f| f.name() == name)
    }

    /// Index among all families, mixed into the seed so that families differ for one seed.
    pub(crate) fn index(self) -> u32 {
        self as u32
    }

    /// The layout, materials, rig and lens of a generated family for one seed.
    pub(crate) fn recipe(self, draw: &mut Stream) -> Recipe {
        let strong = Textures::All(Texture::Strong);
        let demo_ellipse = Rig::Ellipse { baselines: [0.12, 0.08] };
        let (layout, textures, rig) = match self {
            Family::Demo => unreachable!("the demo is not generated"),
            Family::Orbit => {
                (Layout::Room, strong, Rig::Orbit { arc: draw.uniform(25.0, 40.0).to_radians() })
            }
            Family::Forward => (Layout::Room, strong, Rig::Forward { step: draw.uniform(0.04, 0.06) }),
            Family::Sideways => (Layout::Room, strong, Rig::Sideways { step: draw.uniform(0.03, 0.05) }),
            Family::MixedRig => {
                (Layout::Room, Textures::Mixed, Rig::Scattered { spread: draw.uniform(0.1, 0.18) })
            }
            Family::NarrowBaseline => {
                let scale = draw.uniform(0.8, 1.2);
                (Layout::Room, strong, Rig::Ellipse { baselines: [0.015 * scale, 0.008 * scale] })
            }
            Family::WideBaseline => {
                (Layout::Room, strong, Rig::Orbit { arc: draw.uniform(70.0, 90.0).to_radians() })
            }
            Family::LookAround => {
                let pan = draw.uniform(18.0, 26.0).to_radians();
                (Layout::Room, strong, Rig::LookAround { baseline: 0.06, pan })
            }
            Family::Occlusion => (Layout::Clutter, strong, Rig::Ellipse { baselines: [0.14, 0.09] }),
            Family::WeakTexture => (Layout::Room, Textures::All(Texture::Weak), demo_ellipse),
            Family::RepetitiveTexture => (Layout::Room, Textures::All(Texture::Repetitive), demo_ellipse),
            Family::DepthExtent => (Layout::DepthExtent, strong, Rig::Ellipse { baselines: [0.03, 0.02] }),
            Family::Exposure => (Layout::Room, strong, demo_ellipse),
        };
        Recipe {
            layout,
            textures,
            rig,
            focal_per_width: draw.uniform(0.75, 1.1),
            exposure_changes: self == Family::Exposure,
        }
    }
}

impl Recipe {
    /// View `view`'s exposure: sensor noise everywhere, and for the exposure family a
    /// gain, white balance, tone curve and vignetting of its own (view 0's gain is 1, so
    /// that the first image looks like the other families').
    pub(crate) fn exposure(&self, view: usize, draw: &mut Stream) -> Exposure {
        let noise_key = draw.next_u32();
        if !self.exposure_changes {
            return Exposure { noise: SENSOR_NOISE, noise_key, ..Exposure::NONE };
        }
        let gain = if view == 0 { 1.0 } else { draw.uniform(0.5f64.ln(), 1.8f64.ln()).exp() };
        let balance = DVec3::new(draw.uniform(0.9, 1.1), 1.0, draw.uniform(0.9, 1.1));
        Exposure {
            gain: gain * balance,
            gamma: draw.uniform(0.8, 1.25),
            vignette: draw.uniform(0.0, 0.35),
            noise: SENSOR_NOISE,
            noise_key,
        }
    }
}

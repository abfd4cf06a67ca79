//! Camera geometry shared by the GPU runtime and the CPU reference (MODEL.md §0-§3).
//!
//! Everything here is `f64`: it runs once per scene on the host, and the GPU receives
//! the `f32` matrices that [`Camera::gpu`] derives from it.

mod camera;
mod depth_range;
mod frustum;

pub use camera::{rebase_to_first_view, Camera, GpuCamera, Intrinsics};
pub use depth_range::{scene_scale, DepthRange};
pub use frustum::{CellGrid, FrustumBox, GlobalGrid, UV_CLAMP, Z_FLOOR_FRACTION};

/// Errors in camera geometry; each names the view or quantity at fault.
#[derive(Debug, Clone, PartialEq)]
pub enum GeometryError {
    /// Fewer than two views, or every camera centre coincides with view 0's (MODEL.md §1).
    NoBaseline { views: usize, max_baseline: f64 },
    /// A depth range that is not `0 < min < max` (both finite).
    BadDepthRange { min: f64, max: f64 },
    /// A camera whose intrinsics or pose cannot be used (non-finite, zero focal length, ...).
    BadCamera { view: usize, reason: String },
    /// The frustum box is empty: no sample point lies in front of view 0.
    EmptyFrustum,
}

impl std::fmt::Display for GeometryError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::NoBaseline { views, max_baseline } => write!(
                f,
                "no baseline: {views} view(s) whose camera centres are at most {max_baseline:e} \
                 from view 0; give a depth range or views taken from different places"
            ),
            Self::BadDepthRange { min, max } => {
                write!(f, "depth range must satisfy 0 < min < max, got [{min}, {max}]")
            }
            Self::BadCamera { view, reason } => write!(f, "camera of view {view}: {reason}"),
            Self::EmptyFrustum => {
                write!(f, "empty frustum: no depth hypothesis of any view lies in front of view 0")
            }
        }
    }
}

impl std::error::Error for GeometryError {}

use s2smvs_geometry::GeometryError;
use s2smvs_runtime::GpuError;

/// Anything that stops a reconstruction, with the stage, file or field at fault.
#[derive(Debug)]
pub enum EngineError {
    Gpu(GpuError),
    Geometry(GeometryError),
    /// Inputs that do not fit together (sizes, counts); the message says which.
    Input(String),
}

impl std::fmt::Display for EngineError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Gpu(e) => e.fmt(f),
            Self::Geometry(e) => e.fmt(f),
            Self::Input(m) => f.write_str(m),
        }
    }
}

impl std::error::Error for EngineError {}

impl From<GpuError> for EngineError {
    fn from(e: GpuError) -> Self {
        EngineError::Gpu(e)
    }
}

impl From<GeometryError> for EngineError {
    fn from(e: GeometryError) -> Self {
        EngineError::Geometry(e)
    }
}

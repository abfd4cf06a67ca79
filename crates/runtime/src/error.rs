/// What can go wrong on the GPU side; every variant says which resource or stage.
#[derive(Debug, Clone)]
pub enum GpuError {
    /// No adapter could be found (no Vulkan/Metal/DX12 driver, not even lavapipe).
    NoAdapter(String),
    /// The adapter refused to create a device with the limits we asked for.
    DeviceRequest(String),
    /// A tensor larger than the adapter can bind or allocate.
    TensorTooLarge { name: String, bytes: u64, limit: u64 },
    /// wgpu validation failed: a bug in a kernel or its bindings, named by `stage`.
    Validation { stage: String, message: String },
    /// The device ran out of memory during `stage`.
    OutOfMemory { stage: String },
    /// The device was lost (driver reset, hang, removal).
    DeviceLost(String),
    /// Reading a buffer back to the host failed.
    Readback { name: String, message: String },
    /// A kernel variant needs a device capability this device lacks (a bug in variant
    /// selection, or a variant forced by a test or benchmark).
    Unsupported { kernel: String, needs: String },
}

impl std::fmt::Display for GpuError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::NoAdapter(m) => write!(f, "no GPU adapter found ({m}); on a machine without a GPU install Mesa's lavapipe (Debian: mesa-vulkan-drivers)"),
            Self::DeviceRequest(m) => write!(f, "could not create a GPU device: {m}"),
            Self::TensorTooLarge { name, bytes, limit } => write!(
                f,
                "tensor `{name}` needs {bytes} bytes but the adapter binds at most {limit}; use a smaller size or fewer views per chunk"
            ),
            Self::Validation { stage, message } => write!(f, "GPU validation error in {stage}: {message}"),
            Self::OutOfMemory { stage } => write!(f, "GPU out of memory in {stage}"),
            Self::DeviceLost(m) => write!(f, "GPU device lost: {m}"),
            Self::Readback { name, message } => write!(f, "reading `{name}` back from the GPU failed: {message}"),
            Self::Unsupported { kernel, needs } => write!(f, "kernel `{kernel}` needs {needs}, which this device lacks"),
        }
    }
}

impl std::error::Error for GpuError {}

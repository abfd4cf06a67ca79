use crate::profile::{KernelProfiler, KernelTime};
use crate::tensor::MemoryTracker;
use crate::GpuError;
use std::sync::{Arc, Mutex, OnceLock};

/// Which family of kernel variants suits the adapter. CPU rasterisers (lavapipe,
/// llvmpipe, SwiftShader) run each invocation as SIMD lanes of a CPU thread: workgroup
/// memory and barriers cost more than they save there, and per-thread register
/// blocking with vec4 loads wins. Real GPUs want workgroup tiling instead.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KernelProfile {
    Cpu,
    Gpu,
}

impl KernelProfile {
    pub fn for_adapter(info: &wgpu::AdapterInfo) -> Self {
        match info.device_type {
            wgpu::DeviceType::Cpu => KernelProfile::Cpu,
            _ => KernelProfile::Gpu,
        }
    }
}

/// What the engine runs on, for reports.
#[derive(Debug, Clone)]
pub struct AdapterReport {
    pub name: String,
    pub backend: String,
    pub device_type: String,
    pub driver: String,
    pub profile: KernelProfile,
    pub max_storage_binding: u64,
    pub max_buffer_size: u64,
    pub max_workgroups_per_dimension: u32,
    /// Lanes per subgroup where the device has the subgroup feature and one fixed
    /// subgroup size; kernels that need subgroups run only where this is their size.
    pub subgroup_lanes: Option<u32>,
    /// The longest side of a 2D texture, in texels.
    pub max_texture_side: u32,
    /// The most layers of a 2D texture array.
    pub max_texture_layers: u32,
}

impl std::fmt::Display for AdapterReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} ({}, {}, driver {}); kernels: {:?}; max storage binding {} MiB, max buffer {} MiB; subgroups: {}",
            self.name,
            self.backend,
            self.device_type,
            self.driver,
            self.profile,
            self.max_storage_binding >> 20,
            self.max_buffer_size >> 20,
            self.subgroup_lanes.map_or("none".to_string(), |n| format!("{n} lanes"))
        )
    }
}

/// A wgpu device and queue with the bookkeeping the engine needs.
pub struct Gpu {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub report: AdapterReport,
    pub(crate) memory: Arc<MemoryTracker>,
    errors: Arc<Mutex<Vec<String>>>,
    lost: Arc<Mutex<Option<String>>>,
    profiler: OnceLock<KernelProfiler>,
}

impl Gpu {
    /// Creates our own device on the best adapter available: a real GPU if there is
    /// one, else a CPU rasteriser such as lavapipe. `S2SMVS_ADAPTER=cpu` forces the
    /// latter (the CI configuration on a machine that has both).
    pub fn new() -> Result<Gpu, GpuError> {
        pollster::block_on(Self::new_async())
    }

    async fn new_async() -> Result<Gpu, GpuError> {
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let adapters = instance.enumerate_adapters(wgpu::Backends::all()).await;
        let force_cpu = std::env::var("S2SMVS_ADAPTER").map(|v| v == "cpu").unwrap_or(false);
        let rank = |a: &wgpu::Adapter| match a.get_info().device_type {
            wgpu::DeviceType::DiscreteGpu => 0,
            wgpu::DeviceType::IntegratedGpu => 1,
            wgpu::DeviceType::VirtualGpu | wgpu::DeviceType::Other => 2,
            wgpu::DeviceType::Cpu => 3,
        };
        let adapter = adapters
            .into_iter()
            .filter(|a| !force_cpu || a.get_info().device_type == wgpu::DeviceType::Cpu)
            .min_by_key(rank)
            .ok_or_else(|| {
                GpuError::NoAdapter(if force_cpu {
                    "S2SMVS_ADAPTER=cpu".into()
                } else {
                    "none enumerated".into()
                })
            })?;
        // Ask for everything the adapter offers: the defaults cap storage bindings at
        // 128 MiB and buffers at 256 MiB, well below what real GPUs allow.
        let limits = adapter.limits();
        // Subgroups where offered: on lavapipe the network's matmul, attention and
        // convolutions share loads across a subgroup's lanes. Timestamps inside passes
        // where offered, for the kernel profile (they cost nothing until it is started).
        let features = adapter.features()
            & (wgpu::Features::SUBGROUP
                | wgpu::Features::TIMESTAMP_QUERY
                | wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES);
        let (device, queue) = adapter
            .request_device(&wgpu::DeviceDescriptor {
                label: Some("s2s-mvs"),
                required_features: features,
                required_limits: limits,
                experimental_features: wgpu::ExperimentalFeatures::disabled(),
                memory_hints: wgpu::MemoryHints::Performance,
                trace: wgpu::Trace::Off,
            })
            .await
            .map_err(|e| GpuError::DeviceRequest(e.to_string()))?;
        Ok(Self::from_device(device, queue, &adapter.get_info()))
    }

    /// Wraps an application's own device and queue; `info` describes its adapter (it
    /// picks the kernel variants). The engine installs no global handlers beyond an
    /// uncaptured-error hook that records errors instead of panicking.
    pub fn from_device(device: wgpu::Device, queue: wgpu::Queue, info: &wgpu::AdapterInfo) -> Gpu {
        let limits = device.limits();
        let report = AdapterReport {
            name: info.name.clone(),
            backend: format!("{:?}", info.backend),
            device_type: format!("{:?}", info.device_type),
            driver: format!("{} {}", info.driver, info.driver_info).trim().to_string(),
            profile: KernelProfile::for_adapter(info),
            max_storage_binding: limits.max_storage_buffer_binding_size,
            max_buffer_size: limits.max_buffer_size,
            max_workgroups_per_dimension: limits.max_compute_workgroups_per_dimension,
            subgroup_lanes: (device.features().contains(wgpu::Features::SUBGROUP)
                && info.subgroup_min_size == info.subgroup_max_size)
                .then_some(info.subgroup_min_size),
            max_texture_side: limits.max_texture_dimension_2d,
            max_texture_layers: limits.max_texture_array_layers,
        };
        let errors = Arc::new(Mutex::new(Vec::new()));
        let sink = errors.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            sink.lock().unwrap_or_else(|p| p.into_inner()).push(e.to_string());
        }));
        let lost = Arc::new(Mutex::new(None));
        let flag = lost.clone();
        device.set_device_lost_callback(move |reason, message| {
            *flag.lock().unwrap_or_else(|p| p.into_inner()) = Some(format!("{reason:?}: {message}"));
        });
        Gpu {
            device,
            queue,
            report,
            memory: Arc::new(MemoryTracker::default()),
            errors,
            lost,
            profiler: OnceLock::new(),
        }
    }

    /// Times every kernel dispatch from now on, from GPU timestamps (see `profile`).
    /// Needs timestamp queries inside passes, which `Gpu::new` requests where offered;
    /// an application's device must have been created with them.
    pub fn start_kernel_profile(&self) -> Result<(), GpuError> {
        let needed = wgpu::Features::TIMESTAMP_QUERY | wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES;
        if !self.device.features().contains(needed) {
            return Err(GpuError::Unsupported {
                kernel: "kernel profile".into(),
                needs: "timestamp queries inside compute passes".into(),
            });
        }
        self.checked("kernel profile", || self.profiler.get_or_init(|| KernelProfiler::new(self)))?;
        Ok(())
    }

    /// Time per kernel entry point since the profile started or was last taken, longest
    /// first, and the count of dispatches that went untimed (past the timestamps one
    /// stage can hold). Empty when no profile was started.
    pub fn take_kernel_profile(&self) -> (Vec<KernelTime>, u64) {
        self.profiler.get().map(KernelProfiler::take).unwrap_or_default()
    }

    pub(crate) fn kernel_profiler(&self) -> Option<&KernelProfiler> {
        self.profiler.get()
    }

    /// Dispatches `groups` workgroups of the bound pipeline, timed when profiling;
    /// `kernel` (file, pipeline label) names it in the profile.
    pub fn dispatch_workgroups(
        &self,
        pass: &mut wgpu::ComputePass<'_>,
        kernel: (&'static str, &'static str),
        groups: [u32; 3],
    ) {
        let [x, y, z] = groups;
        match self.profiler.get().map(|p| (p, p.open(pass, kernel))) {
            Some((profiler, Some(slot))) => {
                pass.dispatch_workgroups(x, y, z);
                profiler.close(pass, slot);
            }
            _ => pass.dispatch_workgroups(x, y, z),
        }
    }

    pub fn profile(&self) -> KernelProfile {
        self.report.profile
    }

    /// Binds at most `bytes` per storage binding from now on (never more than the
    /// adapter allows): exercises the splitting of large tensors on small inputs, and
    /// leaves headroom on devices shared with an application.
    pub fn limit_storage_binding(&mut self, bytes: u64) {
        self.report.max_storage_binding = self.report.max_storage_binding.min(bytes.max(4));
    }

    /// Makes textures at most `side` texels on a side from now on (never more than the
    /// adapter allows): exercises the splitting of what exceeds a texture on small inputs.
    pub fn limit_texture_side(&mut self, side: u32) {
        self.report.max_texture_side = self.report.max_texture_side.min(side.max(1));
    }

    /// Runs `f` (resource creation, encoding, submission) inside validation and
    /// out-of-memory error scopes and turns what they catch into typed errors.
    pub fn checked<R>(&self, stage: &str, f: impl FnOnce() -> R) -> Result<R, GpuError> {
        self.check_lost()?;
        let oom = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let validation = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let result = f();
        let validation = pollster::block_on(validation.pop());
        let oom = pollster::block_on(oom.pop());
        let error = match (oom, validation) {
            (Some(_), _) => Some(GpuError::OutOfMemory { stage: stage.to_string() }),
            (None, Some(e)) => {
                Some(GpuError::Validation { stage: stage.to_string(), message: e.to_string() })
            }
            (None, None) => self
                .errors
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .pop()
                .map(|message| GpuError::Validation { stage: stage.to_string(), message }),
        };
        if let Some(error) = error {
            return Err(self.lost_or(error));
        }
        self.check_lost()?;
        Ok(result)
    }

    /// `error`, unless the device is lost: a device destroyed while `checked` runs its
    /// calls fails them as invalid objects (a buffer made after the loss is invalid
    /// without an error of its own, and the queue write into it fails validation), and
    /// that failure is the loss's. wgpu runs its lost callback only once the queue is
    /// idle, hence the wait; errors are rare, so it costs nothing that matters.
    fn lost_or(&self, error: GpuError) -> GpuError {
        let _ = self.device.poll(wgpu::PollType::wait_indefinitely());
        self.check_lost().err().unwrap_or(error)
    }

    fn check_lost(&self) -> Result<(), GpuError> {
        // wgpu reports a destroyed device only from a poll (its lost callback runs from
        // device maintenance once the queue is idle); so poll before looking. It returns
        // at once, and any error it has is the next `wait`'s to report.
        let _ = self.device.poll(wgpu::PollType::Poll);
        match self.lost.lock().unwrap_or_else(|p| p.into_inner()).clone() {
            Some(m) => Err(GpuError::DeviceLost(m)),
            None => Ok(()),
        }
    }

    /// Blocks until all submitted work has finished.
    pub fn wait(&self) -> Result<(), GpuError> {
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map(|_| ())
            .map_err(|e| GpuError::DeviceLost(e.to_string()))?;
        self.check_lost()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A device destroyed inside a checked call, after its check for a loss (the race a
    /// loss in the middle of a run can land in: CI once saw it as a validation error on
    /// the classical mode's upload of its grey images), is reported as lost, not as the invalid
    /// buffer the loss leaves behind.
    #[test]
    fn a_device_lost_inside_a_checked_call_is_reported_as_lost() {
        let gpu = Gpu::new().expect("a GPU adapter (install mesa-vulkan-drivers for lavapipe)");
        let result = gpu.checked("write after the loss", || {
            gpu.device.destroy();
            let buffer = gpu.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("made after the loss"),
                size: 16,
                usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            gpu.queue.write_buffer(&buffer, 0, &[0; 16]);
        });
        assert!(matches!(result, Err(GpuError::DeviceLost(_))), "{result:?}");
    }
}

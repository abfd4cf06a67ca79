use s2smvs_runtime::{dispatch_grid, Gpu, GpuError, KernelProfile};

const COMMON: &str = include_str!("../../../shaders/common.wgsl");

/// Every kernel family's WGSL source by file name, without the common prelude.
pub const SOURCES: &[(&str, &str)] = &[
    ("ray_map.wgsl", include_str!("../../../shaders/ray_map.wgsl")),
    ("ncc_features.wgsl", include_str!("../../../shaders/ncc_features.wgsl")),
    ("frustum_bounds.wgsl", include_str!("../../../shaders/frustum_bounds.wgsl")),
    ("global_cost_volume.wgsl", include_str!("../../../shaders/global_cost_volume.wgsl")),
    ("view_volumes.wgsl", include_str!("../../../shaders/view_volumes.wgsl")),
    ("classical_depth.wgsl", include_str!("../../../shaders/classical_depth.wgsl")),
    ("matmul.wgsl", include_str!("../../../shaders/matmul.wgsl")),
    ("matmul_subgroups.wgsl", include_str!("../../../shaders/matmul_subgroups.wgsl")),
    ("attention.wgsl", include_str!("../../../shaders/attention.wgsl")),
    ("attention_subgroups.wgsl", include_str!("../../../shaders/attention_subgroups.wgsl")),
    ("normalization.wgsl", include_str!("../../../shaders/normalization.wgsl")),
    ("elementwise.wgsl", include_str!("../../../shaders/elementwise.wgsl")),
    ("convolution.wgsl", include_str!("../../../shaders/convolution.wgsl")),
    ("convolution_subgroups.wgsl", include_str!("../../../shaders/convolution_subgroups.wgsl")),
    ("convolution_gemm_subgroups.wgsl", include_str!("../../../shaders/convolution_gemm_subgroups.wgsl")),
    ("pooling.wgsl", include_str!("../../../shaders/pooling.wgsl")),
    ("resample.wgsl", include_str!("../../../shaders/resample.wgsl")),
    ("layout.wgsl", include_str!("../../../shaders/layout.wgsl")),
];

/// Families that call functions of another family (matmul's fused GELU epilogue is the
/// standalone GELU of elementwise.wgsl): the other family's source is compiled in front
/// of theirs. Its resources and entry points come along unused; naga and the derived
/// pipeline layouts only consider what an entry point uses.
const DEPENDENCIES: &[(&str, &[&str])] = &[
    ("matmul.wgsl", &["elementwise.wgsl"]),
    ("matmul_subgroups.wgsl", &["elementwise.wgsl", "matmul.wgsl"]),
    ("attention_subgroups.wgsl", &["attention.wgsl"]),
    ("convolution_subgroups.wgsl", &["convolution.wgsl"]),
    (
        "convolution_gemm_subgroups.wgsl",
        &["elementwise.wgsl", "matmul.wgsl", "matmul_subgroups.wgsl", "convolution.wgsl"],
    ),
];

/// Families that use subgroup builtins: they validate only on devices with the subgroup
/// feature, and their kernels assume `SUBGROUP_LANES` lanes per subgroup.
pub const SUBGROUP_SOURCES: &[(&str, u32)] = &[
    ("matmul_subgroups.wgsl", 8),
    ("attention_subgroups.wgsl", 8),
    ("convolution_subgroups.wgsl", 8),
    ("convolution_gemm_subgroups.wgsl", 8),
];

/// The subgroup size `file` assumes, if it uses subgroups.
fn subgroup_lanes(file: &str) -> Option<u32> {
    SUBGROUP_SOURCES.iter().find(|(name, _)| *name == file).map(|(_, lanes)| *lanes)
}

/// The implementations of one heavy kernel family (matmul, attention, convolution):
/// the same product computed for CPU rasterisers, for real GPUs, and for CPU
/// rasterisers with 8-lane subgroups. Which of them runs where is decided here, once for
/// every family.
pub trait KernelVariants: Copy + PartialEq + std::fmt::Debug + 'static {
    const ALL: [Self; 3];
    /// Register-blocked with vec4 loads, no workgroup memory: CPU rasterisers, on which
    /// workgroup memory and barriers cost more than they save.
    const CPU: Self;
    /// Tiles staged through workgroup memory: real GPUs.
    const GPU: Self;
    /// CPU's blocks with loads shared across a subgroup's lanes by broadcast.
    const SUBGROUPS: Self;

    /// The WGSL file of the variant's entry point.
    fn file(self) -> &'static str;
    fn entry(self) -> &'static str;

    /// The fastest variant that runs on `gpu`.
    fn for_gpu(gpu: &Gpu) -> Self {
        match gpu.profile() {
            KernelProfile::Cpu if Self::SUBGROUPS.runs_on(gpu) => Self::SUBGROUPS,
            KernelProfile::Cpu => Self::CPU,
            KernelProfile::Gpu => Self::GPU,
        }
    }

    /// Whether the variant can run on `gpu` (the subgroup one needs 8-lane subgroups).
    fn runs_on(self, gpu: &Gpu) -> bool {
        Shader::supported(gpu, self.file())
    }

    /// Every variant that runs on `gpu` (tests and benchmarks run them all).
    fn running(gpu: &Gpu) -> Vec<Self> {
        Self::ALL.into_iter().filter(|v| v.runs_on(gpu)).collect()
    }
}

/// Threads per workgroup of every 1D kernel (`WORKGROUP` in common.wgsl).
pub const WORKGROUP: u64 = 64;

/// One pipeline of a kernel family: `entry` with its `override` constants set.
pub struct Variant {
    pub label: &'static str,
    pub entry: &'static str,
    pub constants: Vec<(&'static str, f64)>,
}

/// One kernel family compiled on a device: its entry points as compute pipelines
/// whose bind group layouts are derived from the shader.
pub struct Shader {
    /// The family's file, which names its kernels in the kernel profile.
    file: &'static str,
    pipelines: Vec<(&'static str, wgpu::ComputePipeline)>,
}

impl Shader {
    /// The WGSL that is compiled for `file`: the common prelude, the families it depends
    /// on, then the family.
    pub fn source(file: &str) -> String {
        let body =
            |file: &str| SOURCES.iter().find(|(name, _)| *name == file).map(|(_, s)| *s).unwrap_or_default();
        let dependencies =
            DEPENDENCIES.iter().find(|(name, _)| *name == file).map(|(_, d)| *d).unwrap_or_default();
        let mut source = format!("{COMMON}\n");
        for dependency in dependencies {
            source.push_str(body(dependency));
            source.push('\n');
        }
        source.push_str(body(file));
        source
    }

    /// Whether `file` can run on `gpu`: every family can, except those using subgroups
    /// where the device's subgroups are not the size they assume.
    pub fn supported(gpu: &Gpu, file: &str) -> bool {
        subgroup_lanes(file).is_none_or(|lanes| gpu.report.subgroup_lanes == Some(lanes))
    }

    pub fn new(gpu: &Gpu, file: &'static str, entries: &[&'static str]) -> Result<Shader, GpuError> {
        let variants: Vec<Variant> =
            entries.iter().map(|e| Variant { label: e, entry: e, constants: Vec::new() }).collect();
        Self::with_variants(gpu, file, &variants)
    }

    /// Pipelines of entry points specialised by WGSL `override` constants, each
    /// dispatched by its label: the compiler folds the constants, so a branch not
    /// taken costs neither time nor registers.
    pub fn with_variants(gpu: &Gpu, file: &'static str, variants: &[Variant]) -> Result<Shader, GpuError> {
        if !Self::supported(gpu, file) {
            return Err(GpuError::Unsupported {
                kernel: file.to_string(),
                needs: format!(
                    "subgroups of exactly {} lanes (device: {:?})",
                    subgroup_lanes(file).unwrap_or_default(),
                    gpu.report.subgroup_lanes
                ),
            });
        }
        let module = gpu.checked(file, || {
            gpu.device.create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(file),
                source: wgpu::ShaderSource::Wgsl(Self::source(file).into()),
            })
        })?;
        let create = |v: &Variant| {
            // Error scopes are per thread, so each pipeline is checked where it is made.
            gpu.checked(v.label, || {
                gpu.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(v.label),
                    layout: None,
                    module: &module,
                    entry_point: Some(v.entry),
                    compilation_options: wgpu::PipelineCompilationOptions {
                        constants: &v.constants,
                        ..Default::default()
                    },
                    cache: None,
                })
            })
            .map(|pipeline| (v.label, pipeline))
        };
        // Pipelines are created on as many threads as there are cores: lavapipe creates
        // each on the calling thread, and the unrolled subgroup kernels take it tens of
        // seconds (the attention's pipelines: 60–80 s one after another on a 2-core
        // Zen 4, 40–46 s side by side; ARCHITECTURE.md). Variant i goes to worker
        // i % workers; each worker's errors carry its variants' labels.
        let workers =
            std::thread::available_parallelism().map_or(1, |n| n.get()).clamp(1, variants.len().max(1));
        let create = &create;
        let share = move |worker: usize| {
            (worker..variants.len()).step_by(workers).map(move |i| (i, create(&variants[i])))
        };
        let pipelines = std::thread::scope(|scope| {
            let others: Vec<_> =
                (1..workers).map(|w| scope.spawn(move || share(w).collect::<Vec<_>>())).collect();
            let mut made: Vec<_> = share(0).collect();
            for other in others {
                made.extend(other.join().expect("a pipeline-creation thread panicked"));
            }
            made.sort_by_key(|(i, _)| *i);
            made.into_iter().map(|(_, pipeline)| pipeline).collect::<Result<Vec<_>, GpuError>>()
        })?;
        Ok(Shader { file, pipelines })
    }

    fn pipeline(&self, entry: &str) -> &(&'static str, wgpu::ComputePipeline) {
        self.pipelines.iter().find(|(name, _)| *name == entry).expect("entry compiled in Shader::new")
    }

    /// Binds `resources` (binding index, resource) for the pipeline labelled `entry` and dispatches one
    /// thread per item of `threads`, folding the grid past the per-dimension limit.
    pub fn dispatch(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        entry: &str,
        resources: &[(u32, wgpu::BindingResource<'_>)],
        threads: u64,
    ) {
        let groups = dispatch_grid(threads.div_ceil(WORKGROUP), gpu.report.max_workgroups_per_dimension);
        self.dispatch_workgroups(gpu, pass, entry, resources, groups);
    }

    /// Binds `resources` for the pipeline labelled `entry` and dispatches exactly `groups`
    /// workgroups (x, y, z): for kernels whose workgroups are tiles of a 2D or batched
    /// output rather than runs of 64 threads. The caller keeps each count within the
    /// per-dimension limit.
    pub fn dispatch_workgroups(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass<'_>,
        entry: &str,
        resources: &[(u32, wgpu::BindingResource<'_>)],
        groups: [u32; 3],
    ) {
        let (label, pipeline) = self.pipeline(entry);
        let entries: Vec<wgpu::BindGroupEntry<'_>> = resources
            .iter()
            .map(|(binding, resource)| wgpu::BindGroupEntry { binding: *binding, resource: resource.clone() })
            .collect();
        let bind_group = gpu.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(entry),
            layout: &pipeline.get_bind_group_layout(0),
            entries: &entries,
        });
        pass.set_pipeline(pipeline);
        pass.set_bind_group(0, &bind_group, &[]);
        gpu.dispatch_workgroups(pass, (self.file, label), groups);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every shipped WGSL file parses and validates with naga on its own, so a broken
    /// kernel fails here with naga's message rather than at pipeline creation.
    #[test]
    fn every_kernel_family_validates_with_naga() {
        let shader_dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../../shaders");
        let mut on_disk: Vec<String> = std::fs::read_dir(shader_dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .filter(|n| n.ends_with(".wgsl") && n != "common.wgsl")
            .collect();
        on_disk.sort();
        let mut listed: Vec<String> = SOURCES.iter().map(|(n, _)| n.to_string()).collect();
        listed.sort();
        assert_eq!(on_disk, listed, "every file in shaders/ is compiled by the kernels crate");
        for (file, _) in SOURCES {
            let module = naga::front::wgsl::parse_str(&Shader::source(file))
                .unwrap_or_else(|e| panic!("{file}: {}", e.emit_to_string(&Shader::source(file))));
            // Ok or naga's message: its error type is large.
            let validate = |capabilities| {
                naga::valid::Validator::new(naga::valid::ValidationFlags::all(), capabilities)
                    .validate(&module)
                    .map(|_| ())
                    .map_err(|e| format!("{file}: {e:?}"))
            };
            if subgroup_lanes(file).is_some() {
                validate(naga::valid::Capabilities::SUBGROUP).unwrap();
                // Listed for a reason: without the capability it must be refused.
                assert!(validate(naga::valid::Capabilities::empty()).is_err(), "{file} uses no subgroups");
            } else {
                validate(naga::valid::Capabilities::empty()).unwrap();
            }
        }
    }

    /// Pipelines are created on several threads (one per core): they come back in the
    /// variants' order, and a variant that fails on any thread is refused with the error
    /// of its own label.
    #[test]
    fn variants_created_across_threads_keep_their_labels_and_errors() {
        use crate::network::elementwise::Elementwise;
        let gpu = crate::test_scenes::gpu();
        let three = || {
            [("first", "accumulate"), ("second", "gelu_in_place"), ("third", "accumulate")]
                .map(|(label, entry)| Variant { label, entry, constants: Vec::new() })
        };
        let shader = Shader::with_variants(gpu, "elementwise.wgsl", &three()).unwrap();
        let labels: Vec<_> = shader.pipelines.iter().map(|(label, _)| *label).collect();
        assert_eq!(labels, ["first", "second", "third"]);
        for bad in 0..3 {
            let mut variants = three();
            variants[bad].constants.push(("NO_SUCH_CONSTANT", 1.0));
            match Shader::with_variants(gpu, "elementwise.wgsl", &variants) {
                Err(GpuError::Validation { stage, .. }) => assert_eq!(stage, variants[bad].label),
                Err(e) => panic!("variant {bad}: {e}"),
                Ok(_) => panic!("variant {bad}: an unknown constant was accepted"),
            }
        }
        // The device is still usable after the failures.
        let kernel = Elementwise::new(gpu).unwrap();
        let a = gpu.upload("a", &[0.0f32; 300]).unwrap();
        let b = gpu.upload("b", &[2.0f32; 300]).unwrap();
        s2smvs_runtime::Schedule::new(gpu, false)
            .stage("after failures", |pass| {
                kernel.accumulate(gpu, pass, 300, &a, &b).unwrap();
                Ok::<_, GpuError>(())
            })
            .unwrap();
        assert_eq!(gpu.read::<f32>(&a).unwrap(), vec![2.0f32; 300]);
    }

    /// The kernel profile counts every dispatch under its file and pipeline, across
    /// stages, with positive times; past the timestamps one stage holds (2048 dispatches)
    /// the rest are counted untimed, and taking the profile resets it.
    #[test]
    fn kernel_profile_times_every_dispatch_by_file_and_pipeline() {
        use crate::network::elementwise::Elementwise;
        // A device of its own: the shared test device must not be profiled.
        let gpu = Gpu::new().unwrap();
        gpu.start_kernel_profile().unwrap();
        let kernel = Elementwise::new(&gpu).unwrap();
        let (a, b) = (gpu.upload("a", &[1.0f32; 300]).unwrap(), gpu.upload("b", &[2.0f32; 300]).unwrap());
        let mut schedule = s2smvs_runtime::Schedule::new(&gpu, false);
        let mut stage = |accumulates: u32, gelus: u32| {
            schedule
                .stage("profiled", |pass| {
                    for _ in 0..accumulates {
                        kernel.accumulate(&gpu, pass, 300, &a, &b).unwrap();
                    }
                    for _ in 0..gelus {
                        kernel.gelu(&gpu, pass, 300, &a).unwrap();
                    }
                    Ok::<_, GpuError>(())
                })
                .unwrap()
        };
        stage(3, 2);
        stage(1, 0);
        let (times, untimed) = gpu.take_kernel_profile();
        let count = |pipeline: &str| {
            let t = times
                .iter()
                .find(|t| t.pipeline == pipeline)
                .unwrap_or_else(|| panic!("{pipeline}: {times:?}"));
            assert_eq!(t.file, "elementwise.wgsl");
            assert!(t.seconds > 0.0 && t.seconds < 10.0, "{t:?}");
            t.dispatches
        };
        assert_eq!(
            (count("accumulate"), count("gelu_in_place"), times.len(), untimed),
            (4, 2, 2, 0),
            "{times:?}"
        );
        assert_eq!(gpu.take_kernel_profile(), (vec![], 0), "taken once");
        // A stage that fails after some dispatches counts none of them.
        let failed = s2smvs_runtime::Schedule::new(&gpu, false).stage("failing", |pass| {
            kernel.accumulate(&gpu, pass, 300, &a, &b).unwrap();
            Err::<(), _>(GpuError::Unsupported { kernel: "test".into(), needs: "nothing".into() })
        });
        assert!(failed.is_err());
        stage(1, 0);
        let (times, _) = gpu.take_kernel_profile();
        assert_eq!((times.len(), times[0].dispatches), (1, 1), "{times:?}");
        let before = gpu.read::<f32>(&a).unwrap()[299];
        stage(2050, 0);
        let (times, untimed) = gpu.take_kernel_profile();
        assert_eq!((times.len(), times[0].dispatches, untimed), (1, 2048, 2));
        let after = gpu.read::<f32>(&a).unwrap()[299];
        assert!((after - before - 4100.0).abs() < 0.01, "every dispatch ran: {before} → {after}");
    }
}

use crate::{Gpu, GpuError};
use std::time::Instant;

/// Workgroup grid for `workgroups` workgroups: folded into x and y when it exceeds the
/// per-dimension limit. Kernels rebuild the linear index as
/// `wid.x + wid.y * num_workgroups.x` and skip the padding.
pub fn dispatch_grid(workgroups: u64, max_per_dimension: u32) -> [u32; 3] {
    let max = max_per_dimension.max(1) as u64;
    if workgroups <= max {
        return [workgroups.max(1) as u32, 1, 1];
    }
    let y = workgroups.div_ceil(max);
    [workgroups.div_ceil(y) as u32, y as u32, 1]
}

#[derive(Debug, Clone, PartialEq)]
pub struct StageTiming {
    pub name: String,
    pub seconds: f64,
}

/// Records a pipeline stage by stage: each stage's dispatches go into one command
/// buffer, submitted inside error scopes that name the stage. With `timed` the host
/// waits after each stage so its wall time can be attributed (benchmarks, reports);
/// otherwise the stages run back to back. While it is the only one open, dropped
/// scratch tensors ([`Gpu::scratch`]) of its thread keep their buffers for the next ones
/// of the same size (a model's repeated blocks), until a new allocation needs their
/// room under the peak or the schedule's drop frees them.
pub struct Schedule<'g> {
    gpu: &'g Gpu,
    timed: bool,
    pub stages: Vec<StageTiming>,
}

impl<'g> Schedule<'g> {
    pub fn new(gpu: &'g Gpu, timed: bool) -> Self {
        gpu.memory.open_schedule();
        Schedule { gpu, timed, stages: Vec::new() }
    }

    pub fn gpu(&self) -> &'g Gpu {
        self.gpu
    }

    /// Runs one stage: `record` encodes its dispatches into the pass it is given. Its
    /// error type is the caller's (a kernel's or an engine's), into which the device's
    /// own errors convert.
    pub fn stage<R, E: From<GpuError>>(
        &mut self,
        name: &str,
        record: impl FnOnce(&mut wgpu::ComputePass<'_>) -> Result<R, E>,
    ) -> Result<R, E> {
        let start = Instant::now();
        let gpu = self.gpu;
        let result = gpu.checked(name, || {
            let mut encoder =
                gpu.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(name) });
            let result = {
                let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some(name),
                    timestamp_writes: None,
                });
                record(&mut pass)
            };
            if let Some(profiler) = gpu.kernel_profiler() {
                profiler.resolve(&mut encoder);
            }
            gpu.queue.submit([encoder.finish()]);
            result
        });
        if let Some(profiler) = gpu.kernel_profiler() {
            match &result {
                Ok(Ok(_)) => profiler.collect(gpu)?,
                // Its timestamps may not have been written: none of them counts.
                _ => profiler.discard(),
            }
        }
        let result = result??;
        if self.timed {
            gpu.wait()?;
        }
        self.stages.push(StageTiming { name: name.to_string(), seconds: start.elapsed().as_secs_f64() });
        Ok(result)
    }

    pub fn total_seconds(&self) -> f64 {
        self.stages.iter().map(|s| s.seconds).sum()
    }
}

/// Seconds per stage name, summed over the submissions that share it (chunks of a
/// stage), in order of first appearance.
pub fn stage_totals(stages: &[StageTiming]) -> Vec<(String, f64)> {
    let mut out: Vec<(String, f64)> = Vec::new();
    for s in stages {
        match out.iter_mut().find(|(n, _)| *n == s.name) {
            Some((_, t)) => *t += s.seconds,
            None => out.push((s.name.clone(), s.seconds)),
        }
    }
    out
}

impl Drop for Schedule<'_> {
    fn drop(&mut self) {
        self.gpu.memory.close_schedule();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Scratch buffers serve the next request of their size on the thread of the one
    /// open schedule, count as held until then, and are freed by a request of another
    /// size that needs their room, by a second schedule and by the schedule's drop;
    /// outside a schedule a dropped scratch tensor is freed at once.
    #[test]
    fn scratch_buffers_are_reused_by_size_only_within_the_one_open_schedule() {
        let gpu = Gpu::new().expect("a GPU adapter (install mesa-vulkan-drivers for lavapipe)");
        let base = gpu.memory().current;
        let held = || gpu.memory().current - base;
        drop(gpu.scratch("outside", 400).unwrap());
        assert_eq!(held(), 0);
        {
            let _schedule = Schedule::new(&gpu, false);
            let a = gpu.scratch("a", 400).unwrap();
            let first = a.buffer.clone();
            drop(a);
            assert_eq!(held(), 400, "kept");
            let b = gpu.scratch("b", 400).unwrap();
            assert!(b.buffer == first, "the same size reuses the kept buffer");
            assert_eq!(held(), 400);
            drop(b);
            let c = gpu.scratch("c", 800).unwrap();
            assert_eq!(held(), 800, "another size frees what is kept first");
            drop(c);
            assert_eq!(held(), 800);
            // Another thread's tensors are neither kept nor served.
            std::thread::scope(|s| {
                s.spawn(|| {
                    let d = gpu.scratch("d", 800).unwrap();
                    assert!(gpu.memory().current - base == 800, "a fresh buffer after freeing the kept one");
                    drop(d);
                });
            });
            assert_eq!(held(), 0);
            drop(gpu.scratch("e", 400).unwrap());
            assert_eq!(held(), 400);
            {
                let _second = Schedule::new(&gpu, false);
                assert_eq!(held(), 0, "a second schedule frees what is kept");
                drop(gpu.scratch("f", 400).unwrap());
                assert_eq!(held(), 0, "and nothing is kept while two are open");
            }
        }
        assert_eq!(held(), 0);
    }

    /// A new allocation frees kept buffers oldest first, and only until it fits under
    /// the peak: the others stay kept for their sizes, and the peak never rises.
    #[test]
    fn a_new_buffer_frees_only_the_oldest_kept_ones_it_needs_room_for() {
        let gpu = Gpu::new().expect("a GPU adapter (install mesa-vulkan-drivers for lavapipe)");
        gpu.reset_peak_memory();
        let base = gpu.memory().current;
        let held = || gpu.memory().current - base;
        let _schedule = Schedule::new(&gpu, false);
        let (a, b) = (gpu.scratch("a", 400).unwrap(), gpu.scratch("b", 800).unwrap());
        let kept_b = b.buffer.clone();
        drop(a);
        drop(b);
        assert_eq!(held(), 1200, "both kept");
        let c = gpu.scratch("c", 200).unwrap();
        assert_eq!(held(), 1000, "a, kept first, freed to make room; b still kept");
        let d = gpu.scratch("d", 800).unwrap();
        assert!(d.buffer == kept_b, "b's buffer serves the next request of its size");
        assert_eq!(held(), 1000);
        drop((c, d));
        let e = gpu.scratch("e", 1100).unwrap();
        assert_eq!(held(), 1100, "a request larger than the room frees everything kept");
        assert_eq!(gpu.memory().peak - base, 1200, "keeping never raised the peak");
        drop(e);
    }

    #[test]
    fn grids_fold_only_past_the_limit_and_always_cover_the_work() {
        assert_eq!(dispatch_grid(10, 65535), [10, 1, 1]);
        assert_eq!(dispatch_grid(0, 65535), [1, 1, 1]);
        for n in [65535u64, 65536, 200_000, 65535 * 65535] {
            let [x, y, _] = dispatch_grid(n, 65535);
            assert!(x <= 65535 && y <= 65535 && x as u64 * y as u64 >= n, "{n}: {x} x {y}");
            assert!((x as u64 * y as u64) - n < x as u64, "{n}: padding at most one row");
        }
    }
}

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
/// otherwise the stages run back to back.
pub struct Schedule<'g> {
    gpu: &'g Gpu,
    timed: bool,
    pub stages: Vec<StageTiming>,
}

impl<'g> Schedule<'g> {
    pub fn new(gpu: &'g Gpu, timed: bool) -> Self {
        Schedule { gpu, timed, stages: Vec::new() }
    }

    pub fn gpu(&self) -> &'g Gpu {
        self.gpu
    }

    /// Runs one stage: `record` encodes its dispatches into the pass it is given.
    pub fn stage<R>(
        &mut self,
        name: &str,
        record: impl FnOnce(&mut wgpu::ComputePass<'_>) -> Result<R, GpuError>,
    ) -> Result<R, GpuError> {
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

#[cfg(test)]
mod tests {
    use super::*;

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

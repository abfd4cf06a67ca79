//! Per-kernel timings from GPU timestamps: which kernels a whole pipeline spends its
//! time in, on lavapipe and on real GPUs alike. Stage timings say where time goes
//! between stages; this says what inside a stage (a trunk step is ~15 kernels).
//!
//! Off by default: `Gpu::start_kernel_profile` turns it on where the device has
//! timestamp queries inside passes. Each dispatch is then bracketed by two timestamps,
//! and `Schedule::stage` resolves them after the stage's pass and adds each interval to
//! its kernel's total. Timed stages wait for the device anyway, so profiling changes
//! their timings only by the readback of the timestamps; untimed ones wait too while a
//! profile runs. One profile per device: stages recorded on several threads at once
//! would mix their dispatches.

use crate::{Gpu, GpuError};
use std::sync::Mutex;

/// wgpu's ceiling on queries per set: two per dispatch.
const QUERIES: u32 = 4096;

/// Time and dispatch count of one kernel pipeline.
#[derive(Debug, Clone, PartialEq)]
pub struct KernelTime {
    /// The WGSL file of its family.
    pub file: &'static str,
    /// The pipeline's label: its entry point, or the entry point's specialisation.
    pub pipeline: &'static str,
    pub dispatches: u64,
    pub seconds: f64,
}

#[derive(Default)]
struct Pending {
    /// The (file, pipeline) of each bracketed dispatch of the stage being recorded.
    kernels: Vec<(&'static str, &'static str)>,
    /// Dispatches past the query set's capacity in the stage being recorded.
    untimed: u64,
}

pub(crate) struct KernelProfiler {
    queries: wgpu::QuerySet,
    resolved: wgpu::Buffer,
    staging: wgpu::Buffer,
    nanoseconds_per_tick: f64,
    pending: Mutex<Pending>,
    totals: Mutex<(Vec<KernelTime>, u64)>,
}

impl KernelProfiler {
    pub(crate) fn new(gpu: &Gpu) -> KernelProfiler {
        let bytes = QUERIES as u64 * 8;
        let buffer = |label, usage| {
            gpu.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: bytes,
                usage,
                mapped_at_creation: false,
            })
        };
        KernelProfiler {
            queries: gpu.device.create_query_set(&wgpu::QuerySetDescriptor {
                label: Some("kernel profile"),
                ty: wgpu::QueryType::Timestamp,
                count: QUERIES,
            }),
            resolved: buffer(
                "kernel profile resolved",
                wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            ),
            staging: buffer(
                "kernel profile readback",
                wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            ),
            nanoseconds_per_tick: gpu.queue.get_timestamp_period() as f64,
            pending: Mutex::default(),
            totals: Mutex::default(),
        }
    }

    /// Writes the opening timestamp of a dispatch of `kernel`; the returned slot closes it.
    pub(crate) fn open(
        &self,
        pass: &mut wgpu::ComputePass<'_>,
        kernel: (&'static str, &'static str),
    ) -> Option<u32> {
        let mut pending = self.pending.lock().unwrap_or_else(|p| p.into_inner());
        let slot = pending.kernels.len() as u32;
        if 2 * slot + 2 > QUERIES {
            pending.untimed += 1;
            return None;
        }
        pending.kernels.push(kernel);
        pass.write_timestamp(&self.queries, 2 * slot);
        Some(slot)
    }

    pub(crate) fn close(&self, pass: &mut wgpu::ComputePass<'_>, slot: u32) {
        pass.write_timestamp(&self.queries, 2 * slot + 1);
    }

    /// Encodes the copy of this stage's timestamps to the host (after its pass ended).
    pub(crate) fn resolve(&self, encoder: &mut wgpu::CommandEncoder) {
        let count = 2 * self.pending.lock().unwrap_or_else(|p| p.into_inner()).kernels.len() as u32;
        if count > 0 {
            encoder.resolve_query_set(&self.queries, 0..count, &self.resolved, 0);
            encoder.copy_buffer_to_buffer(&self.resolved, 0, &self.staging, 0, count as u64 * 8);
        }
    }

    /// After the stage's submission: waits, reads the timestamps back and adds them up.
    pub(crate) fn collect(&self, gpu: &Gpu) -> Result<(), GpuError> {
        let pending = std::mem::take(&mut *self.pending.lock().unwrap_or_else(|p| p.into_inner()));
        let mut totals = self.totals.lock().unwrap_or_else(|p| p.into_inner());
        totals.1 += pending.untimed;
        if pending.kernels.is_empty() {
            return Ok(());
        }
        let fail = |message: String| GpuError::Readback { name: "kernel profile".into(), message };
        let bytes = pending.kernels.len() as u64 * 16;
        let (sender, receiver) = std::sync::mpsc::channel();
        self.staging.slice(..bytes).map_async(wgpu::MapMode::Read, move |r| {
            let _ = sender.send(r);
        });
        gpu.wait()?;
        receiver.recv().map_err(|e| fail(e.to_string()))?.map_err(|e| fail(e.to_string()))?;
        {
            let view = self.staging.slice(..bytes).get_mapped_range().map_err(|e| fail(e.to_string()))?;
            let ticks: &[u64] = bytemuck::cast_slice(&view);
            for ((file, pipeline), pair) in pending.kernels.iter().zip(ticks.chunks_exact(2)) {
                let seconds = pair[1].saturating_sub(pair[0]) as f64 * self.nanoseconds_per_tick * 1e-9;
                match totals.0.iter_mut().find(|t| t.file == *file && t.pipeline == *pipeline) {
                    Some(t) => {
                        t.dispatches += 1;
                        t.seconds += seconds;
                    }
                    None => totals.0.push(KernelTime { file, pipeline, dispatches: 1, seconds }),
                }
            }
        }
        self.staging.unmap();
        Ok(())
    }

    /// Forgets the stage being recorded (it failed).
    pub(crate) fn discard(&self) {
        *self.pending.lock().unwrap_or_else(|p| p.into_inner()) = Pending::default();
    }

    /// The totals so far, longest first, and how many dispatches went untimed; resets both.
    pub(crate) fn take(&self) -> (Vec<KernelTime>, u64) {
        let (mut times, untimed) =
            std::mem::take(&mut *self.totals.lock().unwrap_or_else(|p| p.into_inner()));
        times.sort_by(|a, b| b.seconds.total_cmp(&a.seconds));
        (times, untimed)
    }
}

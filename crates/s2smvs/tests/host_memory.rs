//! Host memory does not grow with the number of views (README, Guarantees: Memory).
//!
//! A counting global allocator measures the peak of this process's heap (everything Rust
//! allocates: the tool, wgpu's own bookkeeping; not the driver's allocations, which
//! `cargo xtask bench-scale`'s peak RSS includes) over each step of a `reconstruct` of
//! scenes along a camera path, 16 views and 4 times as many: planning, the chunks,
//! fusion, and `fuse` alone. The chunks and fusion of the larger scene may not use more
//! than the smaller's plus 10% plus its larger metadata (plan and report), and stay
//! within the README's bound, computed from the plan; planning holds the sparse model
//! besides. Before fusion streamed, 64 views at this size held about 7 MB more than 16
//! (33 bytes a pixel a view), ten times what the chunks and fusion hold now.

use s2smvs::tool::chunk;
use s2smvs::tool::fuse::{self, FuseArgs};
use s2smvs::tool::plan::{self, Plan};
use s2smvs::tool::processing_size::ProcessingSize;
use s2smvs::tool::reconstruct::{Input, ReconstructArgs};
use s2smvs::tool::report::Timings;
use s2smvs::Gpu;
use s2smvs_outputs::OutputDir;
use s2smvs_scene::{render_along_path, write_scene, SceneSpec};
use std::alloc::{GlobalAlloc, Layout, System};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

struct Counting;

static CURRENT: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            let now = CURRENT.fetch_add(layout.size(), Ordering::Relaxed) + layout.size();
            PEAK.fetch_max(now, Ordering::Relaxed);
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) };
        CURRENT.fetch_sub(layout.size(), Ordering::Relaxed);
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        if !p.is_null() {
            if new_size >= layout.size() {
                let now =
                    CURRENT.fetch_add(new_size - layout.size(), Ordering::Relaxed) + new_size - layout.size();
                PEAK.fetch_max(now, Ordering::Relaxed);
            } else {
                CURRENT.fetch_sub(layout.size() - new_size, Ordering::Relaxed);
            }
        }
        p
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// The heap's growth at its peak while `work` runs, over what was allocated before.
fn peak_growth<T>(work: impl FnOnce() -> T) -> (T, usize) {
    let before = CURRENT.load(Ordering::Relaxed);
    PEAK.store(before, Ordering::Relaxed);
    let result = work();
    (result, PEAK.load(Ordering::Relaxed) - before)
}

const SIZE: ProcessingSize = ProcessingSize { height: 56, width: 84 };
const PER_CHUNK: usize = 4;

fn scene(root: &Path, views: usize) -> PathBuf {
    let dir = root.join(format!("scene{views}"));
    write_scene(&render_along_path(&SceneSpec::demo(views, SIZE.width, SIZE.height, 4)), &dir).unwrap();
    dir
}

/// The README's bound for a finished run: a chunk's images, maps and readbacks, or
/// fusion's cache of views' maps and the views being read back, whichever is larger;
/// plus the run's metadata (its plan and its report, held as parsed JSON: a few times
/// their files' size); plus a constant for the engine's and wgpu's own bookkeeping.
fn readme_bound(out: &Path, plan: &Plan) -> usize {
    let pixels = (plan.processing_size.width * plan.processing_size.height) as usize;
    let chunk = 64 * pixels * plan.views_per_chunk;
    let fusion = 40 * pixels * plan.fusion_cache_views;
    let json = |name: &str| std::fs::metadata(out.join(name)).unwrap().len() as usize;
    chunk.max(fusion) + 16 * (json("plan.json") + json("report.json")) + (1 << 20)
}

/// Bytes of the files under `dir`.
fn bytes_under(dir: &Path) -> usize {
    std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().metadata().unwrap().len() as usize).sum()
}

#[test]
fn chunks_and_fusion_hold_no_more_memory_for_four_times_the_views() {
    let root = Path::new(env!("CARGO_TARGET_TMPDIR")).join("s2smvs-host-memory");
    let _ = std::fs::remove_dir_all(&root);
    let gpu = Gpu::new().unwrap();
    let mut peaks = Vec::new();
    for views in [16, 64] {
        let scene = scene(&root, views);
        let out_dir = root.join(format!("out{views}"));
        let input = Input::Colmap { sparse: scene.join("sparse"), images: scene.join("images") };
        let args = ReconstructArgs {
            size: Some(SIZE),
            views_per_chunk: PER_CHUNK,
            colmap: false,
            ..ReconstructArgs::new(input, out_dir.clone())
        };
        // Plain `reconstruct`'s three steps (`reconstruct::run_on`), each measured.
        let (prepared, planning) = peak_growth(|| plan::prepare(&gpu, &args).unwrap());
        let out = OutputDir::create(&out_dir, false).unwrap();
        let sha256 = plan::write(&out, &prepared.plan).unwrap();
        let plan = &prepared.plan;
        let (records, chunks) = peak_growth(|| {
            (0..plan.chunks.len())
                .map(|k| chunk::execute(&gpu, &prepared.engine, plan, &sha256, &out, k, 0.0).unwrap())
                .collect::<Vec<_>>()
        });
        let (report, fusion) = peak_growth(|| {
            fuse::write_outputs(&out, plan, records, Timings::default(), Instant::now()).unwrap()
        });
        let (fused, fuse_alone) = peak_growth(|| fuse::run(&FuseArgs { dir: out_dir.clone() }).unwrap());
        assert_eq!(fused.report.fused_points, report.fused_points);
        assert!(report.fused_points > 500 * views, "{} points", report.fused_points);
        let bound = readme_bound(&out_dir, plan);
        let model = bytes_under(&scene.join("sparse"));
        println!(
            "{views} views in {} chunks: peak heap growth {:.2} MB planning (the model's files: {:.2} MB), \
             {:.2} MB over the chunks, {:.2} MB fusing, {:.2} MB for fuse alone ({} loads); README bound {:.2} MB",
            plan.chunks.len(),
            planning as f64 / 1e6,
            model as f64 / 1e6,
            chunks as f64 / 1e6,
            fusion as f64 / 1e6,
            fuse_alone as f64 / 1e6,
            fused.report.fusion_loads,
            bound as f64 / 1e6
        );
        for (step, growth) in [("the chunks", chunks), ("fusion", fusion), ("fuse alone", fuse_alone)] {
            assert!(growth <= bound, "{views} views: {step} grew the heap by {growth} bytes, bound {bound}");
        }
        // Planning holds the sparse model besides: the bound, plus a few times its files.
        assert!(planning <= bound + 8 * model, "{views} views: planning grew the heap by {planning} bytes");
        let json = |name: &str| std::fs::metadata(out_dir.join(name)).unwrap().len() as usize;
        peaks.push(([chunks, fusion, fuse_alone], json("plan.json") + json("report.json")));
    }
    let [(small, json16), (large, json64)] = &peaks[..] else { unreachable!() };
    let metadata = 16 * (json64 - json16);
    for (step, (a, b)) in ["the chunks", "fusion", "fuse alone"].iter().zip(small.iter().zip(large)) {
        assert!(b <= &(a + a / 10 + metadata), "{step} grew from {a} to {b} bytes with 4x the views");
    }
    let _ = std::fs::remove_dir_all(&root);
}

//! Memory while reading a file is bounded by the file, not by what its header claims: a
//! counting allocator tracks the peak of live heap bytes on the calling thread.

use s2smvs_network::{Config, Weights, MAX_HEADER_BYTES};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

struct Counting;

thread_local! {
    static LIVE: Cell<usize> = const { Cell::new(0) };
    static PEAK: Cell<usize> = const { Cell::new(0) };
}

fn grow(by: usize) {
    let _ = LIVE.try_with(|l| {
        l.set(l.get() + by);
        let _ = PEAK.try_with(|p| p.set(p.get().max(l.get())));
    });
}

fn shrink(by: usize) {
    // Memory freed here may have been allocated before the measurement began.
    let _ = LIVE.try_with(|l| l.set(l.get().saturating_sub(by)));
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        grow(layout.size());
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        shrink(layout.size());
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        grow(new_size);
        shrink(layout.size());
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// The peak of heap bytes `f` holds at once on this thread.
fn peak_heap(f: impl FnOnce()) -> usize {
    LIVE.with(|l| l.set(0));
    PEAK.with(|p| p.set(0));
    f();
    PEAK.with(|p| p.get())
}

fn with_header(json: &str, claimed: u64) -> Vec<u8> {
    let mut f = claimed.to_le_bytes().to_vec();
    f.extend_from_slice(json.as_bytes());
    f
}

fn refused_peak(file: &[u8]) -> usize {
    let mut refused = false;
    let peak = peak_heap(|| refused = Weights::from_bytes(file, "hostile.safetensors").is_err());
    assert!(refused);
    peak
}

#[test]
fn lying_length_fields_and_shapes_cost_nothing_like_what_they_claim() {
    let huge_shape =
        r#"{"encoder.norm.weight":{"dtype":"F32","shape":[1099511627776],"data_offsets":[0,4398046511104]}}"#;
    for file in [
        with_header("{}", MAX_HEADER_BYTES),
        with_header("{}", MAX_HEADER_BYTES + 1),
        with_header("{}", u64::MAX),
        with_header(huge_shape, huge_shape.len() as u64),
    ] {
        let peak = refused_peak(&file);
        assert!(peak < 16 * 1024, "{peak} bytes held for a {}-byte file", file.len());
    }
}

/// Headers of a few MB built to be expensive: one endless shape, and a hundred thousand
/// tiny tensors (which must all be read before their tiling can be judged). What is held
/// stays within a small multiple of the file, never the 16x of a generic JSON tree.
#[test]
fn large_hostile_headers_cost_a_small_multiple_of_their_size() {
    let zeros = vec!["0"; 1_000_000].join(",");
    let long_shape = format!(r#"{{"a":{{"dtype":"F32","shape":[{zeros}],"data_offsets":[0,0]}}}}"#);
    let metadata = format!(
        r#""__metadata__":{{"format":"s2s-mvs","format_version":"1","config":{}}}"#,
        serde_json::Value::String(Config::tiny().to_json())
    );
    let entries: Vec<String> = (0..100_000)
        .map(|i| format!(r#""t{i}":{{"dtype":"F32","shape":[0],"data_offsets":[0,0]}}"#))
        .collect();
    let many = format!("{{{metadata},{}}}", entries.join(","));
    for header in [long_shape, many] {
        let file = with_header(&header, header.len() as u64);
        let peak = refused_peak(&file);
        assert!(peak < 4 * file.len(), "{peak} bytes held for a {}-byte file", file.len());
    }
}

/// The counter must see allocations, or the tests above prove nothing.
#[test]
fn the_counter_sees_what_is_held() {
    let peak = peak_heap(|| drop(std::hint::black_box(vec![0u8; 1 << 20])));
    assert!(peak >= 1 << 20);
}

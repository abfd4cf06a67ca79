//! Allocations while refusing a file are bounded by the file, not by what its header
//! claims: a counting allocator records the largest single request on this thread.

use s2smvs_network::{Weights, MAX_HEADER_BYTES};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

struct Largest;

thread_local! {
    static LARGEST: Cell<usize> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Largest {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = LARGEST.try_with(|l| l.set(l.get().max(layout.size())));
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let _ = LARGEST.try_with(|l| l.set(l.get().max(new_size)));
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Largest = Largest;

/// The largest allocation `f` makes on this thread.
fn largest_allocation(f: impl FnOnce()) -> usize {
    LARGEST.with(|l| l.set(0));
    f();
    LARGEST.with(|l| l.get())
}

#[test]
fn lying_length_fields_and_shapes_allocate_nothing_like_what_they_claim() {
    let header = |json: &str, claimed: u64| {
        let mut f = claimed.to_le_bytes().to_vec();
        f.extend_from_slice(json.as_bytes());
        f
    };
    let huge_shape =
        r#"{"encoder.norm.weight":{"dtype":"F32","shape":[1099511627776],"data_offsets":[0,4398046511104]}}"#;
    let files = [
        header("{}", MAX_HEADER_BYTES),
        header("{}", MAX_HEADER_BYTES + 1),
        header("{}", u64::MAX),
        header(huge_shape, huge_shape.len() as u64),
    ];
    for file in files {
        let mut refused = false;
        let largest =
            largest_allocation(|| refused = Weights::from_bytes(&file, "lying.safetensors").is_err());
        assert!(refused);
        assert!(largest < 64 * 1024, "{largest} bytes allocated for a {}-byte file", file.len());
    }
}

/// The counter must see allocations, or the test above proves nothing.
#[test]
fn the_counter_sees_a_large_allocation() {
    let largest = largest_allocation(|| drop(std::hint::black_box(vec![0u8; 1 << 20])));
    assert!(largest >= 1 << 20);
}

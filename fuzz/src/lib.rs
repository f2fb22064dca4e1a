//! What every fuzz target shares: an allocator that aborts on one allocation beyond
//! [`MAX_ALLOCATION_BYTES`], so that an allocation sized by an untrusted length is a crash the
//! fuzzer reports (with overcommit a huge `Vec::with_capacity` would otherwise pass unseen).

use std::alloc::{GlobalAlloc, Layout, System};

/// The largest single allocation a reader may make on fuzz input (a whole 640×480 RGB-D
/// frame is 1.5 MB; the inputs are at most a few MB).
pub const MAX_ALLOCATION_BYTES: usize = 64 << 20;

pub struct Capped;

// SAFETY: forwards to the system allocator; only refuses (aborts on) oversized layouts.
unsafe impl GlobalAlloc for Capped {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if layout.size() > MAX_ALLOCATION_BYTES {
            eprintln!("hitch_fuzz: allocation of {} bytes (limit {MAX_ALLOCATION_BYTES})", layout.size());
            std::process::abort();
        }
        System.alloc(layout)
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout)
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if new_size > MAX_ALLOCATION_BYTES {
            eprintln!("hitch_fuzz: reallocation to {new_size} bytes (limit {MAX_ALLOCATION_BYTES})");
            std::process::abort();
        }
        System.realloc(ptr, layout, new_size)
    }
}

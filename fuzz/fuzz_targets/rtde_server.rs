//! The RTDE server's handling of a client's byte stream (framing, decoding, recipe setup,
//! input packages against their recipes) on a controller without sockets or threads.
#![no_main]

#[global_allocator]
static ALLOC: hitch_fuzz::Capped = hitch_fuzz::Capped;

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = hitch_rtde::server::fuzz_session(data);
});

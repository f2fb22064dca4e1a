//! The config parser and validator (`hitch up`, every process, `--check-config`) on any
//! text: a config or a clear error, never a panic.
#![no_main]

#[global_allocator]
static ALLOC: hitch_fuzz::Capped = hitch_fuzz::Capped;

use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    if let Err(e) = rt_config::Config::parse(text, Path::new("fuzz.toml")) {
        // Every error renders (what the user reads).
        let _ = e.to_string();
    }
});

//! The RGB-D recording reader: the manifest (recording.json) and frames.jsonl lines, as
//! `hitch-capture --source replay` reads them.
#![no_main]

#[global_allocator]
static ALLOC: hitch_fuzz::Capped = hitch_fuzz::Capped;

use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    // The manifest, then frame lines after the first NUL.
    let (manifest, frames) = text.split_once('\0').unwrap_or((text, ""));
    let _ = hitch_capture::recording::parse_manifest(manifest, Path::new("recording.json"));
    for (n, line) in frames.lines().enumerate() {
        let _ = hitch_capture::recording::parse_frame_line(line, Path::new("frames.jsonl"), n + 1);
    }
});

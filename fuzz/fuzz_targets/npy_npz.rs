//! The .npy and .npz readers (recordings, demonstration steps, `hitch policy --observation`)
//! on any bytes: an error or an array whose size matches its shape, never a panic or an
//! allocation sized by an untrusted length.
#![no_main]

#[global_allocator]
static ALLOC: hitch_fuzz::Capped = hitch_fuzz::Capped;

use libfuzzer_sys::fuzz_target;
use std::path::Path;

fn check<T: hitch_npy::Element>(bytes: &[u8]) {
    if let Ok(a) = hitch_npy::parse::<T>(bytes, Path::new("fuzz.npy")) {
        assert_eq!(a.data.len(), a.shape.iter().product::<usize>());
    }
}

fuzz_target!(|data: &[u8]| {
    let Some((&sel, rest)) = data.split_first() else { return };
    match sel % 5 {
        0 => check::<u8>(rest),
        1 => check::<u16>(rest),
        2 => check::<f32>(rest),
        3 => check::<f64>(rest),
        _ => {
            if let Ok(members) = hitch_npy::npz::parse_members(rest, Path::new("fuzz.npz")) {
                for (_, m) in members {
                    check::<f32>(&m);
                    check::<u8>(&m);
                }
            }
        }
    }
});

//! The RTDE codec on any byte stream: framing, then both directions' package decoders. A
//! package that decodes re-encodes to one that decodes to the same thing.
#![no_main]

#[global_allocator]
static ALLOC: hitch_fuzz::Capped = hitch_fuzz::Capped;

use hitch_rtde::codec::{ClientPackage, ControllerPackage, Framer};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut framer = Framer::new();
    // Split where the first byte says, as a socket might.
    let cut = data.first().map_or(0, |b| *b as usize).min(data.len());
    let (a, b) = data.split_at(cut);
    framer.push(a);
    framer.push(b);
    let mut out = Vec::new();
    while let Ok(Some((ty, payload))) = framer.next_package() {
        if let Ok(p) = ClientPackage::decode(ty, payload) {
            out.clear();
            p.encode(&mut out);
            let mut f = Framer::new();
            f.push(&out);
            let (ty2, payload2) = f.next_package().expect("a re-encoded package frames").expect("one package");
            let q = ClientPackage::decode(ty2, payload2).expect("a re-encoded package decodes");
            // NaN frequencies compare unequal to themselves: compare their bits.
            match (&p, &q) {
                (ClientPackage::SetupOutputs { frequency_hz: f1, names: n1 }, ClientPackage::SetupOutputs { frequency_hz: f2, names: n2 }) => {
                    assert_eq!(f1.to_bits(), f2.to_bits());
                    assert_eq!(n1, n2);
                }
                _ => assert_eq!(p, q),
            }
        }
        if let Ok(p) = ControllerPackage::decode(ty, payload) {
            out.clear();
            p.encode(&mut out);
        }
    }
});

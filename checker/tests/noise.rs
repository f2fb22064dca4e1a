//! The checker on noisy centrelines: a tie judged on its clean ground-truth centreline gets the
//! same verdict with 1.5 mm of noise on every vertex — including samples pushed into the pole next
//! to the hole, which are dropped as inside the pole, never taken as interpenetration — for the
//! committed fixture's final states (two half hitches) and for states along the way (no hitch).

use hitch_checker::{check_diagram, CheckParams, Pole};
use hitch_npy::npz::read_member;
use std::path::Path;

struct Case {
    centreline: Vec<[f64; 3]>,
    pole: Pole,
    diameter_m: f64,
}

fn cases() -> Vec<(String, Case)> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/demos");
    let mut out = Vec::new();
    for e in ["episode_0000", "episode_0001"] {
        let ep: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(root.join(e).join("episode.json")).unwrap()).unwrap();
        let pole = &ep["scenario"]["pole"];
        let p = Pole { x_m: pole["xy_m"][0].as_f64().unwrap(), y_m: pole["xy_m"][1].as_f64().unwrap(), radius_m: pole["radius_m"].as_f64().unwrap() };
        let d = ep["scenario"]["rope_diameter_m"].as_f64().unwrap();
        for s in ep["steps"].as_array().unwrap() {
            let z = root.join(e).join(s["observation"].as_str().unwrap());
            let cl = read_member::<f32>(&z, "centreline").unwrap();
            let centreline = cl.data.chunks_exact(3).map(|c| [c[0] as f64, c[1] as f64, c[2] as f64]).collect();
            out.push((format!("{e} step {}", s["index"]), Case { centreline, pole: p, diameter_m: d }));
        }
    }
    out
}

/// Gaussian noise (Box–Muller on a SplitMix64 stream), σ per axis.
fn noisy(c: &[[f64; 3]], sigma: f64, seed: u64) -> Vec<[f64; 3]> {
    let mut rng = rt_config::rng::SplitMix64::new(seed);
    let mut g = || {
        let (u1, u2) = (rng.uniform().max(1e-12), rng.uniform());
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    };
    c.iter().map(|p| [p[0] + sigma * g(), p[1] + sigma * g(), p[2] + sigma * g()]).collect()
}

#[test]
fn a_verdict_survives_1_5_mm_of_noise() {
    let params = CheckParams::default();
    let (mut hitches, mut others) = (0, 0);
    for (name, c) in cases() {
        let clean = check_diagram(&c.centreline, &c.pole, c.diameter_m, &params).unwrap();
        hitches += usize::from(clean.valid && clean.half_hitch);
        others += usize::from(!(clean.valid && clean.half_hitch));
        for seed in 0..20 {
            let n = noisy(&c.centreline, 0.0015, seed);
            let r = check_diagram(&n, &c.pole, c.diameter_m, &params).unwrap_or_else(|e| panic!("{name}, noise seed {seed}: refused: {e}"));
            assert_eq!((r.valid, r.half_hitch), (clean.valid, clean.half_hitch), "{name}, noise seed {seed}: {:?} vs clean {:?}", r.reason, clean.reason);
        }
    }
    // Both verdicts are exercised: the tied states (the last route chords, the dress, the end)
    // and the states before the tuck.
    assert!(hitches >= 2 && others >= 10, "{hitches} tied, {others} not");
}

#[test]
fn noise_that_pushes_samples_into_the_pole_by_the_hole_does_not_invalidate_a_tie() {
    let params = CheckParams::default();
    for (name, c) in cases().into_iter().filter(|(n, _)| n.ends_with("step 9") || n.ends_with("step 12")) {
        let clean = check_diagram(&c.centreline, &c.pole, c.diameter_m, &params).unwrap();
        assert!(clean.valid && clean.half_hitch, "{name}");
        // Every vertex within 2 cm of the pole surface is pushed 1.5 mm towards the axis.
        let mut pushed = c.centreline.clone();
        for p in pushed.iter_mut() {
            let (dx, dy) = (p[0] - c.pole.x_m, p[1] - c.pole.y_m);
            let r = (dx * dx + dy * dy).sqrt();
            if r < c.pole.radius_m + 0.02 && r > 1e-9 {
                p[0] -= 0.0015 * dx / r;
                p[1] -= 0.0015 * dy / r;
            }
        }
        let r = check_diagram(&pushed, &c.pole, c.diameter_m, &params).unwrap();
        assert_eq!((r.valid, r.half_hitch), (true, true), "{name}: {:?}", r.reason);
    }
}

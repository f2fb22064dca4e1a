//! The MuJoCo cell: the rope settles on the table from the hole without passing through itself
//! or the pole, grasps hold and release, and the scene is deterministic per seed.

use hitch_sim::world::{GraspState, World};
use nalgebra::Isometry3;
use rt_config::{InitialStratum, RopeRest, SimConfig};

fn cfg() -> SimConfig {
    SimConfig {
        mujoco_plugin_dir: concat!(env!("CARGO_MANIFEST_DIR"), "/../.native/mujoco_plugin").into(),
        ..SimConfig::default()
    }
}

#[test]
fn rope_settles_from_the_hole_onto_the_table() {
    for (seed, stratum) in [(1, InitialStratum::Uncrossed), (2, InitialStratum::Crossed)] {
        let c = SimConfig { initial_state: stratum, ..cfg() };
        let t0 = std::time::Instant::now();
        let w = World::new(&c, seed, 1.0).unwrap();
        let el = t0.elapsed();
        let mut cl = Vec::new();
        w.centreline(&mut cl);
        let d = w.rope().diameter_m;
        eprintln!(
            "seed {seed} {stratum:?}: settle 1 s took {el:?}; speed {:.4} m/s; min nonadjacent {:.4} m; penetration {:.5} m; first {:?} last {:?}",
            w.max_rope_speed_m_s(),
            w.min_nonadjacent_distance_m(),
            w.max_penetration_m(),
            cl[0],
            cl[cl.len() - 1]
        );
        assert_eq!(cl.len(), c.rope_segments + 1);
        assert!(w.min_nonadjacent_distance_m() > 0.8 * d, "rope passes through itself");
        assert!(w.max_penetration_m() < 0.1 * d, "deep penetration {}", w.max_penetration_m());
        // Rope lies on the table: the far part rests at z ≈ r.
        let far = &cl[cl.len() / 2..];
        assert!(far.iter().all(|p| p[2] > -0.002 && p[2] < 3.0 * d), "{far:?}");
        assert!(w.max_rope_speed_m_s() < 0.05, "not settled: {}", w.max_rope_speed_m_s());
    }
}

#[test]
fn a_short_rope_has_a_crossed_initial_state_too() {
    // The loop is drawn in proportion to the rope: a 0.5 m rope (the snug scenario) crosses
    // itself once as well (drawn where a 1 m rope's lies, its loop would lie past the end).
    let c = SimConfig { initial_state: InitialStratum::Crossed, ..hitch_sim::world::snug_config(cfg()) };
    let w = World::new(&c, 2, 0.5).unwrap();
    let mut cl = Vec::new();
    w.centreline(&mut cl);
    let cross = |a: [f64; 3], b: [f64; 3], p: [f64; 3], q: [f64; 3]| {
        let o = |u: [f64; 3], v: [f64; 3], t: [f64; 3]| (v[0] - u[0]) * (t[1] - u[1]) - (v[1] - u[1]) * (t[0] - u[0]);
        o(a, b, p) * o(a, b, q) < 0.0 && o(p, q, a) * o(p, q, b) < 0.0
    };
    let mut crossings = 0;
    for i in 0..cl.len() - 1 {
        for j in i + 2..cl.len() - 1 {
            crossings += usize::from(cross(cl[i], cl[i + 1], cl[j], cl[j + 1]));
        }
    }
    assert_eq!(crossings, 1, "the settled rope should cross itself once");
    assert!(w.min_nonadjacent_distance_m() > 0.8 * w.rope().diameter_m, "rope passes through itself");
}

#[test]
fn grasp_lifts_a_segment_and_release_drops_it() {
    let mut w = World::new(&cfg(), 3, 0.5).unwrap();
    let k = w.rope().segments * 3 / 4;
    let (a, b) = w.segment_ends(k);
    let mid = nalgebra::center(&a, &b);
    let mut tcp = Isometry3::translation(mid.x, mid.y, mid.z);
    w.step(&tcp, true).unwrap();
    assert_eq!(w.grasp(), GraspState::Holding { segment: k });
    // Lift 10 cm at 5 cm/s (0.1 mm per step).
    for _ in 0..1000 {
        tcp.translation.vector.z += 0.0001;
        w.step(&tcp, true).unwrap();
    }
    let (a2, b2) = w.segment_ends(k);
    let mid2 = nalgebra::center(&a2, &b2);
    eprintln!("lifted segment {k} from z {:.4} to {:.4}; slips {}", mid.z, mid2.z, w.slips);
    assert!((mid2.z - (mid.z + 0.1)).abs() < 0.01, "segment at {mid2:?}");
    assert_eq!(w.grasp(), GraspState::Holding { segment: k });
    for _ in 0..500 {
        w.step(&tcp, false).unwrap();
    }
    let (a3, _) = w.segment_ends(k);
    assert!(a3.z < 0.03, "released rope fell back: {a3:?}");
    assert!(w.min_nonadjacent_distance_m() > 0.8 * w.rope().diameter_m);
}

#[test]
fn a_rope_lifted_by_its_end_bends_more_where_it_remembers_its_initial_loop() {
    // The cable plugin measures bending from the rest shape: by default the shape the seed built
    // the rope in, so the crossed stratum's 2π loop is stress-free and a rope hanging from its
    // end still bends there; with `rope_rest = "straight"` it hangs straighter (the `[sim]`
    // defaults' 1 m world, soft contact: the memory does not depend on the snug scenario's keys).
    let turning = |rest: RopeRest| {
        let c = SimConfig { initial_state: InitialStratum::Crossed, rope_rest: rest, ..cfg() };
        let mut w = World::new(&c, 2, 0.3).unwrap();
        let k = w.rope().segments - 1;
        let (a, b) = w.segment_ends(k);
        let mut tcp = Isometry3::translation((a.x + b.x) / 2.0, (a.y + b.y) / 2.0, (a.z + b.z) / 2.0);
        w.step(&tcp, true).unwrap();
        assert_eq!(w.grasp(), GraspState::Holding { segment: k });
        // Up 0.5 m at 15 cm/s (the 1 m rope still slack from the hole), then 1 s to stop swinging.
        for _ in 0..1667 {
            tcp.translation.vector.z += 0.0003;
            w.step(&tcp, true).unwrap();
        }
        for _ in 0..500 {
            w.step(&tcp, true).unwrap();
        }
        assert_eq!(w.grasp(), GraspState::Holding { segment: k });
        // Total turning of the tangent along the hanging part (above 5 cm), rad.
        let mut cl = Vec::new();
        w.centreline(&mut cl);
        let dirs: Vec<nalgebra::Vector3<f64>> = cl.windows(2).filter(|p| p[0][2] > 0.05).map(|p| nalgebra::Vector3::new(p[1][0] - p[0][0], p[1][1] - p[0][1], p[1][2] - p[0][2]).normalize()).collect();
        dirs.windows(2).map(|d| d[0].dot(&d[1]).clamp(-1.0, 1.0).acos()).sum::<f64>()
    };
    let (initial, straight) = (turning(RopeRest::Initial), turning(RopeRest::Straight));
    eprintln!("hanging rope's total turning: initial rest {initial:.2} rad, straight rest {straight:.2} rad");
    // Measured: 2.68 against 1.97 rad (the bend out of the hole is common to both; the tension
    // of the hanging rope pulls most of the loop out).
    assert!(initial > straight + 0.35, "initial rest {initial} rad, straight rest {straight} rad");
}

#[test]
fn same_seed_same_rope() {
    let mut a = Vec::new();
    let mut b = Vec::new();
    World::new(&cfg(), 7, 0.2).unwrap().centreline(&mut a);
    World::new(&cfg(), 7, 0.2).unwrap().centreline(&mut b);
    assert_eq!(a, b);
    let mut c = Vec::new();
    World::new(&cfg(), 8, 0.2).unwrap().centreline(&mut c);
    assert_ne!(a, c);
}

#[test]
fn a_scripted_pick_place_sequence_is_deterministic_for_a_seed() {
    use hitch_sim::scripted::{ExecParams, Executor, PickPlace};
    let run = |seed: u64| {
        let mut w = World::new(&cfg(), seed, 0.3).unwrap();
        let mut ex = Executor::new([0.6, 0.1], ExecParams { settle_s: 0.1, ..ExecParams::default() });
        let n = w.rope().segments;
        let seg = w.rope().segment_m();
        for (k, dx) in [(n * 3 / 4, 0.05), (n / 2, -0.04)] {
            let (a, b) = w.segment_ends(k);
            let c = nalgebra::center(&a, &b);
            let a = PickPlace {
                pick_arc_m: (k as f64 + 0.5) * seg,
                via_xy_m: vec![],
                via_z_m: vec![],
                place_xy_m: [c.x + dx, c.y + 0.03],
                transport_z_m: 0.02,
                theta_rad: 0.3,
                exit_z_m: None,
            };
            assert!(ex.run(&mut w, &a).unwrap(), "grasp held");
        }
        let mut cl = Vec::new();
        w.centreline(&mut cl);
        (cl, ex.monitor.min_segment_distance_m, w.rope().diameter_m)
    };
    let (a, min_a, d) = run(11);
    let (b, _, _) = run(11);
    assert_eq!(a, b, "same seed, same actions → same rope, bit for bit");
    assert!(min_a > 0.8 * d, "interpenetration monitor: {min_a}");
    let (c, _, _) = run(12);
    assert_ne!(a, c);
}

//! Issue 4: a scripted ground-truth sequence of pick–place actions ties a half hitch that the
//! checker accepts; its negative controls (end laid over, tuck skipped, ¾ wrap) are rejected;
//! the same seed gives the same rope bit for bit. And the pull test ("holds", docs/sim.md: the
//! standing part pulled where it enters the turn, rope–table friction lowered for the test):
//! an untucked wrap fails it. The tie does not pass the pull test yet (ignored test below).

use hitch_sim::hitch_test::{diagram, pull_test, PullTest};
use hitch_sim::scripted::{ExecParams, Executor, HalfHitchPlan, TieOutcome, TieVariant};
use hitch_sim::world::World;
use rt_config::SimConfig;

fn cfg() -> SimConfig {
    SimConfig {
        mujoco_plugin_dir: concat!(env!("CARGO_MANIFEST_DIR"), "/../.native/mujoco_plugin").into(),
        ..SimConfig::default()
    }
}

struct Tie {
    world: World,
    ex: Executor,
    plan: HalfHitchPlan,
    out: TieOutcome,
    centreline: Vec<[f64; 3]>,
}

fn tie(seed: u64, variant: TieVariant) -> Tie {
    let t0 = std::time::Instant::now();
    let mut world = World::new(&cfg(), seed, 1.0).unwrap();
    let plan = HalfHitchPlan { variant, ..HalfHitchPlan::default() };
    let mut ex = Executor::new([0.6, 0.0], ExecParams::default());
    let out = plan.execute(&mut world, &mut ex).unwrap();
    let mut centreline = Vec::new();
    world.centreline(&mut centreline);
    eprintln!(
        "seed {seed} {variant:?}: {} actions, all held {}, sim {:.1} s in {:.1} s, min segment distance {:.4} m",
        out.actions,
        out.all_held,
        world.time_s(),
        t0.elapsed().as_secs_f64(),
        ex.monitor.min_segment_distance_m
    );
    Tie { world, ex, plan, out, centreline }
}

#[test]
fn a_scripted_half_hitch_is_formed_and_its_negative_controls_are_rejected() {
    for seed in [1, 2, 3] {
        let t = tie(seed, TieVariant::HalfHitch);
        let d = t.world.rope().diameter_m;
        let r = diagram(&t.world);
        eprintln!("  {r:?}");
        assert!(r.valid && r.half_hitch, "seed {seed}: not a half hitch: {r:?}");
        assert!(r.tail_m.unwrap() >= 0.03);
        assert!(t.out.all_held, "seed {seed}: a grasp slipped");
        assert!(t.ex.monitor.min_segment_distance_m > 0.8 * d, "seed {seed}: interpenetration {}", t.ex.monitor.min_segment_distance_m);
        if seed == 1 {
            let again = tie(seed, TieVariant::HalfHitch);
            assert_eq!(t.centreline, again.centreline, "same seed, same tie → same rope, bit for bit");
        }
    }
    for variant in [TieVariant::EndOver, TieVariant::TuckSkipped, TieVariant::ThreeQuarter] {
        let t = tie(1, variant);
        let r = diagram(&t.world);
        eprintln!("  {r:?}");
        assert!(!r.half_hitch, "{variant:?} accepted: {r:?}");
        assert!(t.ex.monitor.min_segment_distance_m > 0.8 * t.world.rope().diameter_m, "{variant:?}: interpenetration");
    }
}

#[test]
fn the_pull_test_rejects_an_untucked_wrap() {
    let mut t = tie(1, TieVariant::TuckSkipped);
    let f = t.plan.frame_with_sense(&t.world, t.out.sense);
    let mu = t.world.table_friction();
    let p = pull_test(&mut t.world, &mut t.ex, &f, &PullTest::default()).unwrap();
    eprintln!("{p:?}");
    assert_eq!(t.world.table_friction(), mu, "the pull test restores the table's friction");
    assert!(!p.holds);
    assert!(p.end_move_m > PullTest::default().max_end_move_m, "the untucked end slides: {p:?}");
}

#[test]
#[ignore = "the scripted tie is formed but does not hold yet: under the standing-part pull the end slides ~10 cm back through the nip, whose over strand (the slack standing part at the hole) carries no load (docs/sim.md, 'Pull test')"]
fn a_scripted_half_hitch_holds_under_the_pull_test() {
    let mut t = tie(1, TieVariant::HalfHitch);
    let f = t.plan.frame_with_sense(&t.world, t.out.sense);
    let p = pull_test(&mut t.world, &mut t.ex, &f, &PullTest::default()).unwrap();
    eprintln!("{p:?}");
    assert!(p.holds, "{:?}", p.reasons);
}

/// The fourth round's snug tie (docs/sim.md, "Fourth round"): 0.5 m rope, hole at 18 mm, stiff
/// rope–rope contact with 100 CG iterations and rope friction 1.0 (`PhysicsOptions::snug`),
/// `HalfHitchPlan::snug`, and the pull test judged by the rope drawn through the nip
/// (`PullTest::snug`). Its tuck-skipped control must fail the same test.
#[test]
#[ignore = "closest yet, not passing: seed 1 goes taut (the grasp slips at its force limit), stays a half hitch under load and after, 1.7 cm through the nip, but the winding changes 0.27 turns (> 0.25, the 18 cm tail swings); seeds 2-4 draw 2.0-2.2 cm through, seed 5 8.5 cm, and the grip is sensitive to the pull-through (5.4 cm on seed 3 at 7.5 mm lag) (docs/sim.md, 'Fourth round'); fails after 32 s in the test profile"]
fn a_snug_half_hitch_holds_under_the_pull_test() {
    use hitch_sim::world::PhysicsOptions;
    let mut c = cfg();
    c.rope_length_m = 0.5;
    c.hole_height_m = 0.018;
    for (variant, must_hold) in [(TieVariant::HalfHitch, true), (TieVariant::TuckSkipped, false)] {
        let mut world = World::new_with(&c, 1, 1.0, &PhysicsOptions::snug()).unwrap();
        let plan = HalfHitchPlan { variant, ..HalfHitchPlan::snug() };
        let mut ex = Executor::new([0.6, 0.0], ExecParams::default());
        let out = plan.execute(&mut world, &mut ex).unwrap();
        let r = diagram(&world);
        assert_eq!(r.half_hitch, must_hold, "{variant:?}: {r:?}");
        if must_hold {
            assert!(out.all_held && ex.monitor.min_segment_distance_m > 0.8 * world.rope().diameter_m);
        }
        let f = plan.frame_with_sense(&world, out.sense);
        let p = pull_test(&mut world, &mut ex, &f, &PullTest::snug()).unwrap();
        eprintln!("{variant:?}: {p:?}");
        assert_eq!(p.holds, must_hold, "{variant:?}: {:?}", p.reasons);
    }
}

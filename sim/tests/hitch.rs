//! Issue 4: a scripted ground-truth sequence of pick–place actions ties a half hitch that the
//! checker accepts; its negative controls (end laid over, tuck skipped, ¾ wrap) are rejected;
//! the same seed gives the same rope bit for bit. And the pull test ("holds", docs/sim.md: the
//! standing part pulled where it enters the turn, rope–table friction lowered for the test):
//! an untucked wrap fails it. The snug tie in the snug world (`snug_config`: stiff rope–rope
//! contact, the world of configs/sim.toml) holds under the snug pull test, and its negative
//! controls do not; the soft-contact tie of `SimConfig::default()` slides (it is no config's
//! world any more).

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

/// Ties `variant` of `HalfHitchPlan::snug` in the snug scenario and runs `PullTest::snug` (the
/// turn grasped half a turn round and pulled radially up to 10 cm or 5 N, held 2 s; slip judged
/// by the rope drawn through the nip and the turn's winding up to the nip).
fn snug_tie_and_pull(variant: TieVariant) -> (hitch_checker::DiagramReport, TieOutcome, f64, hitch_sim::hitch_test::PullReport) {
    let mut world = World::new(&hitch_sim::world::snug_config(cfg()), 1, 1.0).unwrap();
    let plan = HalfHitchPlan { variant, ..HalfHitchPlan::snug() };
    let mut ex = Executor::new([0.6, 0.0], ExecParams::default());
    let out = plan.execute(&mut world, &mut ex).unwrap();
    let r = diagram(&world);
    let tie_min_m = ex.monitor.min_segment_distance_m;
    let f = plan.frame_with_sense(&world, out.sense);
    let p = pull_test(&mut world, &mut ex, &f, &PullTest::snug()).unwrap();
    eprintln!("{variant:?}: {r:?}\n{p:?}");
    (r, out, tie_min_m, p)
}

/// Formed and holds: the snug tie is a half hitch, every grasp held, no interpenetration, and
/// under the pull it goes taut (the load reaches 5 N), stays a half hitch, draws ≤ 2 cm through
/// the nip and the turn does not unwind.
#[test]
fn a_snug_half_hitch_holds_under_the_pull_test() {
    let (r, out, tie_min_m, p) = snug_tie_and_pull(TieVariant::HalfHitch);
    assert!(r.half_hitch, "{r:?}");
    let d = hitch_sim::world::snug_config(cfg()).rope_diameter_m;
    assert!(out.all_held && tie_min_m > 0.8 * d, "held {}, min segment distance {tie_min_m}", out.all_held);
    assert!(p.holds, "{:?}", p.reasons);
    let limit_n = PullTest::snug().max_force_n.unwrap_or(f64::INFINITY);
    assert!(p.max_force_n >= limit_n && !p.slipped, "taut to the load limit, grasp held: {p:?}");
}

/// The negative controls in the same scenario fail the same pull test.
#[test]
fn snug_negative_controls_do_not_hold() {
    for variant in [TieVariant::TuckSkipped, TieVariant::EndOver, TieVariant::ThreeQuarter] {
        let (r, _, _, p) = snug_tie_and_pull(variant);
        assert!(!r.half_hitch, "{variant:?} formed: {r:?}");
        assert!(!p.holds, "{variant:?} held: {p:?}");
        // Not only the diagram: without a nip and with a full turn missing the rope slides
        // under the load (the tied one reaches the grasp's force limit). The end laid over a
        // 1.45-turn wrap does grip by capstan; only the diagram rejects it.
        if variant != TieVariant::EndOver {
            let limit_n = PullTest::snug().max_force_n.unwrap_or(f64::INFINITY);
            assert!(p.max_force_n < 0.5 * limit_n, "{variant:?} went taut: {p:?}");
        }
    }
}

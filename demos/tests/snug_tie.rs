//! The expert's tie holds in the snug scenario (configs/sim_snug.toml: stiff rope–rope contact):
//! an episode through the servo's RTDE client, as `hitch demos` records it, is formed and passes
//! the pull test; the same world with the soft-contact tie (tuck under the hole leg, no dress)
//! is formed but does not hold. Two episodes, one per test (in parallel), ~2–4 min in a debug
//! build (100 solver iterations).

use hitch_demos::episode::{generate, DemoConfig};
use hitch_demos::expert::ExpertParams;
use rt_config::{Config, SimConfig};
use std::path::Path;

fn snug_config() -> DemoConfig {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let cfg = Config::load(&root.join("configs/sim_snug.toml")).expect("configs/sim_snug.toml");
    let sim = SimConfig { mujoco_plugin_dir: root.join(".native/mujoco_plugin"), ..cfg.sim.clone() };
    DemoConfig::new(sim, cfg.perception.clone())
}

#[test]
fn the_snug_expert_tie_holds() {
    let cfg = snug_config();
    assert!(cfg.expert.dress_m > 0.0, "stiff contact picks the snug tie");
    let dir = tempfile::tempdir().unwrap();
    let m = generate(&cfg, 1, 3, dir.path(), 1, &|_, _, _| {}).unwrap();
    assert!(m.errors.is_empty(), "{:?}", m.errors);
    let e = &m.episodes[0];
    assert!(e.formed, "seed 3: {:?}", e.stop);
    assert_eq!(e.holds, Some(true), "seed 3: {:?}", e.holds_reasons);
}

/// Negative control: the tie tucked only under the hole leg, undressed, in the same world.
#[test]
fn the_loose_tie_does_not_hold_in_the_same_world() {
    let loose = DemoConfig { expert: ExpertParams::default(), ..snug_config() };
    let dir = tempfile::tempdir().unwrap();
    let m = generate(&loose, 1, 1, dir.path(), 1, &|_, _, _| {}).unwrap();
    assert!(m.errors.is_empty(), "{:?}", m.errors);
    let e = &m.episodes[0];
    assert!(e.formed, "loose tie, seed 1: {:?}", e.stop);
    assert_eq!(e.holds, Some(false), "the loose tie should slide");
}

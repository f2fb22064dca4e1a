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

/// Seed 8's route ends early (437°: no clear chord), so its end still lies short after the
/// first dress (488°); with one dress that tie slid 3.9 cm through the nip (run E), with the
/// second it holds.
#[test]
fn the_snug_expert_tie_holds() {
    let cfg = snug_config();
    assert!(cfg.expert.dress_m > 0.0 && cfg.expert.dresses == 2, "stiff contact picks the snug tie");
    let dir = tempfile::tempdir().unwrap();
    let m = generate(&cfg, 1, 8, dir.path(), 1, &|_, _, _| {}).unwrap();
    assert!(m.errors.is_empty(), "{:?}", m.errors);
    let e = &m.episodes[0];
    assert!(e.formed, "seed 8: {:?}", e.stop);
    let ep: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.path().join(&e.dir).join("episode.json")).unwrap()).unwrap();
    let dresses = ep["steps"].as_array().unwrap().iter().filter(|s| s["action"]["phase"] == "dress").count();
    assert_eq!(dresses, 2, "seed 8 is dressed twice");
    assert_eq!(e.holds, Some(true), "seed 8: {:?}", e.holds_reasons);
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

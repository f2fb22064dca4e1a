//! The expert's tie holds in the default world (configs/sim.toml: stiff rope–rope contact):
//! an episode from the crossed stratum through the servo's RTDE client, as `hitch demos` records
//! it, is straightened, formed and passes the pull test. The pull test's negative controls in this
//! world (untucked wraps, loose tucks) are sim/tests/hitch.rs. One episode, ~2–4 min in a debug
//! build (100 solver iterations).

use hitch_demos::episode::{generate, DemoConfig};
use rt_config::{Config, SimConfig};
use std::path::Path;

fn snug_config() -> DemoConfig {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let cfg = Config::load(&root.join("configs/sim.toml")).expect("configs/sim.toml");
    let sim = SimConfig { mujoco_plugin_dir: root.join(".native/mujoco_plugin"), ..cfg.sim.clone() };
    DemoConfig::new(sim, cfg.perception.clone(), &cfg.policy)
}

/// Seed 12 from the crossed stratum: the straighten pulls its curl out, the route goes round and
/// under the standing part, one dress (two at most) draws the slack through; then it holds.
/// With the rope remembering its initial shape (`rope_rest = "initial"`) this seed's end went
/// past the route without a half hitch (`REST=initial RTDE=1 expert_tie 12 1 crossed`): the curl
/// came back as the end was carried.
#[test]
fn the_snug_expert_ties_a_crossed_rope_that_holds() {
    let mut cfg = snug_config();
    assert!(cfg.expert.dress_m > 0.0 && cfg.expert.dresses == 2 && cfg.expert.skip_laid, "stiff contact picks the snug tie");
    assert_eq!(cfg.sim.rope_rest, rt_config::RopeRest::Straight, "configs/sim.toml's rope has no set");
    cfg.sim.initial_state = rt_config::InitialStratum::Crossed;
    let dir = tempfile::tempdir().unwrap();
    let m = generate(&cfg, 1, 12, dir.path(), 1, &|_, _, _| {}).unwrap();
    assert!(m.errors.is_empty(), "{:?}", m.errors);
    let e = &m.episodes[0];
    assert!(e.formed, "seed 12: {:?}", e.stop);
    let ep: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.path().join(&e.dir).join("episode.json")).unwrap()).unwrap();
    let phases: Vec<&str> = ep["steps"].as_array().unwrap().iter().filter_map(|s| s["action"]["phase"].as_str()).collect();
    assert_eq!(phases.first(), Some(&"straighten"), "{phases:?}");
    assert_eq!(phases.last(), Some(&"dress"), "{phases:?}");
    assert_eq!(phases.iter().filter(|p| **p == "dress").count(), 1, "seed 12 is dressed once (its end lies past 505°): {phases:?}");
    assert!(!phases.contains(&"lay"), "the straighten laid the standing part: {phases:?}");
    assert_eq!(e.holds, Some(true), "seed 12: {:?}", e.holds_reasons);
}

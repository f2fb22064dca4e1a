//! Demonstration episodes in the simulated cell, through the servo's RTDE client in lock-step:
//! regenerating the committed fixture's first episode (seed 1, recorded among 100 episodes on two
//! workers) from its seed alone reproduces it exactly — every label, checker state, sim time and
//! observation — and each action is in the policy's action space, labelled against its own
//! observation. One episode, ~2 min in a debug build.

use hitch_demos::episode::{generate, DemoConfig};
use hitch_npy::npz::read_member;
use rt_config::{Config, SimConfig};
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn demo_config() -> DemoConfig {
    let cfg = Config::load(&root().join("configs/sim.toml")).expect("configs/sim.toml");
    let sim = SimConfig { mujoco_plugin_dir: root().join(".native/mujoco_plugin"), ..cfg.sim.clone() };
    let mut d = DemoConfig::new(sim, cfg.perception.clone(), &cfg.policy);
    // The pull test runs after the last observation (sim/tests/hitch.rs tests it); the steps are
    // what is compared here.
    d.pull_test = false;
    d
}

fn json(p: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))).unwrap()
}

#[test]
fn regenerating_the_fixtures_first_episode_reproduces_it_and_every_label_matches_its_observation() {
    let cfg = demo_config();
    let out = tempfile::tempdir().unwrap();
    let m = generate(&cfg, 1, 1, out.path(), 1, &|_, _, _| {}).unwrap();
    assert!(m.errors.is_empty(), "{:?}", m.errors);
    let e = &m.episodes[0];
    assert_eq!((e.seed, e.stratum, e.policy), (1, "uncrossed", "expert"));
    assert!(e.formed, "seed 1: {:?}", e.stop);
    assert_eq!(e.unquantized_actions, 0, "every action in the policy's action space");
    let fixture = root().join("tests/fixtures/demos/episode_0000");
    let (got, want) = (json(&out.path().join(&e.dir).join("episode.json")), json(&fixture.join("episode.json")));
    assert_eq!(got["steps"], want["steps"], "labels, checker states and sim times identical");
    assert_eq!(got["action_space"], want["action_space"]);
    let steps = got["steps"].as_array().unwrap();
    assert_eq!(steps.len() as u32, e.actions + 1, "one observation per action, plus the final one");
    for (i, s) in steps.iter().enumerate() {
        let name = s["observation"].as_str().unwrap();
        let (a, b) = (out.path().join(&e.dir).join(name), fixture.join(name));
        for member in ["keypoints", "keypoint_pixels", "keypoint_grasp_yaw", "centreline"] {
            assert_eq!(read_member::<f32>(&a, member).unwrap(), read_member::<f32>(&b, member).unwrap(), "step {i}: {member}");
        }
        assert!(read_member::<u8>(&a, "rgb").unwrap() == read_member::<u8>(&b, "rgb").unwrap(), "step {i}: the rendered image");
        assert!(read_member::<u16>(&a, "depth").unwrap() == read_member::<u16>(&b, "depth").unwrap(), "step {i}: depth");
        let last = i + 1 == steps.len();
        assert_eq!(s["done"], last, "done only on the observation after the last action");
        if last {
            continue;
        }
        // The label is the keypoint of *this* observation nearest the expert's pick, and the arm
        // grasped under that keypoint (the policy's action space; tests/python/check_demos.py
        // checks θ and the place the same way on the whole fixture).
        let act = &s["action"];
        let f = |key: &str| -> Vec<f64> { act[key].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect() };
        let kp = read_member::<f32>(&a, "keypoints").unwrap();
        assert_eq!(kp.shape, vec![20, 3], "step {i}: {}", s["keypoint_detail"]);
        let pick = f("expert_pick_m");
        let d = |k: usize| ((0..3).map(|j| (kp.data[k * 3 + j] as f64 - pick[j]).powi(2)).sum::<f64>()).sqrt();
        let best = (0..20).min_by(|&x, &y| d(x).total_cmp(&d(y))).unwrap();
        assert_eq!(act["pick_index"].as_u64(), Some(best as u64), "step {i}");
        assert_eq!(act["pick_flagged"], d(best) > cfg.pick_label_max_m);
        let k = &kp.data[best * 3..best * 3 + 3];
        let want = [k[0] as f64, k[1] as f64, k[2] as f64 - cfg.action_space.pick_depth_m];
        // (JSON numbers read back to the last bit or so.)
        assert!(f("pick_m").iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-12), "step {i}: {:?} vs {want:?}", f("pick_m"));
        let bin = act["rotation_bin"].as_u64().unwrap() as u32;
        assert!((act["theta_rad"].as_f64().unwrap() - cfg.action_space.theta_of_bin(bin)).abs() < 1e-12);
        let cell = act["place_cell"].as_array().unwrap();
        let c = hitch_policy::Cell { row: cell[0].as_u64().unwrap() as u32, col: cell[1].as_u64().unwrap() as u32 };
        assert!(f("place_pixel_uv").iter().zip(cfg.action_space.pixel_of_cell(c)).all(|(a, b)| (a - b).abs() < 1e-9));
    }
    assert_eq!(steps.last().unwrap()["checker"]["half_hitch"], true);
}

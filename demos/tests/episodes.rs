//! Demonstration episodes in the simulated cell, through the servo's RTDE client in lock-step:
//! the expert ties a half hitch in the policy's action space; the recording is complete and
//! consistent (labels against the recorded observation); an episode is the same whatever the
//! number of workers (deterministic per seed). ~1 min in a debug build.

use hitch_demos::episode::{generate, DemoConfig};
use hitch_npy::npz::read_member;
use rt_config::{Config, SimConfig};
use std::path::Path;

fn demo_config() -> DemoConfig {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let cfg = Config::load(&root.join("configs/sim.toml")).expect("configs/sim.toml");
    let sim = SimConfig { mujoco_plugin_dir: root.join(".native/mujoco_plugin"), ..cfg.sim.clone() };
    let mut d = DemoConfig::new(sim, cfg.perception.clone(), &cfg.policy);
    // The pull test is the sim crate's business (sim/tests/hitch.rs); here the recording.
    d.pull_test = false;
    d
}

fn json(p: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))).unwrap()
}

#[test]
fn two_workers_record_the_same_episodes_as_one_and_every_label_matches_its_observation() {
    let cfg = demo_config();
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    // Seeds 3 (uncrossed) and 4 (crossed) on two workers; seed 4 again alone.
    let m = generate(&cfg, 2, 3, a.path(), 2, &|_, _, _| {}).unwrap();
    assert!(m.errors.is_empty(), "{:?}", m.errors);
    assert_eq!(m.episodes.iter().map(|e| (e.seed, e.stratum)).collect::<Vec<_>>(), vec![(3, "uncrossed"), (4, "crossed")]);
    let single = generate(&cfg, 1, 4, b.path(), 1, &|_, _, _| {}).unwrap();

    let manifest = json(&a.path().join("manifest.json"));
    assert_eq!(manifest["format"], "robohitch-demos");
    assert_eq!(manifest["episodes"].as_array().unwrap().len(), 2);
    for e in &m.episodes {
        assert!(e.formed, "seed {}: {:?}", e.seed, e.stop);
        assert!((4..=8).contains(&e.actions), "seed {}: {} actions", e.seed, e.actions);
        assert_eq!(e.holds, None, "pull test off");
        let dir = a.path().join(&e.dir);
        let ep = json(&dir.join("episode.json"));
        let steps = ep["steps"].as_array().unwrap();
        assert_eq!(steps.len() as u32, e.actions + 1, "one observation per action, plus the final one");
        for (i, s) in steps.iter().enumerate() {
            let last = i + 1 == steps.len();
            assert_eq!(s["done"], last, "done only on the observation after the last action");
            assert_eq!(s["action"].is_null(), last);
            let z = dir.join(s["observation"].as_str().unwrap());
            let rgb = read_member::<u8>(&z, "rgb").unwrap();
            assert_eq!(rgb.shape, vec![480, 640, 3]);
            assert!(rgb.data.iter().any(|&v| v != 0), "a rendered image");
            assert_eq!(read_member::<u16>(&z, "depth").unwrap().shape, vec![480, 640]);
            let kp = read_member::<f32>(&z, "keypoints").unwrap();
            assert_eq!(s["keypoint_status"], "valid", "step {i}: {}", s["keypoint_detail"]);
            assert_eq!(kp.shape, vec![20, 3]);
            if last {
                continue;
            }
            let act = &s["action"];
            // The pick label is the keypoint of *this* observation nearest the expert's pick,
            // and the arm grasped that keypoint (the policy's action space).
            let f = |key: &str| -> Vec<f64> { act[key].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect() };
            assert_eq!(act["quantized"], true, "step {i}: {}", act["quantize_error"]);
            let pick = f("expert_pick_m");
            let d = |k: usize| ((0..3).map(|j| (kp.data[k * 3 + j] as f64 - pick[j]).powi(2)).sum::<f64>()).sqrt();
            let best = (0..20).min_by(|&x, &y| d(x).total_cmp(&d(y))).unwrap();
            assert_eq!(act["pick_index"].as_u64(), Some(best as u64), "step {i}");
            assert!((act["pick_keypoint_distance_m"].as_f64().unwrap() - d(best)).abs() < 1e-6);
            assert_eq!(act["pick_flagged"], d(best) > cfg.pick_label_max_m);
            assert_eq!(f("pick_m"), (0..3).map(|j| kp.data[best * 3 + j] as f64).collect::<Vec<_>>());
            // θ executed is its bin's centre, within half a bin of the expert's.
            let theta = act["theta_rad"].as_f64().unwrap();
            let bin = act["rotation_bin"].as_u64().unwrap() as u32;
            assert_eq!(theta, cfg.action_space.theta_of_bin(bin));
            let half_bin = std::f64::consts::PI / (cfg.action_space.rotation_bins - 1) as f64 / 2.0;
            assert!((theta - act["expert_theta_rad"].as_f64().unwrap()).abs() <= half_bin + 1e-9);
            // The place is its cell's centre, on the place plane, half a cell from the expert's.
            let cell = act["place_cell"].as_array().unwrap();
            let c = hitch_policy::Cell { row: cell[0].as_u64().unwrap() as u32, col: cell[1].as_u64().unwrap() as u32 };
            assert_eq!(f("place_pixel_uv"), cfg.action_space.pixel_of_cell(c).to_vec());
            let (uv, euv) = (f("place_pixel_uv"), f("expert_place_pixel_uv"));
            assert!((uv[0] - euv[0]).abs() <= cfg.action_space.cell_px / 2.0 + 1e-9 && (uv[1] - euv[1]).abs() <= cfg.action_space.cell_px / 2.0 + 1e-9);
            assert!((f("place_m")[2] - cfg.action_space.place_height_m).abs() < 1e-9);
            assert_eq!(act["held"], true, "step {i}: the grasp held");
        }
        let final_checker = &steps.last().unwrap()["checker"];
        assert_eq!(final_checker["half_hitch"], true);
    }
    // Deterministic: seed 4 on its own worker gives the same episode as beside seed 3.
    let (x, y) = (&m.episodes[1], &single.episodes[0]);
    assert_eq!((x.seed, x.actions, x.formed), (y.seed, y.actions, y.formed));
    let (ea, eb) = (json(&a.path().join(&x.dir).join("episode.json")), json(&b.path().join(&y.dir).join("episode.json")));
    assert_eq!(ea["steps"], eb["steps"], "labels, checker states and sim times identical");
    let last = format!("step_{:03}.npz", x.actions);
    for name in ["centreline", "keypoints"] {
        let p = read_member::<f32>(&a.path().join(&x.dir).join(&last), name).unwrap();
        let q = read_member::<f32>(&b.path().join(&y.dir).join(&last), name).unwrap();
        assert_eq!(p, q, "{name} of the last observation bit-identical");
    }
    let p = read_member::<u8>(&a.path().join(&x.dir).join(&last), "rgb").unwrap();
    let q = read_member::<u8>(&b.path().join(&y.dir).join(&last), "rgb").unwrap();
    assert!(p == q, "the rendered image is identical");
}

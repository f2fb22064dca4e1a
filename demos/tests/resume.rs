//! The resumable expert: from each recorded state of the committed fixture alone (the
//! ground-truth centreline and the pole, no seed history, no plan), `Expert::resume` decides the
//! phase the expert was in and labels the state as the expert did when it recorded it; this is
//! what `hitch dagger` does to the states a policy visits.

use hitch_demos::dagger::relabel;
use hitch_demos::episode::DemoConfig;
use rt_config::{Config, SimConfig};
use std::path::Path;

#[test]
fn an_expert_resumed_from_each_recorded_state_labels_it_as_the_recording_expert_did() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let cfg = Config::load(&root.join("configs/sim.toml")).unwrap();
    let d = DemoConfig::new(SimConfig { mujoco_plugin_dir: root.join(".native/mujoco_plugin"), ..cfg.sim.clone() }, cfg.perception.clone(), &cfg.policy);
    let out = tempfile::tempdir().unwrap();
    let fixture = root.join("tests/fixtures/demos");
    let s = relabel(&d.expert, &d.action_space, d.pick_label_max_m, &fixture, out.path()).unwrap();
    assert_eq!((s.episodes, s.skipped), (2, 0), "{s:?}");
    let (mut n, mut same_pick, mut same_bin) = (0, 0, 0);
    for e in ["episode_0000", "episode_0001"] {
        let read = |p: &Path| -> serde_json::Value { serde_json::from_str(&std::fs::read_to_string(p.join(e).join("episode.json")).unwrap()).unwrap() };
        let (a, b) = (read(&fixture), read(out.path()));
        assert_eq!(b["relabelled_by"], "expert");
        for (x, y) in a["steps"].as_array().unwrap().iter().zip(b["steps"].as_array().unwrap()) {
            assert_eq!(x["done"], y["done"], "{e} step {}: done", x["index"]);
            let (ax, ay) = (&x["action"], &y["action"]);
            if ax.is_null() {
                continue;
            }
            n += 1;
            assert_eq!(ax["phase"], ay["phase"], "{e} step {}: the phase from the state alone", x["index"]);
            same_pick += usize::from(ax["pick_index"] == ay["pick_index"]);
            same_bin += usize::from(ax["rotation_bin"] == ay["rotation_bin"]);
            let cell = |v: &serde_json::Value| (v["place_cell"][0].as_i64().unwrap(), v["place_cell"][1].as_i64().unwrap());
            let ((r0, c0), (r1, c1)) = (cell(ax), cell(ay));
            assert!((r0 - r1).abs() <= 8 && (c0 - c1).abs() <= 8, "{e} step {}: place cell {:?} vs {:?}", x["index"], (r0, c0), (r1, c1));
        }
    }
    // The resumed expert has no retry history and no jitter stream: a few labels may differ.
    assert!(same_pick * 10 >= n * 9 && same_bin * 10 >= n * 9, "picks {same_pick}/{n}, bins {same_bin}/{n}");
}

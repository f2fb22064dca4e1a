//! The main job (README: `make run`): the full process set on the simulated cell, in real time,
//! with the scripted expert as the action source — sim → capture → perception → expert → servo
//! over RTDE — ties a half hitch, and the set stops by itself when the expert is done.
//! A tap checks Algorithm 1's protocol on the bus: one action at a time, each computed from a
//! keypoint set captured after the servo reported the arm settled, each answered done.
//! The cell is the snug scenario's (configs/sim.toml's physics keys, with the rope's initial rest
//! shape, not its `rope_rest = "straight"`; `make run` runs configs/sim.toml itself). Slow: ~3.3 min of real time in a debug build.

use hitch_bus::testing::TestDomain;
use hitch_bus::Bus;
use hitch_tests::{bin, logs};
use shared_types::{services, ActionStatus, ActionV2, ExecOutcome, ExecutionStatusV2, KeypointSetV2, ProcessId, SimGroundTruthV2};
use std::collections::BTreeMap;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn config(dir: &std::path::Path, domain: &TestDomain, host: &str) -> std::path::PathBuf {
    let text = format!(
        r#"{header}
[capture]
source = "sim"

[inference]
enabled = false

[expert]
enabled = true

[servo]
robot_host = "{host}"
lift_m = 0.004
# A debug build on a shared 2-core CI machine: the sim can run late by tens of ms and a process
# can be starved for a few hundred (seen once here with another job saturating both cores).
rtde_timeout_ms = 500
heartbeat_timeout_ms = 1000

{sim}"#,
        header = hitch_tests::config_header(dir, &domain.cfg),
        sim = hitch_tests::default_world_sim(host),
    );
    let p = dir.join("set.toml");
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn the_process_set_with_the_expert_ties_a_half_hitch_and_stops() {
    let domain = TestDomain::new("mainjob");
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(tmp.path(), &domain, "127.0.0.46");
    let run_dir = tmp.path().join("run");
    let tap = Bus::open(&domain.cfg, "mainjob-tap", ProcessId::Tool).unwrap();
    let act_sub = tap.subscriber::<ActionV2>(services::ACTION).unwrap();
    let st_sub = tap.subscriber::<ExecutionStatusV2>(services::EXEC_STATUS).unwrap();
    let kp_sub = tap.subscriber::<KeypointSetV2>(services::KEYPOINTS).unwrap();
    let gt_sub = tap.subscriber::<SimGroundTruthV2>(services::SIM_GROUND_TRUTH).unwrap();
    let log = std::fs::File::create(tmp.path().join("up.log")).unwrap();
    let mut up = Command::new(bin("hitch"))
        .args(["up", "--until-exit", "expert", "--duration-s", "420", "--config"])
        .arg(&cfg)
        .arg("--run-dir")
        .arg(&run_dir)
        .stdin(Stdio::null())
        .stdout(log.try_clone().unwrap())
        .stderr(log)
        .spawn()
        .unwrap();

    let mut kp_capture: BTreeMap<u64, u64> = BTreeMap::new(); // keypoint seq → t_capture
    let mut actions: Vec<ActionV2> = Vec::new();
    let mut settled_before: BTreeMap<u64, u64> = BTreeMap::new(); // action seq → last t_settled seen before it
    let mut done: BTreeMap<u64, ExecOutcome> = BTreeMap::new();
    let mut last_settled = 0u64;
    let mut last_gt: Option<Box<SimGroundTruthV2>> = None;
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = up.try_wait().unwrap() {
            break Some(s);
        }
        if t0.elapsed() > Duration::from_secs(480) {
            let _ = up.kill();
            break None;
        }
        std::thread::sleep(Duration::from_millis(5));
        while let Some(k) = kp_sub.receive().unwrap() {
            kp_capture.insert(k.header.seq, k.header.t_capture_ns);
        }
        while let Some(s) = st_sub.receive().unwrap() {
            if s.settled == 1 {
                last_settled = last_settled.max(s.t_settled_ns);
            }
            let o = ExecOutcome::from_u32(s.outcome);
            if s.action_seq != 0 && matches!(o, ExecOutcome::Done | ExecOutcome::Rejected | ExecOutcome::Failed) {
                done.insert(s.action_seq, o);
            }
        }
        while let Some(a) = act_sub.receive().unwrap() {
            settled_before.insert(a.header.seq, last_settled);
            actions.push(*a);
        }
        while let Some(g) = gt_sub.receive().unwrap() {
            last_gt = Some(Box::new(*g));
        }
    };
    let all_logs = format!("{}\n{}", std::fs::read_to_string(tmp.path().join("up.log")).unwrap_or_default(), logs(&run_dir));
    assert!(status.is_some_and(|s| s.success()), "the set did not stop cleanly by itself:\n{all_logs}");
    let outcome: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(run_dir.join("outcome.json")).unwrap_or_default())
        .unwrap_or_else(|e| panic!("outcome.json: {e}\n{all_logs}"));
    assert_eq!(outcome["formed"], true, "{outcome:#}\n{all_logs}");
    assert_eq!(outcome["stop"], serde_json::Value::Null, "{outcome:#}");

    // Algorithm 1 on the bus: every action valid, answered done, computed from a keypoint set
    // captured after the arm was last reported settled, seqs strictly increasing.
    assert!((3..=12).contains(&actions.len()), "{} actions\n{outcome:#}", actions.len());
    assert_eq!(outcome["actions"].as_u64(), Some(actions.len() as u64));
    for (i, a) in actions.iter().enumerate() {
        assert_eq!(a.status_code(), ActionStatus::Valid);
        assert_eq!(a.header.source_id(), ProcessId::Expert);
        if i > 0 {
            assert!(a.header.seq > actions[i - 1].header.seq);
        }
        assert_eq!(done.get(&a.header.seq), Some(&ExecOutcome::Done), "action {} not done", a.header.seq);
        let t_kp = kp_capture.get(&a.keypoints_seq).copied().expect("the action's keypoint set was published");
        assert_eq!(t_kp, a.header.t_capture_ns, "time of validity is the keypoint set's capture");
        let settled = settled_before[&a.header.seq];
        assert!(settled != 0 && t_kp > settled, "action {} from an observation before the arm settled", a.header.seq);
        assert!((a.pick_index as usize) < shared_types::KEYPOINT_CAPACITY, "pick label is a keypoint index");
        assert!(a.place_pixel_uv.iter().all(|v| v.is_finite()));
    }
    // And the checker, on the last ground truth the tap saw, agrees independently.
    let gt = last_gt.expect("ground truth");
    let n = gt.centreline_count as usize;
    let cl: Vec<[f64; 3]> = gt.centreline_m[..n].iter().map(|p| [p[0] as f64, p[1] as f64, p[2] as f64]).collect();
    let pole = hitch_checker::Pole { x_m: gt.pole_x_m as f64, y_m: gt.pole_y_m as f64, radius_m: gt.pole_radius_m as f64 };
    let d = hitch_checker::check_diagram(&cl, &pole, gt.rope_diameter_m as f64, &hitch_checker::CheckParams::default()).unwrap();
    assert!(d.valid && d.half_hitch, "{d:?}");
}

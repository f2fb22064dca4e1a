//! Through the full RTDE path: `hitch servo execute` connects to the simulated cell's controller,
//! uploads robohitch's control program, and executes one pick–rotate–place; the rope moves as
//! planned (checked on the simulator's ground truth), never passing through itself.

use hitch_bus::testing::TestDomain;
use hitch_bus::Bus;
use hitch_tests::{bin, terminate, write_config};
use shared_types::{services, ProcessId, SimGroundTruthV2};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn latest_truth(sub: &hitch_bus::Subscriber<SimGroundTruthV2>, within: Duration) -> SimGroundTruthV2 {
    let t0 = Instant::now();
    let mut last = None;
    while t0.elapsed() < within {
        while let Some(g) = sub.receive().unwrap() {
            last = Some(*g);
        }
        if last.is_some() {
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    last.expect("ground truth from the sim")
}

#[test]
fn an_executed_pick_place_moves_the_rope_as_planned() {
    let domain = TestDomain::new("simservo");
    let tmp = tempfile::tempdir().unwrap();
    let host = "127.0.0.43";
    let sim = format!(
        "\n[sim]\nenabled = true\nbind_ip = \"{host}\"\ncamera_rate_hz = 0.0\ninitial_state = \"uncrossed\"\nmujoco_plugin_dir = \"{}\"\n",
        concat!(env!("CARGO_MANIFEST_DIR"), "/../.native/mujoco_plugin")
    );
    let cfg = write_config(tmp.path(), &domain.cfg, &tmp.path().join("rec"), 15.0, &sim);
    let tap = Bus::open(&domain.cfg, "simservo-tap", ProcessId::Tool).unwrap();
    let gt = tap.subscriber::<SimGroundTruthV2>(services::SIM_GROUND_TRUTH).unwrap();
    let log = tmp.path().join("sim.log");
    let f = std::fs::File::create(&log).unwrap();
    let mut simp = Command::new(bin("hitch"))
        .args(["sim", "--realtime", "--config"])
        .arg(&cfg)
        .stdout(f.try_clone().unwrap())
        .stderr(f)
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while std::net::TcpStream::connect((host, 30004)).is_err() {
        assert!(t0.elapsed() < Duration::from_secs(30), "{}", std::fs::read_to_string(&log).unwrap_or_default());
        std::thread::sleep(Duration::from_millis(50));
    }
    let before = latest_truth(&gt, Duration::from_secs(5));
    let n = before.centreline_count as usize;
    // Pick the rope 70 % along, place it 8 cm further from the pole.
    let k = n * 7 / 10;
    let (a, b) = (before.centreline_m[k], before.centreline_m[k + 1]);
    let pick = [(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0, (a[2] + b[2]) / 2.0];
    let away = [pick[0] - before.pole_x_m, pick[1] - before.pole_y_m];
    let norm = (away[0].powi(2) + away[1].powi(2)).sqrt();
    let place = [pick[0] + 0.08 * away[0] / norm, pick[1] + 0.08 * away[1] / norm, pick[2]];
    let xyz = |p: [f32; 3]| format!("{},{},{}", p[0], p[1], p[2]);
    let out = Command::new(bin("hitch"))
        .args(["servo", "execute", "--host", host, "--theta", "20", "--pick", &xyz(pick), "--place", &xyz(place), "--config"])
        .arg(&cfg)
        .stdin(Stdio::null())
        .output()
        .unwrap();
    std::thread::sleep(Duration::from_millis(700));
    let after = latest_truth(&gt, Duration::from_secs(5));
    let (_, status) = terminate(&mut simp, Duration::from_secs(5));
    let simlog = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(
        out.status.success(),
        "hitch servo execute failed:\n{}\n{}\n--- sim ---\n{simlog}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON line");
    assert_eq!(v["completed"], true);
    // The picked rope point now lies at the place point (within 2 cm), on the table.
    let (a2, b2) = (after.centreline_m[k], after.centreline_m[k + 1]);
    let moved = [(a2[0] + b2[0]) / 2.0, (a2[1] + b2[1]) / 2.0, (a2[2] + b2[2]) / 2.0];
    let err = ((moved[0] - place[0]).powi(2) + (moved[1] - place[1]).powi(2)).sqrt();
    assert!(err < 0.02, "picked point ended at {moved:?}, planned {place:?} ({err:.3} m off)\n{simlog}");
    assert!(moved[2] < 0.02, "rope not back on the table: {moved:?}");
    assert!(after.grasped_segment < 0 && after.gripper_closed == 0, "gripper released the rope");
    assert!(after.min_segment_distance_m > 0.8 * after.rope_diameter_m, "interpenetration");
    assert_eq!(after.protective_stop, 0);
    assert!(status.is_some_and(|s| s.success()), "{simlog}");
    assert!(simlog.contains("ProgramStarted(\"robohitch_control\")"), "{simlog}");
}

//! The launcher starts the real binaries on an isolated iceoryx2 domain; a recorded sequence
//! flows capture → perception → inference → servo; a tap on the bus checks that every hop carries
//! the sequence number and capture time of the frame it came from; SIGTERM stops everything
//! within 2 s and leaves nothing in shared memory. Perception's frame budget is set below its
//! frame time, so every frame is a deadline miss: counted in its heartbeat, shown by `hitch
//! status` and listed in the latency summary.

use hitch_bus::testing::TestDomain;
use hitch_bus::Bus;
use hitch_tests::{bin, launch, logs, terminate, write_config};
use shared_types::{
    services, ActionStatus, ActionV2, ExecOutcome, ExecReason, ExecutionStatusV2, HeartbeatV3, KeypointSetV2,
    KeypointStatus, ProcessId, RgbdFrameV2, RopeCloudHeaderV2, RopePointV2,
};
use std::collections::{BTreeMap, BTreeSet};
use std::process::Command;
use std::time::{Duration, Instant};

#[test]
fn recorded_sequence_flows_through_every_process_and_shuts_down_cleanly() {
    let domain = TestDomain::new("e2e");
    let tmp = tempfile::tempdir().unwrap();
    let rec = tmp.path().join("rec");
    hitch_capture::synthetic::write_recording(&rec, 8, 7, 30.0).unwrap();
    // 1 µs: below any frame's time (segmentation alone takes ≥ 100 µs).
    let config = write_config(tmp.path(), &domain.cfg, &rec, 20.0, "\n[perception]\npublish_cloud = true\nbudget_ms = 0.001\n");
    let run_dir = tmp.path().join("run");

    // The tap subscribes before the set starts, so it sees every message from the first one.
    let tap = Bus::open(&domain.cfg, "e2e-tap", ProcessId::Tool).unwrap();
    let frames_sub = tap.subscriber::<RgbdFrameV2>(services::CAMERA_RGBD).unwrap();
    let kp_sub = tap.subscriber::<KeypointSetV2>(services::KEYPOINTS).unwrap();
    let act_sub = tap.subscriber::<ActionV2>(services::ACTION).unwrap();
    let exec_sub = tap.subscriber::<ExecutionStatusV2>(services::EXEC_STATUS).unwrap();
    let hb_sub = tap.subscriber::<HeartbeatV3>(services::HEARTBEAT).unwrap();
    let cloud_sub = tap.slice_subscriber::<RopePointV2, RopeCloudHeaderV2>(services::ROPE_CLOUD).unwrap();

    let mut up = launch(&config, &run_dir);
    let mut clouds: BTreeMap<u64, (u64, u32)> = BTreeMap::new(); // frame seq → (t_capture, points)
    let mut kp_points: BTreeMap<u64, u32> = BTreeMap::new(); // frame seq → rope points

    let mut frames: BTreeMap<u64, u64> = BTreeMap::new(); // seq → t_capture
    let mut kps: BTreeMap<u64, (u64, u64)> = BTreeMap::new(); // kp seq → (frame seq, t_capture)
    let mut acts: BTreeMap<u64, (u64, u64, u64)> = BTreeMap::new(); // action seq → (kp seq, frame seq, t)
    let mut answered: BTreeMap<u64, (u64, u64)> = BTreeMap::new(); // action seq → (frame seq, t)
    let mut heartbeats: BTreeSet<ProcessId> = BTreeSet::new();
    let mut misses: BTreeMap<ProcessId, u64> = BTreeMap::new();
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(20) && (answered.len() < 12 || heartbeats.len() < 5) {
        std::thread::sleep(Duration::from_millis(3));
        while let Some(f) = frames_sub.receive().unwrap() {
            assert_eq!(f.header.source_id(), ProcessId::Capture);
            assert!(f.header.t_publish_ns >= f.header.t_capture_ns);
            frames.insert(f.header.seq, f.header.t_capture_ns);
        }
        while let Some(k) = kp_sub.receive().unwrap() {
            // The synthetic recording shows a whole rope on the table: every frame gives N_k
            // keypoints on it.
            assert_eq!(k.status_code(), KeypointStatus::Valid, "{:?}", k.detail);
            assert_eq!(k.count, 20);
            assert!(k.positions_base_m[..20].iter().all(|p| p[2] > 0.0 && p[2] < 0.03), "keypoints off the table");
            kps.insert(k.header.seq, (k.frame_seq, k.header.t_capture_ns));
            kp_points.insert(k.frame_seq, k.rope_point_count);
        }
        while let Some(a) = act_sub.receive().unwrap() {
            assert_eq!(a.status_code(), ActionStatus::NoModel, "{:?}", a.detail);
            acts.insert(a.header.seq, (a.keypoints_seq, a.frame_seq, a.header.t_capture_ns));
        }
        while let Some(s) = exec_sub.receive().unwrap() {
            if s.outcome == ExecOutcome::Rejected as u32 && s.action_seq > 0 {
                // A NoModel action is not executable, whatever the robot.
                assert_eq!(ExecReason::from_u32(s.reason), ExecReason::ActionNotValid);
                answered.insert(s.action_seq, (s.frame_seq, s.header.t_capture_ns));
            }
        }
        while let Some(c) = cloud_sub.receive().unwrap() {
            let h = c.user_header();
            assert_eq!(h.point_count as usize, c.payload().len());
            assert!(c.payload().iter().all(|p| p.p_m[2] > 0.0 && p.p_m[2] < 0.05), "cloud points off the table band");
            clouds.insert(h.frame_seq, (h.header.t_capture_ns, h.point_count));
        }
        while let Some(h) = hb_sub.receive().unwrap() {
            heartbeats.insert(h.header.source_id());
            misses.insert(h.header.source_id(), h.deadline_misses);
        }
        if let Ok(Some(st)) = up.try_wait() {
            panic!("hitch up exited early with {st}\n{}", logs(&run_dir));
        }
    }
    assert!(answered.len() >= 12, "only {} actions answered by the servo\n{}", answered.len(), logs(&run_dir));
    for p in [ProcessId::Capture, ProcessId::Perception, ProcessId::Inference, ProcessId::Servo, ProcessId::Launcher] {
        assert!(heartbeats.contains(&p), "no heartbeat from {p:?}: {heartbeats:?}");
    }

    // Frames are numbered 1, 2, 3, … without gaps, in capture-time order.
    let seqs: Vec<u64> = frames.keys().copied().collect();
    assert_eq!(seqs, (1..=seqs.len() as u64).collect::<Vec<_>>());
    assert!(frames.values().zip(frames.values().skip(1)).all(|(a, b)| a < b));

    // Every hop carries the frame's seq and capture time unchanged.
    let mut chains = 0;
    for (action_seq, (frame_seq, t)) in &answered {
        let (kp_seq, a_frame, a_t) = acts[action_seq];
        assert_eq!((a_frame, a_t), (*frame_seq, *t), "servo answer {action_seq} vs action");
        let (k_frame, k_t) = kps[&kp_seq];
        assert_eq!((k_frame, k_t), (*frame_seq, *t), "action {action_seq} vs keypoints {kp_seq}");
        assert_eq!(frames[frame_seq], *t, "keypoints {kp_seq} vs frame {frame_seq}");
        chains += 1;
    }
    assert!(chains >= 12);
    // The published rope cloud is the one the keypoints came from.
    assert!(clouds.len() >= 10, "only {} clouds", clouds.len());
    for (f, (t, n)) in &clouds {
        assert_eq!(frames[f], *t, "cloud of frame {f}: capture time");
        if let Some(&kn) = kp_points.get(f) {
            assert_eq!(kn, *n, "cloud of frame {f}: point count");
        }
    }

    // `hitch status` sees the running set.
    let status = Command::new(bin("hitch")).args(["status", "--config"]).arg(&config).output().unwrap();
    let text = String::from_utf8_lossy(&status.stdout);
    assert!(status.status.success(), "{text}");
    for p in ["capture", "perception", "inference", "servo"] {
        assert!(text.contains(p), "status lacks {p}:\n{text}");
    }
    assert!(text.contains("no model") && text.contains("no robot"), "{text}");
    // The provoked deadline misses: in perception's heartbeat and its status line, nowhere else.
    assert!(misses[&ProcessId::Perception] > 0, "{misses:?}");
    assert_eq!(misses[&ProcessId::Inference], 0, "{misses:?}");
    let over = |p: &str| -> u64 {
        let line = text.lines().find(|l| l.starts_with(p)).unwrap_or_else(|| panic!("no {p} line:\n{text}"));
        let at = line.find("over budget").unwrap_or_else(|| panic!("{line}"));
        line[at + "over budget".len()..].split_whitespace().next().unwrap().parse().unwrap()
    };
    assert!(over("perception") > 0, "{text}");
    assert_eq!(over("capture"), 0, "{text}");

    // Nothing of the test may hold the domain open: drop the tap, then stop the set.
    drop((frames_sub, kp_sub, act_sub, exec_sub, hb_sub, cloud_sub, tap));
    let (took, exit) = terminate(&mut up, Duration::from_secs(10));
    let exit = exit.expect("hitch up did not stop within 10 s");
    assert!(exit.success(), "hitch up: {exit}\n{}", logs(&run_dir));
    assert!(took < Duration::from_secs(2), "shutdown took {took:?}");
    let left = hitch_bus::domain_files(&domain.cfg);
    assert!(left.is_empty(), "left in shared memory / bus root: {left:?}");
    assert_eq!(hitch_bus::domain_nodes(&domain.cfg).unwrap(), (0, 0));

    // Every stage of every process is in the merged latency report.
    let out = Command::new(bin("hitch")).arg("latency").arg(&run_dir).output().unwrap();
    let report = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{report}{}", String::from_utf8_lossy(&out.stderr));
    for (process, stage) in [
        ("capture", "period_error"),
        ("capture", "publish"),
        ("capture", "age_at_publish"),
        ("perception", "input_age"),
        ("perception", "segment"),
        ("perception", "dbscan"),
        ("perception", "kmeans"),
        ("perception", "svd"),
        ("perception", "total"),
        ("perception", "output_age"),
        ("inference", "input_age"),
        ("inference", "total"),
        ("inference", "output_age"),
        ("servo", "period_error"),
        ("servo", "action_age"),
        ("servo", "cycle"),
    ] {
        let line = report
            .lines()
            .find(|l| l.split_whitespace().take(2).eq([process, stage]))
            .unwrap_or_else(|| panic!("no {process}/{stage} in\n{report}"));
        let count: u64 = line.split_whitespace().nth(2).unwrap().parse().unwrap();
        assert!(count > 0, "{line}");
    }

    // Every perception frame missed its 1 µs budget, and the summary says so.
    let frames_total: u64 = report.lines().find(|l| l.split_whitespace().take(2).eq(["perception", "total"])).unwrap().split_whitespace().nth(2).unwrap().parse().unwrap();
    let miss_line = report.lines().find(|l| l.starts_with("deadline misses: perception total:")).unwrap_or_else(|| panic!("no deadline line in\n{report}"));
    assert!(miss_line.contains(&format!(": {frames_total} of {frames_total} over budget")), "{miss_line} ({frames_total} frames)");
    assert!(!report.contains("deadline misses: inference"), "{report}");

    // The launcher's final status: four processes, none restarted.
    let st: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("status.json")).unwrap()).unwrap();
    let ps = st["processes"].as_array().unwrap();
    assert_eq!(ps.len(), 4);
    assert!(ps.iter().all(|p| p["restarts"] == 0 && p["last_exit"] == "exit 0"), "{st}");
}

#[test]
fn a_killed_process_is_restarted_by_the_policy_and_the_flow_resumes() {
    let domain = TestDomain::new("rst");
    let tmp = tempfile::tempdir().unwrap();
    let rec = tmp.path().join("rec");
    hitch_capture::synthetic::write_recording(&rec, 4, 3, 30.0).unwrap();
    let config = write_config(tmp.path(), &domain.cfg, &rec, 20.0, "");
    let run_dir = tmp.path().join("run");
    let tap = Bus::open(&domain.cfg, "rst-tap", ProcessId::Tool).unwrap();
    let hb = tap.subscriber::<HeartbeatV3>(services::HEARTBEAT).unwrap();
    let kp = tap.subscriber::<KeypointSetV2>(services::KEYPOINTS).unwrap();
    let mut up = launch(&config, &run_dir);

    let perception_pid = |deadline: Duration, not: u32| -> Option<u32> {
        let t0 = Instant::now();
        while t0.elapsed() < deadline {
            hb.wait(Duration::from_millis(50)).unwrap();
            while let Some(h) = hb.receive().unwrap() {
                if h.header.source_id() == ProcessId::Perception && h.pid != not {
                    return Some(h.pid);
                }
            }
        }
        None
    };
    let first = perception_pid(Duration::from_secs(15), 0).expect("perception heartbeat");
    // SAFETY: kill -9 of the child the launcher started (fault injection).
    unsafe { libc::kill(first as libc::pid_t, libc::SIGKILL) };
    let second = perception_pid(Duration::from_secs(15), first).unwrap_or_else(|| {
        panic!("perception was not restarted\n{}", logs(&run_dir));
    });
    assert_ne!(first, second);
    // Keypoints flow again from the new process (its own numbering starts over).
    while kp.receive().unwrap().is_some() {}
    let t0 = Instant::now();
    let mut fresh = 0;
    while t0.elapsed() < Duration::from_secs(10) && fresh < 3 {
        kp.wait(Duration::from_millis(100)).unwrap();
        while kp.receive().unwrap().is_some() {
            fresh += 1;
        }
    }
    assert!(fresh >= 3, "no keypoints after the restart\n{}", logs(&run_dir));

    drop((hb, kp, tap));
    let (_, exit) = terminate(&mut up, Duration::from_secs(10));
    assert!(exit.expect("stopped").success(), "{}", logs(&run_dir));
    let st: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("status.json")).unwrap()).unwrap();
    let p = st["processes"].as_array().unwrap().iter().find(|p| p["name"] == "perception").unwrap().clone();
    assert_eq!(p["restarts"], 1, "{st}");
    assert!(hitch_bus::domain_files(&domain.cfg).is_empty(), "{:?}", hitch_bus::domain_files(&domain.cfg));
}

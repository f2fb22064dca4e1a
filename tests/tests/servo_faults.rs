//! The servo process on the simulated cell over RTDE: a valid action from a command source runs to
//! completion and the servo reports settled; when the command source dies mid-action the arm
//! decelerates and is still within 50 ms after the heartbeat timeout (measured on the sim's
//! ground-truth joint positions), then holds there (phase Holding) without moving until a source
//! asks for a recovery, which releases the rope and returns to the observation pose before it
//! reports settled. A servo killed (kill -9) or terminated (SIGTERM) mid-motion leaves the arm
//! still: the controller's RTDE watchdog, or the servo's own controlled stop; a restarted servo
//! keeps its predecessor's seqs, holds, and never resumes the action.

use hitch_bus::testing::TestDomain;
use hitch_bus::Bus;
use hitch_tests::{bin, drain, launch, logs, pick_place, sim_servo_config, terminate, wait_settled, Guard};
use rt_config::clock::monotonic_ns;
use shared_types::{services, ExecOutcome, ExecPhase, ExecReason, ExecutionStatusV2, ProcessId, SimGroundTruthV2};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const HB_TIMEOUT_MS: u64 = 200;

fn config(dir: &std::path::Path, domain: &TestDomain, host: &str) -> std::path::PathBuf {
    sim_servo_config(dir, &domain.cfg, host, "", &format!("heartbeat_timeout_ms = {HB_TIMEOUT_MS}"))
}

/// A sim + servo set under `hitch up` (its config passed through `edit` first) and a tap on the
/// cell's ground truth and the servo's status. Fields drop in order: the set stops first.
struct Set {
    up: Guard,
    gt: hitch_bus::Subscriber<SimGroundTruthV2>,
    st: hitch_bus::Subscriber<ExecutionStatusV2>,
    _tap: Bus,
    cfg: std::path::PathBuf,
    run_dir: std::path::PathBuf,
    _domain: TestDomain,
    _tmp: tempfile::TempDir,
}

fn start(name: &str, host: &str, edit: impl FnOnce(String) -> String) -> Set {
    let domain = TestDomain::new(name);
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(tmp.path(), &domain, host);
    std::fs::write(&cfg, edit(std::fs::read_to_string(&cfg).unwrap())).unwrap();
    let run_dir = tmp.path().join("run");
    let tap = Bus::open(&domain.cfg, &format!("{name}-tap"), ProcessId::Tool).unwrap();
    let gt = tap.subscriber::<SimGroundTruthV2>(services::SIM_GROUND_TRUTH).unwrap();
    let st = tap.subscriber::<ExecutionStatusV2>(services::EXEC_STATUS).unwrap();
    let up = Guard(launch(&cfg, &run_dir));
    Set { up, gt, st, _tap: tap, cfg, run_dir, _domain: domain, _tmp: tmp }
}

fn source(cfg: &std::path::Path, pick: [f32; 3], place: [f32; 3]) -> Child {
    let xyz = |p: [f32; 3]| format!("{},{},{}", p[0], p[1], p[2]);
    Command::new(bin("fault-action-source"))
        .arg("--config")
        .arg(cfg)
        .args(["--pick", &xyz(pick), "--place", &xyz(place)])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .spawn()
        .unwrap()
}

/// A source that asks the holding servo to recover.
fn recover_source(cfg: &std::path::Path) -> Child {
    Command::new(bin("fault-action-source")).arg("--config").arg(cfg).arg("--recover").stdin(Stdio::null()).stdout(Stdio::null()).spawn().unwrap()
}

fn max_dq(a: &[f64; 6], b: &[f64; 6]) -> f64 {
    (0..6).map(|j| (a[j] - b[j]).abs()).fold(0.0, f64::max)
}

#[test]
fn servo_completes_an_action_and_stops_when_the_command_source_dies() {
    let mut set = start("servofault", "127.0.0.44", |t| t);
    let (gt, st, cfg, run_dir) = (&set.gt, &set.st, set.cfg.clone(), set.run_dir.clone());
    let mut truth: Vec<SimGroundTruthV2> = Vec::new();
    let mut statuses: Vec<ExecutionStatusV2> = Vec::new();
    let pump = |truth: &mut Vec<SimGroundTruthV2>, statuses: &mut Vec<ExecutionStatusV2>| drain(gt, st, truth, statuses);
    // Wait until the servo is connected and settled at the observation pose.
    wait_settled(gt, st, &mut truth, &mut statuses, Duration::from_secs(40), &run_dir);

    // 1. A live command source: the action completes, the servo reports it done and settled.
    let (pick, place) = pick_place(truth.last().unwrap());
    let mut src = source(&cfg, pick, place);
    let t1 = Instant::now();
    let done_seq = loop {
        assert!(t1.elapsed() < Duration::from_secs(60), "action never completed\n{}", logs(&run_dir));
        std::thread::sleep(Duration::from_millis(10));
        pump(&mut truth, &mut statuses);
        if let Some(s) = statuses.iter().find(|s| s.outcome == ExecOutcome::Done as u32 && s.settled == 1) {
            break s.action_seq;
        }
        assert!(
            !statuses.iter().any(|s| s.outcome == ExecOutcome::Failed as u32 || s.outcome == ExecOutcome::Rejected as u32),
            "action failed: {:?}\n{}",
            statuses.last(),
            logs(&run_dir)
        );
    };
    assert_eq!(statuses.iter().rev().find(|s| s.outcome == ExecOutcome::Done as u32).unwrap().last_completed_action_seq, done_seq);
    let _ = src.kill();
    let _ = src.wait();

    // 2. The source dies mid-action: kill it during the transport. A scheduling stall of this
    // shared VM can cut the RTDE link first (reported as RtdeLost); then the attempt is repeated.
    let mut attempts = 0;
    let mut t_start_action2: u64;
    let mut src = loop {
        attempts += 1;
        statuses.clear();
        let (pick, place) = pick_place(truth.last().unwrap());
        t_start_action2 = truth.last().unwrap().header.t_capture_ns;
        let mut src = source(&cfg, pick, place);
        let t2 = Instant::now();
        let mut reached = false;
        while t2.elapsed() < Duration::from_secs(40) {
            std::thread::sleep(Duration::from_millis(2));
            pump(&mut truth, &mut statuses);
            if statuses.iter().any(|s| s.phase == ExecPhase::Transport as u32) {
                reached = true;
                break;
            }
            if statuses.iter().any(|s| s.outcome == ExecOutcome::Failed as u32 && s.reason == ExecReason::RtdeLost as u32) {
                break;
            }
        }
        if reached {
            break src;
        }
        let _ = src.kill();
        let _ = src.wait();
        assert!(attempts < 3, "never reached transport: {:?}\n{}", statuses.last(), logs(&run_dir));
        // Let the servo reconnect and settle.
        let t = Instant::now();
        while t.elapsed() < Duration::from_secs(3) {
            std::thread::sleep(Duration::from_millis(10));
            pump(&mut truth, &mut statuses);
        }
    };
    // Into the transport, the rope in the gripper (minimum-jerk peak at mid-segment).
    std::thread::sleep(Duration::from_millis(300));
    pump(&mut truth, &mut statuses);
    let t_kill_ns = monotonic_ns();
    let _ = src.kill();
    let _ = src.wait();
    // The servo stops and holds where the arm came to rest: no motion without a new action.
    let t3 = Instant::now();
    loop {
        assert!(t3.elapsed() < Duration::from_secs(10), "never held after the stop: {:?}\n{}", statuses.last(), logs(&run_dir));
        std::thread::sleep(Duration::from_millis(5));
        pump(&mut truth, &mut statuses);
        if statuses.last().is_some_and(|s| s.phase == ExecPhase::Holding as u32) {
            break;
        }
    }
    let t_hold = monotonic_ns();
    let th = Instant::now();
    while th.elapsed() < Duration::from_millis(1000) {
        std::thread::sleep(Duration::from_millis(5));
        pump(&mut truth, &mut statuses);
    }
    let held: Vec<&SimGroundTruthV2> = truth.iter().filter(|g| g.header.t_capture_ns > t_hold).collect();
    assert!(held.len() > 20, "too few ground-truth samples while holding");
    for p in held.windows(2) {
        assert!(max_dq(&p[0].q_rad, &p[1].q_rad) < 1e-4, "the arm moved while holding, with no new action");
    }
    assert!(statuses.iter().rev().take(5).all(|s| s.settled == 0), "settled while off the observation pose");
    // A source asks for the recovery: the servo releases the rope and returns to the
    // observation pose before it reports settled again.
    let _ = src.kill();
    let _ = src.wait();
    src = recover_source(&cfg);
    let resettled = loop {
        assert!(t3.elapsed() < Duration::from_secs(30), "never settled again after the stop: {:?}\n{}", statuses.last(), logs(&run_dir));
        std::thread::sleep(Duration::from_millis(5));
        pump(&mut truth, &mut statuses);
        let failed = statuses.iter().find(|s| s.outcome == ExecOutcome::Failed as u32);
        if let Some(s) = failed.and_then(|f| statuses.iter().find(|s| s.header.t_publish_ns > f.header.t_publish_ns && s.settled == 1)) {
            break *s;
        }
    };
    let failed = statuses.iter().find(|s| s.outcome == ExecOutcome::Failed as u32).unwrap();
    assert_eq!(failed.reason, ExecReason::HeartbeatTimeout as u32);
    // At rest by (kill + timeout + 50 ms): the first pair of ground-truth samples after the kill
    // whose q differs by < 1e-4 rad.
    let still_by = t_kill_ns + (HB_TIMEOUT_MS + 50) * 1_000_000;
    let moving_before = truth.iter().filter(|g| g.header.t_capture_ns < t_kill_ns).collect::<Vec<_>>();
    let w = &moving_before[moving_before.len().saturating_sub(3)..];
    assert!(max_dq(&w[0].q_rad, &w[w.len() - 1].q_rad) > 1e-3, "the arm was not moving when the source died");
    let after: Vec<&SimGroundTruthV2> = truth.iter().filter(|g| g.header.t_capture_ns > t_kill_ns).collect();
    let t_rest = after.windows(2).find(|p| max_dq(&p[0].q_rad, &p[1].q_rad) < 1e-4).map(|p| p[0].header.t_capture_ns);
    assert!(t_rest.is_some_and(|t| t <= still_by), "not at rest by the heartbeat timeout + 50 ms: {:?} ms after the kill", t_rest.map(|t| (t - t_kill_ns) / 1_000_000));
    let home = truth.iter().find(|g| g.header.t_capture_ns <= resettled.t_settled_ns && g.header.t_capture_ns >= t_start_action2).map(|g| g.q_rad).unwrap();
    let at = truth.iter().filter(|g| g.header.t_capture_ns <= resettled.t_settled_ns).next_back().unwrap();
    assert!(max_dq(&at.q_rad, &home) < 2e-3 && at.gripper_closed == 0, "settled away from the observation pose or with the rope held");
    // Then still until a fresh action.
    let t4 = Instant::now();
    while t4.elapsed() < Duration::from_millis(1000) {
        std::thread::sleep(Duration::from_millis(5));
        pump(&mut truth, &mut statuses);
    }
    let later: Vec<&SimGroundTruthV2> = truth.iter().filter(|g| g.header.t_capture_ns > resettled.t_settled_ns).collect();
    assert!(later.len() > 20, "too few ground-truth samples after the re-settle");
    for p in later.windows(2) {
        let d = max_dq(&p[0].q_rad, &p[1].q_rad);
        assert!(d < 1e-4, "arm moved {d} rad between samples after the re-settle");
    }
    // The recovery's source goes (two live sources under one id would look like a restart).
    let _ = src.kill();
    let _ = src.wait();
    // 3. The RTDE link is cut mid-action (the controller dies; the launcher restarts it): the
    // servo reports the link lost, reconnects to the new controller, and commands no motion.
    statuses.clear();
    let (pick, place) = pick_place(truth.last().unwrap());
    let mut src = source(&cfg, pick, place);
    let t4 = Instant::now();
    loop {
        assert!(t4.elapsed() < Duration::from_secs(40), "third action never moved\n{}", logs(&run_dir));
        std::thread::sleep(Duration::from_millis(5));
        pump(&mut truth, &mut statuses);
        if statuses.iter().any(|s| s.phase == ExecPhase::Transport as u32) {
            break;
        }
    }
    let status_json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("status.json")).unwrap()).unwrap();
    let sim_pid = status_json["processes"].as_array().unwrap().iter().find(|p| p["name"] == "sim").unwrap()["pid"].as_i64().unwrap();
    // SAFETY: signalling our own child's child by pid.
    unsafe { libc::kill(sim_pid as libc::pid_t, libc::SIGKILL) };
    let t_cut = monotonic_ns();
    let t5 = Instant::now();
    let reconnected = loop {
        assert!(t5.elapsed() < Duration::from_secs(30), "servo never reconnected: {:?}\n{}", statuses.last(), logs(&run_dir));
        std::thread::sleep(Duration::from_millis(10));
        pump(&mut truth, &mut statuses);
        let lost = statuses.iter().any(|s| s.outcome == ExecOutcome::Failed as u32 && s.reason == ExecReason::RtdeLost as u32);
        // Connected to the new controller (which starts at the observation pose), holding.
        if lost && statuses.iter().rev().take(3).any(|s| s.settled == 1 || s.phase == ExecPhase::Holding as u32) {
            break true;
        }
    };
    assert!(reconnected);
    let t6 = Instant::now();
    while t6.elapsed() < Duration::from_millis(1000) {
        std::thread::sleep(Duration::from_millis(10));
        pump(&mut truth, &mut statuses);
    }
    let fresh: Vec<&SimGroundTruthV2> = truth.iter().filter(|g| g.header.t_capture_ns > t_cut).collect();
    assert!(
        fresh.len() > 10,
        "no ground truth from the restarted cell ({} samples in all, last at {:?}, cut at {t_cut})\n{}",
        truth.len(),
        truth.last().map(|g| g.header.t_capture_ns),
        logs(&run_dir)
    );
    for p in fresh.windows(2) {
        assert!(max_dq(&p[0].q_rad, &p[1].q_rad) < 1e-6, "the arm moved after the reconnect");
    }
    let _ = src.kill();
    let _ = src.wait();
    let (_, status) = terminate(&mut set.up.0, Duration::from_secs(10));
    assert!(status.is_some_and(|s| s.success()), "{}", logs(&run_dir));
}

/// The servo's entry in the launcher's `status.json`: (pid, state, restarts).
fn servo_status(run_dir: &std::path::Path) -> (i64, String, i64) {
    let text = std::fs::read_to_string(run_dir.join("status.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let s = v["processes"].as_array().unwrap().iter().find(|p| p["name"] == "servo").unwrap().clone();
    (s["pid"].as_i64().unwrap(), s["state"].as_str().unwrap().to_string(), s["restarts"].as_i64().unwrap())
}

/// Ground truth after `from_ns` never moves by 1e-4 rad between samples (50 Hz) nor by 1e-3 rad
/// in all (no slow creep); returns how many samples.
fn still_after(truth: &[SimGroundTruthV2], from_ns: u64, what: &str) -> usize {
    let after: Vec<&SimGroundTruthV2> = truth.iter().filter(|g| g.header.t_capture_ns >= from_ns).collect();
    for p in after.windows(2) {
        let d = max_dq(&p[0].q_rad, &p[1].q_rad);
        assert!(d < 1e-4, "{what}: the arm moved {d} rad between samples");
    }
    if let (Some(a), Some(b)) = (after.first(), after.last()) {
        let d = max_dq(&a.q_rad, &b.q_rad);
        assert!(d < 1e-3, "{what}: the arm crept {d} rad");
    }
    after.len()
}

/// The arm was moving just before `t_ns` (the fault hit a motion, not a pause).
fn moving_before(truth: &[SimGroundTruthV2], t_ns: u64) -> bool {
    let before: Vec<&SimGroundTruthV2> = truth.iter().filter(|g| g.header.t_capture_ns < t_ns).collect();
    let w = &before[before.len().saturating_sub(3)..];
    w.len() >= 2 && max_dq(&w[0].q_rad, &w[w.len() - 1].q_rad) > 1e-3
}

#[test]
fn a_servo_killed_or_terminated_mid_motion_leaves_the_arm_still_and_never_resumes_the_action() {
    // The restart waits 1 s, longer than the controller's watchdog (5 Hz), which must act first.
    let mut set = start("servokill", "127.0.0.45", |text| {
        assert!(text.contains("backoff_ms = 100, backoff_max_ms = 1000"), "the test header's restart policy changed");
        text.replace("backoff_ms = 100, backoff_max_ms = 1000", "backoff_ms = 1000, backoff_max_ms = 2000")
    });
    let (gt, st, cfg, run_dir) = (&set.gt, &set.st, set.cfg.clone(), set.run_dir.clone());
    let mut truth: Vec<SimGroundTruthV2> = Vec::new();
    let mut statuses: Vec<ExecutionStatusV2> = Vec::new();
    wait_settled(gt, st, &mut truth, &mut statuses, Duration::from_secs(40), &run_dir);
    let pump_for = |d: Duration, truth: &mut Vec<SimGroundTruthV2>, statuses: &mut Vec<ExecutionStatusV2>| {
        let t = Instant::now();
        while t.elapsed() < d {
            std::thread::sleep(Duration::from_millis(5));
            drain(gt, st, truth, statuses);
        }
    };
    // An action from a live source, into its transport (the rope in the gripper).
    let start_transport = |truth: &mut Vec<SimGroundTruthV2>, statuses: &mut Vec<ExecutionStatusV2>| -> Guard {
        statuses.clear();
        let (pick, place) = pick_place(truth.last().unwrap());
        let src = Guard(source(&cfg, pick, place));
        let t = Instant::now();
        while !statuses.iter().any(|s| s.phase == ExecPhase::Transport as u32) {
            assert!(t.elapsed() < Duration::from_secs(40), "never reached transport: {:?}\n{}", statuses.last(), logs(&run_dir));
            std::thread::sleep(Duration::from_millis(2));
            drain(gt, st, truth, statuses);
        }
        std::thread::sleep(Duration::from_millis(300));
        drain(gt, st, truth, statuses);
        src
    };

    let watchdog_stops = |run_dir: &std::path::Path| logs(run_dir).matches("ProgramStopped(\"RTDE watchdog").count();
    let servo_log = |run_dir: &std::path::Path| std::fs::read_to_string(run_dir.join("logs").join("servo.log")).unwrap_or_default();

    // 1. kill -9 mid-motion: nothing in the servo runs any more. The control program servoes to
    // the last target it got (a frozen target: the arm stops within the program's tracking and
    // acceleration limits, abruptly on a real UR) until the controller's RTDE watchdog (5 Hz on
    // the keep-alive register) ends it. The launcher restarts the servo, which reconnects and
    // holds. The source, still alive, then publishes the interrupted action again with its
    // original capture time: the new servo (which knows no earlier action) rejects it as too
    // old and the arm does not move.
    let src = start_transport(&mut truth, &mut statuses);
    let watchdog_before = watchdog_stops(&run_dir);
    let (pid0, _, restarts0) = servo_status(&run_dir);
    // SAFETY: kill -9 of the servo the launcher started (fault injection).
    unsafe { libc::kill(pid0 as libc::pid_t, libc::SIGKILL) };
    let t_kill_ns = monotonic_ns();
    statuses.clear();
    let t = Instant::now();
    let restarted_pid = loop {
        assert!(t.elapsed() < Duration::from_secs(30), "the servo was not restarted and linked again: {:?}\n{}", statuses.last(), logs(&run_dir));
        std::thread::sleep(Duration::from_millis(10));
        drain(gt, st, &mut truth, &mut statuses);
        let (pid, state, restarts) = servo_status(&run_dir);
        // The successor knows its predecessor's action was interrupted: it holds off the pose.
        let from_new = statuses.iter().any(|s| s.header.t_publish_ns > t_kill_ns && s.phase == ExecPhase::Holding as u32);
        if pid != pid0 && state == "running" && restarts == restarts0 + 1 && from_new {
            break pid;
        }
    };
    pump_for(Duration::from_millis(500), &mut truth, &mut statuses);
    // SAFETY: signalling the fault source this test started.
    unsafe { libc::kill(src.0.id() as libc::pid_t, libc::SIGUSR1) };
    let t_resend_ns = monotonic_ns();
    pump_for(Duration::from_millis(1500), &mut truth, &mut statuses);
    let rejected = statuses.iter().find(|s| s.header.t_publish_ns > t_resend_ns && s.outcome == ExecOutcome::Rejected as u32);
    let rejected = rejected.unwrap_or_else(|| panic!("the re-sent old action was not rejected: {:?}\n{}", statuses.last(), logs(&run_dir)));
    assert_eq!(rejected.reason, ExecReason::ObservationTooOld as u32, "{rejected:?}");
    assert!(moving_before(&truth, t_kill_ns), "the arm was not moving when the servo was killed");
    // Watchdog 200 ms + the controller's stop.
    let n = still_after(&truth, t_kill_ns + 600_000_000, "after kill -9 and the restart");
    assert!(n > 50, "too few ground-truth samples after the kill ({n})");
    let in_motion = |s: &&ExecutionStatusV2| (ExecPhase::PreGrasp as u32..=ExecPhase::Retreat as u32).contains(&s.phase) || s.phase == ExecPhase::Return as u32;
    let resumed = statuses.iter().filter(|s| s.header.t_publish_ns > t_kill_ns).find(in_motion);
    assert!(resumed.is_none(), "the restarted servo ran an action: {resumed:?}");
    // It was the controller's watchdog that ended the program (as on a UR).
    assert!(watchdog_stops(&run_dir) > watchdog_before, "{}", logs(&run_dir).lines().filter(|l| l.contains("sim-controller")).collect::<Vec<_>>().join("\n"));
    // The successor continued the predecessor's seqs: the interrupted action's seq is handled.
    assert!(statuses.iter().filter(|s| s.header.t_publish_ns > t_kill_ns).all(|s| s.action_seq >= 1), "the restarted servo forgot its predecessor's seqs");
    drop(src);
    // A recovery brings it back to the observation pose, settled, for the next action.
    let rec = Guard(recover_source(&cfg));
    statuses.clear();
    let t = Instant::now();
    while !statuses.iter().any(|s| s.outcome == ExecOutcome::Done as u32 && s.settled == 1) {
        assert!(t.elapsed() < Duration::from_secs(30), "the recovery never completed: {:?}\n{}", statuses.last(), logs(&run_dir));
        std::thread::sleep(Duration::from_millis(5));
        drain(gt, st, &mut truth, &mut statuses);
    }
    drop(rec);

    // 2. SIGTERM mid-motion: the servo's own controlled stop (the controller-clocked package
    // wait is interrupted, which is no link loss), a Shutdown status, a clean exit, and the
    // launcher does not restart a servo that was told to stop.
    let src = start_transport(&mut truth, &mut statuses);
    let watchdog_before = watchdog_stops(&run_dir);
    // SAFETY: signalling the servo the launcher started.
    unsafe { libc::kill(restarted_pid as libc::pid_t, libc::SIGTERM) };
    let t_term_ns = monotonic_ns();
    pump_for(Duration::from_millis(2500), &mut truth, &mut statuses);
    assert!(moving_before(&truth, t_term_ns), "the arm was not moving at the SIGTERM");
    let statuses: Vec<ExecutionStatusV2> = statuses.into_iter().filter(|s| s.header.t_publish_ns > t_term_ns).collect();
    let stop = statuses.iter().find(|s| s.reason == ExecReason::Shutdown as u32);
    let stop = stop.unwrap_or_else(|| panic!("no Shutdown status after SIGTERM: {:?}\n{}", statuses.last(), logs(&run_dir)));
    assert_eq!(stop.phase, ExecPhase::Stopping as u32);
    assert_eq!(stop.outcome, ExecOutcome::Failed as u32, "the interrupted action must not count as done");
    assert!(!statuses.iter().any(|s| s.reason == ExecReason::RtdeLost as u32), "SIGTERM was taken for a lost link");
    // Its own stop, on the link it had (a wait interrupted by the signal is no link loss), and
    // the controller confirmed the program ended.
    let log = servo_log(&run_dir);
    assert!(log.contains("termination requested: stop sent for") && log.contains("program ended true"), "{log}");
    assert!(!log.contains("termination requested with no controller link"), "{log}");
    let n = still_after(&truth, t_term_ns + 600_000_000, "after SIGTERM");
    assert!(n > 50, "too few ground-truth samples after SIGTERM ({n})");
    // The servo stopped the arm and ended the program itself, before any watchdog.
    assert_eq!(watchdog_stops(&run_dir), watchdog_before, "the servo left the stop to the controller's watchdog\n{}", logs(&run_dir));
    let (pid, state, _) = servo_status(&run_dir);
    assert_eq!((pid, state.as_str()), (restarted_pid, "exited"), "{}", logs(&run_dir));
    drop(src);
    let (_, status) = terminate(&mut set.up.0, Duration::from_secs(10));
    assert!(status.is_some_and(|s| s.success()), "{}", logs(&run_dir));
}

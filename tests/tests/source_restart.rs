//! Restart safety of the action source. The full process set on the simulated cell (sim, capture,
//! perception, the action source, servo over RTDE) under `hitch up`, whose restart policy brings
//! a killed source back after 200 ms — shorter than the servo's heartbeat timeout, so the
//! successor's heartbeats arrive before the predecessor's silence could time out. The source
//! (`hitch-expert`; `hitch-inference` driving the arm with the shipped model) is SIGKILLed in
//! the middle of an action at a different phase each time, and the test asserts on the sim's
//! ground-truth joint positions (the controller's joints):
//!
//! - the arm was moving at the kill and is at rest within heartbeat timeout + deceleration;
//! - the killed action is never completed (outcome Failed: source restarted, or heartbeat lost);
//! - before the servo reports settled again it has released the rope (gripper open) and is back
//!   at the observation pose;
//! - the new incarnation observes afresh (keypoints captured after that settle), numbers its
//!   action after the last one the servo handled, and that action is executed once.
//!
//! CI kills each source 3 times; the fault suite runs more with `HITCH_FAULT_KILLS=20`
//! (`make fault`). ~1.5–3 min of real time per source in a debug build.

use hitch_bus::testing::TestDomain;
use hitch_bus::Bus;
use hitch_tests::{launch, logs, terminate, Guard};
use rt_config::clock::monotonic_ns;
use shared_types::{services, ActionV2, ExecOutcome, ExecPhase, ExecReason, ExecutionStatusV2, KeypointSetV2, ProcessId, SimGroundTruthV2};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// One full process set at a time (two real-time sets would starve each other on 2 cores).
static SERIAL: Mutex<()> = Mutex::new(());

const HB_TIMEOUT_MS: u64 = 1000;
/// The stop: 10 rad/s² from at most ~1.5 rad/s (150 ms), the controller's lookahead and the
/// ground truth's 20 ms sampling.
const DECEL_MS: u64 = 300;
/// Where each kill lands: a phase of the action and how long into it. All of them move the arm
/// (no dwell), all before the rope is put down.
const KILL_AT: [(ExecPhase, u64); 5] =
    [(ExecPhase::Transport, 300), (ExecPhase::PreGrasp, 250), (ExecPhase::Lift, 150), (ExecPhase::Descend, 100), (ExecPhase::Lower, 60)];

fn kills() -> usize {
    std::env::var("HITCH_FAULT_KILLS").ok().and_then(|v| v.parse().ok()).unwrap_or(3)
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn config(dir: &Path, domain: &TestDomain, host: &str, source: &str) -> PathBuf {
    // The launcher's policy with a fixed 200 ms back-off for every restart (the default's first).
    let restart = r#"restart = { policy = "on-failure", max_restarts = 100, backoff_ms = 200, backoff_max_ms = 200 }"#;
    let (inference, expert) = match source {
        "expert" => ("enabled = false".to_string(), format!("enabled = true\n{restart}")),
        _ => (
            format!(
                "enabled = true\nmodel_path = \"{}\"\nonnxruntime_library = \"{}\"\nmax_actions = 100\n{restart}",
                repo().join("models/robohitch.onnx").display(),
                repo().join(".native/lib/libonnxruntime.so").display()
            ),
            "enabled = false".to_string(),
        ),
    };
    let text = format!(
        r#"{header}
[capture]
source = "sim"

[inference]
{inference}

[expert]
{expert}

[servo]
robot_host = "{host}"
rtde_timeout_ms = 500
heartbeat_timeout_ms = {HB_TIMEOUT_MS}

{sim}"#,
        header = hitch_tests::config_header(dir, &domain.cfg),
        sim = hitch_tests::default_world_sim(host),
    );
    let p = dir.join("set.toml");
    std::fs::write(&p, text).unwrap();
    p
}

fn pid_of(run_dir: &Path, name: &str) -> Option<i64> {
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(run_dir.join("status.json")).ok()?).ok()?;
    v["processes"].as_array()?.iter().find(|p| p["name"] == name)?["pid"].as_i64().filter(|p| *p > 0)
}

fn max_dq(a: &[f64; 6], b: &[f64; 6]) -> f64 {
    (0..6).map(|j| (a[j] - b[j]).abs()).fold(0.0, f64::max)
}

#[derive(Default)]
struct Tap {
    truth: Vec<(u64, [f64; 6], bool)>,
    statuses: Vec<ExecutionStatusV2>,
    actions: Vec<ActionV2>,
    kp_capture: BTreeMap<u64, u64>,
}

struct Subs {
    gt: hitch_bus::Subscriber<SimGroundTruthV2>,
    st: hitch_bus::Subscriber<ExecutionStatusV2>,
    act: hitch_bus::Subscriber<ActionV2>,
    kp: hitch_bus::Subscriber<KeypointSetV2>,
}

impl Subs {
    fn pump(&self, t: &mut Tap) {
        while let Some(g) = self.gt.receive().unwrap() {
            t.truth.push((g.header.t_capture_ns, g.q_rad, g.gripper_closed != 0));
        }
        while let Some(s) = self.st.receive().unwrap() {
            t.statuses.push(*s);
        }
        while let Some(a) = self.act.receive().unwrap() {
            t.actions.push(*a);
        }
        while let Some(k) = self.kp.receive().unwrap() {
            t.kp_capture.insert(k.header.seq, k.header.t_capture_ns);
        }
    }
}

/// Pumps until `cond` holds (true) or `limit` passes (false).
fn until(subs: &Subs, tap: &mut Tap, limit: Duration, mut cond: impl FnMut(&Tap) -> bool) -> bool {
    let t0 = Instant::now();
    while t0.elapsed() < limit {
        subs.pump(tap);
        if cond(tap) {
            return true;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    false
}

fn kill_the_source_mid_action(source: &str, proc_name: &str, host: &str) {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let domain = TestDomain::new(&format!("restart-{source}"));
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(tmp.path(), &domain, host, source);
    let run_dir = tmp.path().join("run");
    let tap_bus = Bus::open(&domain.cfg, &format!("restart-{source}-tap"), ProcessId::Tool).unwrap();
    let subs = Subs {
        gt: tap_bus.subscriber(services::SIM_GROUND_TRUTH).unwrap(),
        st: tap_bus.subscriber(services::EXEC_STATUS).unwrap(),
        act: tap_bus.subscriber(services::ACTION).unwrap(),
        kp: tap_bus.subscriber(services::KEYPOINTS).unwrap(),
    };
    // `hitch up` until terminated, its own output beside the run directory.
    let mut up = Guard(launch(&cfg, &run_dir));
    let all_logs = || format!("{}\n{}", std::fs::read_to_string(run_dir.with_extension("log")).unwrap_or_default(), logs(&run_dir));
    let mut tap = Tap::default();

    // The observation pose: where the arm is when the servo first reports settled.
    assert!(until(&subs, &mut tap, Duration::from_secs(120), |t| t.statuses.iter().any(|s| s.settled == 1) && !t.truth.is_empty()), "never settled\n{}", all_logs());
    let q_home = tap.truth.last().unwrap().1;
    let mut last_killed = 0u64;
    let mut t_resettled = 0u64;
    for k in 0..kills() {
        let (phase, into_ms) = KILL_AT[k % KILL_AT.len()];
        // The next action (from the current incarnation) reaches the phase.
        let reached = until(&subs, &mut tap, Duration::from_secs(120), |t| t.statuses.iter().any(|s| s.action_seq > last_killed && s.phase == phase as u32));
        assert!(reached, "kill {k}: no action reached {phase:?}\n{}", all_logs());
        let a = tap.statuses.iter().find(|s| s.action_seq > last_killed && s.phase == phase as u32).unwrap().action_seq;
        let action = *tap.actions.iter().find(|x| x.header.seq == a).unwrap_or_else(|| panic!("kill {k}: action {a} never seen on the bus"));
        if k > 0 {
            // The successor observed afresh: its action derives from keypoints captured after
            // the servo was settled again, and is numbered after the killed one.
            let t_kp = tap.kp_capture.get(&action.keypoints_seq).copied().unwrap_or(action.header.t_capture_ns);
            assert!(t_kp > t_resettled && action.header.t_capture_ns > t_resettled, "kill {k}: action {a} from an observation before the re-settle");
        }
        std::thread::sleep(Duration::from_millis(into_ms));
        // A short segment may have ended in a dwell (closing, opening): kill once the arm moves.
        let moving = |t: &Tap| t.truth.len() >= 3 && max_dq(&t.truth[t.truth.len() - 3].1, &t.truth[t.truth.len() - 1].1) > 2e-3;
        assert!(until(&subs, &mut tap, Duration::from_secs(5), moving), "kill {k}: the arm does not move during action {a}");
        let pid = pid_of(&run_dir, proc_name).unwrap_or_else(|| panic!("no {proc_name} pid in status.json\n{}", all_logs()));
        let t_kill = monotonic_ns();
        // SAFETY: SIGKILL to the action source the launcher started (fault injection).
        unsafe { libc::kill(pid as libc::pid_t, libc::SIGKILL) };
        let ok = until(&subs, &mut tap, Duration::from_secs(60), |t| {
            let failed = t.statuses.iter().find(|s| s.action_seq == a && s.outcome == ExecOutcome::Failed as u32);
            failed.is_some_and(|f| t.statuses.iter().any(|s| s.header.t_publish_ns > f.header.t_publish_ns && s.settled == 1))
        });
        assert!(ok, "kill {k} ({phase:?} + {into_ms} ms): the servo never stopped and settled again: {:?}\n{}", tap.statuses.last(), all_logs());
        assert!(
            !tap.statuses.iter().any(|s| s.action_seq == a && s.outcome == ExecOutcome::Done as u32),
            "kill {k}: the dead source's action {a} was completed"
        );
        let failed = *tap.statuses.iter().find(|s| s.action_seq == a && s.outcome == ExecOutcome::Failed as u32).unwrap();
        let why = ExecReason::from_u32(failed.reason);
        assert!(matches!(why, ExecReason::SourceRestarted | ExecReason::HeartbeatTimeout), "kill {k}: stopped for {why:?}");
        let resettled = *tap.statuses.iter().find(|s| s.header.t_publish_ns > failed.header.t_publish_ns && s.settled == 1).unwrap();
        t_resettled = resettled.t_settled_ns;

        // Ground truth: moving at the kill, at rest within timeout + deceleration.
        let before: Vec<_> = tap.truth.iter().filter(|g| g.0 < t_kill).collect();
        let w = &before[before.len().saturating_sub(3)..];
        assert!(w.len() == 3 && max_dq(&w[0].1, &w[2].1) > 1e-3, "kill {k}: the arm was not moving at the kill ({phase:?}): {:?}", w.iter().map(|g| (g.0 / 1_000_000, g.1)).collect::<Vec<_>>());
        let deadline = t_kill + (HB_TIMEOUT_MS + DECEL_MS) * 1_000_000;
        let after: Vec<_> = tap.truth.iter().filter(|g| g.0 > t_kill).collect();
        let t_rest = after.windows(2).find(|p| max_dq(&p[0].1, &p[1].1) < 1e-4).map(|p| p[0].0);
        assert!(
            t_rest.is_some_and(|t| t <= deadline),
            "kill {k} ({phase:?} + {into_ms} ms): at rest {} ms after the kill (bound {} ms; stop reason {why:?})",
            t_rest.map_or(-1, |t| ((t - t_kill) / 1_000_000) as i64),
            HB_TIMEOUT_MS + DECEL_MS
        );
        // Settled again only after the rope was released and the arm is home.
        let at = tap.truth.iter().filter(|g| g.0 <= resettled.t_settled_ns).next_back().expect("ground truth before the re-settle");
        assert!(!at.2, "kill {k}: settled with the gripper closed\n{}", all_logs());
        assert!(max_dq(&at.1, &q_home) < 2e-3, "kill {k}: settled {} rad away from the observation pose\n{}", max_dq(&at.1, &q_home), all_logs());
        last_killed = a;
        eprintln!("kill {k}: {phase:?} + {into_ms} ms, action {a}: {why:?}, at rest after {} ms", (t_rest.unwrap() - t_kill) / 1_000_000);
    }

    // After the last kill: the successor's next action runs once, to completion.
    let done = until(&subs, &mut tap, Duration::from_secs(120), |t| t.statuses.iter().any(|s| s.action_seq > last_killed && s.outcome == ExecOutcome::Done as u32));
    assert!(done, "no action completed after the last restart: {:?}\n{}", tap.statuses.last(), all_logs());
    let b = tap.statuses.iter().find(|s| s.action_seq > last_killed && s.outcome == ExecOutcome::Done as u32).unwrap().action_seq;
    // Every action on the bus has its own, increasing seq: nothing was re-sent or re-numbered
    // across the incarnations.
    let seqs: Vec<u64> = tap.actions.iter().map(|a| a.header.seq).collect();
    assert!(seqs.windows(2).all(|w| w[1] > w[0]), "action seqs across restarts: {seqs:?}");
    assert_eq!(seqs.iter().filter(|s| **s == b).count(), 1);
    let incarnations: std::collections::BTreeSet<u64> = tap.actions.iter().map(|a| a.header.incarnation).collect();
    assert!(incarnations.len() > kills(), "actions from {} incarnations after {} kills", incarnations.len(), kills());
    let (_, st) = terminate(&mut up.0, Duration::from_secs(15));
    assert!(st.is_some_and(|s| s.success()), "{}", all_logs());
}

#[test]
fn a_killed_expert_stops_the_arm_and_its_successor_goes_on() {
    kill_the_source_mid_action("expert", "expert", "127.0.0.51");
}

#[test]
fn a_killed_inference_process_stops_the_arm_and_its_successor_goes_on() {
    kill_the_source_mid_action("inference", "inference", "127.0.0.52");
}

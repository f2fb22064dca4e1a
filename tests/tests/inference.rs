//! The inference process (`hitch-inference`) on an isolated bus, fed by this test the way the
//! perception process and the servo feed it (frames on `camera/rgbd`, keypoint sets on
//! `perception/keypoints`, `servo/exec_status`), with a recorded observation (the committed
//! fixture) and the committed tiny model:
//! - Algorithm 1: nothing before the servo reports settled; then exactly one action, from an
//!   observation captured after the settle, numbered after the servo's last handled seq, equal to
//!   what `hitch policy` computes for the same observation;
//! - a keypoint set whose frame is no longer held gets no action, and says so;
//! - exactly once across a restart: killed after its action was sent, the new incarnation sends
//!   nothing while the servo runs that action and continues with the next seq afterwards;
//! - a missing, corrupt, wrongly shaped or NaN-producing model: a health state naming the
//!   problem, and never an executable action (a keypoint set is answered `NoModel` /
//!   `ModelError` with the reason, which the servo refuses).

use hitch_bus::testing::TestDomain;
use hitch_bus::Bus;
use hitch_npy::npz::read_member;
use hitch_tests::{bin, config_header};
use rt_config::clock::monotonic_ns;
use shared_types::{services, ActionStatus, ActionV2, ExecOutcome, ExecutionStatusV2, FrameMeta, HealthState, HeartbeatV3, KeypointSetV2, KeypointStatus, ProcessId, RgbdFrameV2};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn config(dir: &Path, domain: &TestDomain, model: &Path) -> PathBuf {
    let text = format!(
        "{}\n[capture]\nsource = \"sim\"\n\n[inference]\nmodel_path = \"{}\"\nonnxruntime_library = \"{}\"\nsettle_ms = 0\nmax_actions = 5\n",
        config_header(dir, &domain.cfg),
        model.display(),
        repo().join(".native/lib/libonnxruntime.so").display()
    );
    let p = dir.join("set.toml");
    std::fs::write(&p, text).unwrap();
    p
}

fn start(cfg: &Path, run_dir: &Path) -> Child {
    std::fs::create_dir_all(run_dir).unwrap();
    let log = std::fs::File::create(run_dir.join("inference.log")).unwrap();
    Command::new(bin("hitch-inference")).arg("--config").arg(cfg).arg("--run-dir").arg(run_dir).stdin(Stdio::null()).stdout(log.try_clone().unwrap()).stderr(log).spawn().unwrap()
}

/// The fixture observation as the pipeline publishes it.
struct Obs {
    rgb: Vec<u8>,
    depth: Vec<u16>,
    kp: Vec<f32>,
    uv: Vec<f32>,
    yaw: Vec<f32>,
    pose: shared_types::Pose,
}

fn obs() -> Obs {
    let z = repo().join("tests/fixtures/demos/episode_0000/step_003.npz");
    let t = read_member::<f64>(&z, "base_from_camera").unwrap().data;
    let mut pose = shared_types::Pose::default();
    for r in 0..3 {
        for c in 0..3 {
            pose.rotation[r][c] = t[r * 4 + c];
        }
        pose.translation_m[r] = t[r * 4 + 3];
    }
    Obs {
        rgb: read_member::<u8>(&z, "rgb").unwrap().data,
        depth: read_member::<u16>(&z, "depth").unwrap().data,
        kp: read_member::<f32>(&z, "keypoints").unwrap().data,
        uv: read_member::<f32>(&z, "keypoint_pixels").unwrap().data,
        yaw: read_member::<f32>(&z, "keypoint_grasp_yaw").unwrap().data,
        pose,
    }
}

/// Stands in for capture, perception and the servo on the bus.
struct Feeder {
    frames: hitch_bus::Publisher<RgbdFrameV2>,
    keypoints: hitch_bus::Publisher<KeypointSetV2>,
    status: hitch_bus::Publisher<ExecutionStatusV2>,
    actions: hitch_bus::Subscriber<ActionV2>,
    heartbeats: hitch_bus::Subscriber<HeartbeatV3>,
    obs: Obs,
}

impl Feeder {
    fn new(bus: &Bus) -> Feeder {
        Feeder {
            frames: bus.publisher(services::CAMERA_RGBD).unwrap(),
            keypoints: bus.publisher(services::KEYPOINTS).unwrap(),
            status: bus.publisher(services::EXEC_STATUS).unwrap(),
            actions: bus.subscriber(services::ACTION).unwrap(),
            heartbeats: bus.subscriber(services::HEARTBEAT).unwrap(),
            obs: obs(),
        }
    }

    /// One frame, then the keypoint set computed from frame `frame_seq` (its own by default).
    fn observe(&mut self, frame_seq: Option<u64>) -> u64 {
        let t = monotonic_ns();
        let meta = FrameMeta { t_capture_ns: t, t_device_ns: t, depth_unit_m: 0.00025, flags: RgbdFrameV2::FLAG_POSE_VALID, intrinsics: hitch_sim::wrist_camera::intrinsics(), base_from_camera: self.obs.pose };
        let (rgb, depth) = (&self.obs.rgb, &self.obs.depth);
        // SAFETY: write_into initialises the whole frame.
        let f = unsafe { self.frames.publish_uninit(|m| RgbdFrameV2::write_into(m, &meta, rgb, depth).unwrap()) }.unwrap();
        let o = &self.obs;
        let pose = o.pose;
        self.keypoints
            .publish(|k| {
                k.header.t_capture_ns = t;
                k.frame_seq = frame_seq.unwrap_or(f);
                k.status = KeypointStatus::Valid as u32;
                k.count = 20;
                for i in 0..20 {
                    k.positions_base_m[i] = [o.kp[3 * i], o.kp[3 * i + 1], o.kp[3 * i + 2]];
                    k.pixel_uv[i] = [o.uv[2 * i], o.uv[2 * i + 1]];
                    k.grasp_yaw_rad[i] = o.yaw[i];
                }
                k.intrinsics = hitch_sim::wrist_camera::intrinsics();
                k.base_from_camera = pose;
            })
            .unwrap();
        f
    }

    /// The servo's status: settled after `last` (or busy with `running`).
    fn servo(&mut self, last: u64, running: Option<u64>, t_settled_ns: u64) {
        self.status
            .publish(|s| {
                s.action_seq = running.unwrap_or(last);
                s.last_completed_action_seq = last;
                s.settled = u32::from(running.is_none());
                s.t_settled_ns = if running.is_none() { t_settled_ns } else { 0 };
                s.outcome = if running.is_some() { ExecOutcome::InProgress as u32 } else { ExecOutcome::Done as u32 };
            })
            .unwrap();
    }

    fn actions(&self) -> Vec<ActionV2> {
        let mut v = Vec::new();
        while let Some(a) = self.actions.receive().unwrap() {
            v.push(*a);
        }
        v
    }

    /// The newest heartbeat of the inference process within `limit`.
    fn health(&self, limit: Duration, want: impl Fn(&HeartbeatV3) -> bool) -> Option<HeartbeatV3> {
        let t0 = Instant::now();
        while t0.elapsed() < limit {
            while let Some(h) = self.heartbeats.receive().unwrap() {
                if h.header.source_id() == ProcessId::Inference && want(&h) {
                    return Some(*h);
                }
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    }
}

/// Feeds observations every 200 ms and the servo's status every 100 ms for `d`; returns the
/// actions seen.
fn run_for(f: &mut Feeder, d: Duration, last: u64, running: Option<u64>, t_settled: u64, frame_seq: Option<u64>) -> Vec<ActionV2> {
    let t0 = Instant::now();
    let mut got = Vec::new();
    let mut k = 0;
    while t0.elapsed() < d {
        f.servo(last, running, t_settled);
        if k % 2 == 0 {
            f.observe(frame_seq);
        }
        k += 1;
        std::thread::sleep(Duration::from_millis(100));
        got.extend(f.actions());
        if !got.is_empty() {
            break;
        }
    }
    got
}

fn kill(c: &mut Child) {
    let _ = c.kill();
    let _ = c.wait();
}

fn hitch_policy(model: &Path) -> serde_json::Value {
    let out = Command::new(bin("hitch"))
        .current_dir(repo())
        .args(["policy", "--observation"])
        .arg(repo().join("tests/fixtures/demos/episode_0000/step_003.npz"))
        .arg("--model")
        .arg(model)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_str(String::from_utf8_lossy(&out.stdout).lines().last().unwrap()).unwrap()
}

#[test]
fn one_action_after_the_settle_exactly_once_across_a_restart() {
    let domain = TestDomain::new("infer1");
    let tmp = tempfile::tempdir().unwrap();
    let model = repo().join("models/tiny/robohitch_tiny.onnx");
    let cfg = config(tmp.path(), &domain, &model);
    let bus = Bus::open(&domain.cfg, "infer-feeder", ProcessId::Tool).unwrap();
    let mut f = Feeder::new(&bus);
    let mut p = start(&cfg, &tmp.path().join("run"));
    f.health(Duration::from_secs(20), |h| h.state == HealthState::Ok as u32).expect("the model loads and the process reports ok");

    // The servo is busy with action 7 (another incarnation's): no action, whatever it observes.
    let early = run_for(&mut f, Duration::from_secs(2), 6, Some(7), 0, None);
    assert!(early.is_empty(), "acted while the servo was busy: {early:?}");
    // A keypoint set whose frame is not held: no action, and the heartbeat says why.
    let t_settled = monotonic_ns();
    let none = run_for(&mut f, Duration::from_secs(2), 7, None, t_settled, Some(1_000_000));
    assert!(none.is_empty(), "acted on a frame it does not have: {none:?}");
    let h = f.health(Duration::from_secs(2), |h| h.detail.as_str().contains("no longer in shared memory")).expect("a status naming the missing frame");
    assert_eq!(h.state, HealthState::Degraded as u32);
    // Settled after 7, observations with their frames: exactly one action, seq 8.
    let got = run_for(&mut f, Duration::from_secs(10), 7, None, t_settled, None);
    assert_eq!(got.len(), 1, "{got:?}");
    let a = got[0];
    assert_eq!(a.header.seq, 8, "numbered after the servo's last handled action");
    assert_eq!(a.status_code(), ActionStatus::Valid);
    assert!(a.header.t_capture_ns > t_settled, "observed after the settle");
    // It carries the observation it came from: the keypoint set's seq and capture time, whose
    // frame it is.
    assert!(a.keypoints_seq > 0 && a.frame_seq > 0 && a.frame_seq < 1_000_000);
    // It is what `hitch policy` computes for the same observation.
    let want = hitch_policy(&model);
    assert_eq!(a.pick_index as u64, want["pick_index"].as_u64().unwrap());
    assert!((a.rotation_theta_rad as f64 - want["theta_deg"].as_f64().unwrap().to_radians()).abs() < 1e-6);
    let wp = want["place_m"].as_array().unwrap();
    for i in 0..3 {
        assert!((a.place_position_base_m[i] as f64 - wp[i].as_f64().unwrap()).abs() < 1e-5, "place {i}");
    }
    // While the servo runs it, nothing more.
    assert!(run_for(&mut f, Duration::from_secs(2), 7, Some(8), 0, None).is_empty());

    // Killed mid-action and restarted: the new incarnation never re-sends 8, and sends nothing
    // while 8 runs.
    kill(&mut p);
    let mut p = start(&cfg, &tmp.path().join("run2"));
    f.health(Duration::from_secs(20), |h| h.state == HealthState::Ok as u32 && h.pid == p.id()).expect("the restarted process is up");
    let during = run_for(&mut f, Duration::from_secs(3), 7, Some(8), 0, None);
    assert!(during.is_empty(), "the restarted process acted during its predecessor's action: {during:?}");
    let t_settled = monotonic_ns();
    let next = run_for(&mut f, Duration::from_secs(10), 8, None, t_settled, None);
    assert_eq!(next.iter().map(|a| a.header.seq).collect::<Vec<_>>(), vec![9], "continues after the last executed action");
    assert!(next[0].header.t_capture_ns > t_settled, "from a fresh observation");
    kill(&mut p);
    assert!(tmp.path().join("run/inference/decisions.jsonl").is_file());
    assert!(tmp.path().join("run/inference/step_000.png").is_file(), "the decision's overlay");
    assert!(tmp.path().join("run/inference/obs_000_rgb.png").is_file() && tmp.path().join("run/inference/obs_000_depth.npy").is_file(), "the observation it was decided on");

    // The run directory's visual log: an .rrd that loads back with rerun-sdk and holds every
    // decision's frame, depth, cloud, keypoints, action and latency.
    let rrd = tmp.path().join("run.rrd");
    let o = Command::new(bin("hitch")).arg("rerun").arg(tmp.path().join("run")).arg("--out").arg(&rrd).current_dir(repo()).output().unwrap();
    assert!(o.status.success(), "hitch rerun: {}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    let check = r#"
import sys
from rerun.chunk import RrdReader
r = RrdReader(sys.argv[1])
assert len(r.recordings()) == 1, r.recordings()
paths = {str(c.entity_path) for c in r.stream()}
need = ["/world/camera", "/world/camera/rgb", "/world/camera/depth", "/world/cloud", "/world/keypoints", "/world/camera/rgb/keypoints",
        "/world/action/pick", "/world/action/place", "/log/decisions", "/latency/infer_ms", "/latency/input_age_ms"]
if sys.argv[2] == "hist":
    need.append("/run/latency_summary")
missing = [p for p in need if p not in paths]
assert not missing, (missing, sorted(paths))
print("ok", len(paths))
"#;
    let has_hist = std::fs::read_dir(tmp.path().join("run/hist")).map(|d| d.count() > 0).unwrap_or(false);
    let o = Command::new(repo().join(".venv/bin/python")).arg("-c").arg(check).arg(&rrd).arg(if has_hist { "hist" } else { "-" }).output().unwrap();
    assert!(o.status.success(), "the .rrd does not load back: {}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
}

fn refuses(model: &Path, state: HealthState, detail_has: &str) {
    let domain = TestDomain::new("inferbad");
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(tmp.path(), &domain, model);
    let bus = Bus::open(&domain.cfg, "infer-feeder", ProcessId::Tool).unwrap();
    let mut f = Feeder::new(&bus);
    let mut p = start(&cfg, &tmp.path().join("run"));
    // Settled, observations with their frames: everything a good model would act on.
    let t_settled = monotonic_ns();
    let (t0, mut seen, mut acted) = (Instant::now(), None, Vec::new());
    while t0.elapsed() < Duration::from_secs(20) && seen.is_none_or(|t: Instant| t.elapsed() < Duration::from_secs(2)) {
        f.servo(0, None, t_settled);
        f.observe(None);
        std::thread::sleep(Duration::from_millis(150));
        acted.extend(f.actions());
        if seen.is_none() && f.health(Duration::from_millis(1), |h| h.state == state as u32 && h.detail.as_str().contains(detail_has)).is_some() {
            seen = Some(Instant::now());
        }
    }
    kill(&mut p);
    assert!(seen.is_some(), "no {state:?} heartbeat naming {detail_has:?} for {}", model.display());
    assert!(acted.iter().all(|a| a.status_code() != ActionStatus::Valid), "{}: an executable action from a bad model: {acted:?}", model.display());
    let want = if state == HealthState::NoModel { ActionStatus::NoModel } else { ActionStatus::ModelError };
    if state != HealthState::Fault || !detail_has.contains("finite") {
        // Every keypoint set gets the status, with the reason.
        assert!(!acted.is_empty() && acted.iter().all(|a| a.status_code() == want && a.detail.as_str().contains(detail_has)), "{}: {acted:?}", model.display());
    } else {
        assert!(acted.is_empty(), "NaN outputs: no action at all: {acted:?}");
    }
}

#[test]
fn a_bad_model_never_moves_the_arm_and_says_why() {
    let tmp = tempfile::tempdir().unwrap();
    refuses(&tmp.path().join("missing.onnx"), HealthState::NoModel, "missing.onnx");
    let corrupt = tmp.path().join("corrupt.onnx");
    std::fs::write(&corrupt, b"\x08\x07not a protobuf").unwrap();
    refuses(&corrupt, HealthState::Fault, "corrupt.onnx");
    let bad = tmp.path().join("bad");
    let out = Command::new(repo().join(".venv/bin/python"))
        .args(["-m", "robohitch_training.export", "--bad-models"])
        .arg(repo().join("training/configs/tiny.toml"))
        .arg("--out")
        .arg(&bad)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    refuses(&bad.join("wrong_names.onnx"), HealthState::Fault, "inputs");
    refuses(&bad.join("wrong_nr.onnx"), HealthState::Fault, "rotation_logits");
    // Loads, but every decision has NaN outputs.
    refuses(&bad.join("nan.onnx"), HealthState::Fault, "not finite");
}

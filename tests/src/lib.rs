//! Helpers for the end-to-end tests: locating the built binaries and writing isolated configs.
//!
//! The binaries must be built first (`cargo build --workspace --bins`; `make test` does it): an
//! integration test of this package cannot make cargo build another package's binaries.

use rt_config::BusConfig;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// `target/<profile>/` of the running test binary.
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let deps = exe.parent().expect("deps dir");
    deps.parent().expect("profile dir").to_path_buf()
}

/// Path of a workspace binary, with a clear failure when it was not built.
pub fn bin(name: &str) -> PathBuf {
    let p = bin_dir().join(name);
    assert!(
        p.is_file(),
        "{} is missing: build the binaries first (cargo build --workspace --bins, or make test)",
        p.display()
    );
    p
}

/// A process-set config on an isolated bus, replaying `recording` at `rate_hz`.
/// The `[bus]`, `[run]` and `[launcher]` tables every test set shares (isolated domain, run
/// directory under `dir`, fast heartbeats and flushes).
pub fn config_header(dir: &Path, bus: &BusConfig) -> String {
    format!(
        r#"
[bus]
prefix = "{prefix}"
root_path = "{root}"

[run]
dir = "{runs}"
histogram_flush_ms = 200
heartbeat_period_ms = 50

[launcher]
grace_period_ms = 1500
# A heartbeat older than this is a hang (SIGKILL, then the restart policy): 40 periods, so that
# a debug build starved on a shared 2-core CI machine is not taken for hung.
health_timeout_ms = 2000
status_period_ms = 200
restart = {{ policy = "on-failure", max_restarts = 3, backoff_ms = 100, backoff_max_ms = 1000 }}
"#,
        prefix = bus.prefix,
        root = bus.root_path.display(),
        runs = dir.join("runs").display(),
    )
}

pub fn write_config(dir: &Path, bus: &BusConfig, recording: &Path, rate_hz: f64, extra: &str) -> PathBuf {
    let text = format!(
        r#"{header}
[capture]
source = "replay"
replay = {{ path = "{rec}", rate_hz = {rate_hz}, loop_playback = true }}

[inference]
model_path = "{dir}/no-model-here.onnx"

[servo]
rate_hz = 500
robot_host = "none"
{extra}
"#,
        header = config_header(dir, bus),
        rec = recording.display(),
        dir = dir.display(),
    );
    let path = dir.join("set.toml");
    std::fs::write(&path, text).expect("write config");
    path
}

/// A process set of the simulated cell (at `host`, no camera, uncrossed) and the servo driving
/// it, capture, perception and inference off; `sim` and `servo` are further keys of those
/// tables (one per line).
pub fn sim_servo_config(dir: &Path, bus: &BusConfig, host: &str, sim: &str, servo: &str) -> PathBuf {
    let extra = format!(
        "\n[perception]\nenabled = false\n\n[sim]\nenabled = true\nbind_ip = \"{host}\"\ncamera_rate_hz = 0.0\ninitial_state = \"uncrossed\"\nmujoco_plugin_dir = \"{}\"\n{sim}\n",
        concat!(env!("CARGO_MANIFEST_DIR"), "/../.native/mujoco_plugin")
    );
    let cfg = write_config(dir, bus, &dir.join("rec"), 15.0, &extra);
    let text = std::fs::read_to_string(&cfg)
        .expect("config")
        .replace("[capture]\n", "[capture]\nenabled = false\n")
        .replace("[inference]\n", "[inference]\nenabled = false\n")
        .replace("robot_host = \"none\"", &format!("robot_host = \"{host}\"\n{servo}"));
    std::fs::write(&cfg, text).expect("write config");
    cfg
}

/// `hitch up` on `config` with run directory `run_dir`, output to `run_dir/../up.log`.
pub fn launch(config: &Path, run_dir: &Path) -> Child {
    let log = std::fs::File::create(run_dir.with_extension("log")).expect("log file");
    Command::new(bin("hitch"))
        .args(["up", "--quiet", "--config"])
        .arg(config)
        .arg("--run-dir")
        .arg(run_dir)
        .stdin(Stdio::null())
        .stdout(log.try_clone().expect("log"))
        .stderr(log)
        .spawn()
        .expect("spawn hitch up")
}

/// Sends SIGTERM and waits; returns how long the exit took and the status.
pub fn terminate(child: &mut Child, limit: Duration) -> (Duration, Option<std::process::ExitStatus>) {
    let t0 = Instant::now();
    // SAFETY: plain kill on our own child.
    unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
    while t0.elapsed() < limit {
        if let Ok(Some(st)) = child.try_wait() {
            return (t0.elapsed(), Some(st));
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let _ = child.kill();
    let _ = child.wait();
    (t0.elapsed(), None)
}

/// Text of the launcher's log next to `run_dir`, and of every process log inside it.
pub fn logs(run_dir: &Path) -> String {
    let mut out = std::fs::read_to_string(run_dir.with_extension("log")).unwrap_or_default();
    if let Ok(entries) = std::fs::read_dir(run_dir.join("logs")) {
        for e in entries.flatten() {
            out.push_str(&format!("\n--- {} ---\n", e.path().display()));
            out.push_str(&std::fs::read_to_string(e.path()).unwrap_or_default());
        }
    }
    out
}

/// Stops a process set (`hitch up`) even when an assertion fails first.
pub struct Guard(pub Child);
impl Drop for Guard {
    fn drop(&mut self) {
        if let Ok(None) = self.0.try_wait() {
            let _ = terminate(&mut self.0, Duration::from_secs(5));
        }
    }
}

/// Appends what the sim's ground-truth and the servo's status topics hold now.
pub fn drain(
    gt: &hitch_bus::Subscriber<shared_types::SimGroundTruthV2>,
    st: &hitch_bus::Subscriber<shared_types::ExecutionStatusV2>,
    truth: &mut Vec<shared_types::SimGroundTruthV2>,
    statuses: &mut Vec<shared_types::ExecutionStatusV2>,
) {
    while let Some(g) = gt.receive().expect("ground truth") {
        truth.push(*g);
    }
    while let Some(s) = st.receive().expect("exec status") {
        statuses.push(*s);
    }
}

/// Drains until the servo has reported settled (connected, at its observation pose) and ground
/// truth has come; fails with the set's logs after `limit`.
pub fn wait_settled(
    gt: &hitch_bus::Subscriber<shared_types::SimGroundTruthV2>,
    st: &hitch_bus::Subscriber<shared_types::ExecutionStatusV2>,
    truth: &mut Vec<shared_types::SimGroundTruthV2>,
    statuses: &mut Vec<shared_types::ExecutionStatusV2>,
    limit: Duration,
    run_dir: &Path,
) {
    let t0 = Instant::now();
    while !(statuses.iter().any(|s| s.settled == 1) && !truth.is_empty()) {
        assert!(t0.elapsed() < limit, "servo never settled\n{}", logs(run_dir));
        std::thread::sleep(Duration::from_millis(10));
        drain(gt, st, truth, statuses);
    }
}

/// A rope point 70 % along the centreline and a place point 8 cm further from the pole.
pub fn pick_place(g: &shared_types::SimGroundTruthV2) -> ([f32; 3], [f32; 3]) {
    let k = g.centreline_count as usize * 7 / 10;
    let (a, b) = (g.centreline_m[k], g.centreline_m[k + 1]);
    let pick = [(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0, (a[2] + b[2]) / 2.0];
    let d = [pick[0] - g.pole_x_m, pick[1] - g.pole_y_m];
    let n = (d[0] * d[0] + d[1] * d[1]).sqrt();
    (pick, [pick[0] + 0.08 * d[0] / n, pick[1] + 0.08 * d[1] / n, pick[2]])
}

/// The `[sim]` section of a real-time process-set test: the default world's physics
/// (configs/sim.toml: 0.5 m rope, stiff rope–rope contact, 100 iterations) with the rope's
/// initial rest shape, seed 3, uncrossed, the simulated controller on `host`. In the soft world
/// (the `[sim]` defaults: 1 m rope, soft contact at 15 iterations) the main-job test failed 2 of
/// 6 real-time runs on an idle machine (physics diverged during the lay, or a lay retry led to a
/// last chord without the nip).
pub fn default_world_sim(host: &str) -> String {
    format!(
        r#"[sim]
enabled = true
realtime = true
seed = 3
bind_ip = "{host}"
initial_state = "uncrossed"
mujoco_plugin_dir = "{plugins}"
rope_length_m = 0.5
hole_height_m = 0.018
rope_contact = "stiff"
solver_iterations = 100
rope_friction = 1.0
"#,
        plugins = concat!(env!("CARGO_MANIFEST_DIR"), "/../.native/mujoco_plugin"),
    )
}

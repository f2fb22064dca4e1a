//! The one TOML file that configures the whole process set.
//!
//! Relative paths are resolved against the working directory of `hitch up` (the repository root
//! in the README's commands); the launcher passes the absolute config path to its children and
//! starts them in the same working directory.

use serde::Deserialize;
use std::path::{Path, PathBuf};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum ConfigError {
    #[error("cannot read config {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("config {path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("config {path}: key `{key}`: {message}")]
    Invalid { path: PathBuf, key: String, message: String },
}

impl ConfigError {
    /// The dotted key that is wrong, when known.
    pub fn key(&self) -> Option<&str> {
        match self {
            ConfigError::Invalid { key, .. } => Some(key),
            _ => None,
        }
    }
}

/// Whole-process-set configuration (`configs/sim.toml`, `configs/robot.toml`).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub bus: BusConfig,
    pub run: RunConfig,
    #[serde(default)]
    pub launcher: LauncherConfig,
    pub capture: CaptureConfig,
    #[serde(default)]
    pub perception: PerceptionConfig,
    #[serde(default)]
    pub inference: InferenceConfig,
    /// The learned policy's action space: what the model outputs, what the inference process
    /// executes, and what the expert's demonstrations are quantized to.
    #[serde(default)]
    pub policy: PolicyConfig,
    #[serde(default)]
    pub servo: ServoConfig,
    /// The scripted expert as the action source (simulated cell only: it reads ground truth).
    #[serde(default)]
    pub expert: ExpertConfig,
    /// The simulated cell (`hitch sim`); absent = no simulated cell in this set.
    #[serde(default)]
    pub sim: SimConfig,
}

/// iceoryx2 isolation: every process of one set uses the same prefix and root path; tests use
/// unique ones so they can run in parallel.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BusConfig {
    /// Prefix of every iceoryx2 resource (shared memory in /dev/shm starts with it).
    pub prefix: String,
    /// iceoryx2 root directory for node and service metadata (absolute).
    pub root_path: PathBuf,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// Base directory of run directories (`<dir>/<stamp>/`, `<dir>/latest`).
    pub dir: PathBuf,
    #[serde(default = "default_flush_ms")]
    pub histogram_flush_ms: u64,
    #[serde(default = "default_heartbeat_ms")]
    pub heartbeat_period_ms: u64,
}

fn default_flush_ms() -> u64 {
    1000
}
fn default_heartbeat_ms() -> u64 {
    100
}

#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum RestartMode {
    Never,
    OnFailure,
    Always,
}

/// Restart policy of a supervised process (`hitch up`'s launcher and the systemd units of
/// `hitch units`, same semantics: `on-failure` = restart after a non-zero exit or a signal, at
/// most `max_restarts` within any `restart_window_ms`, then give up; an exponential back-off
/// from `backoff_ms` capped at `backoff_max_ms` (systemd: `RestartSec=backoff_ms`)).
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(deny_unknown_fields)]
pub struct RestartPolicy {
    pub policy: RestartMode,
    pub max_restarts: u32,
    pub backoff_ms: u64,
    pub backoff_max_ms: u64,
    #[serde(default = "default_restart_window_ms")]
    pub restart_window_ms: u64,
}

fn default_restart_window_ms() -> u64 {
    60_000
}

impl Default for RestartPolicy {
    fn default() -> Self {
        RestartPolicy { policy: RestartMode::OnFailure, max_restarts: 5, backoff_ms: 200, backoff_max_ms: 5000, restart_window_ms: default_restart_window_ms() }
    }
}

impl RestartPolicy {
    /// Delay before restart number `n` (1-based).
    pub fn backoff_for(&self, n: u32) -> u64 {
        let shift = n.saturating_sub(1).min(20);
        self.backoff_ms.saturating_mul(1u64 << shift).min(self.backoff_max_ms)
    }

    /// Whether an exit (`success` = exit status 0) may be followed by another restart, given the
    /// restarts already made within the last `restart_window_ms`.
    pub fn should_restart(&self, success: bool, restarts_in_window: u32) -> bool {
        let wanted = match self.policy {
            RestartMode::Never => false,
            RestartMode::OnFailure => !success,
            RestartMode::Always => true,
        };
        wanted && restarts_in_window < self.max_restarts
    }
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LauncherConfig {
    /// Time between SIGTERM and SIGKILL for children at shutdown.
    #[serde(default = "default_grace_ms")]
    pub grace_period_ms: u64,
    /// A process whose last heartbeat is older than this is reported unhealthy.
    #[serde(default = "default_health_timeout_ms")]
    pub health_timeout_ms: u64,
    /// How often the launcher prints and writes the status of the set.
    #[serde(default = "default_status_ms")]
    pub status_period_ms: u64,
    #[serde(default)]
    pub restart: RestartPolicy,
}

fn default_grace_ms() -> u64 {
    1500
}
fn default_health_timeout_ms() -> u64 {
    1000
}
fn default_status_ms() -> u64 {
    2000
}

impl Default for LauncherConfig {
    fn default() -> Self {
        LauncherConfig {
            grace_period_ms: default_grace_ms(),
            health_timeout_ms: default_health_timeout_ms(),
            status_period_ms: default_status_ms(),
            restart: RestartPolicy::default(),
        }
    }
}

/// Real-time settings of one process.
#[derive(Debug, Clone, Default, Deserialize, PartialEq, Eq)]
#[serde(deny_unknown_fields)]
pub struct RtConfig {
    /// 0 = SCHED_OTHER; 1..=99 = SCHED_FIFO priority.
    #[serde(default)]
    pub priority: i32,
    /// CPUs to pin to (empty = no pinning).
    #[serde(default)]
    pub cpus: Vec<usize>,
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)` at start-up.
    #[serde(default)]
    pub lock_memory: bool,
}

#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum CaptureSource {
    /// Plays a recording from disk (`hitch record` writes them).
    Replay,
    /// Frames rendered by the simulated cell, over iceoryx2.
    Sim,
    /// Intel RealSense L515.
    Realsense,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ReplayConfig {
    /// Recording directory (see docs/recording-format.md).
    pub path: PathBuf,
    /// Playback rate; frames are re-stamped with the replay's capture time.
    #[serde(default = "default_replay_rate")]
    pub rate_hz: f64,
    /// Start again at the first frame after the last one.
    #[serde(default)]
    pub loop_playback: bool,
}

fn default_replay_rate() -> f64 {
    15.0
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CaptureConfig {
    #[serde(default = "yes")]
    pub enabled: bool,
    pub source: CaptureSource,
    pub replay: Option<ReplayConfig>,
    #[serde(default)]
    pub rt: RtConfig,
    pub restart: Option<RestartPolicy>,
}

fn yes() -> bool {
    true
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PerceptionConfig {
    pub enabled: bool,
    /// Also publish the segmented rope cloud as a slice.
    pub publish_cloud: bool,
    /// Valid depth band of the camera, m.
    pub depth_min_m: f32,
    pub depth_max_m: f32,
    /// Rope colour: inclusive RGB box.
    pub rope_rgb_min: [u8; 3],
    pub rope_rgb_max: [u8; 3],
    /// Calibrated table plane z in the base frame, m.
    pub table_z_m: f64,
    /// Height band above the table that can be rope, m.
    pub min_height_m: f64,
    pub max_height_m: f64,
    /// Decimation before segmentation: one pixel of each `pixel_stride` × `pixel_stride` block
    /// (1 = every pixel, or 2). A 10 mm rope is 6–10 px wide at 0.9–0.6 m, so stride 2 still
    /// puts 9–25 points on every 10 mm of rope. `dbscan_min_samples` and `min_cluster_points`
    /// are full-resolution densities: perception divides them by stride² (rounded up).
    pub pixel_stride: usize,
    /// Most rope points per frame (after decimation); a frame with more is answered "over capacity".
    pub max_points: usize,
    pub dbscan_eps_m: f64,
    pub dbscan_min_samples: usize,
    /// Clusters smaller than this get no keypoint.
    pub min_cluster_points: usize,
    /// N_k.
    pub n_keypoints: usize,
    pub kmeans_seed: u64,
    /// K-means restarts per cluster (k-means++ from different seeds; lowest inertia kept).
    pub kmeans_n_init: usize,
    pub kmeans_max_iter: usize,
    /// Neighbourhood radius of the SVD grasp axis, m.
    pub svd_radius_m: f64,
    /// Time budget of one frame (segmentation to keypoints published), ms: a frame over it is
    /// a deadline miss (counted in the heartbeat, `hitch status` and the latency summary).
    pub budget_ms: f64,
    pub rt: RtConfig,
    pub restart: Option<RestartPolicy>,
}

impl Default for PerceptionConfig {
    fn default() -> Self {
        PerceptionConfig {
            enabled: true,
            publish_cloud: false,
            depth_min_m: 0.15,
            depth_max_m: 1.5,
            rope_rgb_min: [0, 0, 100],
            rope_rgb_max: [120, 170, 255],
            table_z_m: 0.0,
            min_height_m: 0.002,
            max_height_m: 0.4,
            pixel_stride: 2,
            max_points: 65_536,
            dbscan_eps_m: 0.015,
            dbscan_min_samples: 10,
            min_cluster_points: 30,
            n_keypoints: 20,
            kmeans_seed: 0,
            kmeans_n_init: 10,
            kmeans_max_iter: 300,
            svd_radius_m: 0.01,
            budget_ms: 30.0,
            rt: RtConfig::default(),
            restart: None,
        }
    }
}

/// The policy's action space (the RoboHitch action (i, θ, p)): pick one of the keypoints, rotate
/// by the centre of one of `rotation_bins` bins over [−90°, 90°] (centres −90° + b·180°/(N_r − 1),
/// so ±90° are representable), place at the centre of one cell of a pixel grid that extends
/// beyond the image (cell (i, j) is pixel (u0 + (j + ½)·s, v0 + (i + ½)·s)), put down where the
/// camera ray through that pixel meets the plane `place_height_m` above the table.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    /// N_r.
    #[serde(default = "default_rotation_bins")]
    pub rotation_bins: u32,
    /// s: pixels per place cell.
    #[serde(default = "default_place_cell_px")]
    pub place_cell_px: f64,
    /// (u0, v0): the grid's top-left corner, pixels (negative: the grid starts outside the image).
    #[serde(default = "default_place_origin_px")]
    pub place_origin_px: [f64; 2],
    /// (W, H): place cells across and down.
    #[serde(default = "default_place_cells")]
    pub place_cells: [u32; 2],
    /// Height of a placed rope point's centre above the table plane (`perception.table_z_m`):
    /// the rope's radius, m.
    #[serde(default = "default_place_height_m")]
    pub place_height_m: f64,
    /// The jaws close this far below the picked keypoint: a keypoint is the centroid of the
    /// rope's visible upper surface, about 0.8 radius above its axis, m.
    #[serde(default = "default_pick_depth_m")]
    pub pick_depth_m: f64,
}

fn default_rotation_bins() -> u32 {
    13
}
fn default_place_cell_px() -> f64 {
    4.0
}
fn default_place_origin_px() -> [f64; 2] {
    [-64.0, -64.0]
}
fn default_place_cells() -> [u32; 2] {
    [192, 152]
}
fn default_place_height_m() -> f64 {
    0.005
}
fn default_pick_depth_m() -> f64 {
    0.004
}

impl Default for PolicyConfig {
    fn default() -> Self {
        PolicyConfig {
            rotation_bins: default_rotation_bins(),
            place_cell_px: default_place_cell_px(),
            place_origin_px: default_place_origin_px(),
            place_cells: default_place_cells(),
            place_height_m: default_place_height_m(),
            pick_depth_m: default_pick_depth_m(),
        }
    }
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct InferenceConfig {
    #[serde(default = "yes")]
    pub enabled: bool,
    /// ONNX policy; absent file = the process reports "no model" and emits no executable action.
    #[serde(default = "default_model_path")]
    pub model_path: PathBuf,
    /// `libonnxruntime.so` taken from the pinned PyPI wheel by scripts/setup.sh.
    #[serde(default = "default_ort_path")]
    pub onnxruntime_library: PathBuf,
    /// Keypoint sets older than this (since capture) are answered as invalid observations.
    #[serde(default = "default_obs_age_ms")]
    pub max_observation_age_ms: u64,
    /// Algorithm 1's step budget: the episode ends after this many actions without the done
    /// classifier firing.
    #[serde(default = "default_inference_max_actions")]
    pub max_actions: u32,
    /// After the servo reports the arm settled, the rope is given this long before the
    /// observation is taken (the expert's `settle_ms`).
    #[serde(default = "default_inference_settle_ms")]
    pub settle_ms: u64,
    /// An action with no outcome from the servo within this long ends the episode.
    #[serde(default = "default_inference_action_timeout_ms")]
    pub action_timeout_ms: u64,
    /// Time budget of one decision (the model's forward pass and decoding), ms: a decision over
    /// it is a deadline miss (counted in the heartbeat, `hitch status` and the latency summary).
    #[serde(default = "default_inference_budget_ms")]
    pub budget_ms: f64,
    #[serde(default)]
    pub rt: RtConfig,
    pub restart: Option<RestartPolicy>,
}

fn default_model_path() -> PathBuf {
    PathBuf::from("models/robohitch.onnx")
}
fn default_ort_path() -> PathBuf {
    PathBuf::from(".native/lib/libonnxruntime.so")
}
fn default_obs_age_ms() -> u64 {
    2000
}
fn default_inference_max_actions() -> u32 {
    15
}
fn default_inference_settle_ms() -> u64 {
    500
}
fn default_inference_budget_ms() -> f64 {
    50.0
}
fn default_inference_action_timeout_ms() -> u64 {
    120_000
}

impl Default for InferenceConfig {
    fn default() -> Self {
        InferenceConfig {
            enabled: true,
            model_path: default_model_path(),
            onnxruntime_library: default_ort_path(),
            max_observation_age_ms: default_obs_age_ms(),
            max_actions: default_inference_max_actions(),
            settle_ms: default_inference_settle_ms(),
            action_timeout_ms: default_inference_action_timeout_ms(),
            budget_ms: default_inference_budget_ms(),
            rt: RtConfig::default(),
            restart: None,
        }
    }
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ServoConfig {
    #[serde(default = "yes")]
    pub enabled: bool,
    /// Control loop rate; e-Series controllers run RTDE at 500 Hz, CB3 at 125 Hz.
    #[serde(default = "default_servo_rate")]
    pub rate_hz: u32,
    /// Controller address; `none` = no robot attached (the loop runs and reports "no robot").
    #[serde(default = "default_robot_host")]
    pub robot_host: String,
    #[serde(default = "default_rtde_port")]
    pub rtde_port: u16,
    /// No robot state for this long = the link is lost: motion ends, reconnect.
    #[serde(default = "default_rtde_timeout_ms")]
    pub rtde_timeout_ms: u64,
    /// Where the control program is uploaded (UR secondary/script port).
    #[serde(default = "default_script_port")]
    pub script_port: u16,
    /// Command-source heartbeat timeout before a controlled stop.
    #[serde(default = "default_hb_timeout_ms")]
    pub heartbeat_timeout_ms: u64,
    /// An action whose observation is older than this (since capture) is never executed.
    #[serde(default = "default_obs_age_ms")]
    pub max_observation_age_ms: u64,
    /// How often the execution status is published when nothing changes.
    #[serde(default = "default_status_period_ms")]
    pub status_period_ms: u64,
    /// Flange → TCP along the tool axis (the controller's TCP setting; Robotiq 2F-140
    /// fingertip centre), m.
    #[serde(default = "default_tcp_offset_m")]
    pub tcp_offset_m: f64,
    /// The loop sleeps until this long before each deadline and polls the clock for the rest
    /// (absorbs kernel wake-up latency; costs this much CPU per cycle on its core). 0 = sleep
    /// all the way. At most a quarter of the period.
    #[serde(default)]
    pub spin_us: u64,
    /// Height of the grasped rope point above its pick and place points during the transport,
    /// m. Low (a few mm: the rope drags) lets a transport pass under a suspended strand.
    #[serde(default = "default_lift_m")]
    pub lift_m: f64,
    /// What clocks the loop (see [`ServoClock`]).
    #[serde(default)]
    pub clock: ServoClock,
    #[serde(default)]
    pub rt: RtConfig,
    pub restart: Option<RestartPolicy>,
}

/// What starts each servo cycle.
#[derive(Debug, Clone, Copy, Default, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum ServoClock {
    /// The controller's next state package (its 500 Hz RTDE output), as the UR ROS driver
    /// runs: one command per controller cycle, the motion advancing one period per package.
    /// A controller that runs late (the simulated cell on a loaded host) slows the loop with
    /// it, so the arm keeps the planned timing in the controller's own time (packages the
    /// loop itself missed are counted and stretch the motion by a period each). Waits at most
    /// `rtde_timeout_ms` in all before the link counts as lost, as with `timer`. Needs
    /// `rate_hz = 500` (the e-Series output rate).
    #[default]
    Controller,
    /// An absolute-deadline timer at `rate_hz` (`clock_nanosleep(TIMER_ABSTIME)`), whatever
    /// the controller does: a late controller sees the targets of the cycles it missed at once.
    Timer,
}

fn default_lift_m() -> f64 {
    0.06
}

/// `[expert]`: the scripted expert process (`hitch-expert`) as the action source in place of
/// the policy; it reads the simulated cell's ground truth, so only with `[sim]`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ExpertConfig {
    #[serde(default)]
    pub enabled: bool,
    /// After the servo reports the arm settled, the rope is left this long before the
    /// observation (keypoints and ground truth captured after it) is used, ms.
    #[serde(default = "default_expert_settle_ms")]
    pub settle_ms: u64,
    /// The episode ends (not tied) after this many actions.
    #[serde(default = "default_expert_max_actions")]
    pub max_actions: u32,
    /// Run-time budget of one action from publish to the servo's "done", ms.
    #[serde(default = "default_expert_action_timeout_ms")]
    pub action_timeout_ms: u64,
    #[serde(default)]
    pub rt: RtConfig,
    pub restart: Option<RestartPolicy>,
}

fn default_expert_settle_ms() -> u64 {
    500
}
fn default_expert_max_actions() -> u32 {
    12
}
fn default_expert_action_timeout_ms() -> u64 {
    60_000
}

impl Default for ExpertConfig {
    fn default() -> Self {
        ExpertConfig {
            enabled: false,
            settle_ms: default_expert_settle_ms(),
            max_actions: default_expert_max_actions(),
            action_timeout_ms: default_expert_action_timeout_ms(),
            rt: RtConfig::default(),
            restart: None,
        }
    }
}

fn default_servo_rate() -> u32 {
    500
}
fn default_robot_host() -> String {
    "none".to_string()
}
fn default_hb_timeout_ms() -> u64 {
    300
}
fn default_status_period_ms() -> u64 {
    100
}
fn default_rtde_timeout_ms() -> u64 {
    100
}
fn default_rtde_port() -> u16 {
    30004
}
fn default_script_port() -> u16 {
    30003
}
fn default_tcp_offset_m() -> f64 {
    0.232
}

impl Default for ServoConfig {
    fn default() -> Self {
        ServoConfig {
            enabled: true,
            rate_hz: default_servo_rate(),
            robot_host: default_robot_host(),
            rtde_port: default_rtde_port(),
            rtde_timeout_ms: default_rtde_timeout_ms(),
            script_port: default_script_port(),
            heartbeat_timeout_ms: default_hb_timeout_ms(),
            max_observation_age_ms: default_obs_age_ms(),
            status_period_ms: default_status_period_ms(),
            tcp_offset_m: default_tcp_offset_m(),
            spin_us: 0,
            lift_m: default_lift_m(),
            clock: ServoClock::default(),
            rt: RtConfig::default(),
            restart: None,
        }
    }
}

#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum RopeMaterial {
    /// Soft braided nylon.
    Nylon,
    /// A stiffer twisted polypropylene-like rope.
    Polypropylene,
}

/// Contact between rope segments (rope–table and rope–pole contacts are the same either way).
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum RopeContact {
    /// MuJoCo's default softness (solref 0.02, solimp 0.9 0.95): what the expert and the
    /// scripted tie are calibrated on; a hard pull can squeeze strands through each other.
    Soft,
    /// Stiff (solref 0.005, solimp 0.99 0.999): strands do not pass through each other under
    /// load; needs `solver_iterations` ≥ 100 (15 and 40 diverged under a pull, docs/sim.md).
    Stiff,
}

/// The rope's stress-free shape (MuJoCo's cable plugin: bending and twist are measured from it).
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum RopeRest {
    /// The seed's initial shape (the plugin's default): the rope keeps a memory of it, the
    /// crossed stratum's 2π loop included, and curls back towards it when slack.
    Initial,
    /// Straight (the plugin's `flat`), as a rope off the reel without set.
    Straight,
}

#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum InitialStratum {
    /// The rope lies without self-crossings.
    Uncrossed,
    /// The rope lies with one self-crossing.
    Crossed,
    /// Either, chosen by the seed.
    Random,
}

#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum Background {
    /// Wood-grain table (the training distribution).
    Seen,
    /// Green-grey checker table.
    Unseen,
}

/// The simulated cell: a UR10e behind an RTDE server, MuJoCo rope/table/pole, a wrist camera.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Start it as part of the process set (`hitch up`).
    pub enabled: bool,
    /// Pace sim time to the wall clock (2 ms per controller cycle); false = as fast as possible.
    pub realtime: bool,
    /// With `realtime`: sim seconds per wall second, ≤ 1 (0.5: a 2 ms cycle every 4 ms). A cell
    /// slower than the wall clock, as a loaded host makes it, on purpose (tests of the servo's
    /// controller clock).
    pub realtime_factor: f64,
    pub seed: u64,
    /// Address the RTDE, dashboard and script servers bind to (a UR controller's ports).
    pub bind_ip: String,
    pub rtde_port: u16,
    pub dashboard_port: u16,
    pub script_port: u16,
    /// Rope physics in MuJoCo; false runs the arm and the RTDE server only.
    pub physics: bool,
    /// MuJoCo plugin libraries (the cable is `mujoco.elasticity.cable`).
    pub mujoco_plugin_dir: PathBuf,
    pub rope_diameter_m: f64,
    pub rope_length_m: f64,
    pub rope_segments: usize,
    pub rope_material: RopeMaterial,
    pub rope_contact: RopeContact,
    /// CG iterations per physics step.
    pub solver_iterations: usize,
    /// Rope friction instead of the material's (rope–pole gets at least 0.9).
    pub rope_friction: Option<f64>,
    pub rope_rest: RopeRest,
    pub initial_state: InitialStratum,
    /// Pole centre on the table (base frame), radius and height.
    pub pole_xy_m: [f64; 2],
    pub pole_radius_m: f64,
    pub pole_height_m: f64,
    /// Height of the hole the rope's standing part is threaded through.
    pub hole_height_m: f64,
    /// Uniform jitter of the pole position per seed.
    pub pole_jitter_m: f64,
    /// Camera frames per second of sim time (0 = no camera).
    pub camera_rate_hz: f64,
    /// Joint positions at start: the observation pose.
    pub q_initial_rad: [f64; 6],
    /// Table texture: the one demonstrations were recorded on, or one never seen in training.
    pub background: Background,
    pub rt: RtConfig,
    pub restart: Option<RestartPolicy>,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            enabled: false,
            realtime: true,
            realtime_factor: 1.0,
            seed: 1,
            bind_ip: "127.0.0.1".into(),
            rtde_port: 30004,
            dashboard_port: 29999,
            script_port: 30003,
            physics: true,
            mujoco_plugin_dir: PathBuf::from(".native/mujoco_plugin"),
            rope_diameter_m: 0.010,
            rope_length_m: 1.0,
            rope_segments: 44,
            rope_material: RopeMaterial::Nylon,
            rope_contact: RopeContact::Soft,
            solver_iterations: 15,
            rope_friction: None,
            rope_rest: RopeRest::Initial,
            initial_state: InitialStratum::Uncrossed,
            pole_xy_m: [0.75, 0.25],
            pole_radius_m: 0.04,
            pole_height_m: 0.25,
            hole_height_m: 0.03,
            pole_jitter_m: 0.0,
            camera_rate_hz: 5.0,
            // TCP at (0.60, 0.10, 0.74) m, tool pointing down: the wrist camera, 0.92 m above the
            // table, sees the rope's area round the pole
            // (`cargo run -p hitch_sim --example observation_pose -- 0.60 0.10 0.74`).
            q_initial_rad: [3.016_378, -1.613_479, 1.069_694, -1.027_011, -std::f64::consts::FRAC_PI_2, -1.696_011],
            background: Background::Seen,
            rt: RtConfig::default(),
            restart: None,
        }
    }
}

/// The processes of the set, in start order (the simulated cell first: it is the robot and the
/// camera the others connect to).
pub const PROCESS_NAMES: [&str; 6] = ["sim", "capture", "perception", "inference", "expert", "servo"];

impl Config {
    /// Reads, parses and validates a config file.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| ConfigError::Read { path: path.to_path_buf(), source })?;
        Self::parse(&text, path)
    }

    /// Parses and validates TOML text; `path` is only used in messages.
    pub fn parse(text: &str, path: &Path) -> Result<Config, ConfigError> {
        let cfg: Config = toml::from_str(text)
            .map_err(|e| ConfigError::Parse { path: path.to_path_buf(), message: e.to_string() })?;
        cfg.validate().map_err(|(key, message)| ConfigError::Invalid {
            path: path.to_path_buf(),
            key,
            message,
        })?;
        Ok(cfg)
    }

    /// Range and consistency checks. Returns the dotted key and what is wrong.
    pub fn validate(&self) -> Result<(), (String, String)> {
        let err = |k: &str, m: String| Err((k.to_string(), m));

        let p = &self.bus.prefix;
        if p.is_empty() || p.len() > 32 || !p.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-') {
            return err("bus.prefix", format!("{p:?} must be 1..=32 characters of [A-Za-z0-9_-]"));
        }
        if !self.bus.root_path.is_absolute() {
            return err("bus.root_path", format!("{} must be an absolute path", self.bus.root_path.display()));
        }
        if self.bus.root_path.as_os_str().len() + p.len() > 64 {
            // iceoryx2 builds event socket paths from root path + prefix + a 40-byte hash;
            // Unix socket paths end at 108 bytes.
            return err("bus.root_path", "root_path and prefix together must be at most 64 bytes".into());
        }
        if self.run.dir.as_os_str().is_empty() {
            return err("run.dir", "must not be empty".into());
        }
        in_range("run.histogram_flush_ms", self.run.histogram_flush_ms, 50, 60_000)?;
        in_range("run.heartbeat_period_ms", self.run.heartbeat_period_ms, 10, 5_000)?;

        let l = &self.launcher;
        in_range("launcher.grace_period_ms", l.grace_period_ms, 100, 10_000)?;
        in_range("launcher.health_timeout_ms", l.health_timeout_ms, self.run.heartbeat_period_ms * 2, 60_000)?;
        in_range("launcher.status_period_ms", l.status_period_ms, 100, 600_000)?;
        check_restart("launcher.restart", &l.restart)?;

        let c = &self.capture;
        check_rt("capture.rt", &c.rt)?;
        if let Some(r) = &c.restart {
            check_restart("capture.restart", r)?;
        }
        match (&c.source, &c.replay) {
            (CaptureSource::Replay, None) => {
                return err("capture.replay", "source = \"replay\" needs a [capture.replay] table with `path`".into())
            }
            (_, Some(r)) => {
                if !(r.rate_hz.is_finite() && (0.1..=120.0).contains(&r.rate_hz)) {
                    return err("capture.replay.rate_hz", format!("{} is outside 0.1..=120", r.rate_hz));
                }
                if r.path.as_os_str().is_empty() {
                    return err("capture.replay.path", "must not be empty".into());
                }
            }
            _ => {}
        }

        let pc = &self.perception;
        check_rt("perception.rt", &pc.rt)?;
        if !(pc.depth_min_m.is_finite() && pc.depth_min_m >= 0.0 && pc.depth_max_m.is_finite() && pc.depth_max_m > pc.depth_min_m) {
            return err("perception.depth_max_m", "need 0 <= depth_min_m < depth_max_m".into());
        }
        if (0..3).any(|c| pc.rope_rgb_min[c] > pc.rope_rgb_max[c]) {
            return err("perception.rope_rgb_max", "each channel must be >= rope_rgb_min".into());
        }
        if !(pc.table_z_m.is_finite() && pc.min_height_m.is_finite() && pc.max_height_m.is_finite() && pc.max_height_m > pc.min_height_m) {
            return err("perception.max_height_m", "need finite heights with min_height_m < max_height_m".into());
        }
        if !matches!(pc.pixel_stride, 1 | 2) {
            return err("perception.pixel_stride", format!("{} is not 1 or 2", pc.pixel_stride));
        }
        in_range("perception.max_points", pc.max_points as u64, 100, 1 << 20)?;
        if !(pc.dbscan_eps_m.is_finite() && (0.001..=0.2).contains(&pc.dbscan_eps_m)) {
            return err("perception.dbscan_eps_m", format!("{} is outside 0.001..=0.2", pc.dbscan_eps_m));
        }
        in_range("perception.dbscan_min_samples", pc.dbscan_min_samples as u64, 1, 1000)?;
        in_range("perception.min_cluster_points", pc.min_cluster_points as u64, 1, 100_000)?;
        in_range("perception.n_keypoints", pc.n_keypoints as u64, 1, 32)?;
        in_range("perception.kmeans_n_init", pc.kmeans_n_init as u64, 1, 100)?;
        in_range("perception.kmeans_max_iter", pc.kmeans_max_iter as u64, 1, 10_000)?;
        if !(pc.svd_radius_m.is_finite() && (0.001..=0.1).contains(&pc.svd_radius_m)) {
            return err("perception.svd_radius_m", format!("{} is outside 0.001..=0.1", pc.svd_radius_m));
        }
        if !(pc.budget_ms.is_finite() && pc.budget_ms > 0.0 && pc.budget_ms <= 10_000.0) {
            return err("perception.budget_ms", format!("{} is outside (0, 10000]", pc.budget_ms));
        }
        if let Some(r) = &self.perception.restart {
            check_restart("perception.restart", r)?;
        }

        let i = &self.inference;
        check_rt("inference.rt", &i.rt)?;
        if let Some(r) = &i.restart {
            check_restart("inference.restart", r)?;
        }
        in_range("inference.max_observation_age_ms", i.max_observation_age_ms, 1, 60_000)?;
        in_range("inference.max_actions", i.max_actions as u64, 1, 100)?;
        in_range("inference.settle_ms", i.settle_ms, 0, 10_000)?;
        in_range("inference.action_timeout_ms", i.action_timeout_ms, 1_000, 600_000)?;
        if !(i.budget_ms.is_finite() && i.budget_ms > 0.0 && i.budget_ms <= 10_000.0) {
            return err("inference.budget_ms", format!("{} is outside (0, 10000]", i.budget_ms));
        }

        let pol = &self.policy;
        in_range("policy.rotation_bins", pol.rotation_bins as u64, 3, 181)?;
        if !(pol.place_cell_px.is_finite() && (1.0..=64.0).contains(&pol.place_cell_px)) {
            return err("policy.place_cell_px", format!("{} is outside 1..=64", pol.place_cell_px));
        }
        if !pol.place_origin_px.iter().all(|v| v.is_finite()) {
            return err("policy.place_origin_px", "must be finite".into());
        }
        in_range("policy.place_cells", pol.place_cells[0].min(pol.place_cells[1]) as u64, 1, 4096)?;
        in_range("policy.place_cells", pol.place_cells[0].max(pol.place_cells[1]) as u64, 1, 4096)?;
        if !(pol.place_height_m.is_finite() && (0.0..=0.05).contains(&pol.place_height_m)) {
            return err("policy.place_height_m", format!("{} is outside 0..=0.05", pol.place_height_m));
        }
        if !(pol.pick_depth_m.is_finite() && (0.0..=0.02).contains(&pol.pick_depth_m)) {
            return err("policy.pick_depth_m", format!("{} is outside 0..=0.02", pol.pick_depth_m));
        }

        let s = &self.servo;
        check_rt("servo.rt", &s.rt)?;
        if let Some(r) = &s.restart {
            check_restart("servo.restart", r)?;
        }
        if s.rate_hz != 125 && s.rate_hz != 500 {
            return err("servo.rate_hz", format!("{} must be 500 (e-Series) or 125 (CB3)", s.rate_hz));
        }
        if s.robot_host.is_empty() {
            return err("servo.robot_host", "must be a host name, an address, or \"none\"".into());
        }
        in_range("servo.heartbeat_timeout_ms", s.heartbeat_timeout_ms, 10, 5_000)?;
        in_range("servo.rtde_timeout_ms", s.rtde_timeout_ms, 10, 5_000)?;
        in_range("servo.max_observation_age_ms", s.max_observation_age_ms, 1, 60_000)?;
        in_range("servo.status_period_ms", s.status_period_ms, 2, 10_000)?;
        if s.clock == ServoClock::Controller && s.rate_hz != 500 {
            // The package stream is the e-Series RTDE output at 500 Hz: each package is one period.
            return err("servo.rate_hz", format!("{} with clock = \"controller\": the controller's packages come at 500 Hz", s.rate_hz));
        }
        if s.spin_us * 4 * s.rate_hz as u64 > 1_000_000 {
            return err("servo.spin_us", format!("{} µs is more than a quarter of the {} Hz period", s.spin_us, s.rate_hz));
        }
        if !(s.tcp_offset_m.is_finite() && (0.0..=0.5).contains(&s.tcp_offset_m)) {
            return err("servo.tcp_offset_m", format!("{} is outside 0..=0.5", s.tcp_offset_m));
        }
        if !(s.lift_m.is_finite() && (0.0..=0.3).contains(&s.lift_m)) {
            return err("servo.lift_m", format!("{} is outside 0..=0.3", s.lift_m));
        }

        let e = &self.expert;
        check_rt("expert.rt", &e.rt)?;
        if let Some(r) = &e.restart {
            check_restart("expert.restart", r)?;
        }
        in_range("expert.settle_ms", e.settle_ms, 0, 10_000)?;
        in_range("expert.max_actions", e.max_actions as u64, 1, 100)?;
        in_range("expert.action_timeout_ms", e.action_timeout_ms, 1_000, 600_000)?;
        if e.enabled && !self.sim.enabled {
            return err("expert.enabled", "the expert reads the simulated cell's ground truth: it needs [sim] enabled".into());
        }
        if e.enabled && self.inference.enabled {
            return err("expert.enabled", "one action source at a time: disable [inference] to use the expert".into());
        }

        let sim = &self.sim;
        check_rt("sim.rt", &sim.rt)?;
        if let Some(r) = &sim.restart {
            check_restart("sim.restart", r)?;
        }
        if sim.bind_ip.parse::<std::net::IpAddr>().is_err() {
            return err("sim.bind_ip", format!("{:?} is not an IP address", sim.bind_ip));
        }
        let ports = [sim.rtde_port, sim.dashboard_port, sim.script_port];
        if ports.contains(&0) || ports[0] == ports[1] || ports[0] == ports[2] || ports[1] == ports[2] {
            return err("sim.rtde_port", "RTDE, dashboard and script ports must be distinct and non-zero".into());
        }
        let pos = |k: &str, v: f64, lo: f64, hi: f64| {
            if v.is_finite() && (lo..=hi).contains(&v) {
                Ok(())
            } else {
                err(k, format!("{v} is outside {lo}..={hi}"))
            }
        };
        pos("sim.rope_diameter_m", sim.rope_diameter_m, 0.004, 0.03)?;
        if sim.enabled && (self.policy.place_height_m - sim.rope_diameter_m / 2.0).abs() > 1e-6 {
            return err(
                "policy.place_height_m",
                format!("{} must be the simulated rope's radius ({} m): the policy puts rope down where the expert does", self.policy.place_height_m, sim.rope_diameter_m / 2.0),
            );
        }
        pos("sim.rope_length_m", sim.rope_length_m, 0.2, 3.0)?;
        in_range("sim.rope_segments", sim.rope_segments as u64, 10, 200)?;
        pos("sim.realtime_factor", sim.realtime_factor, 0.05, 1.0)?;
        in_range("sim.solver_iterations", sim.solver_iterations as u64, 5, 1000)?;
        if sim.rope_contact == RopeContact::Stiff && sim.solver_iterations < 100 {
            return err(
                "sim.solver_iterations",
                format!("{} with rope_contact = \"stiff\": the solver diverges under load below 100", sim.solver_iterations),
            );
        }
        if let Some(mu) = sim.rope_friction {
            pos("sim.rope_friction", mu, 0.05, 2.0)?;
        }
        pos("sim.pole_radius_m", sim.pole_radius_m, 0.005, 0.1)?;
        pos("sim.pole_height_m", sim.pole_height_m, 0.05, 1.0)?;
        pos("sim.hole_height_m", sim.hole_height_m, sim.rope_diameter_m, sim.pole_height_m)?;
        pos("sim.pole_jitter_m", sim.pole_jitter_m, 0.0, 0.1)?;
        pos("sim.camera_rate_hz", sim.camera_rate_hz, 0.0, 60.0)?;
        if !sim.pole_xy_m.iter().all(|v| v.is_finite()) {
            return err("sim.pole_xy_m", "must be finite".into());
        }
        if !sim.q_initial_rad.iter().all(|q| q.is_finite() && q.abs() <= std::f64::consts::TAU) {
            return err("sim.q_initial_rad", "joints must be finite and within ±2π".into());
        }
        // Segment length must allow ≥ 12 segments per turn round the pole.
        let seg_m = sim.rope_length_m / sim.rope_segments as f64;
        let turn_m = std::f64::consts::TAU * (sim.pole_radius_m + sim.rope_diameter_m / 2.0);
        if turn_m / seg_m < 12.0 {
            return err(
                "sim.rope_segments",
                format!("{:.1} segments per turn round the pole; need at least 12", turn_m / seg_m),
            );
        }
        Ok(())
    }

    /// Restart policy in force for a process (its own, else the launcher's default).
    pub fn restart_policy(&self, process: &str) -> RestartPolicy {
        let own = match process {
            "capture" => self.capture.restart,
            "perception" => self.perception.restart,
            "inference" => self.inference.restart,
            "servo" => self.servo.restart,
            "sim" => self.sim.restart,
            "expert" => self.expert.restart,
            _ => None,
        };
        own.unwrap_or(self.launcher.restart)
    }

    pub fn enabled(&self, process: &str) -> bool {
        match process {
            "capture" => self.capture.enabled,
            "perception" => self.perception.enabled,
            "inference" => self.inference.enabled,
            "servo" => self.servo.enabled,
            "sim" => self.sim.enabled,
            "expert" => self.expert.enabled,
            _ => false,
        }
    }
}

fn in_range(key: &str, v: u64, lo: u64, hi: u64) -> Result<(), (String, String)> {
    if v < lo || v > hi {
        return Err((key.to_string(), format!("{v} is outside {lo}..={hi}")));
    }
    Ok(())
}

fn check_rt(key: &str, rt: &RtConfig) -> Result<(), (String, String)> {
    if !(0..=99).contains(&rt.priority) {
        return Err((format!("{key}.priority"), format!("{} is outside 0..=99", rt.priority)));
    }
    if rt.cpus.iter().any(|&c| c >= 1024) {
        return Err((format!("{key}.cpus"), "CPU indices must be < 1024".into()));
    }
    Ok(())
}

fn check_restart(key: &str, r: &RestartPolicy) -> Result<(), (String, String)> {
    in_range(&format!("{key}.max_restarts"), r.max_restarts as u64, 0, 1000)?;
    in_range(&format!("{key}.backoff_ms"), r.backoff_ms, 0, 600_000)?;
    if r.backoff_max_ms < r.backoff_ms {
        return Err((format!("{key}.backoff_max_ms"), "must be >= backoff_ms".into()));
    }
    in_range(&format!("{key}.restart_window_ms"), r.restart_window_ms, 1_000, 86_400_000)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"
[bus]
prefix = "rh_test_"
root_path = "/tmp/robohitch-test/iox2"

[run]
dir = "runs"

[capture]
source = "replay"
replay = { path = "runs/recordings/synthetic", rate_hz = 30.0 }

[servo]
rate_hz = 500
"#;

    fn parse(s: &str) -> Result<Config, ConfigError> {
        Config::parse(s, Path::new("test.toml"))
    }

    #[test]
    fn minimal_config_parses_with_defaults() {
        let c = parse(GOOD).unwrap();
        assert_eq!(c.servo.rate_hz, 500);
        assert_eq!(c.servo.robot_host, "none");
        assert_eq!(c.launcher.restart, RestartPolicy::default());
        assert!(c.perception.enabled);
        assert_eq!(c.restart_policy("servo"), RestartPolicy::default());
    }

    #[test]
    fn shipped_configs_are_valid() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        for name in ["configs/sim.toml", "configs/robot.toml", "configs/sim_clear_view.toml"] {
            Config::load(&root.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        }
    }

    #[test]
    fn the_clear_view_scenario_is_the_default_but_for_its_observation_pose_and_place_cells() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let default = Config::load(&root.join("configs/sim.toml")).unwrap();
        let mut clear = Config::load(&root.join("configs/sim_clear_view.toml")).unwrap();
        assert_ne!(clear.sim.q_initial_rad, default.sim.q_initial_rad);
        // The same 64 px margin round the image, in smaller cells.
        let (c, d) = (&clear.policy, &default.policy);
        assert_eq!(c.place_origin_px, d.place_origin_px);
        for i in 0..2 {
            let covered = |p: &PolicyConfig| p.place_cells[i] as f64 * p.place_cell_px;
            assert!(covered(c) >= covered(d) && covered(c) < covered(d) + c.place_cell_px, "axis {i}");
        }
        clear.sim.q_initial_rad = default.sim.q_initial_rad;
        clear.policy.place_cell_px = default.policy.place_cell_px;
        clear.policy.place_cells = default.policy.place_cells;
        assert_eq!(clear, default);
    }

    #[test]
    fn unknown_key_is_rejected_by_name() {
        let bad = GOOD.replace("rate_hz = 500", "rate_hz = 500\nrate_hzz = 3");
        let e = parse(&bad).unwrap_err().to_string();
        assert!(e.contains("rate_hzz"), "{e}");
        let bad = format!("{GOOD}\n[extra]\nx = 1\n");
        let e = parse(&bad).unwrap_err().to_string();
        assert!(e.contains("extra"), "{e}");
    }

    #[test]
    fn out_of_range_is_rejected_by_key() {
        let bad = GOOD.replace("rate_hz = 500", "rate_hz = 1000");
        let e = parse(&bad).unwrap_err();
        assert_eq!(e.key(), Some("servo.rate_hz"));
        let bad = GOOD.replace("rate_hz = 30.0", "rate_hz = 0.0");
        assert_eq!(parse(&bad).unwrap_err().key(), Some("capture.replay.rate_hz"));
        let bad = GOOD.replace("/tmp/robohitch-test/iox2", "relative/iox2");
        assert_eq!(parse(&bad).unwrap_err().key(), Some("bus.root_path"));
        let bad = GOOD.replace("rh_test_", "bad prefix!");
        assert_eq!(parse(&bad).unwrap_err().key(), Some("bus.prefix"));
        let bad = GOOD.replace("rate_hz = 500", "rate_hz = 500\nspin_us = 600");
        assert_eq!(parse(&bad).unwrap_err().key(), Some("servo.spin_us"));
        assert!(parse(&GOOD.replace("rate_hz = 500", "rate_hz = 500\nspin_us = 500")).is_ok());
        assert_eq!(parse(&GOOD.replace("rate_hz = 500", "rate_hz = 125")).unwrap_err().key(), Some("servo.rate_hz"));
        assert!(parse(&GOOD.replace("rate_hz = 500", "rate_hz = 125\nclock = \"timer\"")).is_ok());
        let bad = format!("{GOOD}\n[servo.rt]\npriority = 120\n").replace("[servo]\nrate_hz = 500\n", "");
        assert_eq!(parse(&bad).unwrap_err().key(), Some("servo.rt.priority"));
        for (stride, ok) in [(1, true), (2, true), (3, false), (4, false), (0, false)] {
            let with = format!("{GOOD}\n[perception]\npixel_stride = {stride}\n");
            let r = parse(&with);
            assert_eq!(r.is_ok(), ok, "pixel_stride {stride}");
            if !ok {
                assert_eq!(r.unwrap_err().key(), Some("perception.pixel_stride"));
            }
        }
    }

    #[test]
    fn the_policy_action_space_is_checked_and_agrees_with_the_simulated_rope() {
        let with = |extra: &str| format!("{GOOD}\n[policy]\n{extra}\n");
        let ok = parse(&with("rotation_bins = 19\nplace_cells = [160, 120]")).unwrap();
        assert_eq!((ok.policy.rotation_bins, ok.policy.place_cells, ok.policy.place_cell_px), (19, [160, 120], 4.0));
        for (bad, key) in [
            ("rotation_bins = 2", "policy.rotation_bins"),
            ("place_cell_px = 0.0", "policy.place_cell_px"),
            ("place_cell_px = nan", "policy.place_cell_px"),
            ("place_cells = [0, 10]", "policy.place_cells"),
            ("place_origin_px = [inf, 0.0]", "policy.place_origin_px"),
            ("place_height_m = -0.001", "policy.place_height_m"),
            ("pick_depth_m = 0.5", "policy.pick_depth_m"),
        ] {
            assert_eq!(parse(&with(bad)).unwrap_err().key(), Some(key), "{bad}");
        }
        assert!(parse(&with("nonsense = 1")).is_err(), "unknown keys are refused");
        // With a simulated cell the policy puts rope down at the rope's radius.
        let sim = format!("{GOOD}\n[sim]\nenabled = true\nmujoco_plugin_dir = \"x\"\nrope_diameter_m = 0.014\n");
        assert_eq!(parse(&sim).unwrap_err().key(), Some("policy.place_height_m"));
        assert!(parse(&format!("{sim}\n[policy]\nplace_height_m = 0.007\n")).is_ok());
    }

    #[test]
    fn stiff_rope_contact_needs_enough_solver_iterations() {
        let sim = |extra: &str| format!("{GOOD}\n[sim]\nmujoco_plugin_dir = \"x\"\n{extra}\n");
        let ok = parse(&sim("rope_contact = \"stiff\"\nsolver_iterations = 100\nrope_friction = 1.0")).unwrap();
        assert_eq!((ok.sim.rope_contact, ok.sim.solver_iterations, ok.sim.rope_friction), (RopeContact::Stiff, 100, Some(1.0)));
        assert_eq!(parse(&sim("")).unwrap().sim.rope_contact, RopeContact::Soft);
        assert_eq!(parse(&sim("rope_contact = \"stiff\"")).unwrap_err().key(), Some("sim.solver_iterations"));
        assert_eq!(parse(&sim("solver_iterations = 2")).unwrap_err().key(), Some("sim.solver_iterations"));
        assert_eq!(parse(&sim("rope_friction = -1.0")).unwrap_err().key(), Some("sim.rope_friction"));
        assert_eq!(parse(&sim("realtime_factor = 0.5")).unwrap().sim.realtime_factor, 0.5);
        for bad in ["realtime_factor = 2.0", "realtime_factor = 0.0", "realtime_factor = nan"] {
            assert_eq!(parse(&sim(bad)).unwrap_err().key(), Some("sim.realtime_factor"), "{bad}");
        }
        assert!(parse(&sim("rope_contact = \"glue\"")).is_err());
        assert_eq!(parse(&sim("")).unwrap().sim.rope_rest, RopeRest::Initial);
        assert_eq!(parse(&sim("rope_rest = \"straight\"")).unwrap().sim.rope_rest, RopeRest::Straight);
        assert!(parse(&sim("rope_rest = \"curly\"")).is_err());
    }

    #[test]
    fn replay_source_needs_replay_table() {
        let bad = GOOD.replace("replay = { path = \"runs/recordings/synthetic\", rate_hz = 30.0 }", "");
        assert_eq!(parse(&bad).unwrap_err().key(), Some("capture.replay"));
    }

    #[test]
    fn restart_policy_semantics() {
        let p = RestartPolicy { policy: RestartMode::OnFailure, max_restarts: 2, backoff_ms: 100, backoff_max_ms: 250, restart_window_ms: 60_000 };
        assert!(p.should_restart(false, 0));
        assert!(p.should_restart(false, 1));
        assert!(!p.should_restart(false, 2));
        assert!(!p.should_restart(true, 0));
        assert_eq!(p.backoff_for(1), 100);
        assert_eq!(p.backoff_for(2), 200);
        assert_eq!(p.backoff_for(3), 250);
        let a = RestartPolicy { policy: RestartMode::Always, ..p };
        assert!(a.should_restart(true, 0));
        let n = RestartPolicy { policy: RestartMode::Never, ..p };
        assert!(!n.should_restart(false, 0));
    }
}

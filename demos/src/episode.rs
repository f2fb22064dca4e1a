//! One demonstration episode, and a dataset of them (`hitch demos`).
//!
//! An episode: a seeded initial state → observe (wrist camera frame at the observation pose,
//! rope keypoints from the perception library run on that frame: what the policy gets) →
//! the expert's action from ground truth → executed through the servo's RTDE client and
//! motion execution against the simulated controller ([`crate::rtde_cell`]) → settle → observe
//! … until the expert is done (the last observation is labelled `done`) → checker: formed, and
//! the pull test: holds. Format: `docs/demos-format.md`.

use crate::cell::ActionOutcome;
use crate::expert::{diagram, Expert, ExpertAction, ExpertParams, RopeView};
use crate::rtde_cell::{RtdeCell, RtdeCellError};
use hitch_npy::npz::NpzWriter;
use hitch_perception::RopeEstimator;
use hitch_servo::motion::MotionParams;
use hitch_sim::camera::{DepthNoise, Renderer, Scene};
use hitch_sim::world::World;
use hitch_policy::{ActionSpace, Camera};
use rt_config::{InitialStratum, PerceptionConfig, PolicyConfig, SimConfig};
use serde::Serialize;
use shared_types::{KeypointSetV2, KeypointStatus, RgbdFrameV2, IMAGE_HEIGHT_PX, IMAGE_WIDTH_PX};
use std::path::{Path, PathBuf};
use std::time::Instant;
use thiserror::Error;

pub const FORMAT: &str = "robohitch-demos";
/// 2: the expert's actions are quantized to the policy's action space (`action_space` in
/// `episode.json`; labels are what the arm executed, the expert's own values beside them).
pub const FORMAT_VERSION: u32 = 2;

#[derive(Debug, Clone)]
pub struct DemoConfig {
    pub sim: SimConfig,
    pub perception: PerceptionConfig,
    pub expert: ExpertParams,
    pub motion: MotionParams,
    /// The policy's action space: every expert action is quantized to it and executed so, as
    /// the policy would output it.
    pub action_space: ActionSpace,
    /// Rope settling after each action, s of sim time.
    pub settle_s: f64,
    /// An episode ends (not formed) after this many actions.
    pub max_actions: u32,
    /// Run the pull test after the tie ("holds").
    pub pull_test: bool,
    /// Which pull test: `PullTest::snug()` (the turn loaded half a turn round, slip judged
    /// through the nip) for the snug tie of stiff contact, whose standing part hugs the pole
    /// from the hole (a standing-part grasp would land on the anchored hole leg); the default
    /// (the standing part where it enters the turn) otherwise.
    pub pull: hitch_sim::hitch_test::PullTest,
    /// A pick label whose keypoint is farther than this from the expert's pick point is
    /// flagged (and counted).
    pub pick_label_max_m: f64,
}

impl DemoConfig {
    pub fn new(sim: SimConfig, perception: PerceptionConfig, policy: &PolicyConfig) -> DemoConfig {
        DemoConfig {
            expert: ExpertParams::for_sim(&sim),
            pull: match sim.rope_contact {
                rt_config::RopeContact::Stiff => hitch_sim::hitch_test::PullTest::snug(),
                rt_config::RopeContact::Soft => hitch_sim::hitch_test::PullTest::default(),
            },
            sim,
            perception,
            motion: crate::cell::expert_motion(),
            action_space: ActionSpace::from_config(policy),
            settle_s: 0.5,
            max_actions: 12,
            pull_test: true,
            pick_label_max_m: 0.02,
        }
    }
}

#[derive(Debug, Error)]
pub enum EpisodeError {
    #[error("world: {0}")]
    World(#[from] hitch_sim::world::WorldError),
    #[error("cell: {0}")]
    Cell(#[from] RtdeCellError),
    #[error("camera: {0:?}")]
    Camera(hitch_sim::camera::CameraError),
    #[error("writing the dataset: {0}")]
    Write(String),
    #[error("action source: {0}")]
    Source(String),
}

impl From<hitch_npy::NpyError> for EpisodeError {
    fn from(e: hitch_npy::NpyError) -> Self {
        EpisodeError::Write(e.to_string())
    }
}
impl From<std::io::Error> for EpisodeError {
    fn from(e: std::io::Error) -> Self {
        EpisodeError::Write(e.to_string())
    }
}

/// Pixel of a base-frame point in a frame (pinhole; the sim camera has no distortion).
pub fn project(frame: &RgbdFrameV2, p_base: [f64; 3]) -> Option<[f64; 2]> {
    use hitch_perception::segment::{project, to_camera};
    project(&frame.intrinsics, to_camera(&frame.base_from_camera, p_base))
}

/// One action's labels. With `quantized` (the rule), `pick_index`, `rotation_bin` and
/// `place_cell` are the policy's outputs for it and `pick_m`, `grasp_yaw_rad`, `theta_rad`,
/// `place_m`, `place_pixel_uv` what the arm executed for them; the `expert_*` values are the
/// expert's own continuous action. Without (no valid keypoints, or a place outside the grid:
/// counted in the summary) the expert's action ran as it was and the step is no training label.
#[derive(Debug, Clone, Serialize)]
pub struct ActionLabel {
    pub phase: &'static str,
    pub quantized: bool,
    /// Why the action could not be quantized.
    pub quantize_error: Option<String>,
    /// Index into this observation's keypoints of the one nearest the expert's pick point.
    pub pick_index: Option<u32>,
    pub pick_keypoint_distance_m: Option<f64>,
    /// The nearest keypoint is farther than `pick_label_max_m` (or there are none).
    pub pick_flagged: bool,
    pub pick_m: [f64; 3],
    pub expert_pick_m: [f64; 3],
    pub pick_arc_m: f64,
    pub grasp_yaw_rad: f64,
    pub theta_rad: f64,
    pub expert_theta_rad: f64,
    pub rotation_bin: u32,
    pub place_m: [f64; 3],
    pub expert_place_m: [f64; 3],
    /// Place point in this observation's image (u right, v down, px): the place cell's centre.
    pub place_pixel_uv: Option<[f64; 2]>,
    pub expert_place_pixel_uv: Option<[f64; 2]>,
    /// [row, column] in the place grid.
    pub place_cell: Option<[u32; 2]>,
    pub held: bool,
    pub min_segment_distance_m: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct CheckerState {
    pub valid: bool,
    pub half_hitch: bool,
    pub clove_hitch: bool,
    pub winding_turns: f64,
    pub tail_m: Option<f64>,
    pub crossings: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct StepRecord {
    pub index: u32,
    /// `step_NNN.npz`: rgb, depth, keypoints, keypoint_pixels, keypoint_grasp_yaw,
    /// base_from_camera, centreline.
    pub observation: String,
    pub keypoint_status: &'static str,
    pub keypoint_detail: String,
    pub keypoint_count: u32,
    pub t_sim_s: f64,
    /// True on the observation after the last action (no action follows).
    pub done: bool,
    /// The expert's action and its labels (demonstrations).
    pub action: Option<ActionLabel>,
    /// The learned policy's decision (evaluation).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub decision: Option<DecisionRecord>,
    /// Ground truth at this observation (analysis only, never a policy input).
    pub checker: Option<CheckerState>,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct Timing {
    pub physics_s: f64,
    pub render_s: f64,
    pub perception_s: f64,
    pub pull_test_s: f64,
    pub writing_s: f64,
    /// Everything else: controller, RTDE round trips, the servo side's planning.
    pub other_s: f64,
    pub total_s: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct EpisodeSummary {
    pub episode: u32,
    pub seed: u64,
    pub stratum: &'static str,
    /// "expert" or "model".
    pub policy: &'static str,
    pub dir: String,
    pub actions: u32,
    pub retries: u32,
    pub formed: bool,
    pub holds: Option<bool>,
    pub holds_reasons: Vec<String>,
    /// Rope drawn through the nip under the pull (the tail's length before minus after
    /// loading), m; None without a pull test or a tail to measure.
    pub pull_slip_m: Option<f64>,
    pub stop: Option<String>,
    pub flagged_picks: u32,
    /// Actions the policy's action space could not express (they ran unquantized).
    pub unquantized_actions: u32,
    pub max_pick_keypoint_distance_m: Option<f64>,
    pub min_segment_distance_m: f64,
    pub sim_s: f64,
    pub timing: Timing,
}

fn stratum_name(s: InitialStratum) -> &'static str {
    match s {
        InitialStratum::Uncrossed => "uncrossed",
        InitialStratum::Crossed => "crossed",
        InitialStratum::Random => "random",
    }
}

fn checker_state(w: &World) -> Option<CheckerState> {
    diagram(&crate::cell::view(w)).map(|d| CheckerState {
        valid: d.valid,
        half_hitch: d.half_hitch,
        clove_hitch: d.clove_hitch,
        winding_turns: d.winding_turns,
        tail_m: d.tail_m,
        crossings: d.crossings.len(),
    })
}

pub struct Observer {
    renderer: Renderer,
    scene: Scene,
    frame: Box<RgbdFrameV2>,
    keypoints: Box<KeypointSetV2>,
    estimator: RopeEstimator,
    noise: DepthNoise,
    frames: u64,
}

impl Observer {
    fn new(p: &PerceptionConfig) -> Result<Observer, EpisodeError> {
        Ok(Observer {
            renderer: Renderer::new(IMAGE_WIDTH_PX, IMAGE_HEIGHT_PX, 1).map_err(EpisodeError::Camera)?,
            scene: Scene::new([25, 25, 28], nalgebra::Vector3::new(0.3, -0.2, 1.0), 0.35),
            // SAFETY: both are plain-data message types for which all-zero bytes are valid.
            frame: unsafe { Box::<RgbdFrameV2>::new_zeroed().assume_init() },
            keypoints: unsafe { Box::<KeypointSetV2>::new_zeroed().assume_init() },
            estimator: RopeEstimator::new(p),
            noise: DepthNoise::l515(),
            frames: 0,
        })
    }

    /// Renders the cell now and runs perception on the frame.
    fn observe(&mut self, cell: &RtdeCell, cfg: &SimConfig, seed: u64, t: &mut Timing) -> Result<(), EpisodeError> {
        let t0 = Instant::now();
        let q = cell.ctl.q_rad();
        hitch_sim::wrist_camera::render_into(
            &mut self.renderer,
            &mut self.scene,
            &cell.world,
            cell.ctl.model(),
            &q,
            cell.gripper_closed(),
            cfg.background,
            &self.noise,
            seed,
            self.frames,
            &mut self.frame,
        )
        .map_err(EpisodeError::Camera)?;
        self.frames += 1;
        self.frame.header.seq = self.frames;
        let t1 = Instant::now();
        *self.keypoints = unsafe { std::mem::zeroed() };
        self.estimator.estimate(&self.frame, &mut self.keypoints);
        t.render_s += (t1 - t0).as_secs_f64();
        t.perception_s += t1.elapsed().as_secs_f64();
        Ok(())
    }

    /// The keypoints of the last observation (none when perception said invalid).
    fn keypoint_positions(&self) -> Vec<[f64; 3]> {
        let k = &self.keypoints;
        if k.status_code() != KeypointStatus::Valid {
            return Vec::new();
        }
        k.positions_base_m[..k.count as usize].iter().map(|p| [p[0] as f64, p[1] as f64, p[2] as f64]).collect()
    }

    fn write(&self, path: &Path, w: &World) -> Result<(), EpisodeError> {
        let k = &self.keypoints;
        let n = if k.status_code() == KeypointStatus::Valid { k.count as usize } else { 0 };
        let mut z = NpzWriter::new(path);
        z.add("rgb", &[IMAGE_HEIGHT_PX, IMAGE_WIDTH_PX, 3], &self.frame.rgb[..])?;
        z.add("depth", &[IMAGE_HEIGHT_PX, IMAGE_WIDTH_PX], &self.frame.depth[..])?;
        let flat = |v: &[[f32; 3]]| v.iter().flatten().copied().collect::<Vec<f32>>();
        z.add("keypoints", &[n, 3], &flat(&k.positions_base_m[..n]))?;
        z.add("keypoint_pixels", &[n, 2], &k.pixel_uv[..n].iter().flatten().copied().collect::<Vec<f32>>())?;
        z.add("keypoint_grasp_yaw", &[n], &k.grasp_yaw_rad[..n])?;
        let t = &self.frame.base_from_camera;
        let mut m = [0.0f64; 16];
        for r in 0..3 {
            for c in 0..3 {
                m[r * 4 + c] = t.rotation[r][c];
            }
            m[r * 4 + 3] = t.translation_m[r];
        }
        m[15] = 1.0;
        z.add("base_from_camera", &[4, 4], &m)?;
        let mut cl = Vec::new();
        w.centreline(&mut cl);
        z.add("centreline", &[cl.len(), 3], &cl.iter().flatten().map(|&v| v as f32).collect::<Vec<f32>>())?;
        z.finish()?;
        Ok(())
    }
}

/// What the arm runs for one action.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Executed {
    pub pick_m: [f64; 3],
    pub grasp_yaw_rad: f64,
    pub theta_rad: f64,
    pub place_m: [f64; 3],
}

/// What the learned policy decided at one observation (`hitch eval`).
#[derive(Debug, Clone, Serialize)]
pub struct DecisionRecord {
    pub pick_index: u32,
    pub pick_probs: Vec<f32>,
    pub rotation_bin: u32,
    pub theta_rad: f64,
    /// [row, column] of the place grid, and its centre pixel.
    pub place_cell: [u32; 2],
    pub place_uv: [f64; 2],
    pub place_m: [f64; 3],
    pub pick_m: [f64; 3],
    pub grasp_yaw_rad: f64,
    pub place_prob: f32,
    pub done_prob: f32,
    /// Wall time of the model's run, ms.
    pub infer_ms: f64,
    pub held: bool,
    pub min_segment_distance_m: f64,
}

/// The next step of an action source at an observation.
pub enum Next {
    Act { run: Executed, label: Option<ActionLabel>, decision: Option<DecisionRecord> },
    /// Finished (the expert's tie is complete, or the policy's done classifier fired).
    Done,
    /// Cannot go on (reason recorded as the episode's `stop`).
    Stop(String),
}

/// What chooses the actions of an episode: the scripted expert (demonstrations) or the learned
/// policy (evaluation). One observation in, one action (or done) out.
pub trait ActionSource {
    /// "expert" or "model".
    fn name(&self) -> &'static str;
    /// The action for this observation (`view` is ground truth: only the expert reads it).
    fn next(&mut self, cfg: &DemoConfig, obs: &Observer, view: &RopeView) -> Next;
    /// After the action ran and the rope settled (the expert checks its phase took).
    fn after(&mut self, view: &RopeView) -> Result<(), String>;
    fn actions(&self) -> u32;
    fn retries(&self) -> u32;
    /// The wrap sense it tied in, when it knows it.
    fn sense(&self) -> Option<f64>;
}

/// The expert, quantized to the policy's action space.
pub struct ExpertSource(pub Expert);

impl ActionSource for ExpertSource {
    fn name(&self) -> &'static str {
        "expert"
    }
    fn next(&mut self, cfg: &DemoConfig, obs: &Observer, view: &RopeView) -> Next {
        let kps = obs.keypoint_positions();
        match self.0.next_action_with(view, Some(&kps)) {
            Ok(Some(a)) => {
                let (label, a) = quantize(cfg, obs, &a);
                Next::Act { run: Executed { pick_m: a.pick_m, grasp_yaw_rad: a.grasp_yaw_rad, theta_rad: a.theta_rad, place_m: a.place_m }, label: Some(label), decision: None }
            }
            Ok(None) => Next::Done,
            Err(e) => Next::Stop(format!("{e:?}")),
        }
    }
    fn after(&mut self, view: &RopeView) -> Result<(), String> {
        self.0.observe(view).map_err(|e| format!("{e:?}"))
    }
    fn actions(&self) -> u32 {
        self.0.actions
    }
    fn retries(&self) -> u32 {
        self.0.retries
    }
    fn sense(&self) -> Option<f64> {
        self.0.sense()
    }
}

/// The learned policy (ONNX through ONNX Runtime, the inference process's code), seeing only
/// what the policy sees: the RGB frame and the keypoint set.
pub struct ModelSource {
    pub model: hitch_policy::PolicyModel,
    out: hitch_policy::Inference,
    actions: u32,
}

impl ModelSource {
    pub fn new(model: hitch_policy::PolicyModel) -> ModelSource {
        let out = hitch_policy::Inference::new(&model.space);
        ModelSource { model, out, actions: 0 }
    }
}

impl ActionSource for ModelSource {
    fn name(&self) -> &'static str {
        "model"
    }
    fn next(&mut self, cfg: &DemoConfig, obs: &Observer, _view: &RopeView) -> Next {
        let k = &obs.keypoints;
        let n = hitch_policy::model::N_KEYPOINTS;
        if k.status_code() != KeypointStatus::Valid || k.count as usize != n {
            return Next::Stop(format!("perception: {} ({} keypoints): no observation the policy can act on", k.status_code().describe(), k.count));
        }
        let o = hitch_policy::Observation {
            rgb: &obs.frame.rgb[..],
            keypoints_m: &k.positions_base_m[..n],
            keypoint_uv: &k.pixel_uv[..n],
            grasp_yaw_rad: &k.grasp_yaw_rad[..n],
            camera: Camera { intrinsics: &obs.frame.intrinsics, base_from_camera: &obs.frame.base_from_camera, table_z_m: cfg.perception.table_z_m },
        };
        let t0 = Instant::now();
        let d = self.model.decide(&o, &mut self.out);
        let infer_ms = t0.elapsed().as_secs_f64() * 1e3;
        match d {
            Ok(hitch_policy::Decision::Done { .. }) => Next::Done,
            Ok(hitch_policy::Decision::Act { action: a, place_prob, done_prob, .. }) => {
                self.actions += 1;
                let rec = DecisionRecord {
                    pick_index: a.pick_index,
                    pick_probs: self.out.pick_probs().to_vec(),
                    rotation_bin: a.rotation_bin,
                    theta_rad: a.theta_rad,
                    place_cell: [a.place_cell.row, a.place_cell.col],
                    place_uv: a.place_uv,
                    place_m: a.place_m,
                    pick_m: a.pick_m,
                    grasp_yaw_rad: a.grasp_yaw_rad,
                    place_prob,
                    done_prob,
                    infer_ms,
                    held: false,
                    min_segment_distance_m: f64::NAN,
                };
                Next::Act { run: Executed { pick_m: a.pick_m, grasp_yaw_rad: a.grasp_yaw_rad, theta_rad: a.theta_rad, place_m: a.place_m }, label: None, decision: Some(rec) }
            }
            Err(e) => Next::Stop(format!("policy: {e}")),
        }
    }
    fn after(&mut self, _view: &RopeView) -> Result<(), String> {
        Ok(())
    }
    fn actions(&self) -> u32 {
        self.actions
    }
    fn retries(&self) -> u32 {
        0
    }
    fn sense(&self) -> Option<f64> {
        None
    }
}

/// Runs one expert episode; with `dir`, records it there (`episode.json` written last).
pub fn run_episode(cfg: &DemoConfig, episode: u32, seed: u64, stratum: InitialStratum, dir: Option<&Path>) -> Result<EpisodeSummary, EpisodeError> {
    run_episode_with(cfg, episode, seed, stratum, dir, &mut ExpertSource(Expert::new(cfg.expert, seed)))
}

/// Runs one episode with `source` choosing the actions.
pub fn run_episode_with(cfg: &DemoConfig, episode: u32, seed: u64, stratum: InitialStratum, dir: Option<&Path>, source: &mut dyn ActionSource) -> Result<EpisodeSummary, EpisodeError> {
    let t_start = Instant::now();
    let mut timing = Timing::default();
    let mut sim = cfg.sim.clone();
    sim.initial_state = stratum;
    let world = World::new(&sim, seed, hitch_sim::SETTLE_S)?;
    let stratum = world.stratum;
    let mut cell = RtdeCell::start(world, sim.q_initial_rad, cfg.motion)?;
    let mut obs = Observer::new(&cfg.perception)?;
    if let Some(d) = dir {
        std::fs::create_dir_all(d)?;
    }
    let mut steps: Vec<StepRecord> = Vec::new();
    let mut stop = None;
    let mut flagged = 0;
    let mut unquantized = 0;
    let mut max_pick_d: Option<f64> = None;
    // Sim time before the first observation: the controller's first cycles, the rope at rest.
    cell.settle(cfg.settle_s)?;
    loop {
        obs.observe(&cell, &sim, seed, &mut timing)?;
        let i = steps.len() as u32;
        let name = format!("step_{i:03}.npz");
        if let Some(d) = dir {
            let t0 = Instant::now();
            obs.write(&d.join(&name), &cell.world)?;
            timing.writing_s += t0.elapsed().as_secs_f64();
        }
        let k = &obs.keypoints;
        let mut rec = StepRecord {
            index: i,
            observation: name,
            keypoint_status: k.status_code().describe(),
            keypoint_detail: k.detail.as_str().to_string(),
            keypoint_count: k.count,
            t_sim_s: cell.world.time_s(),
            done: false,
            action: None,
            decision: None,
            checker: checker_state(&cell.world),
        };
        let next = if source.actions() >= cfg.max_actions {
            stop = Some(format!("{} actions without finishing", cfg.max_actions));
            Next::Done
        } else {
            source.next(cfg, &obs, &crate::cell::view(&cell.world))
        };
        let (run, label, decision) = match next {
            Next::Act { run, label, decision } => (run, label, decision),
            Next::Done => {
                rec.done = true;
                steps.push(rec);
                break;
            }
            Next::Stop(why) => {
                stop = Some(why);
                rec.done = true;
                steps.push(rec);
                break;
            }
        };
        if let Some(label) = &label {
            if label.pick_flagged {
                flagged += 1;
            }
            if !label.quantized {
                unquantized += 1;
            }
            if let Some(d) = label.pick_keypoint_distance_m {
                max_pick_d = Some(max_pick_d.map_or(d, |m: f64| m.max(d)));
            }
        }
        let outcome: ActionOutcome = match cell.run(&run, cfg.settle_s) {
            Ok(o) => o,
            Err(RtdeCellError::Action(why)) => {
                stop = Some(format!("servo: {why}"));
                rec.action = label;
                rec.decision = decision;
                steps.push(rec);
                // The observation after a refused action is the episode's last.
                obs.observe(&cell, &sim, seed, &mut timing)?;
                let i = steps.len() as u32;
                let name = format!("step_{i:03}.npz");
                if let Some(d) = dir {
                    obs.write(&d.join(&name), &cell.world)?;
                }
                steps.push(StepRecord {
                    index: i,
                    observation: name,
                    keypoint_status: obs.keypoints.status_code().describe(),
                    keypoint_detail: obs.keypoints.detail.as_str().to_string(),
                    keypoint_count: obs.keypoints.count,
                    t_sim_s: cell.world.time_s(),
                    done: true,
                    action: None,
                    decision: None,
                    checker: checker_state(&cell.world),
                });
                break;
            }
            Err(e) => return Err(e.into()),
        };
        rec.action = label.map(|l| ActionLabel { held: outcome.held, min_segment_distance_m: outcome.min_segment_distance_m, ..l });
        rec.decision = decision.map(|d| DecisionRecord { held: outcome.held, min_segment_distance_m: outcome.min_segment_distance_m, ..d });
        steps.push(rec);
        if let Err(e) = source.after(&crate::cell::view(&cell.world)) {
            stop = Some(e);
        }
    }
    timing.physics_s = cell.physics_s;
    let min_d = cell.min_segment_distance_m;
    let mut world = cell.finish();
    // The pole as laid out for this seed (jittered): ground truth for analysis.
    let pole = *world.layout();
    let final_diagram = diagram(&crate::cell::view(&world));
    let formed = final_diagram.as_ref().is_some_and(|d| d.valid && d.half_hitch);
    // The wrap sense the pull test loads the turn in: the source's, else the winding's.
    let sense = source.sense().unwrap_or_else(|| final_diagram.as_ref().map_or(1.0, |d| if d.winding_turns < 0.0 { -1.0 } else { 1.0 }));
    let (holds, reasons, pull_slip_m) = if cfg.pull_test && formed {
        let t0 = Instant::now();
        let lay = *world.layout();
        let f = hitch_sim::scripted::PoleFrame { centre: lay.pole_xy_m, radius_m: lay.pole_radius_m, exit_rad: lay.exit_angle_rad, sense };
        let mut ex = hitch_sim::scripted::Executor::new([lay.pole_xy_m[0], lay.pole_xy_m[1]], hitch_sim::scripted::ExecParams::default());
        let rep = hitch_sim::hitch_test::pull_test(&mut world, &mut ex, &f, &cfg.pull)?;
        timing.pull_test_s = t0.elapsed().as_secs_f64();
        (Some(rep.holds), rep.reasons, rep.tail_slip_m)
    } else if cfg.pull_test {
        (Some(false), vec!["not formed".to_string()], None)
    } else {
        (None, vec![], None)
    };
    timing.total_s = t_start.elapsed().as_secs_f64();
    timing.other_s = (timing.total_s - timing.physics_s - timing.render_s - timing.perception_s - timing.pull_test_s - timing.writing_s).max(0.0);
    let summary = EpisodeSummary {
        episode,
        seed,
        stratum: stratum_name(stratum),
        policy: source.name(),
        dir: dir.and_then(|d| d.file_name()).map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
        actions: source.actions(),
        retries: source.retries(),
        formed,
        holds,
        holds_reasons: reasons,
        pull_slip_m,
        stop,
        flagged_picks: flagged,
        unquantized_actions: unquantized,
        max_pick_keypoint_distance_m: max_pick_d,
        min_segment_distance_m: min_d,
        sim_s: world.time_s(),
        timing,
    };
    if let Some(d) = dir {
        let ep = serde_json::json!({
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "summary": &summary,
            "action_space": { "rotation_bins": cfg.action_space.rotation_bins, "place_cell_px": cfg.action_space.cell_px, "place_origin_px": cfg.action_space.origin_px,
                              "place_cells": cfg.action_space.cells, "place_height_m": cfg.action_space.place_height_m, "pick_depth_m": cfg.action_space.pick_depth_m, "table_z_m": cfg.perception.table_z_m },
            "image": { "width_px": IMAGE_WIDTH_PX, "height_px": IMAGE_HEIGHT_PX, "depth_unit_m": obs.frame.depth_unit_m,
                       "intrinsics": { "fx_px": obs.frame.intrinsics.fx_px, "fy_px": obs.frame.intrinsics.fy_px, "cx_px": obs.frame.intrinsics.cx_px, "cy_px": obs.frame.intrinsics.cy_px } },
            "scenario": { "rope_diameter_m": sim.rope_diameter_m, "rope_length_m": sim.rope_length_m, "rope_segments": sim.rope_segments, "material": format!("{:?}", sim.rope_material).to_lowercase(), "background": format!("{:?}", sim.background).to_lowercase(),
                          "rope_contact": format!("{:?}", sim.rope_contact).to_lowercase(), "hole_height_m": sim.hole_height_m, "rope_friction": sim.rope_friction, "rope_rest": format!("{:?}", sim.rope_rest).to_lowercase(),
                          "pole": { "xy_m": pole.pole_xy_m, "radius_m": pole.pole_radius_m, "exit_rad": pole.exit_angle_rad, "wrap_sense": source.sense() } },
            "steps": steps,
        });
        let tmp = d.join("episode.json.tmp");
        std::fs::write(&tmp, serde_json::to_string_pretty(&ep).map_err(|e| EpisodeError::Write(e.to_string()))?)?;
        std::fs::rename(&tmp, d.join("episode.json"))?;
    }
    Ok(summary)
}

/// The expert's action as the policy would output it (and its labels); the action the arm
/// runs. Unquantizable (no keypoints, a place outside the grid): the expert's own action.
fn quantize(cfg: &DemoConfig, obs: &Observer, a: &ExpertAction) -> (ActionLabel, ExpertAction) {
    let k = &obs.keypoints;
    let n = if k.status_code() == KeypointStatus::Valid { (k.count as usize).min(shared_types::KEYPOINT_CAPACITY) } else { 0 };
    let cam = Camera { intrinsics: &obs.frame.intrinsics, base_from_camera: &obs.frame.base_from_camera, table_z_m: cfg.perception.table_z_m };
    let nearest = hitch_policy::action_space::nearest(&k.positions_base_m[..n], a.pick_m);
    let q = cfg.action_space.quantize(&cam, &k.positions_base_m[..n], &k.grasp_yaw_rad[..n], a.pick_m, a.theta_rad, a.place_m);
    let mut label = ActionLabel {
        phase: a.phase.name(),
        quantized: q.is_ok(),
        quantize_error: q.as_ref().err().map(|e| e.to_string()),
        pick_index: nearest.map(|n| n.0 as u32),
        pick_keypoint_distance_m: nearest.map(|n| n.1),
        pick_flagged: nearest.is_none_or(|n| n.1 > cfg.pick_label_max_m),
        pick_m: a.pick_m,
        expert_pick_m: a.pick_m,
        pick_arc_m: a.pick_arc_m,
        grasp_yaw_rad: a.grasp_yaw_rad,
        theta_rad: a.theta_rad,
        expert_theta_rad: a.theta_rad,
        rotation_bin: cfg.action_space.bin_of_theta(a.theta_rad),
        place_m: a.place_m,
        expert_place_m: a.place_m,
        place_pixel_uv: project(&obs.frame, a.place_m),
        expert_place_pixel_uv: project(&obs.frame, a.place_m),
        place_cell: None,
        held: false,
        min_segment_distance_m: f64::NAN,
    };
    let Ok(q) = q else { return (label, *a) };
    label.pick_m = q.pick_m;
    label.grasp_yaw_rad = q.grasp_yaw_rad;
    label.theta_rad = q.theta_rad;
    label.rotation_bin = q.rotation_bin;
    label.place_m = q.place_m;
    label.place_pixel_uv = Some(q.place_uv);
    label.place_cell = Some([q.place_cell.row, q.place_cell.col]);
    (label, ExpertAction { pick_m: q.pick_m, grasp_yaw_rad: q.grasp_yaw_rad, theta_rad: q.theta_rad, place_m: q.place_m, ..*a })
}

/// The stratum of the episode with `seed`: odd seeds uncrossed, even seeds crossed (stratified,
/// and an episode is reproduced from its seed alone), unless the config fixes one.
pub fn stratum_of(cfg: &SimConfig, seed: u64) -> InitialStratum {
    match cfg.initial_state {
        InitialStratum::Random => {
            if seed % 2 == 1 {
                InitialStratum::Uncrossed
            } else {
                InitialStratum::Crossed
            }
        }
        s => s,
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Manifest {
    pub format: &'static str,
    pub version: u32,
    pub seed: u64,
    pub episodes: Vec<EpisodeSummary>,
    /// Episodes that ended in an error (not a failed tie: the cell itself failed).
    pub errors: Vec<(u32, String)>,
}

/// Generates `n` expert episodes (seeds `seed`, `seed + 1`, …) into `out` on `workers` threads;
/// `progress(done, n, formed)` after each. The result does not depend on `workers`.
pub fn generate(cfg: &DemoConfig, n: u32, seed: u64, out: &Path, workers: usize, progress: &(dyn Fn(u32, u32, u32) + Sync)) -> Result<Manifest, EpisodeError> {
    let expert = |s: u64| -> Result<Box<dyn ActionSource>, String> { Ok(Box::new(ExpertSource(Expert::new(cfg.expert, s)))) };
    generate_with(cfg, n, seed, out, workers, &expert, progress)
}

/// [`generate`] with the actions of episode seed `s` chosen by `source(s)`.
pub fn generate_with(
    cfg: &DemoConfig,
    n: u32,
    seed: u64,
    out: &Path,
    workers: usize,
    source: &(dyn Fn(u64) -> Result<Box<dyn ActionSource>, String> + Sync),
    progress: &(dyn Fn(u32, u32, u32) + Sync),
) -> Result<Manifest, EpisodeError> {
    std::fs::create_dir_all(out)?;
    let next = std::sync::atomic::AtomicU32::new(0);
    let done = std::sync::atomic::AtomicU32::new(0);
    let formed = std::sync::atomic::AtomicU32::new(0);
    let results = std::sync::Mutex::new(Vec::new());
    std::thread::scope(|s| {
        for _ in 0..workers.max(1) {
            s.spawn(|| loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                if i >= n {
                    break;
                }
                let dir: PathBuf = out.join(format!("episode_{i:04}"));
                let s_i = seed + i as u64;
                let r = source(s_i).map_err(EpisodeError::Source).and_then(|mut src| run_episode_with(cfg, i, s_i, stratum_of(&cfg.sim, s_i), Some(&dir), src.as_mut()));
                if matches!(&r, Ok(e) if e.formed) {
                    formed.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                }
                let d = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                progress(d, n, formed.load(std::sync::atomic::Ordering::Relaxed));
                results.lock().unwrap_or_else(|p| p.into_inner()).push((i, r.map_err(|e| e.to_string())));
            });
        }
    });
    let mut results = results.into_inner().unwrap_or_else(|p| p.into_inner());
    results.sort_by_key(|r| r.0);
    let mut m = Manifest { format: FORMAT, version: FORMAT_VERSION, seed, episodes: vec![], errors: vec![] };
    for (i, r) in results {
        match r {
            Ok(e) => m.episodes.push(e),
            Err(e) => m.errors.push((i, e)),
        }
    }
    let tmp = out.join("manifest.json.tmp");
    std::fs::write(&tmp, serde_json::to_string_pretty(&m).map_err(|e| EpisodeError::Write(e.to_string()))?)?;
    std::fs::rename(&tmp, out.join("manifest.json"))?;
    Ok(m)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_point_on_the_optical_axis_projects_to_the_principal_point() {
        let mut f: Box<RgbdFrameV2> = unsafe { Box::new_zeroed().assume_init() };
        f.intrinsics = hitch_sim::wrist_camera::intrinsics();
        // Camera 0.6 m above (0.7, 0, 0) looking down: camera z = −base z, x = base x.
        f.base_from_camera.rotation = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]];
        f.base_from_camera.translation_m = [0.7, 0.0, 0.6];
        let uv = project(&f, [0.7, 0.0, 0.0]).unwrap();
        assert!((uv[0] - 319.5).abs() < 1e-9 && (uv[1] - 239.5).abs() < 1e-9, "{uv:?}");
        let uv = project(&f, [0.76, 0.0, 0.0]).unwrap();
        assert!((uv[0] - (319.5 + 605.0 * 0.1)).abs() < 1e-6, "{uv:?}");
        assert!(project(&f, [0.7, 0.0, 1.0]).is_none(), "behind the camera");
    }
}

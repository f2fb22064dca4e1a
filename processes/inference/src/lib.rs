//! Inference process (`hitch-inference`): the learned policy as the action source, speaking
//! Algorithm 1's protocol with the servo (the protocol the expert process speaks):
//!
//! 1. wait until the servo reports the arm settled at the observation pose
//!    (`ExecutionStatusV2::settled`, `t_settled_ns`); a fresh process takes whatever the servo
//!    last handled and continues its seq after it (exactly-once across restarts);
//! 2. give the rope `inference.settle_ms`, then take the first valid keypoint set captured after
//!    that whose RGB frame (matched by frame seq) is still held from shared memory — a frame no
//!    longer there is skipped with a status, never guessed;
//! 3. run the ONNX policy (`hitch_policy`) on the frame's RGB, the 20 keypoints and their pixels;
//!    done → stop; else publish one `ActionV2`: pick = the keypoint (the jaws `pick_depth_m` below
//!    it) with its SVD grasp yaw, θ = the rotation bin's centre, place = where the camera ray
//!    through the place cell's centre meets the plane `place_height_m` above the table;
//! 4. wait for the servo's outcome for that seq; done → 1; rejected/failed → a fresh observation
//!    (three in a row end the episode); no outcome in `action_timeout_ms` → stop.
//!
//! Each decision goes to `<run_dir>/inference/decisions.jsonl` and `step_NNN.png` (written by a
//! helper thread, off the loop); at the end `<run_dir>/outcome.json`. A model that is missing
//! (health `no model`) or unusable (health `fault`, naming the problem: corrupt, wrong inputs,
//! outputs or action space) never yields an executable action: every keypoint set is answered
//! with one `NoModel` / `ModelError` action carrying the reason, which the servo refuses. NaN
//! outputs are a fault for that decision (no action). Stages: `input_age` (keypoints at
//! decision), `infer`, `total` (observation → action published), `output_age`.

use hitch_bus::shutdown_requested;
use hitch_policy::model::{Decision, Inference, ModelError, Observation, PolicyModel, N_KEYPOINTS};
use hitch_policy::{ActionSpace, Camera};
use hitch_runtime::Context;
use rt_config::clock::monotonic_ns;
use serde::Serialize;
use hitch_runtime::recovery::{Recovery, Then};
use shared_types::{services, ActionStatus, ActionV2, ExecOutcome, ExecutionStatusV2, HealthState, KeypointSetV2, KeypointStatus, RgbdFrameV2};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The policy as far as this process could load it.
pub enum PolicyState {
    Ready(Box<PolicyModel>),
    /// No model file.
    NoModel(String),
    /// A model that cannot be used (the error names why).
    Unusable(String),
}

impl PolicyState {
    pub fn load(model_path: &Path, library: &Path, space: &ActionSpace) -> PolicyState {
        match PolicyModel::load(model_path, library, space) {
            Ok(m) => PolicyState::Ready(Box::new(m)),
            Err(e @ ModelError::Missing(_)) => PolicyState::NoModel(e.to_string()),
            Err(e) => PolicyState::Unusable(e.to_string()),
        }
    }

    pub fn health(&self) -> (HealthState, String) {
        match self {
            PolicyState::Ready(m) => (HealthState::Ok, format!("policy {} loaded", m.variant)),
            PolicyState::NoModel(s) => (HealthState::NoModel, s.clone()),
            PolicyState::Unusable(s) => (HealthState::Fault, s.clone()),
        }
    }
}

/// One decision as logged.
#[derive(Debug, Clone, Serialize)]
pub struct DecisionLog {
    pub step: u32,
    pub action_seq: Option<u64>,
    pub frame_seq: u64,
    pub keypoints_seq: u64,
    pub done: bool,
    pub done_prob: f32,
    pub pick_index: Option<u32>,
    pub pick_probs: Vec<f32>,
    pub rotation_bin: Option<u32>,
    pub theta_deg: Option<f64>,
    pub place_uv: Option<[f64; 2]>,
    pub place_m: Option<[f64; 3]>,
    pub pick_m: Option<[f64; 3]>,
    pub place_prob: Option<f32>,
    pub input_age_ms: f64,
    pub infer_ms: f64,
    pub outcome: Option<String>,
    /// What the decision was made on (the visual log's `hitch rerun` reads it with the step's
    /// `obs_NNN_rgb.png` and `obs_NNN_depth.npy`).
    pub observation: ObservationLog,
}

/// The observation of one decision: its frame's camera and the keypoints the model saw.
#[derive(Debug, Clone, Serialize)]
pub struct ObservationLog {
    pub t_capture_ns: u64,
    pub depth_unit_m: f32,
    /// fx, fy, cx, cy (px).
    pub intrinsics_px: [f32; 4],
    /// Rows of the rotation, then the translation (m): camera frame → robot base.
    pub base_from_camera_rotation: [[f64; 3]; 3],
    pub base_from_camera_translation_m: [f64; 3],
    pub keypoints_m: Vec<[f32; 3]>,
    pub keypoint_uv: Vec<[f32; 2]>,
    pub grasp_yaw_rad: Vec<f32>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Outcome {
    pub source: &'static str,
    pub model: String,
    /// The done classifier fired.
    pub done: bool,
    pub actions: u32,
    pub stop: Option<String>,
    pub elapsed_s: f64,
    pub decisions: Vec<DecisionLog>,
}

/// A step's overlay, handed to the writer thread in a buffer that comes back for reuse.
struct StepImage {
    step: u32,
    rgb: Vec<u8>,
    depth: Vec<u16>,
    place_logits: Vec<f32>,
    uv: [[f32; 2]; N_KEYPOINTS],
    pick_probs: [f32; N_KEYPOINTS],
    pick: Option<usize>,
    place_uv: Option<[f64; 2]>,
    line: String,
}

/// The run directory's decision log, written off the loop.
struct Recorder {
    to_writer: crossbeam_channel::Sender<Box<StepImage>>,
    free: crossbeam_channel::Receiver<Box<StepImage>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Recorder {
    fn start(dir: PathBuf, space: ActionSpace) -> std::io::Result<Recorder> {
        std::fs::create_dir_all(&dir)?;
        let (to_writer, from_loop) = crossbeam_channel::bounded::<Box<StepImage>>(2);
        let (give_back, free) = crossbeam_channel::bounded::<Box<StepImage>>(2);
        for _ in 0..2 {
            let _ = give_back.send(Box::new(StepImage {
                step: 0,
                rgb: vec![0; shared_types::IMAGE_PIXELS * 3],
                depth: vec![0; shared_types::IMAGE_PIXELS],
                place_logits: vec![0.0; space.cell_count()],
                uv: [[0.0; 2]; N_KEYPOINTS],
                pick_probs: [0.0; N_KEYPOINTS],
                pick: None,
                place_uv: None,
                line: String::with_capacity(2048),
            }));
        }
        let thread = std::thread::Builder::new().name("inference-log".into()).spawn(move || {
            use std::io::Write;
            let mut log = std::fs::OpenOptions::new().create(true).append(true).open(dir.join("decisions.jsonl")).ok();
            for mut s in from_loop {
                if let Some(f) = log.as_mut() {
                    let _ = writeln!(f, "{}", s.line);
                }
                // The observation as the model saw it, then the overlay drawn on it.
                let (w, h) = (hitch_policy::overlay::W, hitch_policy::overlay::H);
                if let Ok(png) = hitch_policy::overlay::png(&s.rgb, w, h) {
                    let _ = std::fs::write(dir.join(format!("obs_{:03}_rgb.png", s.step)), png);
                }
                let _ = hitch_npy::write::<u16>(&dir.join(format!("obs_{:03}_depth.npy", s.step)), &[h, w], &s.depth);
                hitch_policy::overlay::draw(&mut s.rgb, &space, &s.place_logits, &s.uv, &s.pick_probs, s.pick, s.place_uv);
                if let Ok(png) = hitch_policy::overlay::png(&s.rgb, hitch_policy::overlay::W, hitch_policy::overlay::H) {
                    let _ = std::fs::write(dir.join(format!("step_{:03}.png", s.step)), png);
                }
                let _ = give_back.send(s);
            }
        })?;
        Ok(Recorder { to_writer, free, thread: Some(thread) })
    }

    /// Hands the step to the writer when a buffer is free (a log behind by two steps drops this
    /// step's image rather than wait).
    fn record(&self, fill: impl FnOnce(&mut StepImage)) {
        if let Ok(mut b) = self.free.try_recv() {
            fill(&mut b);
            let _ = self.to_writer.try_send(b);
        }
    }

    fn finish(mut self) {
        drop(self.to_writer);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The last two RGB-D frames, held from shared memory so the frame a keypoint set came from
/// can be fed to the model without a copy.
struct Frames {
    held: [Option<hitch_bus::Received<RgbdFrameV2>>; 2],
}

impl Frames {
    fn drain(&mut self, sub: &hitch_bus::Subscriber<RgbdFrameV2>) -> Result<(), hitch_bus::ReceiveError> {
        loop {
            // Room for the next one: release the older of two (the subscriber lends two at most).
            if self.held.iter().all(|h| h.is_some()) {
                let older = if self.held[0].as_ref().map(|s| s.header.seq) < self.held[1].as_ref().map(|s| s.header.seq) { 0 } else { 1 };
                self.held[older] = None;
            }
            let Some(s) = sub.receive()? else { return Ok(()) };
            let slot = if self.held[0].is_none() { 0 } else { 1 };
            self.held[slot] = Some(s);
        }
    }

    fn find(&self, seq: u64) -> Option<&RgbdFrameV2> {
        self.held.iter().flatten().map(|s| &**s).find(|f| f.header.seq == seq)
    }
}

enum State {
    /// Waiting for the servo to be settled (with `after_seq` completed, when known).
    WaitSettled { after_seq: Option<u64> },
    /// Settled: the first valid observation captured after `not_before_ns`.
    Observe { not_before_ns: u64 },
    /// Action `seq` published at `t_ns`, to the servo of incarnation `servo`.
    Executing { seq: u64, t_ns: u64, servo: u64 },
    /// A recovery (back to the observation pose) asked of the servo.
    Recovering(Recovery),
}

pub fn run(ctx: &mut Context) -> anyhow::Result<()> {
    let cfg = ctx.config.inference.clone();
    let space = ActionSpace::from_config(&ctx.config.policy);
    let table_z_m = ctx.config.perception.table_z_m;
    let keypoints = ctx.bus.subscriber::<KeypointSetV2>(services::KEYPOINTS)?;
    let frames_sub = ctx.bus.subscriber::<RgbdFrameV2>(services::CAMERA_RGBD)?;
    let status = ctx.bus.subscriber::<ExecutionStatusV2>(services::EXEC_STATUS)?;
    let mut actions = ctx.bus.publisher::<ActionV2>(services::ACTION)?;
    let mut heartbeat = ctx.heartbeat()?;
    let mut flush = ctx.flush_schedule();
    let st_in = ctx.hist.stage("input_age")?;
    let st_infer = ctx.hist.stage("infer")?;
    let st_total = ctx.hist.stage("total")?;
    let st_out = ctx.hist.stage("output_age")?;
    let mut deadline = hitch_telemetry::Deadline::new(&mut ctx.hist, "infer", (cfg.budget_ms * 1e6) as u64)?;
    let mut policy = PolicyState::load(&cfg.model_path, &cfg.onnxruntime_library, &space);
    let (h, detail) = policy.health();
    heartbeat.set(h, &detail);
    if h != HealthState::Ok {
        eprintln!("hitch-inference: {detail}: no action will be sent");
    }
    let recorder = match &ctx.run_dir {
        Some(d) => Some(Recorder::start(d.join("inference"), space)?),
        None => None,
    };
    let mut out = Inference::new(&space);
    let mut frames = Frames { held: [None, None] };
    let mut kp: Box<KeypointSetV2> = Box::new(unsafe { std::mem::zeroed() });
    let mut es: Option<ExecutionStatusV2> = None;
    let mut state = State::WaitSettled { after_seq: None };
    let mut log: Vec<DecisionLog> = Vec::with_capacity(cfg.max_actions as usize + 1);
    let (mut n_actions, mut failures, mut missing_frames) = (0u32, 0u32, 0u64);
    let mut stop: Option<String> = None;
    // Recoveries the servo turned down in a row (the episode stops at recovery::MAX_REFUSALS).
    let mut recovery_refusals = 0u32;
    let mut done = false;
    let settle_ns = cfg.settle_ms * 1_000_000;
    let t_start = monotonic_ns();
    let wait = Duration::from_millis(10);

    let finished = loop {
        if shutdown_requested() {
            break false;
        }
        keypoints.wait(wait)?;
        frames.drain(&frames_sub)?;
        let mut new_kp = false;
        while let Some(k) = keypoints.receive()? {
            heartbeat.inputs_received += 1;
            heartbeat.last_input_seq = k.header.seq;
            *kp = *k;
            new_kp = true;
        }
        while let Some(s) = status.receive()? {
            es = Some(*s);
        }
        let now = monotonic_ns();
        let _ = heartbeat.tick(now);
        if flush.due(now) {
            let _ = ctx.hist.flush();
        }
        let model = match &mut policy {
            PolicyState::Ready(m) => m,
            unusable @ (PolicyState::NoModel(_) | PolicyState::Unusable(_)) => {
                let (status, why) = match unusable {
                    PolicyState::NoModel(w) => (ActionStatus::NoModel, w.as_str()),
                    PolicyState::Unusable(w) => (ActionStatus::ModelError, w.as_str()),
                    PolicyState::Ready(_) => (ActionStatus::ModelError, ""),
                };
                // No usable model: a status for the bus, never an executable action.
                if new_kp {
                    let t_in = monotonic_ns();
                    ctx.hist.record(st_in, t_in.saturating_sub(kp.header.t_capture_ns));
                    let published = actions.publish(|m| {
                        m.header.t_capture_ns = kp.header.t_capture_ns;
                        m.frame_seq = kp.frame_seq;
                        m.keypoints_seq = kp.header.seq;
                        m.status = status as u32;
                        m.detail.set(why);
                    });
                    if published.is_ok() {
                        let t_out = monotonic_ns();
                        ctx.hist.record(st_total, t_out - t_in);
                        ctx.hist.record(st_out, t_out.saturating_sub(kp.header.t_capture_ns));
                        heartbeat.outputs_published += 1;
                    }
                }
                continue;
            }
        };
        match state {
            State::WaitSettled { after_seq } => {
                // The servo holds off the observation pose (an action of ours or of a
                // predecessor was interrupted): ask it to recover first.
                match Recovery::ask_if_holding(&mut actions, es.as_ref(), t_start, monotonic_ns()) {
                    Some(Ok(r)) => {
                        eprintln!("hitch-inference: the servo holds off the observation pose: recovery asked for (action {})", r.seq);
                            heartbeat.set(HealthState::Ok, "recovering");
                        state = State::Recovering(r);
                        continue;
                    }
                    Some(Err(e)) => {
                        stop = Some(format!("cannot publish the recovery: {e}"));
                        break true;
                    }
                    None => {}
                }
                // A fresh process (or a fresh observation after a failure): a settled status
                // published after this process started, never a predecessor's stale one.
                let ours = |s: &ExecutionStatusV2| after_seq.map_or(s.header.t_publish_ns > t_start, |a| s.last_completed_action_seq == a);
                let Some(s) = es.filter(|s| s.settled == 1 && s.t_settled_ns != 0 && ours(s)) else { continue };
                // Our seq continues after whatever the servo handled last (a restarted process,
                // or another source earlier in the same servo's life): never a repeat.
                actions.resume_after(s.action_seq.max(s.last_completed_action_seq));
                state = State::Observe { not_before_ns: s.t_settled_ns + settle_ns };
                heartbeat.set(HealthState::Ok, "observing");
            }
            State::Observe { not_before_ns } => {
                if !new_kp || kp.header.t_capture_ns <= not_before_ns {
                    continue;
                }
                if kp.status_code() != KeypointStatus::Valid || kp.count as usize != N_KEYPOINTS {
                    heartbeat.set(HealthState::Degraded, "observation without 20 valid keypoints: waiting for the next");
                    continue;
                }
                let t0 = monotonic_ns();
                let input_age = t0.saturating_sub(kp.header.t_capture_ns);
                let max_age = cfg.max_observation_age_ms * 1_000_000;
                if input_age > max_age {
                    heartbeat.set(HealthState::Degraded, "observation older than max_observation_age_ms: waiting for the next");
                    continue;
                }
                let Some(frame) = frames.find(kp.frame_seq) else {
                    missing_frames += 1;
                    heartbeat.errors += 1;
                    heartbeat.set(HealthState::Degraded, "the keypoints' frame is no longer in shared memory: waiting for the next");
                    continue;
                };
                ctx.hist.record(st_in, input_age);
                let n = N_KEYPOINTS;
                let obs = Observation {
                    rgb: &frame.rgb[..],
                    keypoints_m: &kp.positions_base_m[..n],
                    keypoint_uv: &kp.pixel_uv[..n],
                    grasp_yaw_rad: &kp.grasp_yaw_rad[..n],
                    camera: Camera { intrinsics: &kp.intrinsics, base_from_camera: &kp.base_from_camera, table_z_m },
                };
                let decision = model.decide(&obs, &mut out);
                let t_inf = monotonic_ns();
                ctx.hist.record(st_infer, t_inf - t0);
                if deadline.check(&mut ctx.hist, t_inf - t0) {
                    heartbeat.deadline_misses = deadline.misses;
                }
                let step = log.len() as u32;
                let mut entry = DecisionLog {
                    step,
                    action_seq: None,
                    frame_seq: kp.frame_seq,
                    keypoints_seq: kp.header.seq,
                    done: false,
                    done_prob: out.done_prob(),
                    pick_index: None,
                    pick_probs: out.pick_probs().to_vec(),
                    rotation_bin: None,
                    theta_deg: None,
                    place_uv: None,
                    place_m: None,
                    pick_m: None,
                    place_prob: None,
                    input_age_ms: input_age as f64 * 1e-6,
                    infer_ms: (t_inf - t0) as f64 * 1e-6,
                    outcome: None,
                    observation: ObservationLog {
                        t_capture_ns: kp.header.t_capture_ns,
                        depth_unit_m: frame.depth_unit_m,
                        intrinsics_px: [kp.intrinsics.fx_px, kp.intrinsics.fy_px, kp.intrinsics.cx_px, kp.intrinsics.cy_px],
                        base_from_camera_rotation: kp.base_from_camera.rotation,
                        base_from_camera_translation_m: kp.base_from_camera.translation_m,
                        keypoints_m: kp.positions_base_m[..n].to_vec(),
                        keypoint_uv: kp.pixel_uv[..n].to_vec(),
                        grasp_yaw_rad: kp.grasp_yaw_rad[..n].to_vec(),
                    },
                };
                let record = |entry: &DecisionLog, pick: Option<usize>, place: Option<[f64; 2]>| {
                    if let Some(r) = &recorder {
                        r.record(|b| {
                            b.step = step;
                            b.rgb.copy_from_slice(&frame.rgb[..]);
                            b.depth.copy_from_slice(&frame.depth[..]);
                            b.place_logits.copy_from_slice(&out.place_logits);
                            b.uv.copy_from_slice(&kp.pixel_uv[..N_KEYPOINTS]);
                            b.pick_probs = out.pick_probs();
                            b.pick = pick;
                            b.place_uv = place;
                            b.line.clear();
                            b.line.push_str(&serde_json::to_string(entry).unwrap_or_default());
                        });
                    }
                };
                match decision {
                    Ok(Decision::Done { .. }) => {
                        entry.done = true;
                        record(&entry, None, None);
                        log.push(entry);
                        done = true;
                        break true;
                    }
                    Ok(Decision::Act { action: a, place_prob, .. }) => {
                        if n_actions >= cfg.max_actions {
                            stop = Some(format!("{} actions without the done classifier firing", cfg.max_actions));
                            break true;
                        }
                        let published = actions.publish(|m| {
                            m.header.t_capture_ns = kp.header.t_capture_ns;
                            m.frame_seq = kp.frame_seq;
                            m.keypoints_seq = kp.header.seq;
                            m.status = ActionStatus::Valid as u32;
                            m.pick_index = a.pick_index;
                            m.pick_position_base_m = a.pick_m.map(|v| v as f32);
                            m.grasp_yaw_rad = a.grasp_yaw_rad as f32;
                            m.rotation_theta_rad = a.theta_rad as f32;
                            m.place_pixel_uv = [a.place_uv[0] as f32, a.place_uv[1] as f32];
                            m.place_position_base_m = a.place_m.map(|v| v as f32);
                            m.done_probability = out.done_prob();
                            m.pick_confidence = out.pick_probs()[a.pick_index as usize];
                            m.place_confidence = place_prob;
                            m.detail.set("policy");
                        });
                        let seq = match published {
                            Ok(s) => s,
                            Err(e) => {
                                stop = Some(format!("cannot publish the action: {e}"));
                                break true;
                            }
                        };
                        let t_pub = monotonic_ns();
                        ctx.hist.record(st_total, t_pub - t0);
                        ctx.hist.record(st_out, t_pub.saturating_sub(kp.header.t_capture_ns));
                        heartbeat.outputs_published += 1;
                        n_actions += 1;
                        entry.action_seq = Some(seq);
                        entry.pick_index = Some(a.pick_index);
                        entry.rotation_bin = Some(a.rotation_bin);
                        entry.theta_deg = Some(a.theta_rad.to_degrees());
                        entry.place_uv = Some(a.place_uv);
                        entry.place_m = Some(a.place_m);
                        entry.pick_m = Some(a.pick_m);
                        entry.place_prob = Some(place_prob);
                        record(&entry, Some(a.pick_index as usize), Some(a.place_uv));
                        log.push(entry);
                        heartbeat.set(HealthState::Ok, "executing");
                        state = State::Executing { seq, t_ns: t_pub, servo: es.map_or(0, |s| s.header.incarnation) };
                    }
                    Err(e) => {
                        // A decision that cannot be made (NaN outputs, an action outside the
                        // space) never moves the arm; the next observation may do better.
                        heartbeat.errors += 1;
                        heartbeat.set(HealthState::Fault, &e.to_string());
                        failures += 1;
                        if failures >= 3 {
                            stop = Some(format!("policy: {e}"));
                            break true;
                        }
                    }
                }
            }
            State::Recovering(r) => match r.poll(es.as_ref(), now, cfg.action_timeout_ms * 1_000_000, &mut recovery_refusals).then("inference") {
                Then::Pending => {}
                Then::WaitSettled(after_seq) => state = State::WaitSettled { after_seq },
                Then::Stop(why) => {
                    stop = Some(why);
                    break true;
                }
            },
            State::Executing { seq, t_ns, servo } => {
                if es.is_some_and(|s| s.header.incarnation != servo) {
                    // The servo restarted: the action is lost (the new servo never runs it);
                    // a fresh observation once it is settled (or a recovery first).
                    if let Some(l) = log.last_mut() {
                        l.outcome = Some("servo restarted".into());
                    }
                    eprintln!("hitch-inference: the servo restarted during action {seq}: observing afresh");
                    state = State::WaitSettled { after_seq: None };
                    continue;
                }
                let s = es.filter(|s| s.action_seq == seq);
                let outcome = s.map(|s| ExecOutcome::from_u32(s.outcome));
                match outcome {
                    Some(ExecOutcome::Done) => {
                        if let Some(l) = log.last_mut() {
                            l.outcome = Some("done".into());
                        }
                        failures = 0;
                        state = State::WaitSettled { after_seq: Some(seq) };
                    }
                    Some(o @ (ExecOutcome::Rejected | ExecOutcome::Failed)) => {
                        let why = format!("servo: action {seq} {o:?} ({})", s.map(|s| s.detail.as_str().to_string()).unwrap_or_default());
                        if let Some(l) = log.last_mut() {
                            l.outcome = Some(why.clone());
                        }
                        failures += 1;
                        if failures >= 3 {
                            stop = Some(why);
                            break true;
                        }
                        // A fresh observation once the servo is settled again.
                        state = State::WaitSettled { after_seq: None };
                    }
                    _ if now - t_ns > cfg.action_timeout_ms * 1_000_000 => {
                        stop = Some(format!("servo: no outcome for action {seq} within {} ms", cfg.action_timeout_ms));
                        break true;
                    }
                    _ => {}
                }
            }
        }
    };
    drop(frames);
    if let Some(r) = recorder {
        r.finish();
    }
    if finished {
        let model = match &policy {
            PolicyState::Ready(m) => m.path.display().to_string(),
            _ => String::new(),
        };
        let o = Outcome { source: "model", model, done, actions: n_actions, stop, elapsed_s: (monotonic_ns() - t_start) as f64 * 1e-9, decisions: log };
        println!("hitch-inference: outcome done {} after {} actions{} ({missing_frames} observations skipped: frame gone)", o.done, o.actions, o.stop.as_ref().map(|s| format!(", stopped: {s}")).unwrap_or_default());
        if let Some(dir) = &ctx.run_dir {
            std::fs::write(dir.join("outcome.json"), serde_json::to_string_pretty(&o)?)?;
        }
        heartbeat.set(HealthState::Stopping, if o.done { "done" } else { "stopped" });
    } else {
        heartbeat.set(HealthState::Stopping, "termination requested");
    }
    let _ = heartbeat.send_now();
    ctx.hist.flush()?;
    Ok(())
}

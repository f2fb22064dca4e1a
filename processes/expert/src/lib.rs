//! The expert process (`hitch-expert`): on the simulated cell, the scripted ground-truth expert
//! (`hitch_demos::expert`) is the action source in place of the policy, speaking Algorithm 1's
//! protocol with the servo exactly as inference will:
//!
//! 1. wait until the servo reports the arm settled at the observation pose
//!    (`ExecutionStatusV2::settled`, `t_settled_ns`, `last_completed_action_seq` = our last; a
//!    process that has sent nothing yet takes the first settled status published after it
//!    started — after a stop the servo reports settled only once it has released the rope and
//!    is back at the observation pose — and, when the servo handled actions before it (it is a
//!    restarted expert), takes over the tie from the rope as it lies, `Expert::resume`);
//! 2. let the rope settle `expert.settle_ms`, then take the first keypoint set and ground truth
//!    captured after that;
//! 3. check the last phase took (retry or give up), plan the next action from ground truth,
//!    quantize it to the policy's action space in that observation (`hitch_policy`: pick the
//!    nearest keypoint, θ its bin's centre, place its cell's centre on the table — exactly as
//!    the demonstration recorder does) and publish one `ActionV2` (seq after the servo's last
//!    handled, time of validity = the keypoint set's);
//! 4. wait for the servo's outcome for that seq; done → 1, rejected/failed/timeout → stop.
//!
//! When the expert is done (or gives up) it checks the hitch on ground truth, writes
//! `<run_dir>/outcome.json`, prints it, and exits 0 (`hitch up --until-exit expert` then stops
//! the set). Stages: `input_age` (keypoints at decision), `plan`, `action` (publish → done).

use hitch_bus::shutdown_requested;
use hitch_demos::expert::{diagram, Expert, ExpertParams, RopeView};
use hitch_runtime::Context;
use rt_config::clock::monotonic_ns;
use serde::Serialize;
use hitch_runtime::recovery::{Recovery, Then};
use shared_types::{services, ActionStatus, ActionV2, ExecOutcome, ExecutionStatusV2, HealthState, KeypointSetV2, KeypointStatus, SimGroundTruthV2};
use std::time::Duration;

#[derive(Debug, Clone, Serialize)]
pub struct ActionRecord {
    pub seq: u64,
    pub phase: &'static str,
    pub keypoints_seq: u64,
    pub pick_index: Option<u32>,
    pub pick_keypoint_distance_m: Option<f64>,
    pub theta_deg: f64,
    /// Why the action ran as the expert planned it, not in the policy's action space.
    pub unquantized: Option<String>,
    pub outcome: String,
    pub duration_s: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Outcome {
    pub formed: bool,
    pub valid: bool,
    pub winding_turns: Option<f64>,
    pub tail_m: Option<f64>,
    pub actions: u32,
    pub retries: u32,
    pub stop: Option<String>,
    pub seed: u64,
    pub elapsed_s: f64,
    pub action_log: Vec<ActionRecord>,
}

enum State {
    /// Waiting for the servo to be settled with our last action completed (`None`: this
    /// process has sent nothing yet; any settled status published after it started counts).
    WaitSettled { after_seq: Option<u64> },
    /// Settled at `t_ns`; waiting for an observation captured after `t_ns + settle`.
    Observe { not_before_ns: u64, after_action: bool },
    /// Action `seq` published at `t_ns`, to the servo of incarnation `servo`.
    Executing { seq: u64, t_ns: u64, servo: u64 },
    /// A recovery (back to the observation pose) asked of the servo.
    Recovering(Recovery),
}

/// Pixel of a base-frame point in the keypoint set's camera.
fn pixel(kp: &KeypointSetV2, p: [f64; 3]) -> Option<[f64; 2]> {
    use hitch_perception::segment::{project, to_camera};
    project(&kp.intrinsics, to_camera(&kp.base_from_camera, p))
}

pub fn run(ctx: &mut Context) -> anyhow::Result<()> {
    let cfg = ctx.config.expert.clone();
    // The tie follows the cell's rope–rope contact (`ExpertParams::for_sim`).
    let params = ExpertParams::for_sim(&ctx.config.sim);
    let space = hitch_policy::ActionSpace::from_config(&ctx.config.policy);
    let table_z_m = ctx.config.perception.table_z_m;
    let keypoints = ctx.bus.subscriber::<KeypointSetV2>(services::KEYPOINTS)?;
    let truth = ctx.bus.subscriber::<SimGroundTruthV2>(services::SIM_GROUND_TRUTH)?;
    let status = ctx.bus.subscriber::<ExecutionStatusV2>(services::EXEC_STATUS)?;
    let mut actions = ctx.bus.publisher::<ActionV2>(services::ACTION)?;
    let mut heartbeat = ctx.heartbeat()?;
    let mut flush = ctx.flush_schedule();
    let st_in = ctx.hist.stage("input_age")?;
    let st_plan = ctx.hist.stage("plan")?;
    let st_action = ctx.hist.stage("action")?;
    heartbeat.set(HealthState::Starting, "waiting for the servo to settle");
    let settle_ns = cfg.settle_ms * 1_000_000;
    let timeout_ns = cfg.action_timeout_ms * 1_000_000;
    let t_start = monotonic_ns();
    // The last of each input (ground truth is ~3 KB, keypoint sets ~1.5 KB).
    let mut gt: Box<SimGroundTruthV2> = Box::new(unsafe { std::mem::zeroed() });
    let mut kp: Box<KeypointSetV2> = Box::new(unsafe { std::mem::zeroed() });
    let mut es: Option<ExecutionStatusV2> = None;
    let mut expert: Option<Expert> = None;
    let mut state = State::WaitSettled { after_seq: None };
    // Set when the servo had handled actions before this process's first: a predecessor's (a
    // restart) — the expert then takes over the rope as it lies (`Expert::resume`).
    let mut resumed = false;
    let mut log: Vec<ActionRecord> = Vec::new();
    let mut stop: Option<String> = None;
    // Recoveries the servo turned down in a row (the episode stops at recovery::MAX_REFUSALS).
    let mut recovery_refusals = 0u32;

    let finished = loop {
        if shutdown_requested() {
            break false;
        }
        keypoints.wait(Duration::from_millis(10))?;
        while let Some(k) = keypoints.receive()? {
            heartbeat.inputs_received += 1;
            heartbeat.last_input_seq = k.header.seq;
            *kp = *k;
        }
        while let Some(g) = truth.receive()? {
            *gt = *g;
        }
        while let Some(s) = status.receive()? {
            es = Some(*s);
        }
        let now = monotonic_ns();
        let _ = heartbeat.tick(now);
        if flush.due(now) {
            let _ = ctx.hist.flush();
        }
        match state {
            State::WaitSettled { after_seq } => {
                // The servo holds off the observation pose (an action of ours or of a
                // predecessor was interrupted): ask it to recover first.
                match Recovery::ask_if_holding(&mut actions, es.as_ref(), t_start, monotonic_ns()) {
                    Some(Ok(r)) => {
                        eprintln!("hitch-expert: the servo holds off the observation pose: recovery asked for (action {})", r.seq);
                        state = State::Recovering(r);
                        continue;
                    }
                    Some(Err(e)) => {
                        stop = Some(format!("cannot publish the recovery: {e}"));
                        break true;
                    }
                    None => {}
                }
                let ours = |s: &ExecutionStatusV2| match after_seq {
                    Some(seq) => s.last_completed_action_seq == seq,
                    None => s.header.t_publish_ns > t_start,
                };
                if let Some(s) = es.filter(|s| s.settled == 1 && s.t_settled_ns != 0 && ours(s)) {
                    // Our seq continues after whatever the servo handled last (a restarted
                    // expert, or inference earlier in the same servo's life).
                    actions.resume_after(s.action_seq.max(s.last_completed_action_seq));
                    if after_seq.is_none() && (s.action_seq != 0 || s.last_completed_action_seq != 0) {
                        resumed = true;
                        eprintln!("hitch-expert: the servo handled actions up to {} before this process: taking over the rope as it lies", s.action_seq.max(s.last_completed_action_seq));
                    }
                    state = State::Observe { not_before_ns: s.t_settled_ns + settle_ns, after_action: after_seq.is_some() };
                    heartbeat.set(HealthState::Ok, "observing");
                }
            }
            State::Observe { not_before_ns, after_action } => {
                let fresh = kp.header.t_capture_ns > not_before_ns && gt.header.t_capture_ns > not_before_ns && kp.header.seq != 0;
                if !fresh {
                    continue;
                }
                let t0 = monotonic_ns();
                ctx.hist.record(st_in, t0.saturating_sub(kp.header.t_capture_ns));
                let Some(view) = RopeView::from_ground_truth(&gt) else {
                    stop = Some("ground truth without a usable centreline".into());
                    break true;
                };
                let ex = expert.get_or_insert_with(|| if resumed { Expert::resume(params, gt.seed, &view) } else { Expert::new(params, gt.seed) });
                if after_action {
                    if let Err(e) = ex.observe(&view) {
                        stop = Some(format!("{e:?}"));
                        break true;
                    }
                }
                if ex.actions >= cfg.max_actions {
                    stop = Some(format!("{} actions without finishing", cfg.max_actions));
                    break true;
                }
                let kps: Vec<[f64; 3]> = if kp.status_code() == KeypointStatus::Valid {
                    kp.positions_base_m[..(kp.count as usize).min(shared_types::KEYPOINT_CAPACITY)].iter().map(|p| [p[0] as f64, p[1] as f64, p[2] as f64]).collect()
                } else {
                    Vec::new()
                };
                let a = match ex.next_action_with(&view, Some(&kps)) {
                    Ok(Some(a)) => a,
                    Ok(None) => break true,
                    Err(e) => {
                        stop = Some(format!("{e:?}"));
                        break true;
                    }
                };
                let n = if kp.status_code() == KeypointStatus::Valid { (kp.count as usize).min(shared_types::KEYPOINT_CAPACITY) } else { 0 };
                let near = hitch_policy::action_space::nearest(&kp.positions_base_m[..n], a.pick_m);
                let cam = hitch_policy::Camera { intrinsics: &kp.intrinsics, base_from_camera: &kp.base_from_camera, table_z_m };
                let q = space.quantize(&cam, &kp.positions_base_m[..n], &kp.grasp_yaw_rad[..n], a.pick_m, a.theta_rad, a.place_m);
                // What the arm runs: the policy's action for it, or (unquantizable) the expert's.
                let (pick_m, grasp_yaw_rad, theta_rad, place_m, uv) = match &q {
                    Ok(q) => (q.pick_m, q.grasp_yaw_rad, q.theta_rad, q.place_m, Some(q.place_uv)),
                    Err(_) => (a.pick_m, a.grasp_yaw_rad, a.theta_rad, a.place_m, pixel(&kp, a.place_m)),
                };
                let published = actions.publish(|m| {
                    m.header.t_capture_ns = kp.header.t_capture_ns;
                    m.frame_seq = kp.frame_seq;
                    m.keypoints_seq = kp.header.seq;
                    m.status = ActionStatus::Valid as u32;
                    m.pick_index = near.map_or(u32::MAX, |n| n.0 as u32);
                    m.pick_position_base_m = pick_m.map(|v| v as f32);
                    m.grasp_yaw_rad = grasp_yaw_rad as f32;
                    m.rotation_theta_rad = theta_rad as f32;
                    m.place_pixel_uv = uv.map_or([f32::NAN; 2], |p| [p[0] as f32, p[1] as f32]);
                    m.place_position_base_m = place_m.map(|v| v as f32);
                    m.pick_confidence = 1.0;
                    m.place_confidence = 1.0;
                    m.detail.set(a.phase.name());
                });
                let published_seq = match published {
                    Ok(s) => s,
                    Err(e) => {
                        stop = Some(format!("cannot publish the action: {e}"));
                        break true;
                    }
                };
                heartbeat.outputs_published += 1;
                ctx.hist.record(st_plan, monotonic_ns() - t0);
                log.push(ActionRecord {
                    seq: published_seq,
                    phase: a.phase.name(),
                    keypoints_seq: kp.header.seq,
                    pick_index: near.map(|n| n.0 as u32),
                    pick_keypoint_distance_m: near.map(|n| n.1),
                    theta_deg: theta_rad.to_degrees(),
                    unquantized: q.err().map(|e| e.to_string()),
                    outcome: "in progress".into(),
                    duration_s: 0.0,
                });
                eprintln!("hitch-expert: action {published_seq} ({}) from keypoint set {}", a.phase.name(), kp.header.seq);
                state = State::Executing { seq: published_seq, t_ns: monotonic_ns(), servo: es.map_or(0, |s| s.header.incarnation) };
            }
            State::Recovering(r) => match r.poll(es.as_ref(), now, timeout_ns, &mut recovery_refusals).then("expert") {
                Then::Pending => {}
                Then::WaitSettled(after_seq) => {
                    if after_seq.is_some() {
                        // The rope as it lies after the interruption: the expert takes it over.
                        expert = None;
                        resumed = true;
                    }
                    state = State::WaitSettled { after_seq };
                }
                Then::Stop(why) => {
                    stop = Some(why);
                    break true;
                }
            },
            State::Executing { seq, t_ns, servo } => {
                if es.is_some_and(|s| s.header.incarnation != servo) {
                    // The servo restarted: the action is lost (the new servo never runs it).
                    // The expert takes the rope over as it lies, once the servo is settled.
                    if let Some(r) = log.last_mut() {
                        r.outcome = "servo restarted".into();
                    }
                    eprintln!("hitch-expert: the servo restarted during action {seq}: taking over afresh");
                    expert = None;
                    resumed = true;
                    state = State::WaitSettled { after_seq: None };
                    continue;
                }
                let s = es.filter(|s| s.action_seq == seq);
                let outcome = s.map(|s| ExecOutcome::from_u32(s.outcome));
                let rec = log.last_mut();
                match outcome {
                    Some(ExecOutcome::Done) => {
                        ctx.hist.record(st_action, now - t_ns);
                        if let Some(r) = rec {
                            r.outcome = "done".into();
                            r.duration_s = (now - t_ns) as f64 * 1e-9;
                        }
                        state = State::WaitSettled { after_seq: Some(seq) };
                    }
                    Some(o @ (ExecOutcome::Rejected | ExecOutcome::Failed)) => {
                        let why = format!("servo: action {seq} {o:?} ({})", s.map(|s| s.detail.as_str().to_string()).unwrap_or_default());
                        if let Some(r) = rec {
                            r.outcome = why.clone();
                        }
                        stop = Some(why);
                        break true;
                    }
                    _ if now - t_ns > timeout_ns => {
                        stop = Some(format!("servo: no outcome for action {seq} within {} ms", cfg.action_timeout_ms));
                        break true;
                    }
                    _ => {}
                }
            }
        }
    };
    if finished {
        // The rope as it lies now (ground truth is 50 Hz).
        std::thread::sleep(Duration::from_millis(100));
        while let Some(g) = truth.receive()? {
            *gt = *g;
        }
        let d = RopeView::from_ground_truth(&gt).and_then(|v| diagram(&v));
        let (actions_n, retries) = expert.as_ref().map_or((0, 0), |e| (e.actions, e.retries));
        let out = Outcome {
            formed: d.as_ref().is_some_and(|d| d.valid && d.half_hitch),
            valid: d.as_ref().is_some_and(|d| d.valid),
            winding_turns: d.as_ref().map(|d| d.winding_turns),
            tail_m: d.as_ref().and_then(|d| d.tail_m),
            actions: actions_n,
            retries,
            stop,
            seed: gt.seed,
            elapsed_s: (monotonic_ns() - t_start) as f64 * 1e-9,
            action_log: log,
        };
        let text = serde_json::to_string_pretty(&out)?;
        println!("hitch-expert: outcome {}", serde_json::to_string(&out)?);
        if let Some(dir) = &ctx.run_dir {
            std::fs::write(dir.join("outcome.json"), &text)?;
        }
        heartbeat.set(HealthState::Stopping, if out.formed { "half hitch formed" } else { "not tied" });
        let _ = heartbeat.send_now();
    } else {
        heartbeat.set(HealthState::Stopping, "termination requested");
        let _ = heartbeat.send_now();
    }
    ctx.hist.flush()?;
    Ok(())
}

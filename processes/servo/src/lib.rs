//! Servo process: the only process that moves the arm.
//!
//! A `rate_hz` (500) absolute-deadline loop. Each cycle it takes the actions that arrived, checks
//! each one (executable status, strictly newer seq, finite numbers, observation not older than
//! `max_observation_age_ms`) and answers on `robohitch/servo/exec_status` with the action's seq,
//! frame seq and capture time. With `robot_host = "none"` there is no controller to drive, so an
//! action that passes every check is still rejected with reason `NoRobot`, and the periodic status
//! says phase `NoRobot`. RTDE, trajectories and the safety behaviour land with the servo issue.
//!
//! Stages: `period_error` (wake-up lateness per cycle), `action_age` (receive − capture of each
//! action), `cycle` (work per cycle). The loop only records; a helper thread writes the files
//! (`hitch_telemetry::RtHistograms`), so no file I/O happens on the 2 ms path.

pub mod motion;
pub mod robot;
pub mod servo_core;
pub mod stall_probe;

use hitch_bus::{shutdown_requested, Publisher};
use hitch_runtime::{Context, Every};
use hitch_telemetry::{RtHistograms, StageHistograms};
use rt_config::clock::monotonic_ns;
use rt_config::timer::{PeriodicTimer, TimerError};
use shared_types::{
    services, ActionV2, ExecOutcome, ExecPhase, ExecReason, ExecutionStatusV2, HealthState,
};

pub use servo_core::validate;
use servo_core::LastAction;

fn publish_status(
    publisher: &mut Publisher<ExecutionStatusV2>,
    phase: ExecPhase,
    last: &LastAction,
) -> Result<u64, hitch_bus::PublishError> {
    publish_status_full(publisher, phase, last, 0, 0)
}

fn publish_status_full(
    publisher: &mut Publisher<ExecutionStatusV2>,
    phase: ExecPhase,
    last: &LastAction,
    last_completed: u64,
    t_settled_ns: u64,
) -> Result<u64, hitch_bus::PublishError> {
    publisher.publish(|s| {
        s.last_completed_action_seq = last_completed;
        s.t_settled_ns = t_settled_ns;
        s.header.t_capture_ns = last.t_capture_ns;
        s.action_seq = last.seq;
        s.frame_seq = last.frame_seq;
        s.phase = phase as u32;
        s.outcome = last.outcome as u32;
        s.reason = last.reason as u32;
        s.settled = u32::from(t_settled_ns != 0);
        s.detail.set(match last.reason {
            ExecReason::NoRobot => "no robot: robot_host = none",
            ExecReason::ActionNotValid => "action not executable",
            ExecReason::StaleSeq => "action seq not newer than the last handled",
            ExecReason::ObservationTooOld => "observation too old",
            ExecReason::NonFinite => "non-finite action",
            ExecReason::OutsideWorkspace => "action outside limits",
            ExecReason::Unreachable => "action not reachable",
            ExecReason::HeartbeatTimeout => "command source heartbeat lost: stopped",
            ExecReason::SourceRestarted => "command source restarted: stopped",
            ExecReason::RtdeLost => "RTDE link lost",
            ExecReason::ProtectiveStop => "protective stop",
            ExecReason::Busy => "busy with another action",
            ExecReason::Shutdown => "shutting down",
            _ => "",
        });
    })
}

pub fn run(ctx: &mut Context) -> anyhow::Result<()> {
    let cfg = ctx.config.servo.clone();
    let actions = ctx.bus.subscriber::<ActionV2>(services::ACTION)?;
    let mut status = ctx.bus.publisher::<ExecutionStatusV2>(services::EXEC_STATUS)?;
    let mut heartbeat = ctx.heartbeat()?;
    let mut flush = ctx.flush_schedule();
    let mut status_every = Every::new(cfg.status_period_ms * 1_000_000);
    let st_period = ctx.hist.stage("period_error")?;
    let st_age = ctx.hist.stage("action_age")?;
    let st_cycle = ctx.hist.stage("cycle")?;
    // Connecting (RTDE negotiation, the control program's upload) runs on a helper thread: its
    // own stage, never in `cycle`.
    let st_connect = ctx.hist.stage("connect")?;
    let st_plan = ctx.hist.stage("plan")?;
    // The loop records; a helper thread writes the files (no file I/O on the 2 ms path).
    let set = std::mem::replace(&mut ctx.hist, StageHistograms::new("servo", None)?);
    let mut hist = RtHistograms::new(set)?;
    let has_robot = cfg.robot_host != "none";
    if has_robot {
        return run_robot(ctx, actions, status, heartbeat, flush, status_every, hist, [st_period, st_age, st_cycle, st_connect, st_plan]);
    }
    heartbeat.set(HealthState::NoRobot, "robot_host = none");
    let max_age_ns = cfg.max_observation_age_ms * 1_000_000;
    let mut timer = PeriodicTimer::new(1_000_000_000 / cfg.rate_hz as u64)?.with_spin_ns(cfg.spin_us * 1_000);
    let mut last = LastAction {
        seq: 0,
        frame_seq: 0,
        t_capture_ns: 0,
        outcome: ExecOutcome::None,
        reason: ExecReason::NoRobot,
    };
    let mut missed_total = 0u64;

    while !shutdown_requested() {
        let tick = match timer.wait() {
            Ok(t) => t,
            Err(TimerError::Interrupted) => continue,
            Err(e) => return Err(e.into()),
        };
        hist.record(st_period, tick.late_ns);
        missed_total += tick.missed;

        while let Some(a) = actions.receive()? {
            let now = monotonic_ns();
            hist.record(st_age, now.saturating_sub(a.header.t_capture_ns));
            heartbeat.inputs_received += 1;
            heartbeat.last_input_seq = a.header.seq;
            let reason = match validate(&a, last.seq, now, max_age_ns) {
                Err(r) => r,
                Ok(()) => ExecReason::NoRobot,
            };
            // Every action is accounted for exactly once, even a rejected one.
            last = LastAction {
                seq: last.seq.max(a.header.seq),
                frame_seq: a.frame_seq,
                t_capture_ns: a.header.t_capture_ns,
                outcome: ExecOutcome::Rejected,
                reason,
            };
            let answered = LastAction { seq: a.header.seq, ..last };
            if publish_status(&mut status, ExecPhase::NoRobot, &answered).is_ok() {
                heartbeat.outputs_published += 1;
            } else {
                heartbeat.errors += 1;
            }
        }

        let now = monotonic_ns();
        if status_every.due(now) {
            let _ = publish_status(&mut status, ExecPhase::NoRobot, &last);
        }
        heartbeat.errors = missed_total;
        let _ = heartbeat.tick(now);
        hist.record(st_cycle, monotonic_ns() - tick.woke_ns);
        if flush.due(now) {
            hist.hand_over();
        }
    }
    last.reason = ExecReason::Shutdown;
    let _ = publish_status(&mut status, ExecPhase::Stopping, &last);
    heartbeat.set(HealthState::Stopping, "termination requested");
    let _ = heartbeat.send_now();
    hist.finish()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared_types::ActionStatus;

    fn action(seq: u64) -> ActionV2 {
        // SAFETY: all-zero is a valid ActionV2.
        let mut a: ActionV2 = unsafe { core::mem::zeroed() };
        a.header.seq = seq;
        a.header.t_capture_ns = 1_000;
        a.status = ActionStatus::Valid as u32;
        a.pick_position_base_m = [0.5, 0.0, 0.01];
        a.place_position_base_m = [0.6, 0.1, 0.01];
        a
    }

    const AGE: u64 = 1_000_000;

    #[test]
    fn a_sound_action_passes() {
        assert_eq!(validate(&action(1), 0, 2_000, AGE), Ok(()));
    }

    #[test]
    fn never_executes_invalid_stale_or_old_actions() {
        let mut a = action(1);
        a.status = ActionStatus::NoModel as u32;
        assert_eq!(validate(&a, 0, 2_000, AGE), Err(ExecReason::ActionNotValid));
        let zeroed: ActionV2 = unsafe { core::mem::zeroed() };
        assert_eq!(validate(&zeroed, 0, 2_000, AGE), Err(ExecReason::ActionNotValid));
        assert_eq!(validate(&action(3), 3, 2_000, AGE), Err(ExecReason::StaleSeq));
        assert_eq!(validate(&action(2), 3, 2_000, AGE), Err(ExecReason::StaleSeq));
        assert_eq!(validate(&action(4), 3, 1_000 + AGE + 1, AGE), Err(ExecReason::ObservationTooOld));
        let mut a = action(4);
        a.header.t_capture_ns = 0;
        assert_eq!(validate(&a, 3, 2_000, AGE), Err(ExecReason::ObservationTooOld));
    }

    #[test]
    fn non_finite_or_out_of_range_targets_are_rejected() {
        let mut a = action(1);
        a.place_position_base_m[2] = f32::NAN;
        assert_eq!(validate(&a, 0, 2_000, AGE), Err(ExecReason::NonFinite));
        let mut a = action(1);
        a.grasp_yaw_rad = f32::INFINITY;
        assert_eq!(validate(&a, 0, 2_000, AGE), Err(ExecReason::NonFinite));
        let mut a = action(1);
        a.rotation_theta_rad = 2.0;
        assert_eq!(validate(&a, 0, 2_000, AGE), Err(ExecReason::OutsideWorkspace));
    }
}

/// What a restarted servo needs from its predecessor (`<run_dir>/servo_state.json`): the last
/// seq it handled (no action is ever executed twice), the last it completed, and the observation
/// joints of an action it left unfinished (the arm holds until a recovery).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PersistedState {
    pub last_seq: u64,
    pub last_completed: u64,
    pub interrupted_home_rad: Option<[f64; 6]>,
}

pub const STATE_FILE: &str = "servo_state.json";

/// The predecessor's state in `run_dir`, if it left one that parses.
pub fn read_persisted(run_dir: &std::path::Path) -> Option<PersistedState> {
    let text = std::fs::read_to_string(run_dir.join(STATE_FILE)).ok()?;
    match serde_json::from_str::<PersistedState>(&text) {
        Ok(s) if s.interrupted_home_rad.is_none_or(|h| h.iter().all(|v| v.is_finite())) => Some(s),
        _ => {
            eprintln!("hitch-servo: {} is unreadable: starting without a predecessor's state", run_dir.join(STATE_FILE).display());
            None
        }
    }
}

/// A helper thread that writes the state file (tmp + rename) whenever the loop hands it a new
/// one: the loop's side is a `try_send` of a `Copy` value, no I/O.
fn state_writer(run_dir: Option<std::path::PathBuf>) -> Option<std::sync::mpsc::SyncSender<PersistedState>> {
    let dir = run_dir?;
    let (tx, rx) = std::sync::mpsc::sync_channel::<PersistedState>(8);
    std::thread::Builder::new()
        .name("servo-state".into())
        .spawn(move || {
            while let Ok(mut s) = rx.recv() {
                while let Ok(newer) = rx.try_recv() {
                    s = newer;
                }
                let tmp = dir.join(".servo_state.json.tmp");
                if let Ok(text) = serde_json::to_string(&s) {
                    if std::fs::write(&tmp, text).is_ok() {
                        let _ = std::fs::rename(&tmp, dir.join(STATE_FILE));
                    }
                }
            }
        })
        .ok()?;
    Some(tx)
}

/// The servo on a real (or simulated) UR controller over RTDE: the shell around
/// [`servo_core::ServoCore`] (the link, helper threads for connecting and planning, status,
/// heartbeats, histograms).
#[allow(clippy::too_many_arguments)]
fn run_robot(
    ctx: &mut Context,
    actions: hitch_bus::Subscriber<ActionV2>,
    mut status: Publisher<ExecutionStatusV2>,
    mut heartbeat: hitch_runtime::Heartbeat,
    mut flush: Every,
    mut status_every: Every,
    mut hist: RtHistograms,
    [st_period, st_age, st_cycle, st_connect, st_plan]: [hitch_telemetry::StageId; 5],
) -> anyhow::Result<()> {
    use robot::{Command, RobotLink};
    use servo_core::{Event, Offer, ServoCore};
    use shared_types::{HeartbeatV3, RobotStateV2};
    let cfg = ctx.config.servo.clone();
    let model = ur_kinematics::UrModel::ur10e().with_tool(nalgebra::Isometry3::translation(0.0, 0.0, cfg.tcp_offset_m));
    let params = motion::MotionParams { lift_m: cfg.lift_m, ..motion::MotionParams::default() };
    let hb_sub = ctx.bus.subscriber::<HeartbeatV3>(services::HEARTBEAT)?;
    let mut state_pub = ctx.bus.publisher::<RobotStateV2>(services::ROBOT_STATE)?;
    let stale_ns = cfg.rtde_timeout_ms * 1_000_000;
    let mut timer = PeriodicTimer::new(1_000_000_000 / cfg.rate_hz as u64)?.with_spin_ns(cfg.spin_us * 1_000);
    let dt_s = 1.0 / cfg.rate_hz as f64;
    let mut core = ServoCore::new(
        model,
        servo_core::CoreConfig {
            dt_s,
            max_observation_age_ns: cfg.max_observation_age_ms * 1_000_000,
            heartbeat_timeout_ns: cfg.heartbeat_timeout_ms * 1_000_000,
            stop_decel_rad_s2: STOP_DECEL_RAD_S2,
        },
    );
    // A predecessor's bookkeeping (this servo restarted): its seqs stay handled, and an action
    // it left unfinished leaves the arm holding until a recovery.
    if let Some(p) = ctx.run_dir.as_deref().and_then(read_persisted) {
        eprintln!("hitch-servo: continuing after seq {} (last completed {}){}", p.last_seq, p.last_completed, if p.interrupted_home_rad.is_some() { "; its action was interrupted: holding until a recovery" } else { "" });
        core.resume(p.last_seq, p.last_completed, p.interrupted_home_rad);
    }
    let persist = state_writer(ctx.run_dir.clone());
    let mut persisted = PersistedState { last_seq: core.last().seq, last_completed: core.last_completed(), interrupted_home_rad: core.in_flight_home() };
    let mut link: Option<RobotLink> = None;
    let mut next_connect_ns = 0u64;
    // A connection being made off the loop: (thread, when it started).
    let mut connecting: Option<std::thread::JoinHandle<Result<RobotLink, robot::LinkError>>> = None;
    let mut connect_started_ns = 0u64;
    // The plan being computed off the loop (an accepted action or recovery), and when it began.
    let mut planning: Option<(std::thread::JoinHandle<Result<robot::Execution, robot::LinkError>>, u64)> = None;
    // Cycles over the period, and the gaps a probe thread on the loop's CPU, above the loop's
    // priority, saw: a long cycle inside a gap was the CPU's stall, not the servo's (written at
    // exit). Steps of 250 µs; a wake-up 500 µs late is a gap.
    let long_cycles = stall_probe::CycleLog::default();
    let probe = stall_probe::Probe::start(250_000, 500_000, stall_probe::current_fifo_priority()).ok();
    // The loop's CPUs, for its helper threads (an Arc: handing it over copies no list).
    let loop_cpus: std::sync::Arc<[usize]> = cfg.rt.cpus.clone().into();
    let robot_host: std::sync::Arc<str> = cfg.robot_host.as_str().into();
    let model_shared = std::sync::Arc::new(model);
    let mut missed_total = 0u64;
    let mut cycle = 0u64;
    let period_ns = 1_000_000_000 / cfg.rate_hz as u64;
    // `clock = "controller"`: how long one cycle waits for the next state package before it
    // runs without one (heartbeats, actions and the stale check go on; the motion holds).
    let package_wait = std::time::Duration::from_nanos(5 * period_ns);
    let mut prev_woke_ns = 0u64;
    let mut t_ctrl_prev_s = 0.0f64;
    heartbeat.set(HealthState::Starting, "connecting to the controller");

    while !shutdown_requested() {
        // The cycle starts on the controller's next state package (`clock = "controller"`,
        // linked) or on the timer (`timer`, or no link yet). `advance`: the motion may take
        // its next step this cycle.
        let mut wait_failed = false;
        let (woke_ns, advance) = match link.as_mut() {
            Some(l) if cfg.clock == rt_config::ServoClock::Controller => {
                let fresh = match next_package(l, package_wait) {
                    Ok(f) => f,
                    Err(_) => {
                        wait_failed = true;
                        false
                    }
                };
                let now = monotonic_ns();
                if fresh && prev_woke_ns != 0 {
                    hist.record(st_period, (now - prev_woke_ns).abs_diff(period_ns));
                    // Packages this loop never saw (it overran): counted, as the timer's missed
                    // cycles are; the motion still advances one period (never a jump).
                    let dt_ctrl_s = l.state.t_controller_s - t_ctrl_prev_s;
                    if dt_ctrl_s.is_finite() && dt_ctrl_s > 1.5 * dt_s {
                        missed_total += (dt_ctrl_s / dt_s).round() as u64 - 1;
                    }
                }
                if fresh {
                    prev_woke_ns = now;
                    t_ctrl_prev_s = l.state.t_controller_s;
                }
                (now, fresh)
            }
            _ => {
                let tick = match timer.wait() {
                    Ok(t) => t,
                    Err(TimerError::Interrupted) => continue,
                    Err(e) => return Err(e.into()),
                };
                hist.record(st_period, tick.late_ns);
                missed_total += tick.missed;
                prev_woke_ns = 0;
                (tick.woke_ns, true)
            }
        };
        cycle += 1;
        let used_at_wake = stall_probe::ThreadUsage::now();
        let now = monotonic_ns();
        while let Some(h) = hb_sub.receive()? {
            core.heartbeat(h.header.source as usize, h.header.incarnation, now);
        }

        // The link: (re)connect when down; a stale or broken link ends any motion at once (the
        // control program's watchdog stops the arm when our writes stop).
        // Connecting blocks (TCP, RTDE negotiation, the program's upload: up to its 2 s timeout),
        // so a helper thread does it and the loop takes over the finished link; meanwhile the
        // loop goes on (heartbeats, actions rejected with `RtdeLost`, the watchdog).
        if link.is_none() {
            if connecting.as_ref().is_some_and(|h| h.is_finished()) {
                let done = connecting.take().map(|h| h.join());
                hist.record(st_connect, monotonic_ns().saturating_sub(connect_started_ns));
                match done {
                    Some(Ok(Ok(l))) => {
                        heartbeat.set(HealthState::Ok, "controller connected");
                        link = Some(l);
                        timer = PeriodicTimer::new(1_000_000_000 / cfg.rate_hz as u64)?.with_spin_ns(cfg.spin_us * 1_000);
                    }
                    Some(Ok(Err(e))) => {
                        heartbeat.set(HealthState::Fault, &format!("controller: {e}"));
                        heartbeat.errors += 1;
                        next_connect_ns = monotonic_ns() + 1_000_000_000;
                    }
                    _ => {
                        heartbeat.set(HealthState::Fault, "controller: the connecting thread panicked");
                        heartbeat.errors += 1;
                        next_connect_ns = monotonic_ns() + 1_000_000_000;
                    }
                }
            } else if connecting.is_none() && now >= next_connect_ns {
                // A thread per connection attempt (at most one a second), never per cycle.
                let (host, rtde_port, script_port) = (robot_host.clone(), cfg.rtde_port, cfg.script_port);
                let cpus = loop_cpus.clone();
                connect_started_ns = monotonic_ns();
                connecting = Some(std::thread::Builder::new().name("servo-connect".into()).spawn(move || {
                    stall_probe::leave_the_loop(&cpus);
                    RobotLink::connect(&host, rtde_port, script_port, std::time::Duration::from_secs(2))
                })?);
            }
        }
        let mut lost = wait_failed;
        if let Some(l) = link.as_mut().filter(|_| !wait_failed) {
            match l.poll() {
                Ok(_) if monotonic_ns().saturating_sub(l.state.t_received_ns) > stale_ns && l.state.t_received_ns != 0 => lost = true,
                // The controller stopped our program (its watchdog, a dashboard stop): upload
                // it again through a fresh connection.
                Ok(_) if !l.state.program_running && l.state.t_received_ns != 0 => lost = true,
                Ok(_) => {}
                Err(_) => lost = true,
            }
        }
        if lost {
            link = None;
            // Nothing of the old link is ever re-sent; the timer paces the reconnects from now
            // (rebuilt: it has not run while the controller clocked the loop).
            prev_woke_ns = 0;
            timer = PeriodicTimer::new(1_000_000_000 / cfg.rate_hz as u64)?.with_spin_ns(cfg.spin_us * 1_000);
            next_connect_ns = monotonic_ns() + 200_000_000;
            heartbeat.set(HealthState::Fault, "RTDE link lost; reconnecting");
            core.link_lost();
        }

        while let Some(a) = actions.receive()? {
            let now = monotonic_ns();
            hist.record(st_age, now.saturating_sub(a.header.t_capture_ns));
            heartbeat.inputs_received += 1;
            heartbeat.last_input_seq = a.header.seq;
            match core.offer(&a, link.as_ref().map(|l| &l.state), now) {
                Offer::Plan(req) => {
                    // A thread per accepted action (seconds apart), never per cycle.
                    let (cpus, m) = (loop_cpus.clone(), model_shared.clone());
                    let spawned = std::thread::Builder::new().name("servo-plan".into()).spawn(move || {
                        stall_probe::leave_the_loop(&cpus);
                        req.plan(&m, &params)
                    });
                    match spawned {
                        Ok(job) => planning = Some((job, now)),
                        Err(_) => {
                            heartbeat.errors += 1;
                            if let Some(l) = link.as_ref() {
                                core.planned(Err(robot::LinkError::Stale(std::time::Duration::ZERO)), &l.state, now);
                            }
                        }
                    }
                }
                Offer::Answer(ans) => {
                    let _ = publish_status_full(&mut status, core.phase(), &ans, core.last_completed(), core.t_settled_ns());
                }
            }
        }

        // One command per cycle, always (the keep-alive the program's watchdog needs).
        if let Some(l) = link.as_mut() {
            let st = l.state;
            // A finished plan is the loop's again.
            if planning.as_ref().is_some_and(|(j, _)| j.is_finished()) {
                if let Some((job, started_ns)) = planning.take() {
                    hist.record(st_plan, monotonic_ns().saturating_sub(started_ns));
                    let result = job.join().unwrap_or(Err(robot::LinkError::Stale(std::time::Duration::ZERO)));
                    core.planned(result, &st, now);
                }
            }
            let c = core.step(&st, advance, now);
            // Once per event, not per cycle; no allocation.
            match c.event {
                Some(Event::SourceRestarted { source }) => eprintln!("hitch-servo: command source {source} restarted mid-action: stopping"),
                Some(Event::SourceSilent { source, never_beat: true, .. }) => eprintln!("hitch-servo: command source {source} never sent a heartbeat: stopping"),
                Some(Event::SourceSilent { source, silent_ns, .. }) => eprintln!("hitch-servo: command source {source} silent for {} ms: stopping", silent_ns / 1_000_000),
                Some(Event::TargetFailed) => eprintln!("hitch-servo: a target failed the per-cycle checks: stopping"),
                Some(Event::NoWayBack) => eprintln!("hitch-servo: the way back to the observation pose failed: stopping"),
                None => {}
            }
            if l.send(&c.cmd).is_err() {
                heartbeat.errors += 1;
            }
            if cycle % 10 == 0 {
                let _ = state_pub.publish(|m| {
                    m.header.t_capture_ns = st.t_received_ns;
                    m.t_controller_s = st.t_controller_s;
                    m.q_rad = st.q_rad;
                    m.qd_rad_s = st.qd_rad_s;
                    m.tcp_pose = st.tcp_pose;
                    m.robot_mode = st.robot_mode;
                    m.safety_mode = st.safety_mode;
                    m.runtime_state = st.runtime_state;
                    m.safety_status_bits = st.safety_status_bits;
                    m.connected = 1;
                    m.gripper_closed = u32::from(st.gripper_closed());
                });
            }
        } else if planning.as_ref().is_some_and(|(j, _)| j.is_finished()) {
            // The link went while planning: the core has dropped the action (`link_lost`).
            planning = None;
        }
        // What a successor would need, handed to the writer thread when it changes.
        let now_state = PersistedState { last_seq: core.last().seq, last_completed: core.last_completed(), interrupted_home_rad: core.in_flight_home() };
        if now_state != persisted {
            if let Some(tx) = &persist {
                if tx.try_send(now_state).is_ok() {
                    persisted = now_state;
                }
            }
        }

        let now = monotonic_ns();
        if status_every.due(now) || cycle % 25 == 0 {
            if publish_status_full(&mut status, core.phase(), &core.last(), core.last_completed(), core.t_settled_ns()).is_ok() {
                heartbeat.outputs_published += 1;
            }
        }
        heartbeat.errors = heartbeat.errors.max(missed_total);
        let _ = heartbeat.tick(now);
        let end_ns = monotonic_ns();
        hist.record(st_cycle, end_ns.saturating_sub(woke_ns));
        if end_ns.saturating_sub(woke_ns) > period_ns {
            long_cycles.push(woke_ns, end_ns, stall_probe::ThreadUsage::now().since(used_at_wake));
        }
        if flush.due(now) {
            hist.hand_over();
        }
    }
    if let Some(p) = probe {
        // Each long cycle's cause: what the loop's thread did over it and the probe's gaps.
        let (kept, mut gaps) = (long_cycles.snapshot(), p.gaps.snapshot());
        gaps.sort_unstable();
        let causes: Vec<stall_probe::CycleCause> = kept.iter().map(|&(c, u)| stall_probe::CycleCause::of(c, u, &gaps)).collect();
        let count = |c: stall_probe::CycleCause| causes.iter().filter(|&&x| x == c).count();
        let own = causes.iter().filter(|c| c.own()).count();
        let cycles: Vec<(u64, u64)> = kept.iter().map(|&(c, _)| c).collect();
        let stalled = stall_probe::matched(&cycles, &gaps, 0);
        use stall_probe::CycleCause as C;
        let v = serde_json::json!({
            "cycles_over_period": long_cycles.total(),
            "kept": kept.len(),
            "during_a_probe_gap": stalled,
            "servo_own": own,
            "by_cause": {
                "blocked": count(C::Blocked),
                "probe_gap": count(C::ProbeGap),
                "descheduled": count(C::Descheduled),
                "not_run": count(C::NotRun),
                "ran": count(C::Ran),
            },
            "probe_gaps": p.gaps.total(),
            "probe_gap_ns": p.gap_ns,
            "probe_step_ns": p.step_ns,
            "probe_fifo_priority": p.fifo_priority,
            "period_ns": period_ns,
            // CLOCK_MONOTONIC [start, end] ns of each kept long cycle (with its cause, the
            // thread's CPU ns and voluntary/involuntary switches over it) and probe gap: a tool
            // can window them (hitch faults counts those around each fault).
            "cycles": cycles,
            "causes": causes.iter().map(|c| c.name()).collect::<Vec<_>>(),
            "cycle_usage": kept.iter().map(|&(_, u)| [u.cpu_ns, u.voluntary, u.involuntary]).collect::<Vec<_>>(),
            "gaps": gaps,
        });
        eprintln!(
            "hitch-servo: cycles over {} ms: {} — {} the servo's own (blocked {}, ran {}), {} the machine's (probe gap {}, descheduled {}, not run {}); probe gaps > {} µs: {} (probe SCHED_FIFO {:?})",
            period_ns / 1_000_000,
            long_cycles.total(),
            own,
            count(C::Blocked),
            count(C::Ran),
            kept.len() - own,
            count(C::ProbeGap),
            count(C::Descheduled),
            count(C::NotRun),
            p.gap_ns / 1_000,
            p.gaps.total(),
            p.fifo_priority
        );
        if let Some(d) = &ctx.run_dir {
            let _ = std::fs::write(d.join(format!("servo_cycles.{}.json", std::process::id())), v.to_string());
        }
    }
    // Shutdown: decelerate to a stop (at most 1 s), then end the control program.
    match link.as_mut() {
        Some(l) => {
            let mut cycles = 0;
            while cycles < 500 {
                cycles += 1;
                let _ = l.poll();
                let _ = l.send(&Command::stop(l.state.gripper_closed(), STOP_DECEL_RAD_S2));
                if l.state.still() {
                    break;
                }
                std::thread::sleep(std::time::Duration::from_millis(2));
            }
            let still = l.state.still();
            let ended = l.quit_confirmed(std::time::Duration::from_millis(100));
            let ended = match ended {
                Ok(e) => e.to_string(),
                Err(e) => format!("unknown ({e})"),
            };
            eprintln!("hitch-servo: termination requested: stop sent for {cycles} cycles (still {still}), program ended {ended}");
        }
        None => eprintln!("hitch-servo: termination requested with no controller link"),
    }
    // A clean stop: the successor (if any) starts from where this one left the arm.
    let final_state = PersistedState { last_seq: core.last().seq, last_completed: core.last_completed(), interrupted_home_rad: core.in_flight_home() };
    if let Some(d) = &ctx.run_dir {
        if let Ok(text) = serde_json::to_string(&final_state) {
            let _ = std::fs::write(d.join(STATE_FILE), text);
        }
    }
    drop(persist);
    core.shutdown();
    let _ = publish_status_full(&mut status, ExecPhase::Stopping, &core.last(), core.last_completed(), 0);
    heartbeat.set(HealthState::Stopping, "termination requested");
    let _ = heartbeat.send_now();
    hist.finish()?;
    Ok(())
}

/// Deceleration of every stop the servo commands, rad/s² per joint.
pub const STOP_DECEL_RAD_S2: f64 = 10.0;

/// Waits for the controller's next state package (at most `wait`) and takes the newest the
/// socket holds. `Ok(false)`: none came in time (the caller's stale check decides when that
/// is a lost link).
fn next_package(l: &mut robot::RobotLink, wait: std::time::Duration) -> Result<bool, robot::LinkError> {
    if l.poll()? {
        return Ok(true);
    }
    match l.wait_state(wait) {
        Ok(()) => {
            // Anything queued behind it: the newest counts (a backlog is never replayed).
            l.poll()?;
            Ok(true)
        }
        Err(robot::LinkError::Rtde(hitch_rtde::client::ClientError::Timeout(_))) => Ok(false),
        Err(e) => Err(e),
    }
}

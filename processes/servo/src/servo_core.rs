//! The servo core: what one cycle of the servo does with the actions, the controller's state and
//! the sources' heartbeats, as a pure state machine (inputs → one command). The servo process,
//! `hitch servo execute` and the demonstration cell all execute their actions through it, so
//! the checks, the stops and the recoveries are the same everywhere; only the shell around it
//! differs (where state comes from, where plans are computed, where status goes).
//!
//! Per cycle the shell calls, in this order: [`ServoCore::heartbeat`] for each source heartbeat
//! that arrived, [`ServoCore::offer`] for each action that arrived, [`ServoCore::planned`] for a
//! plan that finished, then [`ServoCore::step`], and sends the command it returns. Plans (IK,
//! the minimum-jerk path, joint-limit fitting: milliseconds) are requests ([`PlanRequest`]): the
//! servo process computes them on a helper thread, the others inline. Nothing here allocates,
//! blocks or prints.
//!
//! The rules:
//! - An action is accepted only when it is valid ([`validate`]), the link is up, no protective
//!   stop is active and the servo is idle (else `Busy`); a seq is handled once.
//! - While an action runs, its source must keep beating: silent for `heartbeat_timeout_ns`, or a
//!   beat from another incarnation (a restart faster than the timeout), stops the arm.
//! - Any action that ends before completing (source lost, a target failing the per-cycle checks,
//!   a protective stop, the link lost) leaves the arm stopped where it was. Once still it holds
//!   in [`ExecPhase::Holding`] and moves again only for a new valid action: an
//!   [`ActionKind::Recover`] (release, rise, joint move back to the joints the interrupted action
//!   started from, the observation pose), which the source asks for when it sees `Holding`.

use crate::motion::{MotionParams, PlanError};
use crate::robot::{Command, Execution, LinkError, RobotState};
use shared_types::{ActionKind, ActionStatus, ActionV2, ExecOutcome, ExecPhase, ExecReason};
use ur_kinematics::UrModel;

/// Heartbeat slots per source id (ProcessId codes are small).
pub const SOURCES: usize = 16;

/// How long a stopping arm must stay at rest before the servo reports it held (a standstill
/// monitor: a speed crossing zero is no stop).
pub const STANDSTILL_NS: u64 = 150_000_000;

/// Joint distance (each joint) under which the arm counts as at its observation pose.
pub const AT_HOME_RAD: f64 = 2e-3;

/// Checks that an action may be executed at all (before any robot-specific check).
pub fn validate(a: &ActionV2, last_handled_seq: u64, now_ns: u64, max_age_ns: u64) -> Result<(), ExecReason> {
    if a.status_code() != ActionStatus::Valid {
        return Err(ExecReason::ActionNotValid);
    }
    if a.header.seq <= last_handled_seq {
        return Err(ExecReason::StaleSeq);
    }
    if a.kind_code().is_none() {
        return Err(ExecReason::UnknownKind);
    }
    let finite = a.pick_position_base_m.iter().all(|v| v.is_finite())
        && a.place_position_base_m.iter().all(|v| v.is_finite())
        && a.grasp_yaw_rad.is_finite()
        && a.rotation_theta_rad.is_finite();
    if !finite {
        return Err(ExecReason::NonFinite);
    }
    if a.rotation_theta_rad.abs() > core::f32::consts::FRAC_PI_2 + 1e-6 {
        return Err(ExecReason::OutsideWorkspace);
    }
    if a.header.t_capture_ns == 0 || now_ns.saturating_sub(a.header.t_capture_ns) > max_age_ns {
        return Err(ExecReason::ObservationTooOld);
    }
    Ok(())
}

#[derive(Debug, Clone, Copy)]
pub struct CoreConfig {
    /// One cycle, s (the motion advances this much per advancing cycle).
    pub dt_s: f64,
    pub max_observation_age_ns: u64,
    /// A running action's source silent for longer than this stops the arm.
    pub heartbeat_timeout_ns: u64,
    /// Deceleration of a stop, rad/s² per joint.
    pub stop_decel_rad_s2: f64,
}

/// What the servo last did with an action, as published on the status topic.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LastAction {
    pub seq: u64,
    pub frame_seq: u64,
    pub t_capture_ns: u64,
    pub outcome: ExecOutcome,
    pub reason: ExecReason,
}

impl LastAction {
    pub const NONE: LastAction = LastAction { seq: 0, frame_seq: 0, t_capture_ns: 0, outcome: ExecOutcome::None, reason: ExecReason::None };
}

/// A plan the core needs (computed by the shell: off the loop in the servo process).
#[derive(Debug, Clone, Copy)]
pub enum PlanRequest {
    /// A pick–rotate–place from the arm's state at acceptance.
    Action { state: RobotState, pick_m: [f64; 3], grasp_yaw_rad: f64, theta_rad: f64, place_m: [f64; 3] },
    /// Back from where the arm stopped to `home_q_rad` ([`Execution::recover`]).
    Recover { state: RobotState, home_q_rad: [f64; 6] },
}

impl PlanRequest {
    pub fn plan(&self, model: &UrModel, p: &MotionParams) -> Result<Execution, LinkError> {
        match *self {
            PlanRequest::Action { state, pick_m, grasp_yaw_rad, theta_rad, place_m } => Execution::new(model, &state, pick_m, grasp_yaw_rad, theta_rad, place_m, p),
            PlanRequest::Recover { state, home_q_rad } => Execution::recover(model, &state, home_q_rad, p),
        }
    }
}

/// The core's answer to an offered action.
#[derive(Debug, Clone, Copy)]
pub enum Offer {
    /// Accepted: compute this plan and hand it to [`ServoCore::planned`].
    Plan(PlanRequest),
    /// Answered at once (rejected, or a recovery with nothing to do): publish this.
    Answer(LastAction),
}

/// Something that happened this cycle, once per event (the shell may log it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Event {
    SourceSilent { source: usize, silent_ns: u64, never_beat: bool },
    SourceRestarted { source: usize },
    /// A target failed the per-cycle checks mid-motion: stopping.
    TargetFailed,
    /// The recovery could not be planned (the arm holds where it stopped).
    NoWayBack,
}

enum Mode {
    /// At the observation pose (or wherever the last completed action left the arm): holding.
    Idle,
    /// An accepted action or recovery being planned; the arm holds. `home`: the joints it
    /// starts from.
    Planning { source: usize, incarnation: u64, recover: bool, home: [f64; 6] },
    Executing { exec: Execution, source: usize, incarnation: u64 },
    /// Decelerating along the current path; once at rest for [`STANDSTILL_NS`] (since
    /// `still_since_ns`, 0 while moving), [`Mode::Holding`] (or idle without a home).
    Stopping { home: Option<[f64; 6]>, still_since_ns: u64 },
    /// Stopped off the observation pose: holds until a recovery is asked for.
    Holding { home: [f64; 6] },
    Recovering { exec: Execution, home: [f64; 6] },
}

pub struct ServoCore {
    model: UrModel,
    cfg: CoreConfig,
    mode: Mode,
    last: LastAction,
    last_completed: u64,
    t_settled_ns: u64,
    phase: ExecPhase,
    last_cmd: Command,
    source_replaced: bool,
    last_seen_ns: [u64; SOURCES],
}

/// One step of a running motion.
enum Motion {
    /// The next target, in this phase.
    Move(Command, ExecPhase),
    /// The path is done and the arm still.
    Complete,
    /// The path is done; the arm is coming to rest.
    Settling,
    /// The next target failed the per-cycle checks.
    Failed,
}

fn motion_step(exec: &mut Execution, model: &UrModel, dt_s: f64, st: &RobotState) -> Motion {
    match exec.step(model, dt_s) {
        Ok(Some(c)) => Motion::Move(c, exec.phase),
        Ok(None) if st.still() => Motion::Complete,
        Ok(None) => Motion::Settling,
        Err(_) => Motion::Failed,
    }
}

/// One cycle's result.
#[derive(Debug, Clone, Copy)]
pub struct Cycle {
    pub cmd: Command,
    pub event: Option<Event>,
}

impl ServoCore {
    pub fn new(model: UrModel, cfg: CoreConfig) -> ServoCore {
        ServoCore {
            model,
            cfg,
            mode: Mode::Idle,
            last: LastAction::NONE,
            last_completed: 0,
            t_settled_ns: 0,
            phase: ExecPhase::Idle,
            last_cmd: Command::hold(false),
            source_replaced: false,
            last_seen_ns: [0; SOURCES],
        }
    }

    /// Continues after a predecessor (a restarted servo): seqs up to `last_seq` are handled;
    /// `interrupted_home`: an action was in flight and these are the joints it started from —
    /// the arm holds until a recovery is asked for, unless it already stands there, jaws open.
    pub fn resume(&mut self, last_seq: u64, last_completed: u64, interrupted_home: Option<[f64; 6]>) {
        self.last = LastAction { seq: last_seq, outcome: ExecOutcome::Failed, reason: ExecReason::None, ..LastAction::NONE };
        self.last_completed = last_completed;
        if let Some(home) = interrupted_home {
            self.mode = Mode::Holding { home };
            self.phase = ExecPhase::Holding;
        }
    }

    pub fn phase(&self) -> ExecPhase {
        self.phase
    }
    pub fn last(&self) -> LastAction {
        self.last
    }
    pub fn last_completed(&self) -> u64 {
        self.last_completed
    }
    /// When the arm settled at the observation pose after the last action (0: not settled).
    pub fn t_settled_ns(&self) -> u64 {
        self.t_settled_ns
    }
    pub fn idle(&self) -> bool {
        matches!(self.mode, Mode::Idle)
    }
    /// The observation joints the arm must go back to, while it holds off them.
    pub fn holding_home(&self) -> Option<[f64; 6]> {
        match &self.mode {
            Mode::Holding { home } => Some(*home),
            _ => None,
        }
    }
    /// The joints the action in flight started from (accepted and not finished), if any.
    pub fn in_flight_home(&self) -> Option<[f64; 6]> {
        match &self.mode {
            Mode::Idle => None,
            Mode::Planning { home, .. } | Mode::Holding { home } | Mode::Recovering { home, .. } => Some(*home),
            Mode::Executing { exec, .. } => Some(exec.start_joints()),
            Mode::Stopping { home, .. } => *home,
        }
    }
    pub fn gripper_closed_cmd(&self) -> bool {
        self.last_cmd.gripper_closed
    }

    /// A heartbeat from `source` (its ProcessId code) of `incarnation`.
    pub fn heartbeat(&mut self, source: usize, incarnation: u64, now_ns: u64) {
        if source < SOURCES {
            self.last_seen_ns[source] = now_ns;
        }
        // A beat under the running action's source id from another incarnation: the sender died
        // and its successor is up (a restart faster than the heartbeat timeout).
        if let Mode::Executing { source: s, incarnation: i, .. } | Mode::Planning { source: s, incarnation: i, .. } = &self.mode {
            if source == *s && incarnation != *i {
                self.source_replaced = true;
            }
        }
    }

    /// An action arrived. `state`: the controller's state, `None` while the link is down.
    pub fn offer(&mut self, a: &ActionV2, state: Option<&RobotState>, now_ns: u64) -> Offer {
        let answer = |outcome, reason| LastAction { seq: a.header.seq, frame_seq: a.frame_seq, t_capture_ns: a.header.t_capture_ns, outcome, reason };
        let kind = a.kind_code();
        let verdict = validate(a, self.last.seq, now_ns, self.cfg.max_observation_age_ns).and_then(|()| match (&self.mode, state, kind) {
            (_, None, _) => Err(ExecReason::RtdeLost),
            (_, Some(st), _) if st.protective_stop() => Err(ExecReason::ProtectiveStop),
            (Mode::Idle, Some(st), Some(ActionKind::PickPlace)) => Ok(PlanRequest::Action {
                state: *st,
                pick_m: a.pick_position_base_m.map(f64::from),
                grasp_yaw_rad: f64::from(a.grasp_yaw_rad),
                theta_rad: f64::from(a.rotation_theta_rad),
                place_m: a.place_position_base_m.map(f64::from),
            }),
            (Mode::Holding { home }, Some(st), Some(ActionKind::Recover)) => Ok(PlanRequest::Recover { state: *st, home_q_rad: *home }),
            (Mode::Holding { .. }, Some(_), _) => Err(ExecReason::NotAtObservationPose),
            // Nothing to recover from: done at once.
            (Mode::Idle, Some(_), Some(ActionKind::Recover)) => Err(ExecReason::None),
            _ => Err(ExecReason::Busy),
        });
        match verdict {
            Ok(req) => {
                let (recover, home) = match req {
                    PlanRequest::Action { state, .. } => (false, state.q_rad),
                    PlanRequest::Recover { home_q_rad, .. } => (true, home_q_rad),
                };
                self.last = answer(ExecOutcome::InProgress, ExecReason::None);
                // The action itself shows its source alive now (a servo that just started may
                // have its first action before the source's next heartbeat).
                let src = (a.header.source as usize).min(SOURCES - 1);
                self.last_seen_ns[src] = self.last_seen_ns[src].max(now_ns);
                self.mode = Mode::Planning { source: a.header.source as usize, incarnation: a.header.incarnation, recover, home };
                self.source_replaced = false;
                self.t_settled_ns = 0;
                Offer::Plan(req)
            }
            Err(ExecReason::None) => {
                self.last = answer(ExecOutcome::Done, ExecReason::None);
                self.last_completed = a.header.seq;
                Offer::Answer(self.last)
            }
            Err(reason) => {
                // Every action is accounted for exactly once; a busy servo's answer leaves the
                // running action's bookkeeping alone (its seq may be handled later by nobody).
                if reason != ExecReason::Busy {
                    self.last.seq = self.last.seq.max(a.header.seq);
                }
                Offer::Answer(answer(ExecOutcome::Rejected, reason))
            }
        }
    }

    /// The plan asked for by the last accepted offer is ready (`st`: the state now). A result
    /// with no plan pending (the link was lost meanwhile) is dropped.
    pub fn planned(&mut self, result: Result<Execution, LinkError>, st: &RobotState, now_ns: u64) {
        let Mode::Planning { source, recover, home, .. } = self.mode else { return };
        let src_age = now_ns.saturating_sub(self.last_seen_ns[source.min(SOURCES - 1)]);
        let back = if recover { Mode::Holding { home } } else { Mode::Idle };
        let fail = |me: &mut ServoCore, outcome, reason| {
            me.last.outcome = outcome;
            me.last.reason = reason;
        };
        match result {
            // Nothing has moved yet: a source that died meanwhile gets its action failed.
            Ok(_) if self.source_replaced => {
                fail(self, ExecOutcome::Failed, ExecReason::SourceRestarted);
                self.mode = back;
            }
            Ok(_) if src_age > self.cfg.heartbeat_timeout_ns => {
                fail(self, ExecOutcome::Failed, ExecReason::HeartbeatTimeout);
                self.mode = back;
            }
            Ok(_) if st.protective_stop() => {
                fail(self, ExecOutcome::Failed, ExecReason::ProtectiveStop);
                self.mode = back;
            }
            Ok(exec) if recover => self.mode = Mode::Recovering { exec, home },
            Ok(exec) => {
                let incarnation = match self.mode {
                    Mode::Planning { incarnation, .. } => incarnation,
                    _ => 0,
                };
                self.mode = Mode::Executing { exec, source, incarnation };
            }
            Err(LinkError::Plan(PlanError::OutsideWorkspace { .. })) => {
                fail(self, ExecOutcome::Rejected, ExecReason::OutsideWorkspace);
                self.mode = back;
            }
            Err(LinkError::Plan(PlanError::NonFinite)) => {
                fail(self, ExecOutcome::Rejected, ExecReason::NonFinite);
                self.mode = back;
            }
            Err(_) => {
                fail(self, ExecOutcome::Rejected, ExecReason::Unreachable);
                self.mode = back;
            }
        }
        if matches!(self.mode, Mode::Idle | Mode::Holding { .. }) {
            self.t_settled_ns = 0;
        }
    }

    /// The link to the controller is gone (stale, broken, the program stopped): whatever was
    /// running is failed; the controller's watchdog stops the arm, which then holds off its
    /// observation pose (if it had left it) until a recovery.
    pub fn link_lost(&mut self) {
        self.last_cmd = Command::hold(false);
        let home = match &self.mode {
            Mode::Idle => return,
            // Nothing moved yet.
            Mode::Planning { recover: false, .. } => None,
            m => match m {
                Mode::Planning { home, .. } | Mode::Holding { home } | Mode::Recovering { home, .. } => Some(*home),
                Mode::Executing { exec, .. } => Some(exec.start_joints()),
                Mode::Stopping { home, .. } => *home,
                Mode::Idle => None,
            },
        };
        if self.last.outcome == ExecOutcome::InProgress {
            self.last.outcome = ExecOutcome::Failed;
            self.last.reason = ExecReason::RtdeLost;
        }
        self.t_settled_ns = 0;
        // The controller's watchdog is stopping the arm out of our sight: once the link is back
        // and the arm has been at rest for the standstill time, it is held.
        self.mode = match home {
            Some(home) => Mode::Stopping { home: Some(home), still_since_ns: 0 },
            None => Mode::Idle,
        };
        self.phase = if home.is_some() { ExecPhase::Stopping } else { ExecPhase::Idle };
    }

    fn stop(&self, st: &RobotState) -> Command {
        Command::stop(st.gripper_closed(), self.cfg.stop_decel_rad_s2)
    }

    fn fail_and_stop(&mut self, reason: ExecReason, home: [f64; 6], st: &RobotState) -> Command {
        self.last.outcome = ExecOutcome::Failed;
        self.last.reason = reason;
        self.mode = Mode::Stopping { home: Some(home), still_since_ns: 0 };
        self.phase = ExecPhase::Stopping;
        self.stop(st)
    }

    /// What a step of a running motion (an action or a recovery) leads to.
    fn after_motion(&mut self, m: Motion, home: [f64; 6], st: &RobotState, now_ns: u64, on_failure: Event, event: &mut Option<Event>) -> Command {
        match m {
            Motion::Move(c, phase) => {
                self.phase = phase;
                c
            }
            Motion::Complete => {
                self.last.outcome = ExecOutcome::Done;
                self.last_completed = self.last.seq;
                self.t_settled_ns = now_ns;
                self.mode = Mode::Idle;
                self.phase = ExecPhase::Idle;
                Command::hold(st.gripper_closed())
            }
            Motion::Settling => {
                self.phase = ExecPhase::Settling;
                Command::hold(st.gripper_closed())
            }
            Motion::Failed => {
                *event = Some(on_failure);
                self.fail_and_stop(ExecReason::Unreachable, home, st)
            }
        }
    }

    /// One cycle with the controller's state `st`. `advance`: the motion may take its next step
    /// (a fresh state package came; without one the last command is repeated).
    pub fn step(&mut self, st: &RobotState, advance: bool, now_ns: u64) -> Cycle {
        let mut event = None;
        let cmd = match &mut self.mode {
            Mode::Idle => {
                self.phase = ExecPhase::Idle;
                if st.still() && self.t_settled_ns == 0 && self.last.outcome != ExecOutcome::InProgress {
                    self.t_settled_ns = now_ns;
                }
                Command::hold(st.gripper_closed())
            }
            Mode::Planning { .. } => {
                self.phase = ExecPhase::Idle;
                Command::hold(st.gripper_closed())
            }
            Mode::Holding { home } => {
                let at_home = home.iter().zip(&st.q_rad).all(|(h, q)| (h - q).abs() < AT_HOME_RAD);
                if at_home && !st.gripper_closed() && st.still() {
                    // Already where a recovery would take it (a restart before the arm moved).
                    self.mode = Mode::Idle;
                    self.phase = ExecPhase::Idle;
                } else {
                    self.phase = ExecPhase::Holding;
                }
                Command::hold(st.gripper_closed())
            }
            Mode::Executing { exec, source, .. } => {
                let source = *source;
                let home = exec.start_joints();
                let seen = self.last_seen_ns[source.min(SOURCES - 1)];
                let src_age = now_ns.saturating_sub(seen);
                if st.protective_stop() {
                    self.last.outcome = ExecOutcome::Failed;
                    self.last.reason = ExecReason::ProtectiveStop;
                    self.mode = Mode::Holding { home };
                    self.phase = ExecPhase::Holding;
                    Command::hold(st.gripper_closed())
                } else if self.source_replaced {
                    event = Some(Event::SourceRestarted { source });
                    self.fail_and_stop(ExecReason::SourceRestarted, home, st)
                } else if src_age > self.cfg.heartbeat_timeout_ns {
                    event = Some(Event::SourceSilent { source, silent_ns: src_age, never_beat: seen == 0 });
                    self.fail_and_stop(ExecReason::HeartbeatTimeout, home, st)
                } else if !advance {
                    // No package this cycle: the controller has not moved on, nor do we.
                    self.last_cmd
                } else {
                    let m = motion_step(exec, &self.model, self.cfg.dt_s, st);
                    self.after_motion(m, home, st, now_ns, Event::TargetFailed, &mut event)
                }
            }
            Mode::Stopping { home, still_since_ns } => {
                self.phase = ExecPhase::Stopping;
                if !st.still() {
                    *still_since_ns = 0;
                } else if *still_since_ns == 0 {
                    *still_since_ns = now_ns.max(1);
                } else if now_ns.saturating_sub(*still_since_ns) >= STANDSTILL_NS {
                    self.mode = match *home {
                        Some(home) => Mode::Holding { home },
                        None => Mode::Idle,
                    };
                }
                self.stop(st)
            }
            Mode::Recovering { exec, home } => {
                let home = *home;
                if st.protective_stop() {
                    self.last.outcome = ExecOutcome::Failed;
                    self.last.reason = ExecReason::ProtectiveStop;
                    self.mode = Mode::Holding { home };
                    self.phase = ExecPhase::Holding;
                    Command::hold(st.gripper_closed())
                } else if !advance {
                    self.last_cmd
                } else {
                    let m = motion_step(exec, &self.model, self.cfg.dt_s, st);
                    self.after_motion(m, home, st, now_ns, Event::NoWayBack, &mut event)
                }
            }
        };
        self.last_cmd = cmd;
        Cycle { cmd, event }
    }

    /// Shutting down: a running action is failed (the shell decelerates the arm).
    pub fn shutdown(&mut self) {
        if !matches!(self.mode, Mode::Idle) && matches!(self.last.outcome, ExecOutcome::InProgress) {
            self.last.outcome = ExecOutcome::Failed;
        }
        self.last.reason = ExecReason::Shutdown;
    }
}

#[cfg(test)]
mod tests {
    //! The core against a plant that tracks every servo target exactly (velocity = the step over
    //! a cycle) and brakes to rest a few cycles after a stop, at the simulated cell's
    //! observation pose.
    use super::*;
    use hitch_rtde::control_registers as reg;
    use shared_types::ActionKind;

    const DT_NS: u64 = 2_000_000;
    const SRC: usize = 5;

    fn model() -> UrModel {
        UrModel::ur10e().with_tool(nalgebra::Isometry3::translation(0.0, 0.0, 0.232))
    }

    fn q_obs() -> [f64; 6] {
        rt_config::SimConfig::default().q_initial_rad
    }

    fn cfg() -> CoreConfig {
        CoreConfig { dt_s: 0.002, max_observation_age_ns: 2_000_000_000, heartbeat_timeout_ns: 300_000_000, stop_decel_rad_s2: 10.0 }
    }

    /// The arm: joints, velocities, jaws, safety.
    struct Plant {
        st: RobotState,
        braking: u32,
        now_ns: u64,
    }

    impl Plant {
        fn new() -> Plant {
            let q = q_obs();
            let st = RobotState { q_rad: q, tcp_pose: ur_kinematics::pose_to_vec(&model().fk(&q)), program_running: true, safety_mode: 1, t_received_ns: 1, ..RobotState::default() };
            Plant { st, braking: 0, now_ns: 10_000_000_000 }
        }

        fn apply(&mut self, c: &Command) {
            self.now_ns += DT_NS;
            match c.cmd {
                reg::CMD_SERVO => {
                    let q0 = self.st.q_rad;
                    self.st.q_rad = c.q_rad;
                    self.st.qd_rad_s = std::array::from_fn(|j| (c.q_rad[j] - q0[j]) / 0.002);
                    self.braking = 0;
                }
                reg::CMD_STOP => {
                    // Brakes to rest over 5 cycles, drifting on meanwhile.
                    self.braking += 1;
                    if self.braking > 5 {
                        self.st.qd_rad_s = [0.0; 6];
                    }
                    self.st.q_rad = std::array::from_fn(|j| self.st.q_rad[j] + self.st.qd_rad_s[j] * 0.002 * 0.5);
                }
                _ => self.st.qd_rad_s = [0.0; 6],
            }
            self.st.digital_output_bits = if c.gripper_closed { 1 << 16 } else { 0 };
            self.st.tcp_pose = ur_kinematics::pose_to_vec(&model().fk(&self.st.q_rad));
            self.st.t_received_ns = self.now_ns;
        }
    }

    fn action(seq: u64, now_ns: u64, kind: ActionKind) -> ActionV2 {
        // SAFETY: all-zero is a valid ActionV2.
        let mut a: ActionV2 = unsafe { core::mem::zeroed() };
        a.header.seq = seq;
        a.header.source = SRC as u32;
        a.header.incarnation = 7;
        a.header.t_capture_ns = now_ns - 1_000_000;
        a.status = ActionStatus::Valid as u32;
        a.kind = kind as u32;
        // A short drag the sim's expert would make: pick near the pole's side, place 10 cm on.
        a.pick_position_base_m = [0.62, 0.12, 0.005];
        a.place_position_base_m = [0.70, 0.18, 0.005];
        a.grasp_yaw_rad = 0.3;
        a.rotation_theta_rad = 0.5;
        a
    }

    /// Offers `a` and plans it inline, as the demo cell does.
    fn offer_and_plan(core: &mut ServoCore, plant: &Plant, a: &ActionV2) -> Offer {
        let o = core.offer(a, Some(&plant.st), plant.now_ns);
        if let Offer::Plan(req) = o {
            core.planned(req.plan(&model(), &MotionParams::default()), &plant.st, plant.now_ns);
        }
        o
    }

    /// A core at the observation pose with action 1 (from incarnation 7) accepted and planned.
    fn started() -> (ServoCore, Plant) {
        let (mut core, plant) = (ServoCore::new(model(), cfg()), Plant::new());
        core.heartbeat(SRC, 7, plant.now_ns);
        assert!(matches!(offer_and_plan(&mut core, &plant, &action(1, plant.now_ns, ActionKind::PickPlace)), Offer::Plan(_)));
        (core, plant)
    }

    /// The answer of an offer that must be answered at once.
    fn answered(o: Offer) -> LastAction {
        match o {
            Offer::Answer(a) => a,
            o => panic!("expected an answer, got {o:?}"),
        }
    }

    /// Runs cycles (the source's incarnation 7 beating each) until `until` or `max` cycles.
    fn run(core: &mut ServoCore, plant: &mut Plant, max: usize, beat: bool, until: impl FnMut(&ServoCore, &Plant) -> bool) -> usize {
        run_beating(core, plant, max, beat.then_some(7), until)
    }

    /// Runs cycles, incarnation `beat` of the source beating each (`None`: silent).
    fn run_beating(core: &mut ServoCore, plant: &mut Plant, max: usize, beat: Option<u64>, mut until: impl FnMut(&ServoCore, &Plant) -> bool) -> usize {
        for i in 0..max {
            if let Some(inc) = beat {
                core.heartbeat(SRC, inc, plant.now_ns);
            }
            let c = core.step(&plant.st, true, plant.now_ns);
            plant.apply(&c.cmd);
            if until(core, plant) {
                return i + 1;
            }
        }
        max
    }

    fn moving(p: &Plant) -> bool {
        p.st.qd_rad_s.iter().any(|v| v.abs() > 1e-3)
    }

    #[test]
    fn an_action_runs_to_completion_and_settles_at_the_observation_pose() {
        let (mut core, mut plant) = (ServoCore::new(model(), cfg()), Plant::new());
        core.heartbeat(SRC, 7, plant.now_ns);
        assert!(matches!(offer_and_plan(&mut core, &plant, &action(1, plant.now_ns, ActionKind::PickPlace)), Offer::Plan(_)));
        assert_eq!(core.last().outcome, ExecOutcome::InProgress);
        let mut moved = false;
        run(&mut core, &mut plant, 20_000, true, |c, p| {
            moved |= moving(p);
            c.last().outcome != ExecOutcome::InProgress
        });
        assert!(moved);
        assert_eq!((core.last().seq, core.last().outcome, core.last().reason), (1, ExecOutcome::Done, ExecReason::None));
        assert_eq!(core.last_completed(), 1);
        assert!(core.t_settled_ns() != 0 && core.idle());
        let off = plant.st.q_rad.iter().zip(q_obs()).fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
        assert!(off < 1e-6, "back at the observation pose: {off} rad off");
    }

    #[test]
    fn a_second_action_while_one_runs_is_busy_and_a_repeated_seq_is_stale() {
        let (mut core, mut plant) = started();
        run(&mut core, &mut plant, 100, true, |_, _| false);
        let a = answered(core.offer(&action(2, plant.now_ns, ActionKind::PickPlace), Some(&plant.st), plant.now_ns));
        assert_eq!((a.seq, a.outcome, a.reason), (2, ExecOutcome::Rejected, ExecReason::Busy));
        // The running action's bookkeeping is untouched by the busy answer.
        assert_eq!((core.last().seq, core.last().outcome), (1, ExecOutcome::InProgress));
        run(&mut core, &mut plant, 20_000, true, |c, _| c.last().outcome == ExecOutcome::Done);
        let a = answered(core.offer(&action(1, plant.now_ns, ActionKind::PickPlace), Some(&plant.st), plant.now_ns));
        assert_eq!(a.reason, ExecReason::StaleSeq);
    }

    #[test]
    fn a_silent_source_stops_the_arm_which_holds_until_a_recovery_takes_it_home() {
        let (mut core, mut plant) = started();
        // Well into the motion, then the source goes quiet.
        run(&mut core, &mut plant, 1500, true, |_, _| false);
        assert!(moving(&plant));
        let quiet_from = plant.now_ns;
        let n = run(&mut core, &mut plant, 1000, false, |c, _| c.phase() == ExecPhase::Stopping);
        let stopped_after_ns = plant.now_ns - quiet_from;
        assert!(stopped_after_ns > 300_000_000 && stopped_after_ns <= 302_000_000 + 2 * DT_NS, "stop after {stopped_after_ns} ns ({n} cycles)");
        assert_eq!((core.last().outcome, core.last().reason), (ExecOutcome::Failed, ExecReason::HeartbeatTimeout));
        let n = run(&mut core, &mut plant, 500, false, |c, _| c.phase() == ExecPhase::Holding);
        assert_eq!(core.phase(), ExecPhase::Holding);
        // Only after the standstill dwell (the plant brakes in 5 cycles).
        assert!(n as u64 * DT_NS >= STANDSTILL_NS, "held after {n} cycles");
        // Holding: still, whatever the cycles, and a pick–place is refused.
        let held = plant.st.q_rad;
        run(&mut core, &mut plant, 500, false, |_, p| moving(p));
        assert!(!moving(&plant) && plant.st.q_rad == held);
        let a = answered(core.offer(&action(2, plant.now_ns, ActionKind::PickPlace), Some(&plant.st), plant.now_ns));
        assert_eq!(a.reason, ExecReason::NotAtObservationPose);
        // The successor asks for the recovery (a new seq): home, jaws open, settled.
        core.heartbeat(SRC, 8, plant.now_ns);
        let mut r = action(3, plant.now_ns, ActionKind::Recover);
        r.header.incarnation = 8;
        assert!(matches!(offer_and_plan(&mut core, &plant, &r), Offer::Plan(PlanRequest::Recover { .. })));
        run_beating(&mut core, &mut plant, 20_000, Some(8), |c, _| c.last().outcome != ExecOutcome::InProgress);
        assert_eq!((core.last().seq, core.last().outcome), (3, ExecOutcome::Done));
        assert!(core.idle() && core.t_settled_ns() != 0 && !plant.st.gripper_closed());
        let off = plant.st.q_rad.iter().zip(q_obs()).fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
        assert!(off < 1e-3, "{off} rad from the observation pose");
    }

    #[test]
    fn a_restarted_source_stops_the_arm_at_its_first_beat() {
        let (mut core, mut plant) = started();
        run(&mut core, &mut plant, 800, true, |_, _| false);
        core.heartbeat(SRC, 9, plant.now_ns);
        let c = core.step(&plant.st, true, plant.now_ns);
        assert_eq!(c.cmd.cmd, reg::CMD_STOP);
        assert_eq!(c.event, Some(Event::SourceRestarted { source: SRC }));
        assert_eq!(core.last().reason, ExecReason::SourceRestarted);
    }

    #[test]
    fn a_protective_stop_fails_the_action_and_refuses_the_next() {
        let (mut core, mut plant) = started();
        run(&mut core, &mut plant, 600, true, |_, _| false);
        plant.st.safety_mode = 3;
        plant.st.qd_rad_s = [0.0; 6];
        core.heartbeat(SRC, 7, plant.now_ns);
        let c = core.step(&plant.st, true, plant.now_ns);
        assert_eq!(c.cmd.cmd, reg::CMD_HOLD);
        assert_eq!((core.last().outcome, core.last().reason), (ExecOutcome::Failed, ExecReason::ProtectiveStop));
        assert_eq!(core.phase(), ExecPhase::Holding);
        let mut r = action(2, plant.now_ns, ActionKind::Recover);
        r.header.t_capture_ns = plant.now_ns;
        let a = answered(core.offer(&r, Some(&plant.st), plant.now_ns));
        assert_eq!(a.reason, ExecReason::ProtectiveStop);
    }

    #[test]
    fn a_target_that_fails_the_per_cycle_checks_mid_motion_stops_the_arm() {
        // The core checks each cycle's target against joints a tenth as fast as the ones the
        // plan was made for: the first fast stretch of the motion fails the check.
        let mut slow = ur_kinematics::JointLimits::ur10e();
        slow.qd_max_rad_s = slow.qd_max_rad_s.map(|v| v * 0.1);
        let (mut core, mut plant) = (ServoCore::new(model().with_limits(slow), cfg()), Plant::new());
        core.heartbeat(SRC, 7, plant.now_ns);
        offer_and_plan(&mut core, &plant, &action(1, plant.now_ns, ActionKind::PickPlace));
        let mut saw = None;
        for _ in 0..20_000 {
            core.heartbeat(SRC, 7, plant.now_ns);
            let c = core.step(&plant.st, true, plant.now_ns);
            if c.event.is_some() {
                saw = c.event;
                assert_eq!(c.cmd.cmd, reg::CMD_STOP);
                break;
            }
            plant.apply(&c.cmd);
        }
        assert_eq!(saw, Some(Event::TargetFailed));
        assert!(moving(&plant), "it failed mid-motion");
        assert_eq!((core.last().outcome, core.last().reason), (ExecOutcome::Failed, ExecReason::Unreachable));
        run(&mut core, &mut plant, 500, true, |c, _| c.phase() == ExecPhase::Holding);
        assert_eq!(core.holding_home(), Some(q_obs()));
    }

    #[test]
    fn a_lost_link_fails_the_action_and_holds_off_the_pose_and_a_plan_arriving_late_is_dropped() {
        let (mut core, mut plant) = started();
        run(&mut core, &mut plant, 700, true, |_, _| false);
        core.link_lost();
        assert_eq!((core.last().outcome, core.last().reason), (ExecOutcome::Failed, ExecReason::RtdeLost));
        // Not held while the link is down (the arm may still be braking); held once the link is
        // back and the arm at rest.
        assert_eq!(core.phase(), ExecPhase::Stopping);
        assert_eq!(core.in_flight_home(), Some(q_obs()));
        plant.st.qd_rad_s = [0.0; 6];
        run(&mut core, &mut plant, 500, true, |c, _| c.phase() == ExecPhase::Holding);
        assert_eq!(core.holding_home(), Some(q_obs()));
        // While planning (nothing moved yet) a lost link leaves the servo idle, and the plan
        // that finishes afterwards is dropped.
        let (mut core, plant) = (ServoCore::new(model(), cfg()), Plant::new());
        core.heartbeat(SRC, 7, plant.now_ns);
        let Offer::Plan(req) = core.offer(&action(1, plant.now_ns, ActionKind::PickPlace), Some(&plant.st), plant.now_ns) else { panic!() };
        core.link_lost();
        assert!(core.idle());
        core.planned(req.plan(&model(), &MotionParams::default()), &plant.st, plant.now_ns);
        assert!(core.idle());
    }

    #[test]
    fn a_restarted_servo_keeps_its_predecessors_seqs_and_holds_until_recovered() {
        let (mut core, mut plant) = (ServoCore::new(model(), cfg()), Plant::new());
        plant.st.q_rad[1] += 0.05;
        plant.st.tcp_pose = ur_kinematics::pose_to_vec(&model().fk(&plant.st.q_rad));
        core.resume(4, 3, Some(q_obs()));
        let c = core.step(&plant.st, true, plant.now_ns);
        assert_eq!((c.cmd.cmd, core.phase()), (reg::CMD_HOLD, ExecPhase::Holding));
        let a = answered(core.offer(&action(4, plant.now_ns, ActionKind::Recover), Some(&plant.st), plant.now_ns));
        assert_eq!(a.reason, ExecReason::StaleSeq);
        // Already at the pose (killed before the arm moved): idle at once.
        let (mut core, plant) = (ServoCore::new(model(), cfg()), Plant::new());
        core.resume(4, 3, Some(q_obs()));
        core.step(&plant.st, true, plant.now_ns);
        assert!(core.idle());
        // A recovery asked of an idle servo has nothing to do: done at once.
        let a = answered(core.offer(&action(5, plant.now_ns, ActionKind::Recover), Some(&plant.st), plant.now_ns));
        assert_eq!((a.seq, a.outcome), (5, ExecOutcome::Done));
        assert_eq!(core.last_completed(), 5);
    }

    #[test]
    fn unknown_kinds_and_bad_numbers_never_plan() {
        let (mut core, plant) = (ServoCore::new(model(), cfg()), Plant::new());
        let mut a = action(1, plant.now_ns, ActionKind::PickPlace);
        a.kind = 9;
        assert!(matches!(core.offer(&a, Some(&plant.st), plant.now_ns), Offer::Answer(LastAction { reason: ExecReason::UnknownKind, .. })));
        let mut a = action(2, plant.now_ns, ActionKind::PickPlace);
        a.place_position_base_m[0] = f32::NAN;
        assert!(matches!(core.offer(&a, Some(&plant.st), plant.now_ns), Offer::Answer(LastAction { reason: ExecReason::NonFinite, .. })));
        let a = action(3, plant.now_ns, ActionKind::PickPlace);
        assert!(matches!(core.offer(&a, None, plant.now_ns), Offer::Answer(LastAction { reason: ExecReason::RtdeLost, .. })));
    }
}

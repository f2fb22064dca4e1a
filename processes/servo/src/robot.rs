//! The link to a UR controller: RTDE (state in, targets out at 500 Hz), robohitch's control
//! program uploaded to the script port, and one action's execution cycle by cycle.

use crate::motion::{joint_target, min_jerk, DownPose, MotionParams, Plan, PlanError, TargetError};
use hitch_rtde::client::{ClientError, InputRecipe, OutputRecipe, RtdeClient};
use hitch_rtde::codec::Value;
use hitch_rtde::control_registers as reg;
use shared_types::ExecPhase;
use std::time::{Duration, Instant};
use thiserror::Error;
use ur_kinematics::{vec_to_pose, UrModel};

const OUTPUTS: [&str; 11] = [
    "timestamp",
    "actual_q",
    "actual_qd",
    "actual_TCP_pose",
    "robot_mode",
    "safety_mode",
    "runtime_state",
    "safety_status_bits",
    "output_int_register_24",
    "output_int_register_25",
    "actual_digital_output_bits",
];

const INPUTS: [&str; 12] = [
    "input_int_register_24",
    "input_int_register_25",
    "input_int_register_26",
    "input_double_register_24",
    "input_double_register_25",
    "input_double_register_26",
    "input_double_register_27",
    "input_double_register_28",
    "input_double_register_29",
    "input_double_register_30",
    "input_double_register_31",
    "input_double_register_32",
];

#[derive(Debug, Error)]
pub enum LinkError {
    #[error("RTDE: {0}")]
    Rtde(#[from] ClientError),
    #[error("controller version {0:?} is not an e-Series (500 Hz RTDE needs major ≥ 5)")]
    NotESeries([u32; 4]),
    #[error("the control program did not start within {0:?} (runtime state {1})")]
    ProgramNotRunning(Duration, u32),
    #[error("no robot state for {0:?}: link lost")]
    Stale(Duration),
    #[error("protective stop (safety mode {0})")]
    ProtectiveStop(i32),
    #[error("the control program stopped")]
    ProgramStopped,
    #[error("plan: {0}")]
    Plan(#[from] PlanError),
    #[error("target: {0}")]
    Target(#[from] TargetError),
    #[error("the servo core stopped the action: {0:?}")]
    Stopped(shared_types::ExecReason),
}

/// The controller's state as last received.
#[derive(Debug, Clone, Copy, Default)]
pub struct RobotState {
    pub t_controller_s: f64,
    pub q_rad: [f64; 6],
    pub qd_rad_s: [f64; 6],
    pub tcp_pose: [f64; 6],
    pub robot_mode: i32,
    pub safety_mode: i32,
    pub runtime_state: u32,
    pub safety_status_bits: u32,
    pub program_running: bool,
    pub keepalive_echo: i32,
    pub digital_output_bits: u64,
    /// CLOCK_MONOTONIC of the receipt.
    pub t_received_ns: u64,
}

impl RobotState {
    pub fn protective_stop(&self) -> bool {
        self.safety_status_bits & (1 << 2) != 0 || self.safety_mode == 3
    }
    pub fn still(&self) -> bool {
        self.qd_rad_s.iter().all(|v| v.abs() < 1e-3)
    }
    pub fn gripper_closed(&self) -> bool {
        self.digital_output_bits & (1 << 16) != 0
    }
}

/// What to write each cycle.
#[derive(Debug, Clone, Copy)]
pub struct Command {
    pub cmd: i32,
    pub q_rad: [f64; 6],
    pub gripper_closed: bool,
    pub lookahead_s: f64,
    pub gain: f64,
    pub stop_decel_rad_s2: f64,
}

impl Command {
    pub fn hold(gripper_closed: bool) -> Command {
        Command { cmd: reg::CMD_HOLD, q_rad: [0.0; 6], gripper_closed, lookahead_s: 0.1, gain: 300.0, stop_decel_rad_s2: 4.0 }
    }
    pub fn stop(gripper_closed: bool, decel_rad_s2: f64) -> Command {
        Command { cmd: reg::CMD_STOP, stop_decel_rad_s2: decel_rad_s2, ..Command::hold(gripper_closed) }
    }
}

pub struct RobotLink {
    client: RtdeClient,
    out: OutputRecipe,
    inp: InputRecipe,
    vals: Vec<Value>,
    cmd_vals: Vec<Value>,
    keepalive: i32,
    pub state: RobotState,
    pub version: [u32; 4],
}

impl RobotLink {
    /// Connects, negotiates, sets up the recipes, uploads the control program and waits until it
    /// runs.
    pub fn connect(host: &str, rtde_port: u16, script_port: u16, timeout: Duration) -> Result<RobotLink, LinkError> {
        let mut client = RtdeClient::connect(host, rtde_port, timeout)?;
        client.negotiate_protocol()?;
        let version = client.controller_version()?;
        if version[0] < 5 {
            return Err(LinkError::NotESeries(version));
        }
        let out = client.setup_outputs(500.0, &OUTPUTS)?;
        let inp = client.setup_inputs(&INPUTS)?;
        client.start()?;
        let vals = out.types.iter().map(|t| hitch_rtde::fields::zero(*t)).collect();
        let cmd_vals = inp.types.iter().map(|t| hitch_rtde::fields::zero(*t)).collect();
        let mut link = RobotLink { client, out, inp, vals, cmd_vals, keepalive: 0, state: RobotState::default(), version };
        link.send(&Command::hold(false))?;
        hitch_rtde::client::send_script(host, script_port, hitch_rtde::CONTROL_SCRIPT, timeout)?;
        let t0 = Instant::now();
        loop {
            link.poll()?;
            link.send(&Command::hold(link.state.gripper_closed()))?;
            if link.state.runtime_state == 2 && link.state.program_running {
                return Ok(link);
            }
            if t0.elapsed() > Duration::from_secs(5) {
                return Err(LinkError::ProgramNotRunning(Duration::from_secs(5), link.state.runtime_state));
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    /// Takes the newest state the socket holds (never blocks). Returns whether it was new.
    pub fn poll(&mut self) -> Result<bool, LinkError> {
        let fresh = self.client.receive_latest(&self.out, &mut self.vals)?;
        if fresh {
            self.decode_state();
        }
        Ok(fresh)
    }

    /// Blocks for the controller's next state package (in order, none skipped): the lock-step
    /// client of a simulated controller whose time waits for it answers every cycle.
    pub fn wait_state(&mut self, timeout: Duration) -> Result<(), LinkError> {
        self.client.receive(&self.out, &mut self.vals, timeout)?;
        self.decode_state();
        Ok(())
    }

    fn decode_state(&mut self) {
        let v = &self.vals;
        let f = |i: usize| if let Value::Double(x) = v[i] { x } else { f64::NAN };
        let v6 = |i: usize| if let Value::Vector6d(x) = v[i] { x } else { [f64::NAN; 6] };
        let i32_ = |i: usize| if let Value::Int32(x) = v[i] { x } else { 0 };
        let u32_ = |i: usize| if let Value::Uint32(x) = v[i] { x } else { 0 };
        self.state = RobotState {
            t_controller_s: f(0),
            q_rad: v6(1),
            qd_rad_s: v6(2),
            tcp_pose: v6(3),
            robot_mode: i32_(4),
            safety_mode: i32_(5),
            runtime_state: u32_(6),
            safety_status_bits: u32_(7),
            program_running: i32_(8) == 1,
            keepalive_echo: i32_(9),
            digital_output_bits: if let Value::Uint64(x) = v[10] { x } else { 0 },
            t_received_ns: rt_config::clock::monotonic_ns(),
        };
    }

    /// Writes one cycle's command (and the keep-alive the program's watchdog needs).
    pub fn send(&mut self, c: &Command) -> Result<(), LinkError> {
        self.keepalive = self.keepalive.wrapping_add(1);
        let v = &mut self.cmd_vals;
        v[0] = Value::Int32(c.cmd);
        v[1] = Value::Int32(i32::from(c.gripper_closed));
        v[2] = Value::Int32(self.keepalive);
        for j in 0..6 {
            v[3 + j] = Value::Double(c.q_rad[j]);
        }
        v[9] = Value::Double(c.lookahead_s);
        v[10] = Value::Double(c.gain);
        v[11] = Value::Double(c.stop_decel_rad_s2);
        self.client.send(&self.inp, &self.cmd_vals)?;
        Ok(())
    }

    /// Ends the control program (the arm must be still).
    pub fn quit(&mut self) -> Result<(), LinkError> {
        for _ in 0..10 {
            self.send(&Command { cmd: reg::CMD_QUIT, ..Command::hold(self.state.gripper_closed()) })?;
            std::thread::sleep(Duration::from_millis(2));
        }
        Ok(())
    }

    /// [`RobotLink::quit`], then the controller's word that the program ended (`quit` only sends
    /// the request): whether a state package said so within `wait`.
    pub fn quit_confirmed(&mut self, wait: Duration) -> Result<bool, LinkError> {
        self.quit()?;
        let t0 = Instant::now();
        while t0.elapsed() < wait {
            self.poll()?;
            if !self.state.program_running {
                return Ok(true);
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        Ok(false)
    }
}

/// The largest joint offset from pointing-down a recovery fades out (a stop at full speed
/// leaves a few mrad); beyond it the servo holds where it stopped.
pub const MAX_RECOVERY_OFFSET_RAD: f64 = 0.05;

/// One action being executed: the plan and where along it the commands are.
pub struct Execution {
    plan: Plan,
    t_s: f64,
    /// The plan's joint target (IK of its pose) at the last command.
    q_cmd: [f64; 6],
    /// Joint velocity the last command implied (the acceleration check's reference).
    qd_cmd_rad_s: [f64; 6],
    /// Where the joints stood beyond the plan's start pose (a stop leaves the tool off
    /// pointing-down); faded out over `fade_s` along a minimum-jerk profile (0 for an action).
    q_offset_rad: [f64; 6],
    fade_s: f64,
    /// The joints the execution started from (for an action: the observation pose).
    q_start_rad: [f64; 6],
    /// A joint-space move that follows the plan (the recovery's way home): target joints, and
    /// once started its start joints, duration and time.
    tail_to_rad: Option<[f64; 6]>,
    tail: Option<([f64; 6], [f64; 6], f64, f64)>,
    pub phase: ExecPhase,
    pub gripper_closed: bool,
}

impl Execution {
    /// Plans from the arm's current pose (`state`) and checks the whole plan is reachable.
    pub fn new(model: &UrModel, state: &RobotState, pick_m: [f64; 3], grasp_yaw_rad: f64, theta_rad: f64, place_m: [f64; 3], p: &MotionParams) -> Result<Execution, LinkError> {
        let start = DownPose::from_iso(&vec_to_pose(&state.tcp_pose));
        let mut plan = Plan::new(start, pick_m, grasp_yaw_rad, theta_rad, place_m, p)?;
        plan.check_reachable(model, &state.q_rad)?;
        // Margin 1.0: the loop checks every cycle at 1.2, so this leaves the controller's
        // tracking 20 % of headroom.
        plan.fit_to_joint_limits(model, &state.q_rad, 0.002, 1.0)?;
        // Starts from rest: executions begin only once the arm has settled.
        Ok(Execution {
            plan,
            t_s: 0.0,
            q_cmd: state.q_rad,
            qd_cmd_rad_s: [0.0; 6],
            q_offset_rad: [0.0; 6],
            fade_s: 0.0,
            q_start_rad: state.q_rad,
            tail_to_rad: None,
            tail: None,
            phase: ExecPhase::PreGrasp,
            gripper_closed: state.gripper_closed(),
        })
    }

    /// The recovery after a stop part-way through an action ([`Plan::recovery`]): release the
    /// rope and rise where the arm stands, then a joint-space move to `home_q_rad` (the joints
    /// the action started from, the observation pose): in joint space the wrist unwinds exactly
    /// as far as it wound, whatever the yaw the action had reached.
    pub fn recover(model: &UrModel, state: &RobotState, home_q_rad: [f64; 6], p: &MotionParams) -> Result<Execution, LinkError> {
        if !home_q_rad.iter().chain(&state.q_rad).all(|v| v.is_finite()) {
            return Err(LinkError::Plan(PlanError::NonFinite));
        }
        // From the joints themselves (forward kinematics). A stop decelerates each joint on its
        // own, so the tool is left a little off pointing-down: the plan starts at the nearest
        // pointing-down pose, and the joints' offset from it fades out while the jaws open.
        let start = DownPose::from_iso(&model.fk(&state.q_rad));
        let home = DownPose::from_iso(&model.fk(&home_q_rad));
        let q_down = model.ik_nearest(&start.iso(), &state.q_rad).map_err(|why| LinkError::Plan(PlanError::Unreachable { what: "stop", why }))?;
        let q_offset_rad: [f64; 6] = std::array::from_fn(|j| state.q_rad[j] - q_down[j]);
        let worst = q_offset_rad.iter().fold(0.0f64, |m, d| m.max(d.abs()));
        if !(worst <= MAX_RECOVERY_OFFSET_RAD) {
            return Err(LinkError::Plan(PlanError::OffPlan { offset_rad: worst }));
        }
        let mut plan = Plan::recovery(start, home, p)?;
        plan.check_reachable(model, &q_down)?;
        plan.fit_to_joint_limits(model, &q_down, 0.002, 1.0)?;
        model.check_limits(&home_q_rad).map_err(|_| LinkError::Plan(PlanError::Limits { what: "observation", why: TargetError::Limits }))?;
        Ok(Execution {
            plan,
            t_s: 0.0,
            q_cmd: q_down,
            qd_cmd_rad_s: [0.0; 6],
            q_offset_rad,
            fade_s: p.open_s,
            q_start_rad: state.q_rad,
            tail_to_rad: Some(home_q_rad),
            tail: None,
            phase: ExecPhase::Open,
            gripper_closed: false,
        })
    }

    /// The TCP pose the plan starts from (for an action: the observation pose it returns to).
    pub fn start_pose(&self) -> DownPose {
        self.plan.segments().first().map_or(DownPose { p_m: [f64::NAN; 3], yaw_rad: f64::NAN }, |s| s.from)
    }

    /// The joints the execution started from (for an action: the observation pose).
    pub fn start_joints(&self) -> [f64; 6] {
        self.q_start_rad
    }

    pub fn total_s(&self) -> f64 {
        self.plan.total_s
    }

    /// The next cycle's command, or `None` when the motion is complete.
    pub fn step(&mut self, model: &UrModel, dt_s: f64) -> Result<Option<Command>, LinkError> {
        self.t_s += dt_s;
        let s = self.plan.sample(self.t_s);
        if s.done {
            return Ok(self.step_tail(model, dt_s));
        }
        // 1.2: the minimum-jerk profile stays within the joint speed and acceleration limits
        // with margin; a target beyond this is a planning error, never sent.
        (self.q_cmd, self.qd_cmd_rad_s) = joint_target(model, &s.pose, &self.q_cmd, &self.qd_cmd_rad_s, dt_s, 1.2)?;
        self.phase = s.phase;
        self.gripper_closed = s.gripper_closed;
        let fade = if self.fade_s > 0.0 { 1.0 - min_jerk(self.t_s / self.fade_s) } else { 0.0 };
        let q_rad: [f64; 6] = std::array::from_fn(|j| self.q_cmd[j] + fade * self.q_offset_rad[j]);
        Ok(Some(Command { cmd: reg::CMD_SERVO, q_rad, gripper_closed: s.gripper_closed, lookahead_s: 0.05, gain: 600.0, stop_decel_rad_s2: 4.0 }))
    }

    /// The joint-space move after the plan (if any): minimum jerk from where the plan ended to
    /// the target joints, timed so that every joint peaks at half its speed and acceleration
    /// limits (1.875·Δq/T and 5.774·Δq/T²). Gripper open.
    fn step_tail(&mut self, model: &UrModel, dt_s: f64) -> Option<Command> {
        if let Some(to) = self.tail_to_rad.take() {
            let from = self.q_cmd;
            let t = (0..6)
                .map(|j| {
                    let dq = (to[j] - from[j]).abs();
                    (1.875 * dq / (0.5 * model.limits.qd_max_rad_s[j])).max((5.774 * dq / (0.5 * model.limits.qdd_max_rad_s2[j])).sqrt())
                })
                .fold(0.05f64, f64::max);
            self.tail = Some((from, to, t, 0.0));
        }
        let (from, to, dur, t) = self.tail.as_mut()?;
        *t += dt_s;
        if *t > *dur {
            return None;
        }
        let k = min_jerk(*t / *dur);
        self.q_cmd = std::array::from_fn(|j| from[j] + k * (to[j] - from[j]));
        self.phase = ExecPhase::Return;
        self.gripper_closed = false;
        Some(Command { cmd: reg::CMD_SERVO, q_rad: self.q_cmd, gripper_closed: false, lookahead_s: 0.05, gain: 600.0, stop_decel_rad_s2: 4.0 })
    }
}

/// Runs one pick–rotate–place action on the controller at `host` to completion (arm back at its
/// start pose and still), at 500 Hz on an absolute-deadline timer, through the servo core (the
/// servo process's checks, stops and per-cycle targets). Used by `hitch servo execute`.
#[allow(clippy::too_many_arguments)]
pub fn execute_once(host: &str, rtde_port: u16, script_port: u16, model: &UrModel, pick_m: [f64; 3], grasp_yaw_rad: f64, theta_rad: f64, place_m: [f64; 3], p: &MotionParams, mut on_phase: impl FnMut(ExecPhase)) -> Result<RobotState, LinkError> {
    use crate::servo_core::{CoreConfig, Offer, PlanRequest, ServoCore};
    use shared_types::{ActionKind, ActionStatus, ActionV2, ExecOutcome};
    let mut link = RobotLink::connect(host, rtde_port, script_port, Duration::from_secs(3))?;
    // Fresh state before planning.
    let t0 = Instant::now();
    while !link.poll()? {
        link.send(&Command::hold(link.state.gripper_closed()))?;
        if t0.elapsed() > Duration::from_millis(200) {
            return Err(LinkError::Stale(Duration::from_millis(200)));
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    // This command is the action's only source: it beats every cycle.
    const SOURCE: usize = shared_types::ProcessId::Tool as usize;
    let mut core = ServoCore::new(
        *model,
        CoreConfig { dt_s: 0.002, max_observation_age_ns: u64::MAX, heartbeat_timeout_ns: 1_000_000_000, stop_decel_rad_s2: crate::STOP_DECEL_RAD_S2 },
    );
    let now = rt_config::clock::monotonic_ns();
    core.heartbeat(SOURCE, 1, now);
    // SAFETY: all-zero is a valid ActionV2 (plain numbers and text).
    let mut a: ActionV2 = unsafe { core::mem::zeroed() };
    a.header.seq = 1;
    a.header.source = SOURCE as u32;
    a.header.incarnation = 1;
    a.header.t_capture_ns = now.max(1);
    a.status = ActionStatus::Valid as u32;
    a.kind = ActionKind::PickPlace as u32;
    a.pick_position_base_m = pick_m.map(|v| v as f32);
    a.grasp_yaw_rad = grasp_yaw_rad as f32;
    a.rotation_theta_rad = theta_rad as f32;
    a.place_position_base_m = place_m.map(|v| v as f32);
    match core.offer(&a, Some(&link.state), now) {
        Offer::Plan(PlanRequest::Action { state, .. }) => {
            // The checks on the message; the plan from the command line's f64 numbers.
            let req = PlanRequest::Action { state, pick_m, grasp_yaw_rad, theta_rad, place_m };
            let exec = req.plan(model, p)?;
            core.planned(Ok(exec), &link.state, now);
            let last = core.last();
            if last.outcome != ExecOutcome::InProgress {
                return Err(LinkError::Stopped(last.reason));
            }
        }
        Offer::Plan(_) => return Err(LinkError::Stopped(shared_types::ExecReason::UnknownKind)),
        Offer::Answer(ans) if ans.reason == shared_types::ExecReason::ProtectiveStop => return Err(LinkError::ProtectiveStop(link.state.safety_mode)),
        Offer::Answer(ans) => return Err(LinkError::Stopped(ans.reason)),
    }
    let mut timer = rt_config::timer::PeriodicTimer::new(2_000_000).map_err(|_| LinkError::Stale(Duration::ZERO))?;
    let stale_after = Duration::from_millis(50);
    let mut phase = ExecPhase::Idle;
    let result = loop {
        let _ = timer.wait();
        if let Err(e) = link.poll() {
            break Err(e);
        }
        let now = rt_config::clock::monotonic_ns();
        if now.saturating_sub(link.state.t_received_ns) > stale_after.as_nanos() as u64 {
            core.link_lost();
            break Err(LinkError::Stale(stale_after));
        }
        if !link.state.program_running {
            core.link_lost();
            break Err(LinkError::ProgramStopped);
        }
        core.heartbeat(SOURCE, 1, now);
        let c = core.step(&link.state, true, now);
        if core.phase() != phase {
            phase = core.phase();
            on_phase(phase);
        }
        let last = core.last();
        match last.outcome {
            ExecOutcome::Done => {
                let _ = link.send(&c.cmd);
                break Ok(link.state);
            }
            ExecOutcome::Failed if last.reason == shared_types::ExecReason::ProtectiveStop => break Err(LinkError::ProtectiveStop(link.state.safety_mode)),
            ExecOutcome::Failed | ExecOutcome::Rejected => {
                // Decelerate along the path until still; the program's watchdog stops the arm
                // if we vanish.
                let mut c = c;
                for _ in 0..500 {
                    let _ = link.send(&c.cmd);
                    std::thread::sleep(Duration::from_millis(2));
                    let _ = link.poll();
                    c = core.step(&link.state, true, rt_config::clock::monotonic_ns());
                    if link.state.still() && core.phase() != ExecPhase::Stopping {
                        break;
                    }
                }
                break Err(LinkError::Stopped(last.reason));
            }
            _ => {}
        }
        if let Err(e) = link.send(&c.cmd) {
            break Err(e);
        }
    };
    match &result {
        Ok(_) => {
            let _ = link.quit();
        }
        Err(_) => {
            // Hold where it stopped; the program's watchdog stops it if we vanish.
            for _ in 0..50 {
                let _ = link.poll();
                let _ = link.send(&Command::stop(link.state.gripper_closed(), crate::STOP_DECEL_RAD_S2));
                std::thread::sleep(Duration::from_millis(2));
            }
        }
    }
    result
}

#[cfg(test)]
mod control_program {
    //! The program the servo uploads (`hitch_rtde::CONTROL_SCRIPT`, the file itself) against the
    //! register layout this client writes and reads: every register the script touches is the
    //! one the recipe names at that place, the command codes are the client's, and the
    //! keep-alive is echoed where the client reads it.
    use super::*;

    fn script_lines() -> Vec<&'static str> {
        hitch_rtde::CONTROL_SCRIPT.lines().map(str::trim).filter(|l| !l.starts_with('#')).collect()
    }

    fn count(pat: &str) -> usize {
        script_lines().iter().map(|l| l.matches(pat).count()).sum()
    }

    #[test]
    fn the_script_reads_and_writes_the_registers_of_the_client_recipes() {
        let s = script_lines().join("\n");
        // Inputs, in recipe order: cmd, gripper, keep-alive, q0..q5, lookahead, gain, decel.
        assert_eq!(INPUTS[0], format!("input_int_register_{}", reg::CMD));
        assert_eq!(INPUTS[1], format!("input_int_register_{}", reg::GRIPPER));
        assert_eq!(INPUTS[2], format!("input_int_register_{}", reg::KEEPALIVE));
        for j in 0..6 {
            assert_eq!(INPUTS[3 + j], format!("input_double_register_{}", reg::Q0 + j as u16));
        }
        assert_eq!(INPUTS[9], format!("input_double_register_{}", reg::LOOKAHEAD));
        assert_eq!(INPUTS[10], format!("input_double_register_{}", reg::GAIN));
        assert_eq!(INPUTS[11], format!("input_double_register_{}", reg::STOP_DECEL));
        assert!(s.contains(&format!("cmd = read_input_integer_register({})", reg::CMD)), "{s}");
        assert!(s.contains(&format!("g = read_input_integer_register({})", reg::GRIPPER)));
        let q: Vec<String> = (0..6).map(|j| format!("read_input_float_register({})", reg::Q0 + j)).collect();
        assert!(s.contains(&format!("q = [{}]", q.join(", "))), "the joint target registers: {s}");
        assert!(s.contains(&format!("servoj(q, 0, 0, 0.002, read_input_float_register({}), read_input_float_register({}))", reg::LOOKAHEAD, reg::GAIN)));
        assert!(s.contains(&format!("stopj(read_input_float_register({}))", reg::STOP_DECEL)));
        // Command codes.
        assert!(s.contains(&format!("if cmd == {}:", reg::CMD_SERVO)));
        assert!(s.contains(&format!("elif cmd == {}:", reg::CMD_STOP)));
        assert!(s.contains(&format!("elif cmd == {}:", reg::CMD_QUIT)));
        // The keep-alive: the controller's watchdog on the register the client counts, at the
        // client's rate limit; the echo where the client reads it (OUTPUTS[9]).
        assert!(s.contains(&format!("rtde_set_watchdog(\"input_int_register_{}\", {}, \"stop\")", reg::KEEPALIVE, reg::WATCHDOG_HZ)));
        assert!(s.contains(&format!("write_output_integer_register({}, read_input_integer_register({}))", reg::OUT_KEEPALIVE_ECHO, reg::KEEPALIVE)));
        assert_eq!(OUTPUTS[8], format!("output_int_register_{}", reg::OUT_RUNNING));
        assert_eq!(OUTPUTS[9], format!("output_int_register_{}", reg::OUT_KEEPALIVE_ECHO));
        assert!(s.contains(&format!("write_output_integer_register({}, 1)", reg::OUT_RUNNING)) && s.contains(&format!("write_output_integer_register({}, 0)", reg::OUT_RUNNING)));
        // No register outside the client's recipes.
        for (pat, allowed) in [
            ("read_input_integer_register(", vec![reg::CMD, reg::GRIPPER, reg::KEEPALIVE]),
            ("read_input_float_register(", (reg::Q0..=reg::STOP_DECEL).collect::<Vec<_>>()),
            ("write_output_integer_register(", vec![reg::OUT_RUNNING, reg::OUT_KEEPALIVE_ECHO]),
        ] {
            for l in script_lines() {
                for part in l.split(pat).skip(1) {
                    let n: u16 = part.split(|c: char| !c.is_ascii_digit()).next().unwrap().parse().unwrap();
                    assert!(allowed.contains(&n), "{pat}{n}) is not in the client's layout: {l}");
                }
            }
        }
        assert_eq!(count("read_input_float_register("), 9);
    }

    #[test]
    fn the_program_is_named_as_the_client_starts_it() {
        assert!(hitch_rtde::CONTROL_SCRIPT.starts_with(&format!("def {}():", hitch_rtde::CONTROL_PROGRAM_NAME)));
        assert!(hitch_rtde::CONTROL_SCRIPT.trim_end().ends_with("end"));
    }
}

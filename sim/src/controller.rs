//! A UR e-Series controller as RTDE clients see it, on a kinematic UR10e: robot/safety modes,
//! runtime state, servoj/servol tracking with lookahead and gain, the path sanity check
//! (protective stop on target jumps), `rtde_set_watchdog`, and a native stand-in for the
//! control script that the PyPI `ur-rtde` RTDEControlInterface uploads (its register handshake,
//! docs/sim.md, "The controller"). One [`Controller::step`] is one 2 ms controller cycle.

use hitch_rtde::fields::{input_double_register, input_int_register, output_int_register, slot};
use hitch_rtde::server::{CycleIo, DashboardCommand, ScriptProgram};
use ur_kinematics::{pose_to_vec, vec_to_pose, UrModel};

/// robot_mode values.
pub const ROBOT_MODE_POWER_OFF: i32 = 3;
pub const ROBOT_MODE_IDLE: i32 = 5;
pub const ROBOT_MODE_RUNNING: i32 = 7;
/// safety_mode values.
pub const SAFETY_MODE_NORMAL: i32 = 1;
pub const SAFETY_MODE_PROTECTIVE_STOP: i32 = 3;
/// runtime_state values.
pub const RUNTIME_STOPPED: u32 = 1;
pub const RUNTIME_PLAYING: u32 = 2;

/// Commands of ur_rtde's control script (input_int_register_0).
mod cmd {
    pub const NONE: i32 = 0;
    pub const SPEEDJ: i32 = 9;
    pub const SPEEDL: i32 = 10;
    pub const SERVOJ: i32 = 11;
    pub const SERVOC: i32 = 12;
    pub const SERVO_STOP: i32 = 16;
    pub const SERVOL: i32 = 24;
    pub const SET_WATCHDOG: i32 = 35;
    pub const STOP_SCRIPT: i32 = 255;
}

#[derive(Debug, Clone)]
pub struct ControllerConfig {
    pub cycle_s: f64,
    pub q_initial_rad: [f64; 6],
    /// Hardware acceleration limit of the joint servos while tracking servo targets (servoj
    /// ignores its own a/v arguments).
    pub servo_accel_rad_s2: f64,
    /// Path sanity check: a servo target implying more than this joint speed relative to the
    /// last target (or to the actual position for the first one) is a protective stop.
    pub max_target_speed_rad_s: f64,
    /// Log routine events (program started/stopped); protective stops are always logged.
    pub log_events: bool,
}

impl Default for ControllerConfig {
    #[allow(clippy::approx_constant)]
    fn default() -> Self {
        ControllerConfig {
            cycle_s: 0.002,
            // Elbow up, tool pointing down over the table in front of the base. (−1.570796, not
            // FRAC_PI_2: recorded runs start from this exact pose.)
            q_initial_rad: [0.0, -1.9, 1.9, -1.570_796, -1.570_796, 0.0],
            servo_accel_rad_s2: 15.0,
            max_target_speed_rad_s: 20.0,
            log_events: true,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Motion {
    Hold,
    /// Track a joint target (servoj / servol) with the given lookahead time and gain.
    Servo { q_target: [f64; 6], lookahead_s: f64, gain: f64 },
    /// Decelerate every joint to rest at `decel`.
    Stopping { decel_rad_s2: f64 },
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Program {
    None,
    /// The ur-rtde control script, emulated natively.
    RtdeControl { last_cmd: i32, executed: bool },
    /// robohitch's control program (`rtde/scripts/robohitch_control.script`), emulated natively.
    Robohitch { gripper: i32 },
}

#[derive(Debug, Clone, Copy)]
struct Watchdog {
    register: u16,
    min_hz: f64,
    /// Cycle of the first check, so a fresh watchdog is not already expired.
    armed_cycle: u64,
}

/// Why the controller stopped a program or the arm (also logged).
#[derive(Debug, Clone, PartialEq)]
pub enum ControllerEvent {
    ProgramStarted(String),
    ProgramStopped(String),
    ProtectiveStop(String),
    UnsupportedScript(String),
}

pub struct Controller {
    cfg: ControllerConfig,
    model: UrModel,
    q: [f64; 6],
    qd: [f64; 6],
    qdd: [f64; 6],
    q_target: [f64; 6],
    motion: Motion,
    program: Program,
    watchdog: Option<Watchdog>,
    robot_mode: i32,
    safety_mode: i32,
    time_s: f64,
    cycle: u64,
    events: Vec<ControllerEvent>,
    /// Wall time since the previous cycle when the host paced it (real-time mode), s.
    wall_dt_s: f64,
}

impl Controller {
    pub fn new(cfg: ControllerConfig, model: UrModel) -> Controller {
        let q = cfg.q_initial_rad;
        Controller {
            cfg,
            model,
            q,
            qd: [0.0; 6],
            qdd: [0.0; 6],
            q_target: q,
            motion: Motion::Hold,
            program: Program::None,
            watchdog: None,
            robot_mode: ROBOT_MODE_RUNNING,
            safety_mode: SAFETY_MODE_NORMAL,
            time_s: 0.0,
            cycle: 0,
            events: Vec::new(),
            wall_dt_s: 0.0,
        }
    }

    /// Real-time mode: the wall time since the previous cycle. A real controller never runs
    /// late; this one can (a loaded host), and then a client streaming on the wall clock has
    /// moved on by several cycles' worth: the path sanity check judges a target's jump over
    /// the time that really passed, never less than one cycle, so the sim's own lateness is
    /// not the client's protective stop.
    pub fn note_wall_elapsed(&mut self, s: f64) {
        self.wall_dt_s = if s.is_finite() { s.max(0.0) } else { 0.0 };
    }

    pub fn q_rad(&self) -> [f64; 6] {
        self.q
    }
    pub fn qd_rad_s(&self) -> [f64; 6] {
        self.qd
    }
    pub fn model(&self) -> &UrModel {
        &self.model
    }
    pub fn time_s(&self) -> f64 {
        self.time_s
    }
    pub fn protective_stop(&self) -> bool {
        self.safety_mode == SAFETY_MODE_PROTECTIVE_STOP
    }
    pub fn program_running(&self) -> bool {
        self.program != Program::None
    }
    /// Events since the last call.
    pub fn drain_events(&mut self) -> Vec<ControllerEvent> {
        std::mem::take(&mut self.events)
    }

    /// One controller cycle: read inputs, run the program, move the joints, write outputs.
    pub fn step(&mut self, io: &mut CycleIo<'_>) {
        self.cycle = io.cycle;
        while let Some(c) = io.take_dashboard() {
            self.dashboard(c);
        }
        while let Some(p) = io.take_script() {
            self.load_script(p);
        }
        self.check_watchdog(io);
        self.run_program(io);
        self.integrate();
        self.time_s += self.cfg.cycle_s;
        self.write_outputs(io);
    }

    fn event(&mut self, e: ControllerEvent) {
        // Program start/stop is routine in batch runs; everything else is always logged.
        let routine = matches!(e, ControllerEvent::ProgramStarted(_) | ControllerEvent::ProgramStopped(_));
        if self.cfg.log_events || !routine {
            eprintln!("[sim-controller] t={:.3}s {e:?}", self.time_s);
        }
        self.events.push(e);
    }

    fn dashboard(&mut self, c: DashboardCommand) {
        match c {
            DashboardCommand::Stop | DashboardCommand::Pause => self.stop_program("dashboard stop"),
            DashboardCommand::PowerOff => {
                self.stop_program("power off");
                self.robot_mode = ROBOT_MODE_POWER_OFF;
                self.qd = [0.0; 6];
                self.motion = Motion::Hold;
            }
            DashboardCommand::PowerOn => {
                if self.robot_mode == ROBOT_MODE_POWER_OFF {
                    self.robot_mode = ROBOT_MODE_IDLE;
                }
            }
            DashboardCommand::BrakeRelease => self.robot_mode = ROBOT_MODE_RUNNING,
            DashboardCommand::UnlockProtectiveStop => {
                if self.safety_mode == SAFETY_MODE_PROTECTIVE_STOP && self.is_still() {
                    self.safety_mode = SAFETY_MODE_NORMAL;
                }
            }
            DashboardCommand::Play | DashboardCommand::CloseSafetyPopup | DashboardCommand::RestartSafety => {}
        }
    }

    fn load_script(&mut self, p: ScriptProgram) {
        if p.name == "rtde_control" {
            if self.robot_mode != ROBOT_MODE_RUNNING || self.protective_stop() {
                self.event(ControllerEvent::UnsupportedScript("robot not running: program not started".into()));
                return;
            }
            // A new program replaces the running one, as on a controller.
            self.stop_motion_hold();
            self.program = Program::RtdeControl { last_cmd: -1, executed: false };
            self.watchdog = None;
            self.event(ControllerEvent::ProgramStarted(p.name));
        } else if p.name == hitch_rtde::CONTROL_PROGRAM_NAME {
            if self.robot_mode != ROBOT_MODE_RUNNING || self.protective_stop() {
                self.event(ControllerEvent::UnsupportedScript("robot not running: program not started".into()));
                return;
            }
            self.stop_motion_hold();
            self.program = Program::Robohitch { gripper: -1 };
            // The program's first line: rtde_set_watchdog("input_int_register_26", 5, "stop").
            self.watchdog = Some(Watchdog { register: hitch_rtde::control_registers::KEEPALIVE, min_hz: hitch_rtde::control_registers::WATCHDOG_HZ, armed_cycle: self.cycle });
            self.event(ControllerEvent::ProgramStarted(p.name));
        } else if p.name.is_empty() && p.text.starts_with("stop") {
            self.stop_program("script statement");
        } else {
            let what = if p.name.is_empty() { p.text.chars().take(60).collect() } else { p.name };
            self.event(ControllerEvent::UnsupportedScript(what));
        }
    }

    fn stop_motion_hold(&mut self) {
        self.motion = if self.is_still() { Motion::Hold } else { Motion::Stopping { decel_rad_s2: 10.0 } };
    }

    fn stop_program(&mut self, why: &str) {
        if self.program != Program::None {
            self.program = Program::None;
            self.watchdog = None;
            self.stop_motion_hold();
            self.event(ControllerEvent::ProgramStopped(why.to_string()));
        }
    }

    fn protective(&mut self, why: String) {
        self.safety_mode = SAFETY_MODE_PROTECTIVE_STOP;
        self.program = Program::None;
        self.watchdog = None;
        // A protective stop brakes hard (stop category 2 on UR: a controlled stop).
        self.motion = Motion::Stopping { decel_rad_s2: 20.0 };
        self.event(ControllerEvent::ProtectiveStop(why));
    }

    fn check_watchdog(&mut self, io: &CycleIo<'_>) {
        let Some(w) = self.watchdog else { return };
        let last = io.last_write_cycle(input_int_register(w.register)).max(w.armed_cycle);
        let allowed_cycles = (1.0 / (w.min_hz * self.cfg.cycle_s)).ceil() as u64;
        if io.cycle.saturating_sub(last) > allowed_cycles {
            self.stop_program("RTDE watchdog: the watched input register was not updated in time");
        }
    }

    fn run_program(&mut self, io: &mut CycleIo<'_>) {
        if let Program::Robohitch { gripper } = self.program {
            self.run_robohitch(io, gripper);
            return;
        }
        let Program::RtdeControl { last_cmd, executed } = self.program else {
            return;
        };
        let t = &*io.table;
        let c = t.i32(input_int_register(0));
        let d = |i: u16| t.f64(input_double_register(i));
        let new_cmd = c != last_cmd;
        let mut executed = executed && !new_cmd;
        let mut reply = 1; // ready
        match c {
            cmd::NONE => {}
            cmd::SERVOJ | cmd::SERVOL => {
                let target: [f64; 6] = std::array::from_fn(|i| d(i as u16));
                let (lookahead_s, gain) = (d(9), d(10));
                let q_target = if c == cmd::SERVOJ {
                    Some(target)
                } else {
                    let seed = match self.motion {
                        Motion::Servo { q_target, .. } => q_target,
                        _ => self.q,
                    };
                    if target.iter().all(|x| x.is_finite()) {
                        self.model.ik_nearest(&vec_to_pose(&target), &seed).ok()
                    } else {
                        None
                    }
                };
                match q_target {
                    Some(q) => self.servo(q, lookahead_s, gain),
                    None => self.protective(format!("servo target {target:?} is not reachable")),
                }
            }
            cmd::SERVO_STOP => {
                if !executed {
                    let a = d(0);
                    self.motion = Motion::Stopping { decel_rad_s2: if a.is_finite() && a > 0.0 { a } else { 10.0 } };
                    executed = true;
                }
                reply = if self.is_still() { 2 } else { 1 };
            }
            cmd::SET_WATCHDOG => {
                if !executed {
                    let f = d(0);
                    self.watchdog = (f.is_finite() && f > 0.0).then_some(Watchdog { register: 0, min_hz: f, armed_cycle: io.cycle });
                    executed = true;
                }
                reply = 2;
            }
            cmd::STOP_SCRIPT => {
                io.table.set_i32(output_int_register(0), 2);
                self.stop_program("stopScript");
                return;
            }
            cmd::SPEEDJ | cmd::SPEEDL | cmd::SERVOC => {
                self.stop_program(&format!("command {c} is not emulated"));
                return;
            }
            other => {
                if new_cmd {
                    self.stop_program(&format!("command {other} is not emulated"));
                    return;
                }
            }
        }
        if let Program::RtdeControl { .. } = self.program {
            self.program = Program::RtdeControl { last_cmd: c, executed };
        }
        io.table.set_i32(output_int_register(0), reply);
    }

    fn run_robohitch(&mut self, io: &mut CycleIo<'_>, gripper: i32) {
        use hitch_rtde::control_registers as r;
        let t = &mut *io.table;
        let cmd = t.i32(input_int_register(r::CMD));
        let g = t.i32(input_int_register(r::GRIPPER));
        if g != gripper {
            // set_tool_digital_out(0, g == 1): tool outputs are bits 16.. of the output bits.
            let bits = t.u64(slot::ACTUAL_DIGITAL_OUTPUT_BITS);
            t.set_u64(slot::ACTUAL_DIGITAL_OUTPUT_BITS, if g == 1 { bits | (1 << 16) } else { bits & !(1 << 16) });
            self.program = Program::Robohitch { gripper: g };
        }
        let echo = t.i32(input_int_register(r::KEEPALIVE));
        t.set_i32(output_int_register(r::OUT_KEEPALIVE_ECHO), echo);
        t.set_i32(output_int_register(r::OUT_RUNNING), 1);
        let d = |i: u16| t.f64(input_double_register(i));
        match cmd {
            r::CMD_SERVO => {
                let q: [f64; 6] = std::array::from_fn(|i| d(r::Q0 + i as u16));
                let (la, gain) = (d(r::LOOKAHEAD), d(r::GAIN));
                self.servo(q, la, gain);
            }
            r::CMD_STOP => {
                let a = d(r::STOP_DECEL);
                if !matches!(self.motion, Motion::Stopping { .. } | Motion::Hold) {
                    self.motion = Motion::Stopping { decel_rad_s2: if a.is_finite() && a > 0.0 { a } else { 4.0 } };
                }
            }
            r::CMD_QUIT => {
                io.table.set_i32(output_int_register(r::OUT_RUNNING), 0);
                self.stop_program("robohitch_control: quit");
            }
            _ => {
                // No servoj call this cycle: the arm stops along its path.
                if matches!(self.motion, Motion::Servo { .. }) {
                    self.motion = Motion::Stopping { decel_rad_s2: 4.0 };
                }
            }
        }
    }

    /// Path sanity check, then track.
    fn servo(&mut self, q_target: [f64; 6], lookahead_s: f64, gain: f64) {
        if self.protective_stop() {
            return;
        }
        if !q_target.iter().all(|q| q.is_finite()) {
            self.protective(format!("servo target {q_target:?} is not finite"));
            return;
        }
        if let Err(e) = self.model.limits.check(&q_target) {
            self.protective(format!("servo target outside joint limits: {e}"));
            return;
        }
        let reference = match self.motion {
            Motion::Servo { q_target, .. } => q_target,
            _ => self.q,
        };
        let step = ur_kinematics::max_joint_step_rad(&reference, &q_target);
        let dt = self.cfg.cycle_s.max(self.wall_dt_s);
        if step / dt > self.cfg.max_target_speed_rad_s {
            self.protective(format!(
                "path sanity check: target jump of {step:.3} rad in {:.1} ms ({:.0} rad/s)",
                dt * 1e3,
                step / dt
            ));
            return;
        }
        // URScript ranges: lookahead 0.03..0.2 s, gain 100..2000.
        let lookahead_s = if lookahead_s.is_finite() { lookahead_s.clamp(0.03, 0.2) } else { 0.1 };
        let gain = if gain.is_finite() { gain.clamp(100.0, 2000.0) } else { 300.0 };
        self.motion = Motion::Servo { q_target, lookahead_s, gain };
    }

    fn is_still(&self) -> bool {
        self.qd.iter().all(|v| v.abs() < 1e-4)
    }

    /// Joint dynamics: servo tracking is a first-order response with time constant
    /// τ = lookahead · 300 / gain (longer lookahead and lower gain are smoother and lag more,
    /// as on a UR), limited by joint speed and the servo acceleration limit.
    fn integrate(&mut self) {
        let dt = self.cfg.cycle_s;
        let lim = &self.model.limits;
        let prev = self.qd;
        match self.motion {
            Motion::Hold => self.qd = [0.0; 6],
            Motion::Servo { q_target, lookahead_s, gain } => {
                self.q_target = q_target;
                let tau = (lookahead_s * 300.0 / gain).max(dt);
                for j in 0..6 {
                    let v_des = ((q_target[j] - self.q[j]) / tau).clamp(-lim.qd_max_rad_s[j], lim.qd_max_rad_s[j]);
                    let dv_max = self.cfg.servo_accel_rad_s2 * dt;
                    // Never overshoot the target within one cycle.
                    let v = (prev[j] + (v_des - prev[j]).clamp(-dv_max, dv_max)).clamp(-lim.qd_max_rad_s[j], lim.qd_max_rad_s[j]);
                    self.qd[j] = if (q_target[j] - self.q[j]).abs() < (v * dt).abs() { (q_target[j] - self.q[j]) / dt } else { v };
                }
            }
            Motion::Stopping { decel_rad_s2 } => {
                let dv = decel_rad_s2 * dt;
                for j in 0..6 {
                    let v = prev[j];
                    self.qd[j] = if v.abs() <= dv { 0.0 } else { v - dv * v.signum() };
                }
                if self.is_still() {
                    self.motion = Motion::Hold;
                    self.q_target = self.q;
                }
            }
        }
        for j in 0..6 {
            self.qdd[j] = (self.qd[j] - prev[j]) / dt;
            self.q[j] += self.qd[j] * dt;
        }
        if matches!(self.motion, Motion::Hold) {
            self.q_target = self.q;
        }
    }

    fn write_outputs(&self, io: &mut CycleIo<'_>) {
        let t = &mut *io.table;
        let tcp = self.model.fk(&self.q);
        let tcp_target = self.model.fk(&self.q_target);
        t.set_f64(slot::TIMESTAMP, self.time_s);
        t.set_v6(slot::ACTUAL_Q, self.q);
        t.set_v6(slot::ACTUAL_QD, self.qd);
        t.set_v6(slot::TARGET_Q, self.q_target);
        t.set_v6(slot::TARGET_QD, self.qd);
        t.set_v6(slot::TARGET_QDD, self.qdd);
        t.set_v6(slot::ACTUAL_TCP_POSE, pose_to_vec(&tcp));
        t.set_v6(slot::TARGET_TCP_POSE, pose_to_vec(&tcp_target));
        let jac = self.model.jacobian(&self.q);
        let qd = nalgebra::Vector6::from_row_slice(&self.qd);
        let twist = jac * qd;
        let twist: [f64; 6] = std::array::from_fn(|i| twist[i]);
        t.set_v6(slot::ACTUAL_TCP_SPEED, twist);
        t.set_v6(slot::TARGET_TCP_SPEED, twist);
        let elbow = self.model.fk_all(&self.q)[3].translation.vector;
        t.set_v3(slot::ELBOW_POSITION, [elbow.x, elbow.y, elbow.z]);
        t.set_v6(slot::JOINT_TEMPERATURES, [32.0; 6]);
        t.set_f64(slot::ACTUAL_EXECUTION_TIME, 0.3);
        t.set_i32(slot::ROBOT_MODE, self.robot_mode);
        t.set(slot::JOINT_MODE, hitch_rtde::codec::Value::Vector6Int32([if self.robot_mode == ROBOT_MODE_RUNNING { 253 } else { 239 }; 6]));
        t.set_i32(slot::SAFETY_MODE, self.safety_mode);
        t.set_i32(slot::SAFETY_STATUS, self.safety_mode);
        let speed_fraction = t.f64(slot::TARGET_SPEED_FRACTION);
        t.set_f64(slot::SPEED_SCALING, 1.0);
        if speed_fraction == 0.0 && io.cycle == 1 {
            t.set_f64(slot::TARGET_SPEED_FRACTION, 1.0);
        }
        t.set_f64(slot::ACTUAL_MAIN_VOLTAGE, 48.0);
        t.set_f64(slot::ACTUAL_ROBOT_VOLTAGE, 48.0);
        let running = self.program != Program::None;
        t.set_u32(slot::RUNTIME_STATE, if running { RUNTIME_PLAYING } else { RUNTIME_STOPPED });
        let powered = self.robot_mode != ROBOT_MODE_POWER_OFF;
        t.set_u32(slot::ROBOT_STATUS_BITS, u32::from(powered) | (u32::from(running) << 1));
        let prot = self.protective_stop();
        // bit 0 normal mode, bit 2 protective stopped.
        t.set_u32(slot::SAFETY_STATUS_BITS, if prot { 1 << 2 } else { 1 });
        t.set_f64(slot::TOOL_TEMPERATURE, 30.0);
        io.set_program(match self.program {
            Program::None => None,
            Program::RtdeControl { .. } => Some("rtde_control"),
            Program::Robohitch { .. } => Some(hitch_rtde::CONTROL_PROGRAM_NAME),
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ctl() -> Controller {
        Controller::new(ControllerConfig::default(), crate::robot_model())
    }

    #[test]
    fn a_target_jump_is_a_protective_stop_unless_that_much_wall_time_passed() {
        let mut c = ctl();
        let mut q = c.q_rad();
        q[5] += 0.076; // 38 rad/s over one 2 ms cycle
        c.servo(q, 0.1, 300.0);
        assert!(c.protective_stop(), "a jump the client could not have meant");

        // The same jump after the sim itself ran 40 ms late: 1.9 rad/s of real time.
        let mut c = ctl();
        c.note_wall_elapsed(0.040);
        c.servo(q, 0.1, 300.0);
        assert!(!c.protective_stop());
        // Lateness never excuses a real jump: 1 rad in 40 ms is 25 rad/s.
        let mut c = ctl();
        c.note_wall_elapsed(0.040);
        let mut far = c.q_rad();
        far[5] += 1.0;
        c.servo(far, 0.1, 300.0);
        assert!(c.protective_stop());
        // Nor does a bogus elapsed time shrink the check below one cycle.
        let mut c = ctl();
        c.note_wall_elapsed(f64::NAN);
        c.servo(q, 0.1, 300.0);
        assert!(c.protective_stop());
    }
}

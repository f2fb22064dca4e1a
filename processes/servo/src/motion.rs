//! From one pick–rotate–place action to a time-parametrised TCP path and, cycle by cycle, to joint
//! targets the controller can follow: observation pose → above the pick point with the jaws across
//! the rope → descend → close → lift → transport while rotating by θ → lower at the place point →
//! open → retreat → back to the observation pose. Each segment is a minimum-jerk blend in
//! Cartesian space (position and yaw), its duration set by the speed limits; every target is
//! solved by IK nearest the previous one and checked against joint limits and the joint speed
//! limits before it is sent. Nothing here allocates.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use shared_types::ExecPhase;
use thiserror::Error;
use ur_kinematics::UrModel;

#[derive(Debug, Clone, Copy)]
pub struct MotionParams {
    /// Height above the pick/place point of the approach and retreat poses, m.
    pub hover_m: f64,
    /// TCP height above the rope centre when grasping, m (0: fingertips centred on the rope).
    pub grasp_offset_m: f64,
    /// Height of the lifted rope during transport above the place point, m.
    pub lift_m: f64,
    pub speed_m_s: f64,
    /// Speed and peak accelerations of the free moves between the observation pose and the
    /// hover poses (gripper open, above the rope): the rope is not touched there, so only the
    /// joints bound them (the plan is stretched where a joint would exceed its limits).
    pub free_speed_m_s: f64,
    pub free_accel_m_s2: f64,
    pub free_yaw_accel_rad_s2: f64,
    /// Slow speed near the rope (descend, lower).
    pub approach_speed_m_s: f64,
    pub yaw_rate_rad_s: f64,
    /// Peak TCP acceleration and yaw acceleration of a segment: with the speeds they size each
    /// segment's duration, so that joint accelerations stay inside the UR10e limits the servo
    /// checks every cycle (yaw is the last wrist joint almost one to one).
    pub accel_m_s2: f64,
    pub yaw_accel_rad_s2: f64,
    pub close_s: f64,
    pub open_s: f64,
    /// Workspace of pick/place points (base frame): x, y, z ranges.
    pub workspace_min_m: [f64; 3],
    pub workspace_max_m: [f64; 3],
}

impl Default for MotionParams {
    fn default() -> Self {
        MotionParams {
            hover_m: 0.10,
            grasp_offset_m: 0.0,
            lift_m: 0.06,
            speed_m_s: 0.20,
            // At 0.2 m/s, 0.4 m/s² and 0.75 rad/s² these two moves were 12 of an action's 22 s
            // of sim time (the demos' physics, bench/README.md); now ~6 s.
            free_speed_m_s: 0.5,
            free_accel_m_s2: 0.5,
            // Wrist 3 follows the yaw almost one to one: under its 1.4 rad/s² limit.
            free_yaw_accel_rad_s2: 1.0,
            approach_speed_m_s: 0.08,
            yaw_rate_rad_s: 1.5,
            // 0.5 m/s² left joint 3 at 1.69 rad/s² (limit 1.4 × 1.2) on 2 of 30 demonstration
            // episodes (crossed seeds 10, 14): the Cartesian bound is not a joint bound (the free
            // moves' 0.5 m/s² below relies on `fit_to_joint_limits`, which stretches them).
            accel_m_s2: 0.4,
            yaw_accel_rad_s2: 0.75,
            close_s: 0.5,
            open_s: 0.4,
            workspace_min_m: [0.2, -0.6, -0.01],
            workspace_max_m: [1.2, 0.6, 0.3],
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Error)]
pub enum PlanError {
    #[error("pick or place point is not finite")]
    NonFinite,
    #[error("{what} point {p_m:?} is outside the workspace")]
    OutsideWorkspace { what: &'static str, p_m: [f64; 3] },
    #[error("{what} pose is not reachable: {why}")]
    Unreachable { what: &'static str, why: ur_kinematics::IkError },
    #[error("{what}: no timing within the joint limits ({why})")]
    Limits { what: &'static str, why: TargetError },
    #[error("the joints stand {offset_rad:.3} rad off the nearest pointing-down pose")]
    OffPlan { offset_rad: f64 },
    #[error("{what}: the joints need {total_s:.0} s for this motion (at most {MAX_PLAN_S} s): a wrist turn or an IK branch change")]
    TooLong { what: &'static str, total_s: f64 },
}

/// The longest motion a plan may take: fitting to the joint limits stretches segments, and a
/// plan that needs more than this (a jump the limits cannot absorb) is refused, never run or
/// sampled further.
pub const MAX_PLAN_S: f64 = 60.0;

/// A TCP pose with the tool pointing down: position and yaw about the base z axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DownPose {
    pub p_m: [f64; 3],
    pub yaw_rad: f64,
}

impl DownPose {
    pub fn iso(&self) -> Isometry3<f64> {
        let r = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.yaw_rad)
            * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
        Isometry3::from_parts(Translation3::new(self.p_m[0], self.p_m[1], self.p_m[2]), r)
    }
    /// Yaw of a tool-down pose (tool z ≈ −z).
    pub fn from_iso(iso: &Isometry3<f64>) -> DownPose {
        let x = iso.rotation * Vector3::x();
        let t = iso.translation.vector;
        DownPose { p_m: [t.x, t.y, t.z], yaw_rad: x.y.atan2(x.x) }
    }
}

#[derive(Debug, Clone, Copy)]
pub struct Segment {
    pub phase: ExecPhase,
    pub from: DownPose,
    pub to: DownPose,
    pub duration_s: f64,
    pub gripper_closed: bool,
}

pub const MAX_SEGMENTS: usize = 10;

/// The whole motion of one action.
#[derive(Debug, Clone, Copy)]
pub struct Plan {
    segs: [Segment; MAX_SEGMENTS],
    n: usize,
    pub total_s: f64,
}

/// Where the motion is at time t.
#[derive(Debug, Clone, Copy)]
pub struct Sample {
    pub pose: DownPose,
    pub gripper_closed: bool,
    pub phase: ExecPhase,
    pub done: bool,
}

pub fn min_jerk(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
}

fn wrap_pi(a: f64) -> f64 {
    (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

/// The free moves: observation pose → above the pick, and back from above the place (gripper
/// open, the rope untouched), timed by the `free_*` limits.
pub fn is_free_move(phase: ExecPhase) -> bool {
    matches!(phase, ExecPhase::PreGrasp | ExecPhase::Return)
}

impl Plan {
    /// `start`: the TCP now (the observation pose); the plan ends back there.
    pub fn new(start: DownPose, pick_m: [f64; 3], grasp_yaw_rad: f64, theta_rad: f64, place_m: [f64; 3], p: &MotionParams) -> Result<Plan, PlanError> {
        let scalars = [grasp_yaw_rad, theta_rad, start.yaw_rad];
        let finite = pick_m.iter().chain(&place_m).chain(&scalars).chain(&start.p_m).all(|v| v.is_finite());
        if !finite {
            return Err(PlanError::NonFinite);
        }
        for (what, q) in [("pick", pick_m), ("place", place_m)] {
            if (0..3).any(|i| q[i] < p.workspace_min_m[i] || q[i] > p.workspace_max_m[i]) {
                return Err(PlanError::OutsideWorkspace { what, p_m: q });
            }
        }
        // The jaws close along the tool y axis; perception's grasp yaw is the closing direction
        // (across the rope), so the tool yaw is that plus 90°, wrapped near the start yaw.
        let yaw_pick = start.yaw_rad + wrap_pi(grasp_yaw_rad + std::f64::consts::FRAC_PI_2 - start.yaw_rad);
        let yaw_place = yaw_pick + theta_rad;
        let above = |q: [f64; 3], h: f64, yaw: f64| DownPose { p_m: [q[0], q[1], q[2] + h], yaw_rad: yaw };
        let grasp = above(pick_m, p.grasp_offset_m, yaw_pick);
        let pre = above(pick_m, p.hover_m, yaw_pick);
        let lift = above(pick_m, p.lift_m, yaw_pick);
        let carry = above(place_m, p.lift_m, yaw_place);
        let put = above(place_m, p.grasp_offset_m, yaw_place);
        let post = above(place_m, p.hover_m, yaw_place);
        let mut plan = Plan::empty(start);
        let mut push = |phase, from: DownPose, to: DownPose, speed: f64, closed: bool, dwell_s: f64| plan.push(phase, from, to, speed, closed, dwell_s, p);
        push(ExecPhase::PreGrasp, start, pre, p.free_speed_m_s, false, 0.0);
        push(ExecPhase::Descend, pre, grasp, p.approach_speed_m_s, false, 0.0);
        push(ExecPhase::Close, grasp, grasp, 1.0, true, p.close_s);
        push(ExecPhase::Lift, grasp, lift, p.approach_speed_m_s, true, 0.0);
        push(ExecPhase::Transport, lift, carry, p.speed_m_s, true, 0.0);
        push(ExecPhase::Lower, carry, put, p.approach_speed_m_s, true, 0.0);
        push(ExecPhase::Open, put, put, 1.0, false, p.open_s);
        push(ExecPhase::Retreat, put, post, p.approach_speed_m_s, false, 0.0);
        push(ExecPhase::Return, post, start, p.free_speed_m_s, false, 0.0);
        Ok(plan)
    }

    /// The first part of the way back after an action was stopped part-way (its source died):
    /// release the rope where the arm stands, then rise `hover_m` straight up (at most to
    /// `home`'s height, at least where it is). Gripper open throughout. The move home follows
    /// in joint space (`robot::Execution::recover`).
    pub fn recovery(start: DownPose, home: DownPose, p: &MotionParams) -> Result<Plan, PlanError> {
        let finite = start.p_m.iter().chain(&home.p_m).chain(&[start.yaw_rad, home.yaw_rad]).all(|v| v.is_finite());
        if !finite {
            return Err(PlanError::NonFinite);
        }
        let up_z = (start.p_m[2] + p.hover_m).min(home.p_m[2]).max(start.p_m[2]);
        let up = DownPose { p_m: [start.p_m[0], start.p_m[1], up_z], yaw_rad: start.yaw_rad };
        let mut plan = Plan::empty(start);
        plan.push(ExecPhase::Open, start, start, 1.0, false, p.open_s, p);
        plan.push(ExecPhase::Retreat, start, up, p.approach_speed_m_s, false, 0.0, p);
        Ok(plan)
    }

    fn empty(start: DownPose) -> Plan {
        Plan { segs: [Segment { phase: ExecPhase::Idle, from: start, to: start, duration_s: 0.0, gripper_closed: false }; MAX_SEGMENTS], n: 0, total_s: 0.0 }
    }

    /// Appends one minimum-jerk segment, timed by the speed and acceleration limits of its kind.
    #[allow(clippy::too_many_arguments)]
    fn push(&mut self, phase: ExecPhase, from: DownPose, to: DownPose, speed: f64, closed: bool, dwell_s: f64, p: &MotionParams) {
        let d = ((0..3).map(|i| (to.p_m[i] - from.p_m[i]).powi(2)).sum::<f64>()).sqrt();
        let dyaw = (to.yaw_rad - from.yaw_rad).abs();
        let (accel, yaw_accel) = if is_free_move(phase) { (p.free_accel_m_s2, p.free_yaw_accel_rad_s2) } else { (p.accel_m_s2, p.yaw_accel_rad_s2) };
        // Minimum jerk peaks at 1.875× the mean speed and at 5.774·D/T² in acceleration:
        // size the duration for both peaks, in translation and in yaw.
        let t = (1.875 * d / speed)
            .max(1.875 * dyaw / p.yaw_rate_rad_s)
            .max((5.774 * d / accel).sqrt())
            .max((5.774 * dyaw / yaw_accel).sqrt())
            .max(dwell_s)
            .max(0.05);
        self.segs[self.n] = Segment { phase, from, to, duration_s: t, gripper_closed: closed };
        self.n += 1;
        self.total_s += t;
    }

    pub fn segments(&self) -> &[Segment] {
        &self.segs[..self.n]
    }

    pub fn sample(&self, t_s: f64) -> Sample {
        let mut t = t_s.max(0.0);
        for s in self.segments() {
            if t <= s.duration_s {
                let k = min_jerk(t / s.duration_s);
                let lerp = |a: f64, b: f64| a + k * (b - a);
                let pose = DownPose {
                    p_m: [lerp(s.from.p_m[0], s.to.p_m[0]), lerp(s.from.p_m[1], s.to.p_m[1]), lerp(s.from.p_m[2], s.to.p_m[2])],
                    yaw_rad: lerp(s.from.yaw_rad, s.to.yaw_rad),
                };
                return Sample { pose, gripper_closed: s.gripper_closed, phase: s.phase, done: false };
            }
            t -= s.duration_s;
        }
        let last = self.segs[self.n.saturating_sub(1)];
        Sample { pose: last.to, gripper_closed: false, phase: ExecPhase::Return, done: true }
    }

    /// Runs the whole plan at `dt_s` through the per-cycle joint limits (speed and, from the
    /// previous cycle's joint velocity, acceleration, both × `margin` — use a stricter margin
    /// than the loop's) and stretches each segment whose joints would exceed them by what the
    /// worst excess needs (speed ∝ 1/T, acceleration ∝ 1/T²): the Cartesian speed and
    /// acceleration bounds are not joint bounds near some poses. Repeats until every cycle
    /// passes (at most 8 rounds). Returns the rounds that stretched something. Allocation-free;
    /// ~9000 IK solutions a round for a typical action.
    pub fn fit_to_joint_limits(&mut self, model: &UrModel, q_start: &[f64; 6], dt_s: f64, margin: f64) -> Result<u32, PlanError> {
        const ROUNDS: u32 = 8;
        for round in 0..=ROUNDS {
            let mut q = *q_start;
            let mut qd = [0.0; 6];
            let mut t = 0.0;
            // Per segment: the factor its duration needs (1 = within the limits).
            let mut need = [1.0f64; MAX_SEGMENTS];
            let mut worst: Option<(usize, TargetError)> = None;
            loop {
                t += dt_s;
                let s = self.sample(t);
                if s.done {
                    break;
                }
                let q1 = model.ik_nearest(&s.pose.iso(), &q).map_err(|why| PlanError::Unreachable { what: phase_name(s.phase), why })?;
                model.check_limits(&q1).map_err(|_| PlanError::Limits { what: phase_name(s.phase), why: TargetError::Limits })?;
                let i = self.segment_at(t);
                for j in 0..6 {
                    let qd1 = (q1[j] - q[j]) / dt_s;
                    let speed = qd1.abs() / (model.limits.qd_max_rad_s[j] * margin);
                    let accel = ((qd1 - qd[j]).abs() / dt_s) / (model.limits.qdd_max_rad_s2[j] * margin);
                    let k = speed.max(accel.sqrt());
                    if k > need[i] {
                        need[i] = k;
                        worst = Some((
                            i,
                            if speed >= accel.sqrt() {
                                TargetError::Jump { joint: j, step_rad: (q1[j] - q[j]).abs(), limit_rad: model.limits.qd_max_rad_s[j] * dt_s * margin }
                            } else {
                                TargetError::Accel { joint: j, accel_rad_s2: (qd1 - qd[j]).abs() / dt_s, limit_rad_s2: model.limits.qdd_max_rad_s2[j] * margin }
                            },
                        ));
                    }
                    qd[j] = qd1;
                }
                q = q1;
            }
            let Some((i, e)) = worst else { return Ok(round) };
            if round == ROUNDS {
                return Err(PlanError::Limits { what: phase_name(self.segs[i].phase), why: e });
            }
            for (seg, k) in self.segs[..self.n].iter_mut().zip(need) {
                if k > 1.0 {
                    let k = (k * 1.02).min(4.0);
                    self.total_s += seg.duration_s * (k - 1.0);
                    seg.duration_s *= k;
                }
            }
            if !(self.total_s <= MAX_PLAN_S) {
                return Err(PlanError::TooLong { what: phase_name(self.segs[i].phase), total_s: self.total_s });
            }
        }
        Ok(ROUNDS)
    }

    /// Index of the segment running at time `t_s`.
    fn segment_at(&self, t_s: f64) -> usize {
        let mut t = t_s.max(0.0);
        for (i, s) in self.segments().iter().enumerate() {
            if t <= s.duration_s {
                return i;
            }
            t -= s.duration_s;
        }
        self.n.saturating_sub(1)
    }

    /// Checks every segment end is reachable from `q_start` (IK chained nearest the last).
    pub fn check_reachable(&self, model: &UrModel, q_start: &[f64; 6]) -> Result<(), PlanError> {
        let mut q = *q_start;
        for s in self.segments() {
            q = model.ik_nearest(&s.to.iso(), &q).map_err(|why| PlanError::Unreachable { what: phase_name(s.phase), why })?;
        }
        Ok(())
    }
}

fn phase_name(p: ExecPhase) -> &'static str {
    match p {
        ExecPhase::PreGrasp => "pre-grasp",
        ExecPhase::Descend => "grasp",
        ExecPhase::Lift => "lift",
        ExecPhase::Transport => "transport",
        ExecPhase::Lower => "place",
        ExecPhase::Retreat => "retreat",
        ExecPhase::Return => "observation",
        _ => "motion",
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Error)]
pub enum TargetError {
    #[error("IK failed: {0}")]
    Ik(#[from] ur_kinematics::IkError),
    #[error("joint {joint} would move {step_rad:.4} rad in one cycle (limit {limit_rad:.4})")]
    Jump { joint: usize, step_rad: f64, limit_rad: f64 },
    #[error("target outside the joint limits")]
    Limits,
    #[error("joint {joint} would accelerate at {accel_rad_s2:.3} rad/s² (limit {limit_rad_s2:.3})")]
    Accel { joint: usize, accel_rad_s2: f64, limit_rad_s2: f64 },
}

/// Joint target for TCP `pose` nearest `q_prev`, refused when any joint would exceed its speed
/// limit or, from the previous command's joint velocity `qd_prev_rad_s`, its acceleration limit
/// (both × `margin`) over `dt_s`: the arm never jumps or jerks. Returns the target and the joint
/// velocity it commands.
pub fn joint_target(
    model: &UrModel,
    pose: &DownPose,
    q_prev: &[f64; 6],
    qd_prev_rad_s: &[f64; 6],
    dt_s: f64,
    margin: f64,
) -> Result<([f64; 6], [f64; 6]), TargetError> {
    let q = model.ik_nearest(&pose.iso(), q_prev)?;
    model.check_limits(&q).map_err(|_| TargetError::Limits)?;
    let mut qd = [0.0; 6];
    for j in 0..6 {
        let step = (q[j] - q_prev[j]).abs();
        let limit = model.limits.qd_max_rad_s[j] * dt_s * margin;
        if !(step <= limit) {
            return Err(TargetError::Jump { joint: j, step_rad: step, limit_rad: limit });
        }
        qd[j] = (q[j] - q_prev[j]) / dt_s;
        let accel = (qd[j] - qd_prev_rad_s[j]).abs() / dt_s;
        let limit = model.limits.qdd_max_rad_s2[j] * margin;
        if !(accel <= limit) {
            return Err(TargetError::Accel { joint: j, accel_rad_s2: accel, limit_rad_s2: limit });
        }
    }
    Ok((q, qd))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> UrModel {
        UrModel::ur10e().with_tool(Isometry3::translation(0.0, 0.0, 0.232))
    }

    fn start() -> DownPose {
        DownPose { p_m: [0.6, 0.1, 0.74], yaw_rad: 0.0 }
    }

    #[test]
    fn plan_visits_pick_and_place_and_returns() {
        let p = MotionParams::default();
        let plan = Plan::new(start(), [0.7, 0.0, 0.005], 0.3, 0.5, [0.8, 0.2, 0.005], &p).unwrap();
        assert_eq!(plan.segments().len(), 9);
        let grasp = plan.segments()[2];
        assert_eq!(grasp.phase, ExecPhase::Close);
        assert!((grasp.to.p_m[0] - 0.7).abs() < 1e-12 && (grasp.to.p_m[2] - 0.005).abs() < 1e-12);
        let put = plan.segments()[5].to;
        assert!((put.p_m[0] - 0.8).abs() < 1e-12 && (put.p_m[1] - 0.2).abs() < 1e-12);
        assert!((put.yaw_rad - grasp.to.yaw_rad - 0.5).abs() < 1e-12, "rotated by θ during transport");
        let end = plan.sample(plan.total_s + 1.0);
        assert!(end.done && end.pose == start());
        // Gripper closed exactly from close to lower.
        let closed: Vec<bool> = plan.segments().iter().map(|s| s.gripper_closed).collect();
        assert_eq!(closed, [false, false, true, true, true, true, false, false, false]);
        plan.check_reachable(&model(), &rt_config::SimConfig::default().q_initial_rad).unwrap();
    }

    #[test]
    fn a_stopped_action_recovers_open_up_and_home() {
        let p = MotionParams::default();
        // Stopped mid-transport, the rope in the jaws, 6 cm over the table and rotated.
        let stopped = DownPose { p_m: [0.75, 0.05, 0.065], yaw_rad: 0.4 };
        let plan = Plan::recovery(stopped, start(), &p).unwrap();
        let phases: Vec<ExecPhase> = plan.segments().iter().map(|s| s.phase).collect();
        assert_eq!(phases, [ExecPhase::Open, ExecPhase::Retreat]);
        assert!(plan.segments().iter().all(|s| !s.gripper_closed), "the rope is released first and the jaws stay open");
        assert!(plan.segments()[0].duration_s >= p.open_s && plan.segments()[0].to == stopped, "opens where it stopped");
        let up = plan.segments()[1].to;
        assert!((up.p_m[2] - (0.065 + p.hover_m)).abs() < 1e-12 && up.p_m[0] == 0.75 && up.p_m[1] == 0.05, "straight up by hover_m: {up:?}");
        // Stopped higher than home less hover: the rise is capped at home's height, never down.
        let high = DownPose { p_m: [0.7, 0.0, 0.70], yaw_rad: 0.0 };
        let plan = Plan::recovery(high, start(), &p).unwrap();
        assert!((plan.segments()[1].to.p_m[2] - 0.74).abs() < 1e-12);
        let above = DownPose { p_m: [0.7, 0.0, 0.80], yaw_rad: 0.0 };
        assert!((Plan::recovery(above, start(), &p).unwrap().segments()[1].to.p_m[2] - 0.80).abs() < 1e-12);
        plan.check_reachable(&model(), &rt_config::SimConfig::default().q_initial_rad).unwrap();
        // From a stop mid-transport: reachable and within the joint limits once fitted.
        let q0 = rt_config::SimConfig::default().q_initial_rad;
        let home = DownPose::from_iso(&model().fk(&q0));
        let action = Plan::new(home, [0.75, 0.05, 0.005], 0.3, 0.5, [0.8, 0.2, 0.005], &p).unwrap();
        let mid = action.sample(action.segments()[..4].iter().map(|s| s.duration_s).sum::<f64>() + 0.5).pose;
        let q_mid = model().ik_nearest(&mid.iso(), &q0).unwrap();
        let mut back = Plan::recovery(mid, home, &p).unwrap();
        back.check_reachable(&model(), &q_mid).unwrap();
        back.fit_to_joint_limits(&model(), &q_mid, 0.002, 1.0).unwrap();
        assert!(all_samples_pass(&back, &q_mid, 1.2).is_ok());
        let nan = DownPose { p_m: [f64::NAN, 0.0, 0.1], yaw_rad: 0.0 };
        assert_eq!(Plan::recovery(nan, start(), &p).unwrap_err(), PlanError::NonFinite);
    }

    /// Every 2 ms sample of `plan` through the loop's joint check at `margin`.
    fn all_samples_pass(plan: &Plan, q0: &[f64; 6], margin: f64) -> Result<(), TargetError> {
        let (mut q, mut qd, mut t) = (*q0, [0.0; 6], 0.0);
        loop {
            t += 0.002;
            let s = plan.sample(t);
            if s.done {
                return Ok(());
            }
            (q, qd) = joint_target(&model(), &s.pose, &q, &qd, 0.002, margin)?;
        }
    }

    #[test]
    fn a_plan_too_fast_for_the_joints_is_stretched_until_every_cycle_passes() {
        let q0 = rt_config::SimConfig::default().q_initial_rad;
        // Five times the speeds and ten to twelve times the accelerations the defaults allow.
        let p = MotionParams { speed_m_s: 1.0, free_speed_m_s: 2.5, yaw_rate_rad_s: 7.5, accel_m_s2: 4.0, free_accel_m_s2: 6.0, yaw_accel_rad_s2: 7.5, free_yaw_accel_rad_s2: 12.0, ..MotionParams::default() };
        let mut plan = Plan::new(start(), [0.7, 0.0, 0.005], 0.3, 1.2, [0.8, 0.2, 0.005], &p).unwrap();
        assert!(all_samples_pass(&plan, &q0, 1.0).is_err(), "the test needs a plan that fails");
        let before = plan.total_s;
        let rounds = plan.fit_to_joint_limits(&model(), &q0, 0.002, 1.0).unwrap();
        assert!(rounds > 0 && plan.total_s > before);
        all_samples_pass(&plan, &q0, 1.0).unwrap();
        // Still the same path: same poses at the segment ends.
        let orig = Plan::new(start(), [0.7, 0.0, 0.005], 0.3, 1.2, [0.8, 0.2, 0.005], &p).unwrap();
        for (a, b) in plan.segments().iter().zip(orig.segments()) {
            assert_eq!((a.from, a.to, a.phase), (b.from, b.to, b.phase));
        }
        // A plan within the limits is left as it is.
        let mut ok = Plan::new(start(), [0.7, 0.0, 0.005], 0.3, 0.5, [0.8, 0.2, 0.005], &MotionParams::default()).unwrap();
        let t = ok.total_s;
        assert_eq!(ok.fit_to_joint_limits(&model(), &q0, 0.002, 1.0).unwrap(), 0);
        assert_eq!(ok.total_s, t);
    }

    #[test]
    fn the_path_never_exceeds_the_speed_limits_and_targets_never_jump() {
        let p = MotionParams::default();
        let m = model();
        let q0 = rt_config::SimConfig::default().q_initial_rad;
        let s0 = DownPose::from_iso(&m.fk(&q0));
        let plan = Plan::new(s0, [0.9, -0.3, 0.005], -1.2, 1.5, [0.4, 0.4, 0.005], &p).unwrap();
        let dt = 0.002;
        let mut q = q0;
        let mut qd = [0.0; 6];
        let mut prev = plan.sample(0.0).pose;
        let mut t = 0.0;
        while t < plan.total_s + 0.1 {
            t += dt;
            let s = plan.sample(t);
            let v = ((0..3).map(|i| (s.pose.p_m[i] - prev.p_m[i]).powi(2)).sum::<f64>()).sqrt() / dt;
            let limit = if is_free_move(s.phase) { p.free_speed_m_s } else { p.speed_m_s };
            assert!(v <= limit * 1.01, "TCP speed {v} at t {t} ({:?})", s.phase);
            // Margin 1.0: within the UR10e's speed and acceleration limits at every cycle.
            (q, qd) = joint_target(&m, &s.pose, &q, &qd, dt, 1.0).unwrap_or_else(|e| panic!("t {t}: {e}"));
            prev = s.pose;
        }
        assert!(ur_kinematics::max_joint_step_rad(&q, &q0) < 1e-6, "back at the observation pose");
    }

    // 1.5707: just inside θ's ±90° (the exact FRAC_PI_2 is the range's edge).
    #[allow(clippy::approx_constant)]
    #[test]
    fn plans_stay_within_joint_speed_and_acceleration_limits_across_the_action_space() {
        let p = MotionParams::default();
        let m = model();
        let q0 = rt_config::SimConfig::default().q_initial_rad;
        let s0 = DownPose::from_iso(&m.fk(&q0));
        let dt = 0.002;
        let picks = [[0.5, 0.0, 0.005], [0.75, 0.25, 0.005], [0.45, -0.2, 0.02]];
        let places = [[0.5, 0.01, 0.005], [0.8, -0.1, 0.005], [0.6, 0.3, 0.01]];
        let mut stretched = 0;
        for pick in picks {
            for place in places {
                for (grasp_yaw, theta) in [(0.0, 1.5707), (1.2, -1.5707), (-0.7, 0.3), (0.4, 0.0)] {
                    // As the servo executes it: fitted to the joint limits first (the free
                    // moves' Cartesian bounds are not joint bounds everywhere).
                    let mut plan = Plan::new(s0, pick, grasp_yaw, theta, place, &p).unwrap();
                    let planned: Vec<f64> = plan.segments().iter().map(|s| s.duration_s).collect();
                    if plan.fit_to_joint_limits(&m, &q0, dt, 1.0).unwrap() > 0 {
                        stretched += 1;
                    }
                    // Near the rope the plan's own bounds hold the joints: only the free moves
                    // are ever stretched, the rope's motion keeps its planned timing.
                    for (s, t) in plan.segments().iter().zip(&planned) {
                        if !is_free_move(s.phase) {
                            assert_eq!(s.duration_s, *t, "{:?} stretched: pick {pick:?} place {place:?} yaw {grasp_yaw} θ {theta}", s.phase);
                        }
                    }
                    let (mut q, mut qd) = (q0, [0.0; 6]);
                    let mut t = 0.0;
                    while t < plan.total_s + 0.05 {
                        t += dt;
                        (q, qd) = joint_target(&m, &plan.sample(t).pose, &q, &qd, dt, 1.0)
                            .unwrap_or_else(|e| panic!("pick {pick:?} place {place:?} yaw {grasp_yaw} θ {theta} t {t}: {e}"));
                    }
                }
            }
        }
        // The plan's own bounds do most of the work: few plans need stretching.
        assert!(stretched <= 36 / 4, "{stretched} of 36 plans stretched");
    }

    #[test]
    fn bad_actions_are_refused() {
        let p = MotionParams::default();
        assert_eq!(Plan::new(start(), [f64::NAN, 0.0, 0.0], 0.0, 0.0, [0.7, 0.0, 0.0], &p).unwrap_err(), PlanError::NonFinite);
        assert!(matches!(Plan::new(start(), [2.0, 0.0, 0.0], 0.0, 0.0, [0.7, 0.0, 0.0], &p), Err(PlanError::OutsideWorkspace { what: "pick", .. })));
        assert!(matches!(Plan::new(start(), [0.7, 0.0, 0.0], 0.0, 0.0, [0.7, 0.0, -0.5], &p), Err(PlanError::OutsideWorkspace { what: "place", .. })));
        // A target far from the last one is a jump, never sent.
        let m = model();
        let q0 = rt_config::SimConfig::default().q_initial_rad;
        let far = DownPose { p_m: [0.9, -0.4, 0.1], yaw_rad: 1.0 };
        assert!(matches!(joint_target(&m, &far, &q0, &[0.0; 6], 0.002, 1.0), Err(TargetError::Jump { .. })));
        // A target within the speed limit but a step change of velocity from rest is refused.
        let q1 = m.fk(&q0);
        let near = DownPose::from_iso(&Isometry3::from_parts((q1.translation.vector + nalgebra::Vector3::new(0.0002, 0.0, 0.0)).into(), q1.rotation));
        assert!(matches!(joint_target(&m, &near, &q0, &[0.0; 6], 0.002, 1.0), Err(TargetError::Accel { .. })));
        // NaN never passes as "within the limit".
        let nan = DownPose { p_m: [f64::NAN, 0.0, 0.5], yaw_rad: 0.0 };
        assert!(joint_target(&m, &nan, &q0, &[0.0; 6], 0.002, 1.0).is_err());
    }
}

//! Scripted pick–place actions executed kinematically on the [`World`] (no controller, no RTDE):
//! the ground-truth way to put the rope where a plan says, for checker calibration and tests.
//! The servo process executes the same action shape on the real path (descend → close → lift →
//! transport → lower → open → retreat).

use crate::world::{World, WorldError};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

/// One action in the policy's action space, with the route the transport takes.
#[derive(Debug, Clone)]
pub struct PickPlace {
    /// Rope arc length from the hole to the picked point, m (ground truth picks a segment).
    pub pick_arc_m: f64,
    /// Horizontal way-points of the transport (routes around the pole), then the place point.
    pub via_xy_m: Vec<[f64; 2]>,
    /// Height of each way-point (the grasped rope centre); empty: all at `transport_z_m`.
    pub via_z_m: Vec<f64>,
    pub place_xy_m: [f64; 2],
    /// Height of the grasped rope centre while transporting (the rope radius drags it on the
    /// table, which also passes under a suspended strand).
    pub transport_z_m: f64,
    /// Rotation about the vertical during transport, rad.
    pub theta_rad: f64,
    /// Rise to this height after the last way-point before moving to the place point (lays the
    /// rope over what lies between), m.
    pub exit_z_m: Option<f64>,
}

#[derive(Debug, Clone, Copy)]
pub struct ExecParams {
    pub speed_m_s: f64,
    pub hover_z_m: f64,
    pub settle_s: f64,
}

impl Default for ExecParams {
    fn default() -> Self {
        // 0.15 m/s is 0.3 mm per 2 ms step, well under a quarter of the rope radius.
        ExecParams { speed_m_s: 0.15, hover_z_m: 0.06, settle_s: 0.4 }
    }
}

/// What the interpenetration monitor saw during execution.
#[derive(Debug, Clone, Copy, Default)]
pub struct Monitor {
    pub min_segment_distance_m: f64,
    pub steps: u64,
    pub slips: u64,
}

pub struct Executor {
    pub tcp: Isometry3<f64>,
    pub params: ExecParams,
    pub monitor: Monitor,
}

pub fn down(x: f64, y: f64, z: f64, yaw: f64) -> Isometry3<f64> {
    // Tool z pointing down (rotation π about x), then yaw about the world vertical.
    let r = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw) * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
    Isometry3::from_parts(Translation3::new(x, y, z), r)
}

impl Executor {
    pub fn new(start_xy: [f64; 2], params: ExecParams) -> Executor {
        Executor {
            tcp: down(start_xy[0], start_xy[1], params.hover_z_m, 0.0),
            params,
            monitor: Monitor { min_segment_distance_m: f64::INFINITY, ..Monitor::default() },
        }
    }

    pub fn step(&mut self, w: &mut World, closed: bool) -> Result<(), WorldError> {
        w.step(&self.tcp, closed)?;
        self.monitor.steps += 1;
        if self.monitor.steps % 10 == 0 {
            self.monitor.min_segment_distance_m = self.monitor.min_segment_distance_m.min(w.min_nonadjacent_distance_m());
        }
        Ok(())
    }

    /// Straight TCP motion to `goal` (position and yaw interpolated) at the configured speed.
    pub fn move_to(&mut self, w: &mut World, goal: &Isometry3<f64>, closed: bool) -> Result<(), WorldError> {
        let start = self.tcp;
        let dist = (goal.translation.vector - start.translation.vector).norm();
        let n = ((dist / (self.params.speed_m_s * crate::world::TIMESTEP_S)).ceil() as usize).max(1);
        for i in 1..=n {
            let t = i as f64 / n as f64;
            let p = start.translation.vector.lerp(&goal.translation.vector, t);
            let r = start.rotation.slerp(&goal.rotation, t);
            self.tcp = Isometry3::from_parts(Translation3::from(p), r);
            self.step(w, closed)?;
        }
        Ok(())
    }

    pub fn wait(&mut self, w: &mut World, s: f64, closed: bool) -> Result<(), WorldError> {
        for _ in 0..(s / crate::world::TIMESTEP_S).round() as usize {
            self.step(w, closed)?;
        }
        Ok(())
    }

    /// Goes over the rope segment at arc length `arc_m` at hover height, descends onto it and
    /// closes: (the grasped point, the tool yaw, whether the grasp took, slips so far).
    fn grasp_at_arc(&mut self, w: &mut World, arc_m: f64) -> Result<(Point3<f64>, f64, bool, u64), WorldError> {
        let seg_m = w.rope().segment_m();
        let k = ((arc_m / seg_m).floor() as usize).min(w.rope().segments - 1);
        let (p0, p1) = w.segment_ends(k);
        let pick: Point3<f64> = nalgebra::center(&p0, &p1);
        let yaw = self.tcp.rotation.euler_angles().2;
        let hover = self.params.hover_z_m;
        self.move_to(w, &down(self.tcp.translation.x, self.tcp.translation.y, hover, yaw), false)?;
        self.move_to(w, &down(pick.x, pick.y, hover, yaw), false)?;
        self.move_to(w, &down(pick.x, pick.y, pick.z, yaw), false)?;
        self.step(w, true)?;
        let held = matches!(w.grasp(), crate::world::GraspState::Holding { .. });
        Ok((pick, yaw, held, w.slips))
    }

    /// Executes one action; returns whether the rope was held all the way to the place point.
    pub fn run(&mut self, w: &mut World, a: &PickPlace) -> Result<bool, WorldError> {
        let (pick, yaw, held_at_start, slips_before) = self.grasp_at_arc(w, a.pick_arc_m)?;
        let hover = self.params.hover_z_m;
        self.move_to(w, &down(pick.x, pick.y, a.transport_z_m.max(pick.z), yaw), true)?;
        let total = a.via_xy_m.len() + 1;
        for (i, xy) in a.via_xy_m.iter().enumerate() {
            let yaw_i = yaw + a.theta_rad * (i + 1) as f64 / total as f64;
            let z = a.via_z_m.get(i).copied().unwrap_or(a.transport_z_m);
            self.move_to(w, &down(xy[0], xy[1], z, yaw_i), true)?;
        }
        let z_last = match a.exit_z_m {
            Some(z) => {
                let t = self.tcp.translation.vector;
                self.move_to(w, &down(t.x, t.y, z, yaw), true)?;
                z
            }
            None => self.tcp.translation.z,
        };
        self.move_to(w, &down(a.place_xy_m[0], a.place_xy_m[1], z_last, yaw + a.theta_rad), true)?;
        let r = w.rope().diameter_m / 2.0;
        let last = self.tcp.translation.vector;
        self.move_to(w, &down(last.x, last.y, r, yaw + a.theta_rad), true)?;
        let held = held_at_start && w.slips == slips_before;
        self.step(w, false)?;
        self.move_to(w, &down(last.x, last.y, hover, yaw + a.theta_rad), false)?;
        self.wait(w, self.params.settle_s, false)?;
        self.monitor.slips = w.slips;
        Ok(held)
    }
}

impl Executor {
    /// Picks the rope at `pick_arc_m` and drags it along the table in the horizontal direction
    /// `dir` until the grasp lags its handle by `lag_m` (the rope has gone taut behind it: the
    /// pull is force-limited well inside the grasp's slip limit) or `max_m`; then lays it down
    /// and lets go. Returns (held all the way, distance pulled).
    pub fn pull_until_taut(&mut self, w: &mut World, pick_arc_m: f64, dir: [f64; 2], max_m: f64, lag_m: f64) -> Result<(bool, f64), WorldError> {
        let (pick, yaw, held_at_start, slips_before) = self.grasp_at_arc(w, pick_arc_m)?;
        let hover = self.params.hover_z_m;
        let n = dir[0].hypot(dir[1]).max(1e-12);
        let (ux, uy) = (dir[0] / n, dir[1] / n);
        let ds = self.params.speed_m_s * crate::world::TIMESTEP_S;
        let mut s = 0.0;
        while s < max_m && w.slips == slips_before && w.grasp_lag_m < lag_m {
            s += ds;
            self.tcp = down(pick.x + ux * s, pick.y + uy * s, pick.z, yaw);
            self.step(w, true)?;
        }
        let held = held_at_start && w.slips == slips_before;
        self.step(w, false)?;
        let t = self.tcp.translation.vector;
        self.move_to(w, &down(t.x, t.y, hover, yaw), false)?;
        self.wait(w, self.params.settle_s, false)?;
        self.monitor.slips = w.slips;
        Ok((held, s))
    }
}

/// Points along the arc from polar (ρ0, α0) to (ρ1, α1) about `centre`, every `step_rad`,
/// excluding the start.
pub fn arc_points(centre: [f64; 2], rho0: f64, a0: f64, rho1: f64, a1: f64, step_rad: f64) -> Vec<[f64; 2]> {
    let n = (((a1 - a0).abs() / step_rad).ceil() as usize).max(1);
    (1..=n)
        .map(|i| {
            let t = i as f64 / n as f64;
            let (rho, a) = (rho0 + t * (rho1 - rho0), a0 + t * (a1 - a0));
            [centre[0] + rho * a.cos(), centre[1] + rho * a.sin()]
        })
        .collect()
}

/// Polar helper about the pole: world xy of (ρ, α) where α is measured from the rope's exit
/// direction in the wrap sense `sense` (+1 counter-clockwise seen from above).
#[derive(Debug, Clone, Copy)]
pub struct PoleFrame {
    pub centre: [f64; 2],
    pub radius_m: f64,
    pub exit_rad: f64,
    pub sense: f64,
}

impl PoleFrame {
    pub fn xy(&self, rho: f64, alpha: f64) -> [f64; 2] {
        let a = self.exit_rad + self.sense * alpha;
        [self.centre[0] + rho * a.cos(), self.centre[1] + rho * a.sin()]
    }
    /// (ρ, α) of a world point, α in (−π, π].
    pub fn polar(&self, xy: [f64; 2]) -> (f64, f64) {
        let (dx, dy) = (xy[0] - self.centre[0], xy[1] - self.centre[1]);
        let a = (dy.atan2(dx) - self.exit_rad) * self.sense;
        (dx.hypot(dy), (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI)
    }
    /// Way-points from `from` to `to` that keep `clear_m` from the pole: straight when the chord
    /// clears it, otherwise round it along an arc (the shorter way).
    pub fn route(&self, from: [f64; 2], to: [f64; 2], clear_m: f64) -> Vec<[f64; 2]> {
        let c = Point3::new(self.centre[0], self.centre[1], 0.0);
        let a = Point3::new(from[0], from[1], 0.0);
        let b = Point3::new(to[0], to[1], 0.0);
        if crate::world::point_segment_distance(&c, &a, &b) > self.radius_m + clear_m {
            return vec![];
        }
        let (r0, a0) = self.polar(from);
        let (r1, mut a1) = self.polar(to);
        if a1 - a0 > std::f64::consts::PI {
            a1 -= std::f64::consts::TAU;
        } else if a0 - a1 > std::f64::consts::PI {
            a1 += std::f64::consts::TAU;
        }
        let rho = r0.max(r1).max(self.radius_m + clear_m + 0.01);
        let mut v = vec![self.xy(rho, a0)];
        v.extend(self.arc(rho, a0, rho, a1));
        v
    }
    pub fn arc(&self, rho0: f64, a0: f64, rho1: f64, a1: f64) -> Vec<[f64; 2]> {
        let n = (((a1 - a0).abs() / 0.2).ceil() as usize).max(1);
        (1..=n)
            .map(|i| {
                let t = i as f64 / n as f64;
                self.xy(rho0 + t * (rho1 - rho0), a0 + t * (a1 - a0))
            })
            .collect()
    }
}

/// How the scripted tie ends: the half hitch, or one of the checker's negative controls.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TieVariant {
    /// The end passes under the standing part where it hangs from the hole.
    HalfHitch,
    /// The end is carried over the standing part instead of under.
    EndOver,
    /// The turn is completed up to the standing part, the end laid beside it, not under.
    TuckSkipped,
    /// Only three quarters of a turn.
    ThreeQuarter,
}

/// The rope's vertices in a pole frame: (ρ, α, z) with α unwrapped along the rope (continuous,
/// starting in (−π, π] at the hole), so α says how far round the pole the rope has gone.
pub fn polar_centreline(w: &World, f: &PoleFrame) -> Vec<(f64, f64, f64)> {
    let mut cl = Vec::new();
    w.centreline(&mut cl);
    let mut out: Vec<(f64, f64, f64)> = Vec::with_capacity(cl.len());
    for p in &cl {
        let (rho, a) = f.polar([p[0], p[1]]);
        let a = match out.last() {
            Some(&(_, prev, _)) => prev + (a - prev + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI,
            None => a,
        };
        out.push((rho, a, p[2]));
    }
    out
}

/// The scripted half hitch, a ground-truth expert reading the live rope between actions (pole
/// frame: α from the exit direction in the wrap sense):
/// 1. lay the standing part straight out of the hole;
/// 2. carry the rope's end half way round the pole at `wrap_radius_m` (the rope behind it
///    follows loosely, it is not pulled taut round the pole);
/// 3. carry the end on round to `wrap_end_rad`;
/// 4. tuck: drag the end along the table in against the pole, under the standing part where it
///    hangs from the hole, and on past it — with the end leading, so no tail is dragged back
///    through the tuck.
///
/// The variants change step 4 (and 3 for the ¾ wrap).
#[derive(Debug, Clone, Copy)]
pub struct HalfHitchPlan {
    /// First action: the rope point at this arc length from the hole ...
    pub standing_m: f64,
    /// ... is placed here (ρ, m; α, rad): the standing part leaves the hole radially and turns
    /// back to the pole, with no slack out on the table to take up later.
    pub first_place: (f64, f64),
    /// Radius (rope centreline) at which the end is carried round, m.
    pub wrap_radius_m: f64,
    /// Where the carry stops (half way, and before the tuck), rad.
    pub wrap_half_rad: f64,
    pub wrap_end_rad: f64,
    /// Clearance of the tucked end from the pole surface (centreline radius = R + r + this), m.
    pub hug_clearance_m: f64,
    /// Where the end starts hugging the pole for the tuck, rad.
    pub tuck_in_rad: f64,
    /// How far past the standing part the end is carried, rad.
    pub tuck_past_rad: f64,
    /// Height of the carried rope centre above its resting height, m.
    pub lift_m: f64,
    /// Dressing: the end is finally pulled this far radially out along the table, taking the
    /// slack out of the turn (the grasp's force limit bounds the pull), m; 0 skips it.
    pub dress_m: f64,
    pub variant: TieVariant,
    /// Experimental, off by default (docs/sim.md, "Pull test": tried, not yet working): lay the
    /// turn from the hole first instead of action 1's straight standing part. Each (arc from
    /// the hole, α) carries that rope point round against the pole to α, so the standing side
    /// is short and the rope's bulk ends up beyond the turn, in the tail. Any number of points;
    /// actions 2–3 are skipped where the end is already that far round.
    pub lay_turn: Option<&'static [(f64, f64)]>,
    /// Experimental, off by default: instead of the fixed dress, pull the end out (at the dress
    /// speed) until the grasp lags this much (the tail has come through the nip and the turn is
    /// loaded) or `pull_through_max_m`. Used only while `dress_m > 0`.
    pub pull_through_lag_m: Option<f64>,
    pub pull_through_max_m: f64,
    /// Pull through along the wrap direction (tangent to the pole at the end) instead of
    /// radially out.
    pub pull_through_tangent: bool,
    /// Experimental, off by default: after the tuck, lift the end to this height (m) and carry it
    /// radially out to this radius (m) over whatever standing part lies between (so the end
    /// leaves the nip over the first turn rather than under it again).
    pub exit_over: Option<(f64, f64)>,
    /// +1 counter-clockwise seen from above, −1 clockwise; None: the side the free rope lies on.
    pub sense: Option<f64>,
}

impl Default for HalfHitchPlan {
    fn default() -> Self {
        HalfHitchPlan {
            standing_m: 0.12,
            first_place: (0.133, 0.0),
            wrap_radius_m: 0.09,
            wrap_half_rad: 180f64.to_radians(),
            wrap_end_rad: 290f64.to_radians(),
            hug_clearance_m: 0.004,
            tuck_in_rad: 325f64.to_radians(),
            tuck_past_rad: 55f64.to_radians(),
            lift_m: 0.015,
            dress_m: 0.06,
            variant: TieVariant::HalfHitch,
            lay_turn: None,
            pull_through_lag_m: None,
            pull_through_max_m: 0.5,
            pull_through_tangent: false,
            exit_over: None,
            sense: None,
        }
    }
}

impl HalfHitchPlan {
    /// The fourth round's snug half hitch (docs/sim.md, "Fourth round"; not the default): for a
    /// 0.5 m rope with the hole at 18 mm on [`crate::world::snug_config`]. A 5 cm hole
    /// leg placed 9 cm out, the end tucked under the hole leg and carried 150° on past it round
    /// the pole (more wrap for the capstan), lifted 5 cm and carried out to 14 cm over the
    /// first turn, then pulled through along the wrap until the grasp lags 6 mm (≤ 10 cm).
    pub fn snug() -> Self {
        HalfHitchPlan {
            standing_m: 0.05,
            first_place: (0.09, 0.0),
            tuck_past_rad: 150f64.to_radians(),
            exit_over: Some((0.14, 0.05)),
            pull_through_lag_m: Some(0.006),
            pull_through_max_m: 0.10,
            pull_through_tangent: true,
            ..HalfHitchPlan::default()
        }
    }
}

/// What a scripted tie did.
#[derive(Debug, Clone, Copy)]
pub struct TieOutcome {
    pub actions: usize,
    /// Every grasp held from pick to place (no slip).
    pub all_held: bool,
    pub sense: f64,
    /// How far the final pull-through dragged the end (0 without it), m.
    pub pulled_through_m: f64,
}

impl HalfHitchPlan {
    /// The pole frame of this tie on `w` (wrap sense resolved).
    pub fn frame(&self, w: &World) -> PoleFrame {
        let lay = w.layout();
        let mut f = PoleFrame { centre: lay.pole_xy_m, radius_m: lay.pole_radius_m, exit_rad: lay.exit_angle_rad, sense: 1.0 };
        f.sense = match self.sense {
            Some(s) => s.signum(),
            None => {
                let pc = polar_centreline(w, &f);
                let end = pc.last().map(|p| p.1).unwrap_or(0.0);
                if end >= 0.0 {
                    1.0
                } else {
                    -1.0
                }
            }
        };
        f
    }

    /// The pole frame with a given wrap sense (what [`TieOutcome::sense`] reports).
    pub fn frame_with_sense(&self, w: &World, sense: f64) -> PoleFrame {
        let lay = w.layout();
        PoleFrame { centre: lay.pole_xy_m, radius_m: lay.pole_radius_m, exit_rad: lay.exit_angle_rad, sense }
    }

    fn carry_end(&self, w: &mut World, ex: &mut Executor, f: &PoleFrame, path: &[(f64, f64, f64)]) -> Result<bool, WorldError> {
        let end_arc = w.rope().length_m - 0.5 * w.rope().segment_m();
        let pc = polar_centreline(w, f);
        let &(rho_e, a_e, _) = pc.last().expect("rope");
        self.carry_from(w, ex, f, end_arc, (rho_e, a_e), path)
    }

    /// Carries the rope point at `pick_arc_m` from the hole along `path` (ρ, α, z), from its
    /// own polar position, α interpolated (the way round the pole is the path's).
    fn carry(&self, w: &mut World, ex: &mut Executor, f: &PoleFrame, pick_arc_m: f64, path: &[(f64, f64, f64)]) -> Result<bool, WorldError> {
        let pc = polar_centreline(w, f);
        let seg_m = w.rope().segment_m();
        let k = ((pick_arc_m / seg_m).floor() as usize).min(w.rope().segments - 1);
        let start = ((pc[k].0 + pc[k + 1].0) / 2.0, (pc[k].1 + pc[k + 1].1) / 2.0);
        self.carry_from(w, ex, f, pick_arc_m, start, path)
    }

    /// [`Self::carry`] with the path's polar start (ρ, unwrapped α) given.
    fn carry_from(&self, w: &mut World, ex: &mut Executor, f: &PoleFrame, pick_arc_m: f64, start: (f64, f64), path: &[(f64, f64, f64)]) -> Result<bool, WorldError> {
        let (rho_e, a_e) = start;
        let r = w.rope().diameter_m / 2.0;
        let min_rho = f.radius_m + r + 0.003;
        // Arc from the end's own (unwrapped) angle to each way-point in turn, radius interpolated.
        let mut via = Vec::new();
        let mut via_z = Vec::new();
        let (mut rho0, mut a0) = (rho_e, a_e);
        let mut theta = 0.0;
        let mut start_z = None;
        for &(rho1, a1, z1) in path {
            let n = (((a1 - a0).abs() / 0.1).ceil() as usize).max(1);
            for i in 1..=n {
                let t = i as f64 / n as f64;
                let rho = (rho0 + t * (rho1 - rho0)).max(min_rho);
                via.push(f.xy(rho, a0 + t * (a1 - a0)));
                via_z.push(z1);
            }
            theta += (a1 - a0) * f.sense;
            start_z.get_or_insert(z1);
            (rho0, a0) = (rho1, a1);
        }
        let place = via.pop().expect("path");
        via_z.pop();
        ex.run(
            w,
            &PickPlace { pick_arc_m, via_xy_m: via, via_z_m: via_z, place_xy_m: place, transport_z_m: start_z.unwrap_or(r), theta_rad: theta, exit_z_m: None },
        )
    }

    /// Runs the plan on `w`.
    pub fn execute(&self, w: &mut World, ex: &mut Executor) -> Result<TieOutcome, WorldError> {
        self.execute_observed(w, ex, &mut |_, _| {})
    }

    /// [`HalfHitchPlan::execute`], calling `after(i, world)` after each action.
    pub fn execute_observed(&self, w: &mut World, ex: &mut Executor, after: &mut dyn FnMut(usize, &World)) -> Result<TieOutcome, WorldError> {
        use std::f64::consts::TAU;
        let f = self.frame(w);
        let lay = *w.layout();
        let r = w.rope().diameter_m / 2.0;
        let z_lift = r + self.lift_m;
        let hug = lay.pole_radius_m + r + self.hug_clearance_m;
        let start_r = (lay.pole_radius_m - w.rope().segment_m()).max(0.0);
        let mut n = 0;
        let mut all_held = true;
        let mut pulled_through = 0.0;
        let _ = start_r;
        if let Some(turn) = self.lay_turn {
            // 1'. The turn from the hole, against the pole.
            for &(arc, a) in turn {
                all_held &= self.carry(w, ex, &f, arc, &[(hug + 0.004, a, z_lift)])?;
                after(n, w);
                n += 1;
            }
        } else {
            // 1. Standing part straight out of the hole.
            let stand = f.xy(self.first_place.0, self.first_place.1);
            all_held &= ex.run(w, &PickPlace { pick_arc_m: self.standing_m, via_xy_m: vec![], via_z_m: vec![], place_xy_m: stand, transport_z_m: z_lift, theta_rad: 0.0, exit_z_m: None })?;
            after(n, w);
            n += 1;
        }
        // 2–3. Carry the end round.
        let wr = self.wrap_radius_m;
        let three_q = self.variant == TieVariant::ThreeQuarter;
        let a_end = if three_q { 0.75 * TAU - 0.3 } else { self.wrap_end_rad };
        for a in [self.wrap_half_rad, a_end] {
            // A turn laid from the hole may already have brought the end this far round.
            let a_now = polar_centreline(w, &f).last().map(|p| p.1).unwrap_or(0.0);
            if self.lay_turn.is_some() && a_now > a - 0.2 {
                continue;
            }
            all_held &= self.carry_end(w, ex, &f, &[(wr, a, z_lift)])?;
            after(n, w);
            n += 1;
        }
        // 4. The tuck (or its negative control).
        let a_in = self.tuck_in_rad;
        let path: Vec<(f64, f64, f64)> = match self.variant {
            TieVariant::HalfHitch => {
                let mut p = vec![(hug + 0.01, a_in, r), (hug, TAU, r), (hug, TAU + self.tuck_past_rad, r)];
                if let Some((rho, z)) = self.exit_over {
                    p.push((hug, TAU + self.tuck_past_rad, z));
                    p.push((rho, TAU + self.tuck_past_rad, z));
                }
                p
            }
            TieVariant::EndOver => {
                // High enough that the rope trailing the end drapes over the standing part too.
                let over = lay.hole_height_m + 0.06;
                vec![(hug + 0.01, a_in, over), (hug, TAU + self.tuck_past_rad, over)]
            }
            TieVariant::TuckSkipped => vec![(hug + 0.01, a_in, r), (hug, TAU - 0.25, r)],
            TieVariant::ThreeQuarter => vec![(hug + 0.01, 0.75 * TAU, r)],
        };
        all_held &= self.carry_end(w, ex, &f, &path)?;
        after(n, w);
        n += 1;
        // 5. Dress: pull the end straight out from the pole until the turn is snug.
        if let (Some(lag), true) = (self.pull_through_lag_m, self.dress_m > 0.0) {
            let pc = polar_centreline(w, &f);
            let &(_, a_e, _) = pc.last().expect("rope");
            let saved = ex.params.speed_m_s;
            ex.params.speed_m_s = 0.03;
            let dir = f.xy(1.0, a_e);
            let dir = [dir[0] - f.centre[0], dir[1] - f.centre[1]];
            let dir = if self.pull_through_tangent { [-dir[1] * f.sense, dir[0] * f.sense] } else { dir };
            let end_arc = w.rope().length_m - 0.5 * w.rope().segment_m();
            let (held, pulled) = ex.pull_until_taut(w, end_arc, dir, self.pull_through_max_m, lag)?;
            pulled_through = pulled;
            all_held &= held;
            ex.params.speed_m_s = saved;
            after(n, w);
            n += 1;
        } else if self.dress_m > 0.0 {
            let pc = polar_centreline(w, &f);
            let &(rho_e, a_e, _) = pc.last().expect("rope");
            let saved = ex.params.speed_m_s;
            ex.params.speed_m_s = 0.03;
            let _ = self.carry_end(w, ex, &f, &[(rho_e + self.dress_m, a_e, r)])?;
            ex.params.speed_m_s = saved;
            after(n, w);
            n += 1;
        }
        Ok(TieOutcome { actions: n, all_held, sense: f.sense, pulled_through_m: pulled_through })
    }
}

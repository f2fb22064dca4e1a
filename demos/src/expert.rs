//! A ground-truth expert that ties a half hitch using only the policy's action space: pick a
//! rope point, rotate θ ∈ [−90°, 90°] during the transport, place at a point on the table (a
//! pixel of the observation image). The servo turns each action into the same straight
//! descend → close → lift → transport → lower → open motion it runs for the policy, so a carry
//! round the pole is a sequence of chords, each clear of the pole.
//!
//! Between actions the expert reads the ground-truth centreline and checks the phase took
//! (the checker's diagram for the tuck); a phase that did not take is retried with a jittered
//! target (docs/hitch.md, "Expert plan").

use hitch_checker::{check_diagram, CheckParams, DiagramReport, Pole};
use rt_config::rng::SplitMix64;
use std::f64::consts::{FRAC_PI_2, PI, TAU};
#[cfg(test)]
use shared_types::SimGroundTruthV2;

/// What the expert knows of the cell (ground truth; never the policy's input).
#[derive(Debug, Clone)]
pub struct RopeView {
    /// Rope centreline from the hole to the working end, base frame, m.
    pub centreline_m: Vec<[f64; 3]>,
    pub pole_xy_m: [f64; 2],
    pub pole_radius_m: f64,
    pub diameter_m: f64,
    /// Direction the rope leaves the hole, rad about z.
    pub exit_rad: f64,
}

/// The phases of the half hitch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Only when the rope starts crossing itself (the crossed stratum's curl): pull the end
    /// straight out from the hole until the rope is taut, which pops the curl out as twist.
    Straighten,
    /// Lay the standing part straight out of the hole.
    Lay,
    /// Carry the end round the pole and tuck it: one chord to route way-point `k` (the
    /// furthest one a chord clear of the pole reaches).
    Route(u16),
    /// Pull the end out radially to take up slack in the turn.
    Dress,
    /// The last chord ended past the standing part without the nip (the end went over it):
    /// draw the end back out to the wrap's radius before the standing part, then tuck again.
    BackOut,
}

impl Phase {
    pub fn name(&self) -> &'static str {
        match self {
            Phase::Straighten => "straighten",
            Phase::Lay => "lay",
            Phase::Route(_) => "route",
            Phase::Dress => "dress",
            Phase::BackOut => "back_out",
        }
    }
}

/// One action in the policy's action space.
#[derive(Debug, Clone, Copy)]
pub struct ExpertAction {
    pub phase: Phase,
    /// Arc length from the hole of the picked rope point, m (ground truth; the pick label is
    /// the keypoint nearest `pick_m`).
    pub pick_arc_m: f64,
    /// The picked rope point (rope centre), base frame, m.
    pub pick_m: [f64; 3],
    /// Closing direction of the jaws (across the rope), wrapped into [−90°, 90°].
    pub grasp_yaw_rad: f64,
    /// Rotation during transport, [−90°, 90°].
    pub theta_rad: f64,
    /// Where the picked point is put down (rope centre on the table), base frame, m.
    pub place_m: [f64; 3],
}

/// Geometry of the tie, in the pole frame (ρ from the pole axis, α from the rope's exit
/// direction in the wrap sense).
#[derive(Debug, Clone, Copy)]
pub struct ExpertParams {
    /// Lay: the rope point this far from the hole goes to (ρ, α = 0).
    pub lay_arc_m: f64,
    pub lay_rho_m: f64,
    /// The end's route (ρ, α): round the pole at `wrap_rho_m` from `wrap_from_rad` to
    /// `wrap_to_rad`, then in along the tuck's (ρ, α) points, under the standing part where it
    /// hangs from the hole (α = 2π) and on round. Way-points every `route_step_rad`.
    pub wrap_rho_m: f64,
    pub wrap_from_rad: f64,
    pub wrap_to_rad: f64,
    pub tuck: [(f64, f64); 3],
    pub route_step_rad: f64,
    /// Most rotation of the route one chord may cover, round the pole and (smaller: the end
    /// goes in under the standing part gently) past the end of the wrap.
    pub max_chord_rad: f64,
    /// The same after a straighten (the rope taut along the exit ray, the end far out).
    pub max_chord_taut_rad: f64,
    pub max_tuck_chord_rad: f64,
    /// Dress: the end is pulled radially out by this much, m, and on round (wrap sense) by
    /// `dress_round_rad`.
    pub dress_m: f64,
    pub dress_round_rad: f64,
    /// Dresses at most (each another `dress_m` out and `dress_round_rad` on), repeated while
    /// the end lies short of `dress_until_rad` (unwrapped α) after the last one. Whether there
    /// is a dress at all is `dress_m > 0`: 0 and 1 both mean one.
    pub dresses: u32,
    pub dress_until_rad: f64,
    /// Re-tucks when a dress draws the end back out of the nip: the route resumes from where
    /// the end lies (its first way-point past the end), then the dress again.
    pub re_tucks: u32,
    /// Straighten (a rope that crosses itself at the start): the end goes out along the exit
    /// ray this fraction of its arc from where the rope leaves the pole, so the rope is taut
    /// (0.9 left the curl in every crossed seed tried, 1.0 removed it in all 8); 0 never
    /// straightens.
    pub straighten_frac: f64,
    /// Skips the lay of a rope that already lies along the exit ray (its standing point within
    /// 3 cm of the ray, from 3 cm past to 6 cm short of the lay's place), as it always does after
    /// a straighten.
    pub skip_laid: bool,
    /// Picked point for the end: this far back from the tip, m.
    pub end_back_m: f64,
    /// Least distance of the gripper path (the rope centre under it) from the pole surface.
    pub clearance_m: f64,
    /// With the observation's keypoints given, the pick moves to the rope point nearest the
    /// keypoint nearest the wanted point when that keypoint is within this distance (so the
    /// pick label — that keypoint — is where the expert really picked), m.
    pub snap_max_m: f64,
    /// Where the servo accepts pick and place points (its `MotionParams` workspace), x and y, m:
    /// an end lying outside is picked further back along the rope, inside.
    pub workspace_min_xy_m: [f64; 2],
    pub workspace_max_xy_m: [f64; 2],
    /// Retries per phase (each with a jittered target) before the episode gives up.
    pub retries: u32,
    /// Back-outs (then a re-tuck) when the last chord ends without the nip.
    pub back_outs: u32,
    /// How far back round the pole (rad) a back-out draws the end, at `wrap_rho_m`.
    pub back_out_rad: f64,
    pub jitter_rho_m: f64,
    pub jitter_alpha_rad: f64,
}

impl Default for ExpertParams {
    fn default() -> Self {
        ExpertParams {
            lay_arc_m: 0.12,
            lay_rho_m: 0.133,
            wrap_rho_m: 0.12,
            wrap_from_rad: 60f64.to_radians(),
            wrap_to_rad: 290f64.to_radians(),
            tuck: [(0.062, 325f64.to_radians()), (0.060, 365f64.to_radians()), (0.058, 410f64.to_radians())],
            route_step_rad: 10f64.to_radians(),
            max_chord_rad: 130f64.to_radians(),
            max_chord_taut_rad: 130f64.to_radians(),
            max_tuck_chord_rad: 50f64.to_radians(),
            // Off: pulling the end out through the nip (straight or twisted) drags the strands
            // through each other in soft rope–rope contact (monitor 0.5–3.9 mm, seeds 7, 9); on
            // in `snug()`.
            dress_m: 0.0,
            dress_round_rad: 0.0,
            dresses: 1,
            dress_until_rad: 0.0,
            re_tucks: 1,
            straighten_frac: 1.0,
            skip_laid: false,
            end_back_m: 0.015,
            clearance_m: 0.008,
            snap_max_m: 0.04,
            workspace_min_xy_m: [0.22, -0.58],
            workspace_max_xy_m: [1.18, 0.58],
            retries: 2,
            // Off: in today's soft rope–rope contact drawing the end back out drags it through
            // the standing part (segments 0.4–1 mm apart; seeds 74, 84, 100: 0 clean ties).
            back_outs: 0,
            back_out_rad: 60f64.to_radians(),
            jitter_rho_m: 0.006,
            jitter_alpha_rad: 6f64.to_radians(),
        }
    }
}

impl ExpertParams {
    /// The tie for stiff rope–rope contact (docs/sim.md, "Expert ties that hold"): the end is
    /// tucked on past the loaded strand to 480° (not 410°: a nip under the unloaded hole leg
    /// lets the turn slide round), then dressed, pulled 2 cm out and 45° on round, which draws
    /// the slack of the turn through the nip before any load, and once more when the end still
    /// lies short of 505° (a route ended early by the pole's clearance). Strands that cannot pass through
    /// each other are what makes the dress safe; with soft contact it drags them through.
    /// A rope already lying along the exit ray is not laid (`skip_laid`: most uncrossed seeds),
    /// and a chord may cover up to 150° (from an end lying far out the chord clears the pole that
    /// far round: the uncrossed wrap reaches 290° in two chords; bench/README.md), 130° after a
    /// straighten.
    pub fn snug() -> ExpertParams {
        ExpertParams {
            tuck: [(0.062, 325f64.to_radians()), (0.058, 400f64.to_radians()), (0.056, 480f64.to_radians())],
            // 3 cm held 7 ties that slide at 2 cm and 7 that hold there, but made others slide
            // that hold at 2 cm (bench/README.md, "a 3 cm dress"): no better.
            dress_m: 0.02,
            dress_round_rad: 45f64.to_radians(),
            // With one dress (seeds 1–70) every tie whose end lay short of 500° after it
            // slid (6 of 6, 2.5–3.9 cm through the nip), and 60 of the 64 past 505° held.
            dresses: 2,
            dress_until_rad: 505f64.to_radians(),
            skip_laid: true,
            max_chord_rad: 150f64.to_radians(),
            // Not after a straighten: from the taut rope's end a 150° chord dragged the rope
            // round, and 3 of 21 crossed seeds (10, 28, 38) ended without the nip; at 130° all
            // three hold (bench/README.md).
            max_chord_taut_rad: 130f64.to_radians(),
            ..ExpertParams::default()
        }
    }

    /// The tie for the cell `sim` describes: [`ExpertParams::snug`] with stiff rope–rope
    /// contact, the default otherwise.
    pub fn for_sim(sim: &rt_config::SimConfig) -> ExpertParams {
        match sim.rope_contact {
            rt_config::RopeContact::Stiff => ExpertParams::snug(),
            rt_config::RopeContact::Soft => ExpertParams::default(),
        }
    }
}

/// Pole frame: polar coordinates about the pole axis (α from the exit direction, in the wrap
/// sense) — the scripted tie's.
pub use hitch_sim::scripted::PoleFrame as Frame;

/// Distance from the pole axis of the segment a–b (table plane).
pub fn chord_distance(f: &Frame, a: [f64; 2], b: [f64; 2]) -> f64 {
    let (ax, ay) = (a[0] - f.centre[0], a[1] - f.centre[1]);
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let l2 = dx * dx + dy * dy;
    let t = if l2 > 0.0 { (-(ax * dx + ay * dy) / l2).clamp(0.0, 1.0) } else { 0.0 };
    (ax + t * dx).hypot(ay + t * dy)
}

pub fn wrap_pi(a: f64) -> f64 {
    (a + PI).rem_euclid(TAU) - PI
}

/// Into [−π/2, π/2] (a line's direction: the jaws are symmetric).
pub fn wrap_half_pi(a: f64) -> f64 {
    let a = wrap_pi(a);
    if a > FRAC_PI_2 {
        a - PI
    } else if a < -FRAC_PI_2 {
        a + PI
    } else {
        a
    }
}

/// Arc-length parametrised view of a centreline.
pub struct Polyline<'a> {
    pts: &'a [[f64; 3]],
    cum: Vec<f64>,
}

impl<'a> Polyline<'a> {
    pub fn new(pts: &'a [[f64; 3]]) -> Polyline<'a> {
        let mut cum = Vec::with_capacity(pts.len());
        let mut s = 0.0;
        for i in 0..pts.len() {
            if i > 0 {
                s += dist3(&pts[i - 1], &pts[i]);
            }
            cum.push(s);
        }
        Polyline { pts, cum }
    }
    pub fn length_m(&self) -> f64 {
        self.cum.last().copied().unwrap_or(0.0)
    }
    /// Arc length of the point of the polyline between arc lengths `lo` and `hi` nearest `q`,
    /// and its distance from `q`.
    pub fn project_within(&self, q: [f64; 3], lo: f64, hi: f64) -> (f64, f64) {
        let mut best = (f64::INFINITY, lo);
        for i in 0..self.pts.len().saturating_sub(1) {
            if self.cum[i + 1] < lo || self.cum[i] > hi {
                continue;
            }
            let (a, b) = (self.pts[i], self.pts[i + 1]);
            let d = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            let l2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
            let t = if l2 > 0.0 { (((q[0] - a[0]) * d[0] + (q[1] - a[1]) * d[1] + (q[2] - a[2]) * d[2]) / l2).clamp(0.0, 1.0) } else { 0.0 };
            let p = [a[0] + t * d[0], a[1] + t * d[1], a[2] + t * d[2]];
            let e = dist3(&p, &q);
            if e < best.0 {
                best = (e, self.cum[i] + t * (self.cum[i + 1] - self.cum[i]));
            }
        }
        (best.1.clamp(lo, hi), best.0)
    }

    /// Point and unit tangent (towards the working end) at arc length `s`.
    pub fn at(&self, s: f64) -> ([f64; 3], [f64; 3]) {
        let n = self.pts.len();
        if n < 2 {
            return (self.pts.first().copied().unwrap_or([0.0; 3]), [1.0, 0.0, 0.0]);
        }
        let s = s.clamp(0.0, self.length_m());
        let i = match self.cum.binary_search_by(|c| c.total_cmp(&s)) {
            Ok(i) => i.min(n - 2),
            Err(i) => i.saturating_sub(1).min(n - 2),
        };
        let (a, b) = (self.pts[i], self.pts[i + 1]);
        let l = (self.cum[i + 1] - self.cum[i]).max(1e-12);
        let t = ((s - self.cum[i]) / l).clamp(0.0, 1.0);
        let p = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), a[2] + t * (b[2] - a[2])];
        let d = [(b[0] - a[0]) / l, (b[1] - a[1]) / l, (b[2] - a[2]) / l];
        (p, d)
    }
}

fn dist3(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Self-crossings of the rope seen from above, as the checker finds them (before its
/// simplification; the rope inside the pole left out). None when the checker refuses the view.
pub fn self_crossings(v: &RopeView) -> Option<usize> {
    diagram(v).map(|d| d.crossings_raw)
}

/// The checker's diagram test on a view.
pub fn diagram(v: &RopeView) -> Option<DiagramReport> {
    let pole = Pole { x_m: v.pole_xy_m[0], y_m: v.pole_xy_m[1], radius_m: v.pole_radius_m };
    check_diagram(&v.centreline_m, &pole, v.diameter_m, &CheckParams::default()).ok()
}

/// Unwrapped polar angle (α, pole frame) of every centreline vertex, and each ρ.
pub fn unwrapped_alpha(v: &RopeView, f: &Frame) -> Vec<(f64, f64)> {
    let mut out: Vec<(f64, f64)> = Vec::with_capacity(v.centreline_m.len());
    for p in &v.centreline_m {
        let (rho, a) = f.polar([p[0], p[1]]);
        let a = match out.last() {
            Some(&(_, prev)) => prev + wrap_pi(a - prev),
            None => a,
        };
        out.push((rho, a));
    }
    out
}

/// Why an episode stopped early.
#[derive(Debug, Clone, PartialEq)]
pub enum ExpertStop {
    /// A phase failed after all its retries.
    PhaseFailed { phase: Phase, why: String },
    /// No chord towards the next target clears the pole.
    NoClearChord(Phase),
}

/// The expert: phase state, retries, the jitter stream (seeded: an episode is deterministic).
pub struct Expert {
    pub p: ExpertParams,
    frame: Option<Frame>,
    phase: Option<Phase>,
    attempt: u32,
    rng: SplitMix64,
    /// The target of the action in flight and the arc length it picked (progress check).
    target: Option<(f64, f64)>,
    picked_arc_m: f64,
    /// The lay's target was cut back to what the anchored rope reaches.
    lay_clipped: bool,
    /// Whether the straighten was considered (it is, once, before the first lay).
    straighten_checked: bool,
    /// A straighten took (the rope no longer crosses itself).
    straightened: bool,
    /// Back-outs done (each followed by a re-tuck with jittered targets).
    backed_out: u32,
    /// Dresses done, and re-tucks after a dress that lost the nip.
    dressed: u32,
    re_tucked: u32,
    pub actions: u32,
    pub retries: u32,
}

impl Expert {
    pub fn new(p: ExpertParams, seed: u64) -> Expert {
        Expert { p, frame: None, phase: Some(Phase::Lay), attempt: 0, rng: SplitMix64::new(seed ^ 0x6578_7065_7274), target: None, picked_arc_m: 0.0, lay_clipped: false, straighten_checked: false, straightened: false, backed_out: 0, dressed: 0, re_tucked: 0, actions: 0, retries: 0 }
    }

    /// An expert taking over the rope as it lies now, its phase decided from this state alone (no
    /// seed history, no recorded plan): the resumable expert that labels the states a learned
    /// policy visits (DAgger) and finishes a tie from any intermediate state.
    ///
    /// From the end's unwrapped angle round the pole (α, wrap sense from the side the end lies
    /// on) and the checker's diagram: a rope that crosses itself before it is wound is
    /// straightened first; an end not yet round to the wrap's start is laid (or, lying along the
    /// exit ray already, routed); an end on the route is routed on from its next way-point; an
    /// end past the route with a half hitch is dressed while it lies short of `dress_until_rad`
    /// (else the tie is complete: `next_action` says done); past the route without one, it is
    /// backed out (when the parameters allow) or routed again.
    pub fn resume(p: ExpertParams, seed: u64, v: &RopeView) -> Expert {
        let mut e = Expert::new(p, seed);
        let f = e.frame(v);
        let a_end = unwrapped_alpha(v, &f).last().map(|x| x.1).unwrap_or(0.0);
        let route = e.route();
        let route_end = route.last().map(|w| w.1).unwrap_or(0.0);
        let d = diagram(v);
        let half_hitch = d.as_ref().is_some_and(|d| d.valid && d.half_hitch);
        let crossed = d.as_ref().is_some_and(|d| d.crossings_raw > 0);
        e.straighten_checked = true;
        e.phase = Some(if a_end < p.wrap_from_rad - 10f64.to_radians() {
            if crossed && a_end.abs() < FRAC_PI_2 && p.straighten_frac > 0.0 {
                Phase::Straighten
            } else {
                Phase::Lay
            }
        } else if a_end < route_end - 5f64.to_radians() {
            Phase::Route(0)
        } else if half_hitch {
            if p.dress_m > 0.0 && a_end < p.dress_until_rad {
                Phase::Dress
            } else {
                e.phase = None;
                return e;
            }
        } else if p.back_outs > 0 {
            e.backed_out = 1;
            Phase::BackOut
        } else {
            Phase::Route(0)
        });
        e
    }

    /// The wrap sense (+1 counter-clockwise seen from above), once the first action chose it.
    pub fn sense(&self) -> Option<f64> {
        self.frame.map(|f| f.sense)
    }

    pub fn phase(&self) -> Option<Phase> {
        self.phase
    }

    /// Whether the rope point the lay picks already lies on the exit ray where the lay puts it
    /// (within 3 cm across the ray, from 3 cm past to 6 cm short of its place: the lay's own
    /// test for a target the anchored rope cannot quite reach).
    fn already_laid(&self, v: &RopeView, f: &Frame) -> bool {
        let (p, _) = Polyline::new(&v.centreline_m).at(self.p.lay_arc_m);
        let (rho, a) = f.polar([p[0], p[1]]);
        let (lateral_m, short_m) = (rho * a.sin().abs(), self.p.lay_rho_m - rho * a.cos());
        a.cos() > 0.0 && lateral_m < 0.03 && (-0.03..0.06).contains(&short_m)
    }

    /// The wrap sense is fixed once, from the side the free rope lies on at the start.
    fn frame(&mut self, v: &RopeView) -> Frame {
        if let Some(f) = self.frame {
            return f;
        }
        let mut f = Frame { centre: v.pole_xy_m, radius_m: v.pole_radius_m, exit_rad: v.exit_rad, sense: 1.0 };
        let end = unwrapped_alpha(v, &f).last().map(|x| x.1).unwrap_or(0.0);
        f.sense = if end >= 0.0 { 1.0 } else { -1.0 };
        self.frame = Some(f);
        f
    }

    fn jitter(&mut self) -> (f64, f64) {
        if self.attempt == 0 && self.backed_out == 0 {
            return (0.0, 0.0);
        }
        let u = |r: &mut SplitMix64| r.uniform() * 2.0 - 1.0;
        (u(&mut self.rng) * self.p.jitter_rho_m, u(&mut self.rng) * self.p.jitter_alpha_rad)
    }

    /// The end's route as (ρ, α) way-points (unwrapped α).
    pub fn route(&self) -> Vec<(f64, f64)> {
        let p = &self.p;
        let mut v = Vec::new();
        let n = (((p.wrap_to_rad - p.wrap_from_rad) / p.route_step_rad).ceil() as usize).max(1);
        for i in 0..=n {
            v.push((p.wrap_rho_m, p.wrap_from_rad + (p.wrap_to_rad - p.wrap_from_rad) * i as f64 / n as f64));
        }
        let mut prev = (p.wrap_rho_m, p.wrap_to_rad);
        for &t in &p.tuck {
            let n = (((t.1 - prev.1) / p.route_step_rad).ceil() as usize).max(1);
            for i in 1..=n {
                let u = i as f64 / n as f64;
                v.push((prev.0 + u * (t.0 - prev.0), prev.1 + u * (t.1 - prev.1)));
            }
            prev = t;
        }
        v
    }

    /// The next action for the rope as it is now, or `Ok(None)` when the tie is complete.
    pub fn next_action(&mut self, v: &RopeView) -> Result<Option<ExpertAction>, ExpertStop> {
        self.next_action_with(v, None)
    }

    /// [`Expert::next_action`], picking at the observation's `keypoints` (base frame) where one
    /// is near the wanted pick point (`snap_max_m`).
    pub fn next_action_with(&mut self, v: &RopeView, keypoints: Option<&[[f64; 3]]>) -> Result<Option<ExpertAction>, ExpertStop> {
        match self.plan(v, keypoints) {
            // The snapped pick leaves no clear chord: pick where the expert wanted instead.
            Err(ExpertStop::NoClearChord(_)) if keypoints.is_some() => self.plan(v, None),
            r => r,
        }
    }

    fn plan(&mut self, v: &RopeView, keypoints: Option<&[[f64; 3]]>) -> Result<Option<ExpertAction>, ExpertStop> {
        let f = self.frame(v);
        let Some(phase) = self.phase else { return Ok(None) };
        let line = Polyline::new(&v.centreline_m);
        let r = v.diameter_m / 2.0;
        let polar = unwrapped_alpha(v, &f);
        let snap_max_m = self.p.snap_max_m;
        let snap = |arc: f64| -> f64 {
            let Some(kps) = keypoints else { return arc };
            let (p, _) = line.at(arc);
            // Keypoints near the wanted point that lie on this stretch of rope (not on a strand
            // crossing nearby): the one nearest along the rope. Never past the tip: the grasp
            // needs rope on both sides of the jaws.
            let (lo, hi) = ((arc - snap_max_m).max(0.0), (arc + snap_max_m).min(line.length_m() - 0.005));
            kps.iter()
                .filter(|k| dist3(k, &p) <= snap_max_m)
                .map(|k| line.project_within(*k, lo, hi))
                .filter(|&(_, off)| off <= r + 0.006)
                .map(|(s, _)| s)
                .min_by(|a, b| (a - arc).abs().total_cmp(&(b - arc).abs()))
                .unwrap_or(arc)
        };
        let inside = |arc: f64| {
            let (p, _) = line.at(arc);
            (0..2).all(|i| p[i] >= self.p.workspace_min_xy_m[i] && p[i] <= self.p.workspace_max_xy_m[i])
        };
        // An end out of the arm's workspace: the nearest point back along the rope that is in
        // it (the end trails behind the carry).
        let in_workspace = |mut arc: f64| {
            while !inside(arc) && arc > line.length_m() - 0.3 {
                arc -= 0.01;
            }
            arc
        };
        let end_arc_unsnapped = in_workspace((line.length_m() - self.p.end_back_m).max(0.0));
        let end_arc = in_workspace(snap((line.length_m() - self.p.end_back_m).max(0.0)));
        let (jr, ja) = self.jitter();
        // The gripper path must clear the pole (the chord of the rope point under it).
        let min_d = f.radius_m + r + self.p.clearance_m;
        if phase == Phase::Lay && !self.straighten_checked {
            self.straighten_checked = true;
            // A view the checker refuses is not straightened (nor, after a straighten, taken
            // as uncrossed): either way the tie goes on by the lay.
            if self.p.straighten_frac > 0.0 && self_crossings(v).is_some_and(|n| n > 0) {
                self.phase = Some(Phase::Straighten);
                return self.plan(v, keypoints);
            }
        }
        let (phase, pick_arc, target) = match phase {
            Phase::Straighten => {
                let exit = polar.iter().position(|&(rho, _)| rho > f.radius_m + 0.01).unwrap_or(0);
                // Out along the exit ray (α = 0), where the lay would put the standing part:
                // taut along it, the standing part is laid too. A retry's jitter only shortens
                // the pull: it is already as long as the rope.
                let place_for = |arc: f64| f.xy(polar[exit].0 + self.p.straighten_frac * (arc - line.cum[exit]).max(0.0) - jr.abs(), 0.0);
                let in_reach = |p: [f64; 2]| (0..2).all(|i| p[i] >= self.p.workspace_min_xy_m[i] && p[i] <= self.p.workspace_max_xy_m[i]);
                let clear = |arc: f64| {
                    let (pick, _) = line.at(arc);
                    let place = place_for(arc);
                    in_reach(place) && chord_distance(&f, [pick[0], pick[1]], place) >= min_d
                };
                // The snapped pick first, then the end where the expert wants it.
                let Some(arc) = [end_arc, end_arc_unsnapped].into_iter().find(|&a| clear(a)) else {
                    // Out of the arm's reach or through the pole: tie from the rope as it lies.
                    self.phase = Some(Phase::Lay);
                    self.attempt = 0;
                    return self.plan(v, keypoints);
                };
                (phase, arc, f.polar(place_for(arc)))
            }
            Phase::Lay if (self.straightened || self.p.skip_laid) && self.already_laid(v, &f) => {
                // Pulled taut along the exit ray (or lying along it from the start): the
                // standing part already lies where the lay would put it. (Also after a lay
                // that missed its place but left the rope on the ray: the route starts afresh,
                // unjittered.)
                self.attempt = 0;
                self.phase = Some(Phase::Route(0));
                return self.plan(v, keypoints);
            }
            Phase::Lay => {
                let arc = snap(self.p.lay_arc_m);
                // The rope is anchored in the hole: the picked point can go at most its arc
                // from where the rope leaves the pole; 95 % of that keeps the grasp from being
                // pulled out by the anchor (a snapped pick can be 4 cm shorter).
                let exit_arc = polar.iter().position(|&(rho, _)| rho > f.radius_m).map(|i| line.cum[i]).unwrap_or(0.0);
                let reach = f.radius_m + 0.95 * (arc - exit_arc).max(0.0);
                self.lay_clipped = reach < self.p.lay_rho_m;
                (phase, arc, (self.p.lay_rho_m.min(reach) + jr, ja))
            }
            Phase::Route(_) => {
                let (pick, _) = line.at(end_arc);
                // The end's own unwrapped angle: the polar angle of the vertex nearest the pick.
                let a_end = polar.last().map(|x| x.1).unwrap_or(0.0);
                let route = self.route();
                let first = route.iter().position(|w| w.1 > a_end + 5f64.to_radians());
                let Some(first) = first else {
                    // The end is already past the route's last way-point: the route is done.
                    return self.route_done(v, keypoints, phase);
                };
                let mut best = None;
                for (j, w) in route.iter().enumerate().skip(first) {
                    let max_chord = if self.straightened { self.p.max_chord_taut_rad } else { self.p.max_chord_rad };
                    let limit = if w.1 > self.p.wrap_to_rad + 1e-9 { self.p.max_tuck_chord_rad } else { max_chord };
                    if w.1 - a_end > limit {
                        break;
                    }
                    let xy = f.xy(w.0 + jr, w.1 + ja);
                    if chord_distance(&f, [pick[0], pick[1]], xy) >= min_d {
                        best = Some(j);
                    }
                }
                let Some(j) = best else {
                    // Tucked past the hole leg but hugging the pole too closely for another
                    // chord: the route is done if the half hitch is there. Not for a pick
                    // snapped to a keypoint: the wanted pick may still have a chord
                    // (`next_action_with` tries it on `NoClearChord`).
                    let tucked = keypoints.is_none() && a_end > TAU + 20f64.to_radians() && diagram(v).is_some_and(|d| d.valid && d.half_hitch);
                    return if tucked { self.route_done(v, keypoints, phase) } else { Err(ExpertStop::NoClearChord(phase)) };
                };
                (Phase::Route(j as u16), end_arc, (route[j].0 + jr, route[j].1 + ja))
            }
            Phase::Dress => {
                let (rho, a) = polar.last().copied().unwrap_or((0.1, 0.0));
                (phase, end_arc, (rho + self.p.dress_m + jr, a + self.p.dress_round_rad + ja))
            }
            Phase::BackOut => {
                let (pick, _) = line.at(end_arc);
                let a_end = polar.last().map(|x| x.1).unwrap_or(0.0);
                // Back round the pole by `back_out_rad`, or less when that chord would touch it.
                let target = [1.0, 0.75, 0.5]
                    .iter()
                    .map(|k| (self.p.wrap_rho_m + jr, a_end - k * self.p.back_out_rad + ja))
                    .find(|t| chord_distance(&f, [pick[0], pick[1]], f.xy(t.0, t.1)) >= min_d);
                let Some(target) = target else { return Err(ExpertStop::NoClearChord(phase)) };
                (phase, end_arc, target)
            }
        };
        self.phase = Some(phase);
        let (pick, tangent) = line.at(pick_arc);
        let place_xy = f.xy(target.0, target.1);
        // A dress starts at the end, which may lie against the pole: its path must only never
        // come much closer to the pole than where it starts, nor within 2 mm of touching it.
        let min_d = if phase == Phase::Dress { min_d.min((f.polar([pick[0], pick[1]]).0 - 0.003).max(f.radius_m + r + 0.002)) } else { min_d };
        if chord_distance(&f, [pick[0], pick[1]], place_xy) < min_d {
            return Err(ExpertStop::NoClearChord(phase));
        }
        let phi_pick = tangent[1].atan2(tangent[0]);
        // Where the rope should point once placed: along the wrap (tangent of the circle in
        // the wrap sense) on the route, radially out for the lay and the dress.
        let a_world = f.exit_rad + f.sense * target.1;
        let phi_place = match phase {
            Phase::Straighten => f.exit_rad,
            Phase::Lay => a_world,
            // Straight out as it lies: twisting the end in the nip drags strands into each other.
            Phase::Dress | Phase::BackOut => phi_pick,
            Phase::Route(_) => a_world + f.sense * FRAC_PI_2,
        };
        let theta = wrap_pi(phi_place - phi_pick).clamp(-FRAC_PI_2, FRAC_PI_2);
        self.target = Some(target);
        self.picked_arc_m = pick_arc;
        self.actions += 1;
        Ok(Some(ExpertAction {
            phase,
            pick_arc_m: pick_arc,
            pick_m: pick,
            grasp_yaw_rad: wrap_half_pi(phi_pick + FRAC_PI_2),
            theta_rad: theta,
            place_m: [place_xy[0], place_xy[1], r],
        }))
    }

    /// The route has ended: on to the dress (when there is one) with a half hitch, else stop.
    fn route_done(&mut self, v: &RopeView, keypoints: Option<&[[f64; 3]]>, phase: Phase) -> Result<Option<ExpertAction>, ExpertStop> {
        match diagram(v) {
            Some(d) if d.valid && d.half_hitch => {
                self.phase = if self.p.dress_m > 0.0 { Some(Phase::Dress) } else { None };
                if self.phase.is_some() {
                    self.plan(v, keypoints)
                } else {
                    Ok(None)
                }
            }
            _ => {
                self.phase = None;
                Err(ExpertStop::PhaseFailed { phase, why: "the end is past the route without a half hitch".into() })
            }
        }
    }

    /// After the action ran and the rope settled: did the phase take? Advances, or schedules a
    /// retry, or gives up.
    pub fn observe(&mut self, v: &RopeView) -> Result<(), ExpertStop> {
        let f = self.frame(v);
        let Some(phase) = self.phase else { return Ok(()) };
        let polar = unwrapped_alpha(v, &f);
        let (_, a_end) = polar.last().copied().unwrap_or((0.0, 0.0));
        let route_len = self.route().len();
        let half_hitch = || match diagram(v) {
            Some(d) if d.valid && d.half_hitch => (true, String::new()),
            Some(d) => (false, format!("diagram: half hitch {}, valid {}, w {:.2}, {:?}", d.half_hitch, d.valid, d.winding_turns, d.reason)),
            None => (false, "checker refused the centreline".into()),
        };
        let (ok, why) = match phase {
            Phase::Straighten => {
                match self_crossings(v) {
                    Some(n) => (n == 0, format!("{n} self-crossings after straightening")),
                    None => (false, "checker refused the centreline".into()),
                }
            }
            Phase::Lay => {
                let line = Polyline::new(&v.centreline_m);
                let (p, _) = line.at(self.picked_arc_m);
                let t = self.target.unwrap_or((self.p.lay_rho_m, 0.0));
                let want = f.xy(t.0, t.1);
                let d = (p[0] - want[0]).hypot(p[1] - want[1]);
                // A target cut back to what the anchored rope reaches may still be out of
                // reach by a few cm (the rope is not straight from the hole): what the route
                // needs is the standing part laid out along α = 0, so a point on that ray,
                // short of its place by less than 6 cm, counts.
                let (rho, a) = f.polar([p[0], p[1]]);
                let da = wrap_pi(a - t.1);
                let lateral_m = rho * da.sin().abs();
                let short_m = t.0 - rho * da.cos();
                let on_ray = self.lay_clipped && da.cos() > 0.0 && lateral_m < 0.03 && (-0.03..0.06).contains(&short_m);
                (d < 0.03 || on_ray, format!("standing point {:.1} cm from its place ({:.1} cm off the ray, {:.1} cm short)", d * 100.0, lateral_m * 100.0, short_m * 100.0))
            }
            Phase::Route(j) => {
                let want = self.target.map(|t| t.1).unwrap_or(0.0);
                if a_end < want - 25f64.to_radians() {
                    (false, format!("end at {:.0}°, wanted {:.0}°", a_end.to_degrees(), want.to_degrees()))
                } else if j as usize + 1 == route_len {
                    half_hitch()
                } else {
                    (true, String::new())
                }
            }
            Phase::Dress => half_hitch(),
            // Back before the standing part (α = 2π), clear of where the tuck goes under it.
            Phase::BackOut => {
                let limit = TAU - 10f64.to_radians();
                (a_end < limit, format!("end still at {:.0}° after backing out", a_end.to_degrees()))
            }
        };
        let last_chord_without_nip = matches!(phase, Phase::Route(j) if j as usize + 1 == route_len)
            && a_end >= self.target.map(|t| t.1).unwrap_or(0.0) - 25f64.to_radians();
        if !ok && last_chord_without_nip && self.backed_out < self.p.back_outs {
            self.backed_out += 1;
            self.retries += 1;
            self.phase = Some(Phase::BackOut);
            return Ok(());
        }
        if !ok && phase == Phase::Dress && self.re_tucked < self.p.re_tucks {
            // The dress drew the end back out of the nip (seen in real time, not in the
            // lock-stepped demos): tuck it again from where it lies, never dress it further out.
            self.re_tucked += 1;
            self.retries += 1;
            self.phase = Some(Phase::Route(0));
            return Ok(());
        }
        if phase == Phase::Straighten && !ok && self.attempt >= self.p.retries.min(1) {
            // Still crossed after a retry: tie from the rope as it lies (a crossed rope can
            // still take the hitch).
            self.attempt = 0;
            self.phase = Some(Phase::Lay);
            return Ok(());
        }
        if ok {
            self.attempt = 0;
            self.phase = match phase {
                Phase::Straighten => {
                    self.straightened = true;
                    Some(Phase::Lay)
                }
                Phase::BackOut => Some(Phase::Route(0)),
                Phase::Lay => Some(Phase::Route(0)),
                Phase::Route(j) if j as usize + 1 < route_len => Some(Phase::Route(j + 1)),
                Phase::Route(_) if self.p.dress_m > 0.0 => Some(Phase::Dress),
                Phase::Dress => {
                    self.dressed += 1;
                    (self.dressed < self.p.dresses && a_end < self.p.dress_until_rad).then_some(Phase::Dress)
                }
                Phase::Route(_) => None,
            };
            Ok(())
        } else if self.attempt < self.p.retries && !matches!(phase, Phase::Dress) && !last_chord_without_nip {
            self.attempt += 1;
            self.retries += 1;
            Ok(())
        } else {
            self.phase = None;
            Err(ExpertStop::PhaseFailed { phase, why })
        }
    }
}

impl RopeView {
    /// The view from the simulated cell's ground-truth message. The exit direction is that of
    /// the rope's first segment, which sits radially in the hole.
    pub fn from_ground_truth(gt: &shared_types::SimGroundTruthV2) -> Option<RopeView> {
        let n = (gt.centreline_count as usize).min(shared_types::SIM_CENTRELINE_CAP);
        if n < 3 {
            return None;
        }
        let cl: Vec<[f64; 3]> = gt.centreline_m[..n].iter().map(|p| [p[0] as f64, p[1] as f64, p[2] as f64]).collect();
        if !cl.iter().flatten().all(|v| v.is_finite()) {
            return None;
        }
        let (dx, dy) = (cl[1][0] - cl[0][0], cl[1][1] - cl[0][1]);
        Some(RopeView {
            centreline_m: cl,
            pole_xy_m: [gt.pole_x_m as f64, gt.pole_y_m as f64],
            pole_radius_m: gt.pole_radius_m as f64,
            diameter_m: gt.rope_diameter_m as f64,
            exit_rad: dy.atan2(dx),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A rope from the hole straight out along the exit direction, then bending to one side.
    fn view() -> RopeView {
        let mut cl = Vec::new();
        let (cx, cy, exit) = (0.7, 0.0, PI);
        for i in 0..45 {
            let s = i as f64 * 1.0 / 44.0;
            let (r, a) = (0.02 + s * 0.5, exit + 2.5 * s);
            cl.push([cx + r * a.cos(), cy + r * a.sin(), if s < 0.05 { 0.03 } else { 0.005 }]);
        }
        RopeView { centreline_m: cl, pole_xy_m: [cx, cy], pole_radius_m: 0.02, diameter_m: 0.01, exit_rad: exit }
    }

    #[test]
    fn half_pi_wrap_keeps_a_line_direction() {
        for a in [-3.0, -1.6, -0.3, 0.0, 1.2, 1.6, 3.1, 7.0] {
            let w = wrap_half_pi(a);
            assert!((-FRAC_PI_2..=FRAC_PI_2).contains(&w), "{a} → {w}");
            // Same line: differs by a multiple of π.
            let k = (a - w) / PI;
            assert!((k - k.round()).abs() < 1e-9, "{a} → {w}");
        }
    }

    #[test]
    fn polyline_points_and_tangents_follow_arc_length() {
        let pts = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 2.0, 0.0]];
        let l = Polyline::new(&pts);
        assert!((l.length_m() - 3.0).abs() < 1e-12);
        let (p, t) = l.at(2.0);
        assert!((p[0] - 1.0).abs() < 1e-12 && (p[1] - 1.0).abs() < 1e-12);
        assert!((t[1] - 1.0).abs() < 1e-12);
        assert_eq!(l.at(-1.0).0, [0.0, 0.0, 0.0]);
        assert_eq!(l.at(9.0).0, [1.0, 2.0, 0.0]);
    }

    #[test]
    fn every_action_is_in_the_policy_action_space_and_its_chord_clears_the_pole() {
        let v = view();
        let mut ex = Expert::new(ExpertParams::default(), 7);
        let f = ex.frame(&v);
        let min_d = f.radius_m + v.diameter_m / 2.0 + ex.p.clearance_m;
        let a = ex.next_action(&v).unwrap().unwrap();
        assert_eq!(a.phase, Phase::Lay);
        for x in [a.grasp_yaw_rad, a.theta_rad] {
            assert!((-FRAC_PI_2..=FRAC_PI_2).contains(&x));
        }
        assert!(chord_distance(&f, [a.pick_m[0], a.pick_m[1]], [a.place_m[0], a.place_m[1]]) >= min_d);
        assert!((a.place_m[2] - 0.005).abs() < 1e-12, "placed on the table");
        // The lay is judged by where the standing point went: unmoved, it is retried, then given up.
        for attempt in 0..=ex.p.retries {
            let r = ex.observe(&v);
            if attempt < ex.p.retries {
                assert!(r.is_ok());
                let b = ex.next_action(&v).unwrap().unwrap();
                assert_eq!(b.phase, Phase::Lay);
                // A retry is jittered.
                assert!((b.place_m[0] - a.place_m[0]).abs() + (b.place_m[1] - a.place_m[1]).abs() > 0.0);
            } else {
                assert!(matches!(r, Err(ExpertStop::PhaseFailed { phase: Phase::Lay, .. })));
            }
        }
        assert!(ex.next_action(&v).unwrap().is_none(), "a given-up episode has no more actions");
    }

    /// A 0.4 m rope from the hole, out along the exit direction, with one full curl (a loop of
    /// 12 cm of rope, from 0.15 m) when `curl`, the later strand laid over.
    fn curled(curl: bool) -> RopeView {
        let (cx, cy, exit) = (0.7, 0.0, PI);
        let (seg, mut heading) = (0.005, exit);
        let mut cl = vec![[cx + 0.02 * exit.cos(), cy + 0.02 * exit.sin(), 0.005]];
        for i in 1..=80 {
            let s = i as f64 * seg;
            if curl && (0.15..0.27).contains(&s) {
                heading += TAU / 0.12 * seg;
            } else {
                heading += 0.3 * seg;
            }
            let p = cl[i - 1];
            cl.push([p[0] + seg * heading.cos(), p[1] + seg * heading.sin(), 0.005]);
        }
        RopeView { centreline_m: cl, pole_xy_m: [cx, cy], pole_radius_m: 0.02, diameter_m: 0.01, exit_rad: exit }
    }

    #[test]
    fn self_crossings_are_counted_from_above() {
        assert_eq!(self_crossings(&curled(false)), Some(0));
        assert_eq!(self_crossings(&curled(true)), Some(1));
        // Height does not matter (seen from above), adjacency does not count; what the checker
        // refuses is no count.
        let on = |cl: Vec<[f64; 3]>| RopeView { centreline_m: cl, ..curled(false) };
        let x = vec![[0.0, 0.0, 0.005], [0.3, 0.3, 0.005], [0.3, 0.0, 0.2], [0.0, 0.3, 0.2]];
        assert_eq!(self_crossings(&on(x.clone())), Some(1));
        assert_eq!(self_crossings(&on(x[..3].to_vec())), Some(0));
        assert_eq!(self_crossings(&on(vec![])), None);
        assert_eq!(self_crossings(&on(vec![[f64::NAN, 0.0, 0.0], [0.1, 0.0, 0.0]])), None);
    }

    #[test]
    fn a_rope_that_crosses_itself_is_pulled_taut_first_and_only_then() {
        // Uncrossed: the lay comes first, as always.
        let mut ex = Expert::new(ExpertParams::default(), 3);
        assert_eq!(ex.next_action(&curled(false)).unwrap().unwrap().phase, Phase::Lay);

        let v = curled(true);
        let mut ex = Expert::new(ExpertParams::default(), 3);
        let f = ex.frame(&v);
        let a = ex.next_action(&v).unwrap().unwrap();
        assert_eq!(a.phase, Phase::Straighten);
        let line = Polyline::new(&v.centreline_m);
        // The end is picked, and goes out along the exit ray (α = 0) as far from where the rope
        // leaves the pole as the rope between them is long.
        assert!((a.pick_arc_m - (line.length_m() - ex.p.end_back_m)).abs() < 1e-9);
        let polar = unwrapped_alpha(&v, &f);
        let exit = polar.iter().position(|&(rho, _)| rho > f.radius_m + 0.01).unwrap();
        let (rho, alpha) = f.polar([a.place_m[0], a.place_m[1]]);
        assert!(alpha.abs() < 1e-9, "on the exit ray");
        let want = polar[exit].0 + ex.p.straighten_frac * (a.pick_arc_m - line.cum[exit]);
        assert!((rho - want).abs() < 1e-9);
        assert!(rho > f.polar([a.pick_m[0], a.pick_m[1]]).0 + 0.05, "further out than the end lies");
        assert!((-FRAC_PI_2..=FRAC_PI_2).contains(&a.theta_rad));
        // Still crossed: retried once (jittered), then the tie goes on from the rope as it lies.
        ex.observe(&v).unwrap();
        let b = ex.next_action(&v).unwrap().unwrap();
        assert_eq!(b.phase, Phase::Straighten);
        assert!((b.place_m[0] - a.place_m[0]).abs() + (b.place_m[1] - a.place_m[1]).abs() > 0.0);
        // The jitter only shortens a pull that is already as long as the rope.
        let (rho_b, alpha_b) = f.polar([b.place_m[0], b.place_m[1]]);
        assert!(alpha_b.abs() < 1e-9 && rho_b < rho && rho_b >= rho - ex.p.jitter_rho_m);
        ex.observe(&v).unwrap();
        assert_eq!(ex.next_action(&v).unwrap().unwrap().phase, Phase::Lay);

        // Uncrossed by it, and the standing part taut along the exit ray: the lay is already
        // done, on to the route (never straightened again).
        let mut ex = Expert::new(ExpertParams::default(), 3);
        assert_eq!(ex.next_action(&v).unwrap().unwrap().phase, Phase::Straighten);
        ex.observe(&curled(false)).unwrap();
        assert!(matches!(ex.next_action(&curled(false)).unwrap().unwrap().phase, Phase::Route(_)));
        // Uncrossed but the standing part off the ray: the lay as usual.
        let mut ex = Expert::new(ExpertParams::default(), 3);
        assert_eq!(ex.next_action(&v).unwrap().unwrap().phase, Phase::Straighten);
        ex.observe(&curled(false)).unwrap();
        assert_eq!(ex.next_action(&view()).unwrap().unwrap().phase, Phase::Lay);
        // Off by configuration.
        let mut ex = Expert::new(ExpertParams { straighten_frac: 0.0, ..ExpertParams::default() }, 3);
        assert_eq!(ex.next_action(&v).unwrap().unwrap().phase, Phase::Lay);
    }

    #[test]
    fn a_rope_already_along_the_exit_ray_is_laid_only_without_skip_laid() {
        let skip = ExpertParams { skip_laid: true, ..ExpertParams::default() };
        // Uncrossed, its standing point on the exit ray: straight to the route.
        let mut ex = Expert::new(skip, 3);
        assert!(matches!(ex.next_action(&curled(false)).unwrap().unwrap().phase, Phase::Route(_)));
        // The standing part off the ray: laid all the same.
        let mut ex = Expert::new(skip, 3);
        assert_eq!(ex.next_action(&view()).unwrap().unwrap().phase, Phase::Lay);
        // Without it, laid wherever it lies (unless a straighten pulled it taut).
        let mut ex = Expert::new(ExpertParams::default(), 3);
        assert_eq!(ex.next_action(&curled(false)).unwrap().unwrap().phase, Phase::Lay);
        assert!(ExpertParams::snug().skip_laid && !ExpertParams::default().skip_laid);
    }

    #[test]
    fn after_a_straighten_a_chord_covers_at_most_the_taut_limit() {
        let p = ExpertParams { skip_laid: true, max_chord_rad: 170f64.to_radians(), max_chord_taut_rad: 100f64.to_radians(), ..ExpertParams::default() };
        let chord_deg = |ex: &mut Expert, v: &RopeView| {
            let f = ex.frame(v);
            let a_end = unwrapped_alpha(v, &f).last().unwrap().1;
            let a = ex.next_action(v).unwrap().unwrap();
            assert!(matches!(a.phase, Phase::Route(_)), "{:?}", a.phase);
            (ex.target.unwrap().1 - a_end).to_degrees()
        };
        // Straightened (crossed, then taut): the first chord stays within 100°.
        let mut ex = Expert::new(p, 3);
        assert_eq!(ex.next_action(&curled(true)).unwrap().unwrap().phase, Phase::Straighten);
        ex.observe(&curled(false)).unwrap();
        let taut = chord_deg(&mut ex, &curled(false));
        assert!(taut <= 100.0 + 1e-9, "{taut}°");
        // The same rope never straightened: the wider limit, and the chord goes further round.
        let mut ex = Expert::new(p, 3);
        let free = chord_deg(&mut ex, &curled(false));
        assert!(free > taut + 10.0 && free <= 170.0 + 1e-9, "{free}° vs {taut}°");
    }

    #[test]
    fn a_straighten_whose_snapped_pick_has_no_place_in_reach_picks_the_end_unsnapped() {
        let v = curled(true);
        let line = Polyline::new(&v.centreline_m);
        let plain = Expert::new(ExpertParams::default(), 3).next_action(&v).unwrap().unwrap();
        assert_eq!(plain.phase, Phase::Straighten);
        // A keypoint 1 cm nearer the tip than the wanted pick: snapped there, the pull is 1 cm
        // longer. A workspace edge 3 mm beyond the unsnapped place puts only that one in reach.
        let (k, _) = line.at(plain.pick_arc_m + 0.01);
        let dir = [plain.place_m[0] - 0.7, plain.place_m[1]];
        assert!(dir[0] < 0.0 && dir[0].abs() > 10.0 * dir[1].abs(), "the exit ray runs along −x");
        let tight = ExpertParams { workspace_min_xy_m: [plain.place_m[0] - 0.003, -0.58], ..ExpertParams::default() };
        let snapped = Expert::new(ExpertParams::default(), 3).next_action_with(&v, Some(&[k])).unwrap().unwrap();
        assert!((snapped.pick_arc_m - plain.pick_arc_m - 0.01).abs() < 1e-3, "snapped to the keypoint");
        let a = Expert::new(tight, 3).next_action_with(&v, Some(&[k])).unwrap().unwrap();
        assert_eq!(a.phase, Phase::Straighten);
        assert!((a.pick_arc_m - plain.pick_arc_m).abs() < 1e-9, "the unsnapped end: {} vs {}", a.pick_arc_m, plain.pick_arc_m);
        // With no place in reach for either, the lay.
        let none = ExpertParams { workspace_min_xy_m: [plain.place_m[0] + 0.003, -0.58], ..ExpertParams::default() };
        assert_eq!(Expert::new(none, 3).next_action_with(&v, Some(&[k])).unwrap().unwrap().phase, Phase::Lay);
    }

    #[test]
    fn the_pick_moves_to_a_keypoint_on_the_same_stretch_of_rope_never_to_a_crossing_strand() {
        let v = view();
        let line = Polyline::new(&v.centreline_m);
        let mut plain = Expert::new(ExpertParams::default(), 3);
        let a = plain.next_action(&v).unwrap().unwrap();
        // A keypoint 1.5 cm further along the rope (on its surface, 4 mm up), and one closer
        // in space that belongs to another strand (1.5 cm above the rope: a crossing).
        let (on, _) = line.at(a.pick_arc_m + 0.015);
        let on = [on[0], on[1], on[2] + 0.004];
        let crossing = [a.pick_m[0], a.pick_m[1], a.pick_m[2] + 0.015];
        let far = [a.pick_m[0] + 0.2, a.pick_m[1], a.pick_m[2]];
        let mut snapped = Expert::new(ExpertParams::default(), 3);
        let b = snapped.next_action_with(&v, Some(&[crossing, on, far])).unwrap().unwrap();
        assert!((b.pick_arc_m - (a.pick_arc_m + 0.015)).abs() < 1e-3, "{} vs {}", b.pick_arc_m, a.pick_arc_m);
        assert!(dist3(&b.pick_m, &on) < 0.005, "the pick is on the rope under the keypoint");
        // Only keypoints of other strands, or far away: the wanted point stands.
        let mut alone = Expert::new(ExpertParams::default(), 3);
        let c = alone.next_action_with(&v, Some(&[crossing, far])).unwrap().unwrap();
        assert_eq!(c.pick_arc_m, a.pick_arc_m);
        assert_eq!(c.place_m, a.place_m);
    }

    /// A rope whose end lies `end_deg` round a 2 cm pole (from the exit, counter-clockwise), at
    /// `end_rho` from its axis, with no crossing (the tuck went over, not under).
    fn wound(end_deg: f64, end_rho: f64) -> RopeView {
        let (cx, cy, exit) = (0.7, 0.0, 0.0);
        let mut cl = Vec::new();
        let n = 60;
        for i in 0..=n {
            let u = i as f64 / n as f64;
            let a = exit + u * end_deg.to_radians();
            let rho = 0.021 + u * (end_rho - 0.021) + 0.04 * (1.0 - u) * u;
            cl.push([cx + rho * a.cos(), cy + rho * a.sin(), 0.005 + 0.02 * (1.0 - u)]);
        }
        RopeView { centreline_m: cl, pole_xy_m: [cx, cy], pole_radius_m: 0.02, diameter_m: 0.01, exit_rad: exit }
    }

    #[test]
    fn a_last_chord_without_the_nip_is_backed_out_and_the_tuck_redone() {
        let p = ExpertParams { back_outs: 2, ..ExpertParams::default() };
        let mut ex = Expert::new(p, 5);
        let last = ex.route().len() - 1;
        // The expert believes it just ran the last chord of the route.
        let before = wound(300.0, 0.10);
        let _ = ex.frame(&before);
        ex.phase = Some(Phase::Route(last as u16));
        ex.target = Some(*ex.route().last().unwrap());
        let past = wound(400.0, 0.05);
        assert!(diagram(&past).is_some_and(|d| !d.half_hitch), "the test rope has no nip");
        assert!(ex.observe(&past).is_ok(), "a back-out, not a give-up");
        assert_eq!(ex.phase(), Some(Phase::BackOut));
        let f = ex.frame(&past);
        let a = ex.next_action(&past).unwrap().unwrap();
        assert_eq!(a.phase, Phase::BackOut);
        // The end goes back before the standing part, at the wrap's radius, on a clear chord.
        let (rho, alpha) = f.polar([a.place_m[0], a.place_m[1]]);
        let alpha = if alpha < 0.0 { alpha + TAU } else { alpha };
        assert!(alpha < TAU - 10f64.to_radians() && alpha > 250f64.to_radians(), "α {}", alpha.to_degrees());
        assert!((rho - ex.p.wrap_rho_m).abs() < ex.p.jitter_rho_m + 1e-9, "ρ {rho}");
        let min_d = f.radius_m + 0.005 + ex.p.clearance_m;
        assert!(chord_distance(&f, [a.pick_m[0], a.pick_m[1]], [a.place_m[0], a.place_m[1]]) >= min_d);
        // Backed out: the route starts again from where the end now is.
        assert!(ex.observe(&wound(330.0, 0.12)).is_ok());
        assert!(matches!(ex.phase(), Some(Phase::Route(_))));
        // Still past after a back-out: retried like any phase, then given up.
        let mut ex2 = Expert::new(p, 5);
        let _ = ex2.frame(&before);
        ex2.phase = Some(Phase::BackOut);
        for _ in 0..ex2.p.retries {
            assert!(ex2.observe(&past).is_ok());
            assert_eq!(ex2.phase(), Some(Phase::BackOut));
        }
        assert!(matches!(ex2.observe(&past), Err(ExpertStop::PhaseFailed { phase: Phase::BackOut, .. })));
    }

    /// A half hitch round a 2 cm pole: out of the hole radially, raised (the standing part),
    /// then one turn spiralling in to pass under it at α = 2π (the nip), and the end on round
    /// at that radius to `end_deg` (checker/tests/shapes.rs's `wrap`).
    fn hitched(end_deg: f64) -> RopeView {
        let (cx, cy, d, r) = (0.7, 0.0, 0.01, 0.02);
        let (r1, rc) = (r + 4.0 * d, r + 1.5 * d);
        let mut pol = vec![];
        let mut seg = |a0: f64, rho0: f64, z0: f64, a1: f64, rho1: f64, z1: f64, n: usize| {
            for i in 1..=n {
                let u = i as f64 / n as f64;
                pol.push((a0 + u * (a1 - a0), rho0 + u * (rho1 - rho0), z0 + u * (z1 - z0)));
            }
        };
        let rho = |a: f64| r1 + (rc - r1) * a / TAU;
        seg(0.0, r, 1.5 * d, 0.0, r1, 1.5 * d, 8);
        seg(0.0, r1, 1.5 * d, 0.5, rho(0.5), 0.5 * d, 6);
        seg(0.5, rho(0.5), 0.5 * d, TAU - 0.6, rho(TAU - 0.6), 0.5 * d, 60);
        seg(TAU - 0.6, rho(TAU - 0.6), 0.5 * d, TAU, rc, 0.5 * d, 6);
        let end = end_deg.to_radians();
        seg(TAU, rc, 0.5 * d, end, rc, 0.5 * d, ((end - TAU) / 0.06).ceil() as usize);
        let mut cl = vec![[cx + r, cy, 1.5 * d]];
        cl.extend(pol.iter().map(|&(a, rho, z)| [cx + rho * a.cos(), cy + rho * a.sin(), z]));
        RopeView { centreline_m: cl, pole_xy_m: [cx, cy], pole_radius_m: r, diameter_m: d, exit_rad: 0.0 }
    }

    #[test]
    fn the_end_is_dressed_again_while_it_lies_short_and_at_most_dresses_times() {
        let p = ExpertParams { dresses: 2, dress_until_rad: 505f64.to_radians(), ..ExpertParams::snug() };
        assert!(diagram(&hitched(480.0)).is_some_and(|d| d.valid && d.half_hitch), "the test rope is a half hitch");
        let dressed_once = |end_deg: f64| {
            let mut ex = Expert::new(p, 3);
            let _ = ex.frame(&hitched(440.0));
            ex.phase = Some(Phase::Dress);
            assert!(ex.observe(&hitched(end_deg)).is_ok());
            ex
        };
        // Short of 505° after the first dress: a second one, planned from where the end lies.
        let mut ex = dressed_once(480.0);
        assert_eq!(ex.phase(), Some(Phase::Dress));
        let a = ex.next_action(&hitched(480.0)).unwrap().unwrap();
        assert_eq!(a.phase, Phase::Dress);
        // After the second, done wherever the end lies (two at most).
        assert!(ex.observe(&hitched(490.0)).is_ok());
        assert_eq!(ex.phase(), None);
        assert!(ex.next_action(&hitched(490.0)).unwrap().is_none());
        // Past 505° after the first: done.
        assert_eq!(dressed_once(520.0).phase(), None);
        // One dress allowed: done even when short.
        let mut one = Expert::new(ExpertParams { dresses: 1, ..p }, 3);
        let _ = one.frame(&hitched(440.0));
        one.phase = Some(Phase::Dress);
        assert!(one.observe(&hitched(480.0)).is_ok());
        assert_eq!(one.phase(), None);
    }

    #[test]
    fn a_dress_that_loses_the_nip_is_tucked_again_once_then_given_up() {
        let p = ExpertParams::snug();
        let mut ex = Expert::new(p, 3);
        let _ = ex.frame(&hitched(440.0));
        ex.phase = Some(Phase::Dress);
        // The end came back out from under the standing part: no crossing at all.
        let out = wound(430.0, 0.07);
        assert!(diagram(&out).is_some_and(|d| !d.half_hitch), "the test rope has no nip");
        assert!(ex.observe(&out).is_ok(), "a re-tuck, not a give-up");
        assert!(matches!(ex.phase(), Some(Phase::Route(_))));
        // The route resumes past where the end lies, on a chord that clears the pole.
        let f = ex.frame(&out);
        let a = ex.next_action(&out).unwrap().unwrap();
        assert!(matches!(a.phase, Phase::Route(_)), "{:?}", a.phase);
        let (_, alpha) = f.polar([a.place_m[0], a.place_m[1]]);
        let end = unwrapped_alpha(&out, &f).last().unwrap().1;
        let placed = end + wrap_pi(alpha - end);
        assert!(placed > end, "placed on round: α {:.0}° from {:.0}°", placed.to_degrees(), end.to_degrees());
        assert!(chord_distance(&f, [a.pick_m[0], a.pick_m[1]], [a.place_m[0], a.place_m[1]]) >= f.radius_m + 0.005 + p.clearance_m);
        assert_eq!(ex.retries, 1);
        // A second dress that loses it: given up (re_tucks = 1).
        ex.phase = Some(Phase::Dress);
        assert!(matches!(ex.observe(&out), Err(ExpertStop::PhaseFailed { phase: Phase::Dress, .. })));
        // None allowed: the first loss is final.
        let mut none = Expert::new(ExpertParams { re_tucks: 0, ..p }, 3);
        let _ = none.frame(&hitched(440.0));
        none.phase = Some(Phase::Dress);
        assert!(matches!(none.observe(&out), Err(ExpertStop::PhaseFailed { phase: Phase::Dress, .. })));
    }

    #[test]
    fn the_route_goes_round_the_pole_and_under_the_standing_part() {
        let ex = Expert::new(ExpertParams::default(), 1);
        let r = ex.route();
        assert!(r.windows(2).all(|w| w[1].1 > w[0].1), "α increases along the route");
        let last = r.last().unwrap();
        assert!(last.1 > TAU, "the end goes past the standing part (α = 2π)");
        // Where it crosses α = 2π it hugs the pole (under the strand hanging from the hole).
        let at = r.iter().find(|w| w.1 >= TAU).unwrap();
        assert!(at.0 < 0.07);
    }

    #[test]
    fn the_view_from_ground_truth_takes_the_exit_from_the_first_segment() {
        let mut gt: SimGroundTruthV2 = unsafe { std::mem::zeroed() };
        let v = view();
        for (i, p) in v.centreline_m.iter().enumerate() {
            gt.centreline_m[i] = [p[0] as f32, p[1] as f32, p[2] as f32];
        }
        gt.centreline_count = v.centreline_m.len() as u32;
        gt.pole_x_m = 0.7;
        gt.pole_radius_m = 0.02;
        gt.rope_diameter_m = 0.01;
        let g = RopeView::from_ground_truth(&gt).unwrap();
        assert!(wrap_pi(g.exit_rad - v.exit_rad).abs() < 0.2, "{} vs {}", g.exit_rad, v.exit_rad);
        gt.centreline_m[3][1] = f32::NAN;
        assert!(RopeView::from_ground_truth(&gt).is_none(), "a non-finite centreline is refused");
        gt.centreline_count = 2;
        assert!(RopeView::from_ground_truth(&gt).is_none());
    }
}

//! Hitch checker on a rope centreline around a vertical pole.
//!
//! Implements the planar-diagram test of `docs/hitch.md`:
//! drop samples inside the pole, resample and lightly smooth, project along the pole axis
//! (the pole becomes a puncture point), find self-crossings, simplify with pole-aware
//! Reidemeister moves, then look for a half hitch / clove hitch among the surviving crossings.
//!
//! Conventions:
//! - The centreline runs from the standing side (where the rope leaves the pole's hole) to the
//!   working end. Leading samples inside the pole are the rope in the hole: they are dropped and
//!   the rope is made to start where it crosses the pole surface. Samples inside the pole further
//!   along mean the rope penetrates the pole: they are dropped too, but the frame is invalid.
//! - Winding is signed, in turns, counter-clockwise seen from above (+z) positive.
//! - A crossing's `sign` follows the knot-theory convention: +1 when the over tangent turned
//!   counter-clockwise (< 180°) meets the under tangent, i.e. `cross(t_over, t_under) > 0`.
//! - Knot verdicts are only reported on valid frames (`valid == false` forces them false), since
//!   an interpenetrating or pole-piercing rope has no trustworthy diagram.
//!
//! Clove hitch: crossings `a` then `b` (ordered by their later visit) with round(w) = ±1 and the
//! same sign, `b` a nip with enough tail, and `b`'s over-strand lying after `a`'s earlier visit
//! along the rope. The "original standing part" is taken as the rope before the first
//! pole-enclosing loop starts, i.e. before `a`'s earlier visit. We deliberately do not demand
//! that `b`'s over-strand lies after `a`'s *later* visit (after the first turn has closed): in
//! the usual clove the riding strand is the one that closes the first turn by crossing the
//! standing part, and the end may be tucked under it before or after that crossing along the
//! rope; the stricter rule would reject such ties. Note that with the pole as a puncture a
//! second nip under the standing part seldom reaches this rule: after a round turn it closes
//! two turns (w = 2), and a hook back under it forms a bigon that R2 removes.

use serde::{Deserialize, Serialize};
use std::f64::consts::{PI, TAU};

/// Most resampled points accepted (40 m of rope at 4 mm); the crossing search is quadratic.
pub const MAX_SAMPLES: usize = 10_000;

/// Vertical pole: its axis passes through (`x_m`, `y_m`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pole {
    pub x_m: f64,
    pub y_m: f64,
    pub radius_m: f64,
}

/// Thresholds of the diagram test (starting points to calibrate in simulation).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CheckParams {
    /// Arc-length spacing of the resampled centreline.
    pub resample_m: f64,
    /// Rope needed from the nip to the working end.
    pub min_tail_m: f64,
    /// Largest |w − round(w)| accepted for a crossing's winding (turns).
    pub winding_tol: f64,
    /// A surviving crossing whose height gap is below this fraction of the diameter is
    /// interpenetration.
    pub min_gap_fraction: f64,
}

impl Default for CheckParams {
    fn default() -> Self {
        Self {
            resample_m: 0.004,
            min_tail_m: 0.03,
            winding_tol: 0.1,
            min_gap_fraction: 0.5,
        }
    }
}

/// One crossing of the projected centreline. Arc positions are measured along the resampled
/// rope from its start at the pole surface.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Crossing {
    /// Location in the table plane.
    pub x_m: f64,
    pub y_m: f64,
    /// Arc position of the visit that is on top.
    pub s_over_m: f64,
    /// Arc position of the visit that is underneath.
    pub s_under_m: f64,
    /// The working-side (later) visit is on top; false means a nip.
    pub over_is_later: bool,
    /// +1 or −1, `cross(t_over, t_under)` in the table plane.
    pub sign: i8,
    /// Signed turns about the pole axis of the rope between the two visits.
    pub winding: f64,
    /// Height difference between the two visits.
    pub gap_m: f64,
}

impl Crossing {
    /// Arc position of the visit nearer the standing side.
    pub fn s_earlier_m(&self) -> f64 {
        self.s_over_m.min(self.s_under_m)
    }

    /// Arc position of the visit nearer the working end.
    pub fn s_later_m(&self) -> f64 {
        self.s_over_m.max(self.s_under_m)
    }

    /// The later (working-side) strand passes under the earlier one.
    pub fn is_nip(&self) -> bool {
        !self.over_is_later
    }
}

/// Outcome of the diagram test, with the quantities a planner tracks between phases.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DiagramReport {
    /// No interpenetration, no rope inside the pole, every surviving winding near an integer.
    pub valid: bool,
    /// All of `reasons` joined with "; ", or None when valid.
    pub reason: Option<String>,
    pub reasons: Vec<String>,
    pub half_hitch: bool,
    pub clove_hitch: bool,
    /// Signed turns of the whole rope about the pole axis, start to working end.
    pub winding_turns: f64,
    /// Signed turns of the rope from its start to the nip's later (under) pass: the turn the
    /// nip closes plus where round the pole the nip sits. Unlike `winding_turns` it does not
    /// count the tail beyond the nip, which swings freely on a slippery table without the
    /// hitch changing. None when there is no nip.
    pub turn_winding_turns: Option<f64>,
    /// Crossings found before simplification.
    pub crossings_raw: usize,
    /// Crossings that survive simplification, ordered by their later visit.
    pub crossings: Vec<Crossing>,
    /// Index into `crossings` of the half-hitch nip candidate (a nip with |w| = 1) with the
    /// longest tail, whether or not that tail is long enough.
    pub nip: Option<usize>,
    /// Rope from that nip to the working end.
    pub tail_m: Option<f64>,
    /// Indices into `crossings` of the clove hitch's (a, b) when found.
    pub clove: Option<[usize; 2]>,
    /// Length of the resampled rope outside the pole.
    pub rope_length_m: f64,
    /// Input samples dropped because they lie inside the pole.
    pub dropped_inside_pole: usize,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CheckError {
    #[error("centreline has {0} points; at least 2 are needed")]
    TooFewPoints(usize),
    #[error("centreline point {0} has a non-finite coordinate")]
    NonFinitePoint(usize),
    #[error("pole position or radius is not finite")]
    NonFinitePole,
    #[error("pole radius {0} m is not positive")]
    NonPositiveRadius(f64),
    #[error("rope diameter {0} m is not positive and finite")]
    BadDiameter(f64),
    #[error("check parameter {0} is out of range")]
    BadParam(&'static str),
    #[error("every centreline point lies inside the pole")]
    AllInsidePole,
    #[error("only {0} centreline point(s) lie outside the pole; at least 2 are needed")]
    TooFewOutsidePole(usize),
    #[error("centreline outside the pole has zero length")]
    ZeroLength,
    #[error("resampling would give {0} samples, more than {MAX_SAMPLES}")]
    TooManySamples(f64),
}

/// Runs the diagram test on one centreline (metres, z up, table at z = 0).
pub fn check_diagram(
    centreline: &[[f64; 3]],
    pole: &Pole,
    diameter_m: f64,
    params: &CheckParams,
) -> Result<DiagramReport, CheckError> {
    validate(centreline, pole, diameter_m, params)?;
    let kept = drop_inside_pole(centreline, pole)?;
    let mut pts = resample(&kept.points, params.resample_m)?;
    smooth(&mut pts);
    let s_m = arc_lengths(&pts);
    let phi = unwrapped_phi(&pts, pole);
    let rope_length_m = s_m.last().copied().unwrap_or(0.0);

    let raw = find_crossings(&pts, &s_m, &phi, pole);
    let mut kept_idx = simplify(&raw, params.winding_tol);
    kept_idx.sort_by(|&a, &b| raw[a].s_late.total_cmp(&raw[b].s_late));
    let crossings: Vec<Crossing> = kept_idx.iter().map(|&k| raw[k].to_crossing()).collect();

    let mut reasons = Vec::new();
    if kept.dropped_beyond_hole > 0 {
        reasons.push(format!(
            "rope passes inside the pole beyond the hole ({} samples dropped)",
            kept.dropped_beyond_hole
        ));
    }
    let tol = params.winding_tol;
    let min_gap_m = params.min_gap_fraction * diameter_m;
    for c in &crossings {
        if !near_integer(c.winding, tol) {
            reasons.push(format!(
                "crossing at s = {:.3} m has winding {:.3}, not within {tol} of an integer",
                c.s_later_m(),
                c.winding
            ));
        }
        if c.gap_m < min_gap_m {
            reasons.push(format!(
                "interpenetration: crossing at s = {:.3} m has height gap {:.4} m < {:.4} m",
                c.s_later_m(),
                c.gap_m,
                min_gap_m
            ));
        }
    }
    let valid = reasons.is_empty();

    // Half hitch: a nip closing exactly one turn about the pole, with rope left beyond it.
    let tail_of = |c: &Crossing| rope_length_m - c.s_later_m();
    let turns_of = |c: &Crossing| {
        if near_integer(c.winding, tol) {
            c.winding.round()
        } else {
            0.0
        }
    };
    let nip = (0..crossings.len())
        .filter(|&i| crossings[i].is_nip() && turns_of(&crossings[i]).abs() == 1.0)
        .max_by(|&a, &b| tail_of(&crossings[a]).total_cmp(&tail_of(&crossings[b])));
    let tail_m = nip.map(|i| tail_of(&crossings[i]));
    let turn_winding_turns = nip.map(|i| (phi_at(&s_m, &phi, crossings[i].s_later_m()) - phi[0]) / TAU);
    let half_hitch = valid && tail_m.is_some_and(|t| t >= params.min_tail_m);

    // Clove hitch: see the module docs for the riding-turn rule.
    let mut clove = None;
    'outer: for b in 0..crossings.len() {
        let cb = &crossings[b];
        let wb = turns_of(cb);
        if !cb.is_nip() || wb.abs() != 1.0 || tail_of(cb) < params.min_tail_m {
            continue;
        }
        for (a, ca) in crossings.iter().enumerate().take(b) {
            if turns_of(ca) == wb && cb.s_earlier_m() > ca.s_earlier_m() {
                clove = Some([a, b]);
                break 'outer;
            }
        }
    }
    let clove_hitch = valid && clove.is_some();

    Ok(DiagramReport {
        valid,
        reason: if valid {
            None
        } else {
            Some(reasons.join("; "))
        },
        reasons,
        half_hitch,
        clove_hitch,
        winding_turns: (phi[phi.len() - 1] - phi[0]) / TAU,
        turn_winding_turns,
        crossings_raw: raw.len(),
        crossings,
        nip,
        tail_m,
        clove,
        rope_length_m,
        dropped_inside_pole: kept.dropped_leading + kept.dropped_beyond_hole,
    })
}

fn near_integer(w: f64, tol: f64) -> bool {
    (w - w.round()).abs() < tol
}

fn validate(
    centreline: &[[f64; 3]],
    pole: &Pole,
    diameter_m: f64,
    params: &CheckParams,
) -> Result<(), CheckError> {
    if centreline.len() < 2 {
        return Err(CheckError::TooFewPoints(centreline.len()));
    }
    if let Some(i) = centreline
        .iter()
        .position(|p| !p.iter().all(|v| v.is_finite()))
    {
        return Err(CheckError::NonFinitePoint(i));
    }
    if !(pole.x_m.is_finite() && pole.y_m.is_finite() && pole.radius_m.is_finite()) {
        return Err(CheckError::NonFinitePole);
    }
    if pole.radius_m <= 0.0 {
        return Err(CheckError::NonPositiveRadius(pole.radius_m));
    }
    if !(diameter_m.is_finite() && diameter_m > 0.0) {
        return Err(CheckError::BadDiameter(diameter_m));
    }
    let p = params;
    if !(p.resample_m.is_finite() && p.resample_m > 0.0) {
        return Err(CheckError::BadParam("resample_m"));
    }
    if !(p.min_tail_m.is_finite() && p.min_tail_m >= 0.0) {
        return Err(CheckError::BadParam("min_tail_m"));
    }
    // Above 0.5 every real number is "near an integer", which would disable the check.
    if !(p.winding_tol > 0.0 && p.winding_tol <= 0.5) {
        return Err(CheckError::BadParam("winding_tol"));
    }
    if !(p.min_gap_fraction.is_finite() && p.min_gap_fraction >= 0.0) {
        return Err(CheckError::BadParam("min_gap_fraction"));
    }
    Ok(())
}

struct Kept {
    points: Vec<[f64; 3]>,
    dropped_leading: usize,
    dropped_beyond_hole: usize,
}

fn horizontal_dist2(p: &[f64; 3], pole: &Pole) -> f64 {
    let (dx, dy) = (p[0] - pole.x_m, p[1] - pole.y_m);
    dx * dx + dy * dy
}

fn lerp3(a: &[f64; 3], b: &[f64; 3], t: f64) -> [f64; 3] {
    [
        a[0] + t * (b[0] - a[0]),
        a[1] + t * (b[1] - a[1]),
        a[2] + t * (b[2] - a[2]),
    ]
}

fn dist3(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2) + (b[2] - a[2]).powi(2)).sqrt()
}

fn drop_inside_pole(centreline: &[[f64; 3]], pole: &Pole) -> Result<Kept, CheckError> {
    let r2 = pole.radius_m * pole.radius_m;
    let inside = |p: &[f64; 3]| horizontal_dist2(p, pole) < r2;
    let lead = centreline.iter().take_while(|p| inside(p)).count();
    if lead == centreline.len() {
        return Err(CheckError::AllInsidePole);
    }
    let mut points = Vec::with_capacity(centreline.len() - lead + 1);
    if lead > 0 {
        // Start the rope where it leaves the hole (crosses the pole surface), so that a sparse
        // centreline does not start a sample's length away from the pole.
        let (a, b) = (&centreline[lead - 1], &centreline[lead]);
        let (ax, ay) = (a[0] - pole.x_m, a[1] - pole.y_m);
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let qa = dx * dx + dy * dy;
        let qb = 2.0 * (ax * dx + ay * dy);
        let qc = ax * ax + ay * ay - r2; // < 0: a is inside, so one root lies in [0, 1]
        if qa > 0.0 {
            let t = (-qb + (qb * qb - 4.0 * qa * qc).max(0.0).sqrt()) / (2.0 * qa);
            points.push(lerp3(a, b, t.clamp(0.0, 1.0)));
        }
    }
    let mut dropped_beyond_hole = 0;
    let mut outside = 0;
    for p in &centreline[lead..] {
        if inside(p) {
            dropped_beyond_hole += 1;
        } else {
            outside += 1;
            points.push(*p);
        }
    }
    if outside < 2 {
        return Err(CheckError::TooFewOutsidePole(outside));
    }
    Ok(Kept {
        points,
        dropped_leading: lead,
        dropped_beyond_hole,
    })
}

/// Uniform resampling along 3D arc length; both end points are kept.
fn resample(points: &[[f64; 3]], step_m: f64) -> Result<Vec<[f64; 3]>, CheckError> {
    let seg_len: Vec<f64> = points.windows(2).map(|w| dist3(&w[0], &w[1])).collect();
    let total: f64 = seg_len.iter().sum();
    if total.is_nan() || total <= 0.0 {
        return Err(CheckError::ZeroLength);
    }
    let n_seg_f = (total / step_m).ceil().max(1.0);
    if n_seg_f.is_nan() || n_seg_f >= MAX_SAMPLES as f64 {
        return Err(CheckError::TooManySamples(n_seg_f + 1.0));
    }
    let n_seg = n_seg_f as usize;
    let h = total / n_seg as f64;
    let mut out = Vec::with_capacity(n_seg + 1);
    out.push(points[0]);
    let (mut seg, mut seg_start) = (0usize, 0.0f64);
    for k in 1..n_seg {
        let s = k as f64 * h;
        while seg + 1 < seg_len.len() && seg_start + seg_len[seg] < s {
            seg_start += seg_len[seg];
            seg += 1;
        }
        let t = if seg_len[seg] > 0.0 {
            ((s - seg_start) / seg_len[seg]).clamp(0.0, 1.0)
        } else {
            0.0
        };
        out.push(lerp3(&points[seg], &points[seg + 1], t));
    }
    out.push(points[points.len() - 1]);
    Ok(out)
}

/// One pass of a [1/4, 1/2, 1/4] filter: removes sample jitter without moving the ends or
/// visibly shrinking a turn (a 4 mm step shrinks a 2 cm turn radius by ~0.1 mm).
fn smooth(pts: &mut [[f64; 3]]) {
    if pts.len() < 3 {
        return;
    }
    let orig = pts.to_vec();
    for i in 1..pts.len() - 1 {
        for k in 0..3 {
            pts[i][k] = 0.25 * orig[i - 1][k] + 0.5 * orig[i][k] + 0.25 * orig[i + 1][k];
        }
    }
}

fn arc_lengths(pts: &[[f64; 3]]) -> Vec<f64> {
    let mut s = Vec::with_capacity(pts.len());
    let mut acc = 0.0;
    s.push(0.0);
    for w in pts.windows(2) {
        acc += dist3(&w[0], &w[1]);
        s.push(acc);
    }
    s
}

fn wrap_pi(a: f64) -> f64 {
    (a + PI).rem_euclid(TAU) - PI
}

fn polar_angle(x: f64, y: f64, pole: &Pole) -> f64 {
    (y - pole.y_m).atan2(x - pole.x_m)
}

/// φ at arc length `s` (clamped to the rope), linear between samples.
fn phi_at(s_m: &[f64], phi: &[f64], s: f64) -> f64 {
    let i = s_m.partition_point(|&x| x <= s);
    if i == 0 {
        return phi[0];
    }
    if i >= s_m.len() {
        return phi[phi.len() - 1];
    }
    let (s0, s1) = (s_m[i - 1], s_m[i]);
    let t = if s1 > s0 { (s - s0) / (s1 - s0) } else { 0.0 };
    phi[i - 1] + t * (phi[i] - phi[i - 1])
}

/// Polar angle about the pole axis, unwrapped along the rope.
fn unwrapped_phi(pts: &[[f64; 3]], pole: &Pole) -> Vec<f64> {
    let mut phi = Vec::with_capacity(pts.len());
    let mut prev = polar_angle(pts[0][0], pts[0][1], pole);
    let mut acc = prev;
    phi.push(acc);
    for p in &pts[1..] {
        let a = polar_angle(p[0], p[1], pole);
        acc += wrap_pi(a - prev);
        prev = a;
        phi.push(acc);
    }
    phi
}

/// One self-crossing, described by its earlier and later visit along the rope.
#[derive(Debug, Clone)]
struct RawCrossing {
    x_m: f64,
    y_m: f64,
    s_early: f64,
    s_late: f64,
    z_early: f64,
    z_late: f64,
    phi_early: f64,
    phi_late: f64,
    tan_early: [f64; 2],
    tan_late: [f64; 2],
}

impl RawCrossing {
    fn over_is_later(&self) -> bool {
        self.z_late > self.z_early
    }

    /// Whether the given visit (early or late) is the one on top.
    fn visit_is_over(&self, early: bool) -> bool {
        early != self.over_is_later()
    }

    fn winding(&self) -> f64 {
        (self.phi_late - self.phi_early) / TAU
    }

    fn to_crossing(&self) -> Crossing {
        let later_over = self.over_is_later();
        let (t_over, t_under) = if later_over {
            (self.tan_late, self.tan_early)
        } else {
            (self.tan_early, self.tan_late)
        };
        let cross = t_over[0] * t_under[1] - t_over[1] * t_under[0];
        Crossing {
            x_m: self.x_m,
            y_m: self.y_m,
            s_over_m: if later_over {
                self.s_late
            } else {
                self.s_early
            },
            s_under_m: if later_over {
                self.s_early
            } else {
                self.s_late
            },
            over_is_later: later_over,
            sign: if cross >= 0.0 { 1 } else { -1 },
            winding: self.winding(),
            gap_m: (self.z_late - self.z_early).abs(),
        }
    }
}

/// All crossings of the projected polyline between non-adjacent segments. Parameters are taken
/// half-open, [0, 1), so a crossing through a shared vertex is counted once.
fn find_crossings(pts: &[[f64; 3]], s_m: &[f64], phi: &[f64], pole: &Pole) -> Vec<RawCrossing> {
    let n_seg = pts.len() - 1;
    let bbox: Vec<[f64; 4]> = pts
        .windows(2)
        .map(|w| {
            [
                w[0][0].min(w[1][0]),
                w[0][0].max(w[1][0]),
                w[0][1].min(w[1][1]),
                w[0][1].max(w[1][1]),
            ]
        })
        .collect();
    // Exact polar angle of a point on segment i, continuous with the unwrapped samples.
    let phi_at = |i: usize, x: f64, y: f64| {
        phi[i] + wrap_pi(polar_angle(x, y, pole) - polar_angle(pts[i][0], pts[i][1], pole))
    };
    let mut out = Vec::new();
    for i in 0..n_seg {
        let (p, bi) = (&pts[i], &bbox[i]);
        let r = [pts[i + 1][0] - p[0], pts[i + 1][1] - p[1]];
        for j in (i + 2)..n_seg {
            let bj = &bbox[j];
            if bj[0] > bi[1] || bj[1] < bi[0] || bj[2] > bi[3] || bj[3] < bi[2] {
                continue;
            }
            let q = &pts[j];
            let sv = [pts[j + 1][0] - q[0], pts[j + 1][1] - q[1]];
            let denom = r[0] * sv[1] - r[1] * sv[0];
            let scale = (r[0].hypot(r[1])) * (sv[0].hypot(sv[1]));
            if denom.abs() <= 1e-12 * scale || scale == 0.0 {
                continue; // parallel or degenerate: no transversal crossing
            }
            let qp = [q[0] - p[0], q[1] - p[1]];
            let t = (qp[0] * sv[1] - qp[1] * sv[0]) / denom;
            let u = (qp[0] * r[1] - qp[1] * r[0]) / denom;
            if !((0.0..1.0).contains(&t) && (0.0..1.0).contains(&u)) {
                continue;
            }
            let x = p[0] + t * r[0];
            let y = p[1] + t * r[1];
            out.push(RawCrossing {
                x_m: x,
                y_m: y,
                s_early: s_m[i] + t * (s_m[i + 1] - s_m[i]),
                s_late: s_m[j] + u * (s_m[j + 1] - s_m[j]),
                z_early: p[2] + t * (pts[i + 1][2] - p[2]),
                z_late: q[2] + u * (pts[j + 1][2] - q[2]),
                phi_early: phi_at(i, x, y),
                phi_late: phi_at(j, x, y),
                tan_early: r,
                tan_late: sv,
            });
        }
    }
    out
}

/// A visit of the rope to a crossing: (arc position, crossing index, is the earlier visit).
type Visit = (f64, usize, bool);

/// Pole-aware Reidemeister simplification; returns the indices of the surviving crossings.
/// A monogon (R1) or a bigon with one strand over at both crossings (R2) is removed only when
/// its loop does not wind about the pole (|w| < tol), so real turns round the pole survive.
fn simplify(raw: &[RawCrossing], tol: f64) -> Vec<usize> {
    let mut alive: Vec<usize> = (0..raw.len()).collect();
    loop {
        let mut visits: Vec<Visit> = alive
            .iter()
            .flat_map(|&k| [(raw[k].s_early, k, true), (raw[k].s_late, k, false)])
            .collect();
        visits.sort_by(|a, b| a.0.total_cmp(&b.0));
        let removed = find_r1(raw, &visits, tol)
            .map(|k| [k, k])
            .or_else(|| find_r2(raw, &visits, tol));
        match removed {
            Some([k1, k2]) => alive.retain(|&k| k != k1 && k != k2),
            None => return alive,
        }
    }
}

fn find_r1(raw: &[RawCrossing], visits: &[Visit], tol: f64) -> Option<usize> {
    visits
        .windows(2)
        .find(|w| w[0].1 == w[1].1 && raw[w[0].1].winding().abs() < tol)
        .map(|w| w[0].1)
}

fn find_r2(raw: &[RawCrossing], visits: &[Visit], tol: f64) -> Option<[usize; 2]> {
    // Position in `visits` of each crossing's earlier and later visit.
    let mut pos = vec![[usize::MAX; 2]; raw.len()];
    for (i, v) in visits.iter().enumerate() {
        pos[v.1][usize::from(!v.2)] = i;
    }
    let phi_of = |v: &Visit| {
        if v.2 {
            raw[v.1].phi_early
        } else {
            raw[v.1].phi_late
        }
    };
    for i in 0..visits.len().saturating_sub(1) {
        let (va, vb) = (&visits[i], &visits[i + 1]);
        let (k1, k2) = (va.1, vb.1);
        if k1 == k2 {
            continue;
        }
        // Arc A runs from k1 to k2 with no visit between; arc B must join their other visits.
        let o1 = pos[k1][usize::from(va.2)];
        let o2 = pos[k2][usize::from(vb.2)];
        if o1.abs_diff(o2) != 1 {
            continue;
        }
        // Same strand on top at both crossings, else it is a clasp, not a removable bigon.
        if raw[k1].visit_is_over(va.2) != raw[k2].visit_is_over(vb.2) {
            continue;
        }
        // Loop: along A from k1 to k2, then back along B from k2 to k1.
        let dphi = phi_of(vb) - phi_of(va) + phi_of(&visits[o1]) - phi_of(&visits[o2]);
        if (dphi / TAU).abs() < tol {
            return Some([k1, k2]);
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A synthetic crossing for exercising the simplification on Gauss codes directly.
    fn raw(s: [f64; 2], later_over: bool, phi: [f64; 2]) -> RawCrossing {
        RawCrossing {
            x_m: 0.0,
            y_m: 0.0,
            s_early: s[0],
            s_late: s[1],
            z_early: if later_over { 0.0 } else { 1.0 },
            z_late: if later_over { 1.0 } else { 0.0 },
            phi_early: phi[0],
            phi_late: phi[1],
            tan_early: [1.0, 0.0],
            tan_late: [0.0, 1.0],
        }
    }

    #[test]
    fn r1_removes_only_loops_that_miss_the_pole() {
        let curl = [raw([0.1, 0.2], false, [0.3, 0.3])];
        assert!(simplify(&curl, 0.1).is_empty());
        let turn = [raw([0.1, 0.2], false, [0.3, 0.3 + TAU])];
        assert_eq!(simplify(&turn, 0.1), vec![0]);
        let turn_cw = [raw([0.1, 0.2], true, [0.3, 0.3 - TAU])];
        assert_eq!(simplify(&turn_cw, 0.1), vec![0]);
    }

    #[test]
    fn r2_needs_same_over_strand_and_no_pole_inside() {
        // Gauss code 1 2 1 2 (visits at s = 0.1, 0.2, 0.3, 0.4): arcs 1e→2e and 1l→2l bound a
        // bigon whose winding is [φ(2e) − φ(1e) − (φ(2l) − φ(1l))] / 2π.
        let bigon = |second_later_over: bool, extra_turns: f64| {
            let (p1e, p2e, p1l) = (0.2, 0.5, 0.2 + TAU);
            let p2l = p1l + (p2e - p1e) + extra_turns * TAU;
            vec![
                raw([0.1, 0.3], false, [p1e, p1l]),
                raw([0.2, 0.4], second_later_over, [p2e, p2l]),
            ]
        };
        // The earlier strand is over at both crossings and the bigon misses the pole: removed.
        assert!(simplify(&bigon(false, 0.0), 0.1).is_empty());
        // Over at one crossing, under at the other (a clasp): kept.
        assert_eq!(simplify(&bigon(true, 0.0), 0.1).len(), 2);
        // The bigon goes round the pole: kept.
        assert_eq!(simplify(&bigon(false, 1.0), 0.1).len(), 2);
        assert_eq!(simplify(&bigon(false, -1.0), 0.1).len(), 2);
    }

    #[test]
    fn resample_keeps_ends_and_spacing() {
        let pts = [[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.1, 0.1, 0.0]];
        let out = resample(&pts, 0.004).unwrap();
        assert_eq!(out.len(), 51);
        assert_eq!(out[0], pts[0]);
        assert_eq!(out[50], pts[2]);
        for w in out.windows(2) {
            assert!((dist3(&w[0], &w[1]) - 0.004).abs() < 1e-9);
        }
    }

    #[test]
    fn leading_samples_in_the_hole_start_the_rope_at_the_surface() {
        let pole = Pole {
            x_m: 1.0,
            y_m: 2.0,
            radius_m: 0.02,
        };
        let pts = [
            [1.0, 2.0, 0.01],
            [1.01, 2.0, 0.01],
            [1.03, 2.0, 0.01],
            [1.05, 2.0, 0.01],
        ];
        let kept = drop_inside_pole(&pts, &pole).unwrap();
        assert_eq!(kept.dropped_leading, 2);
        assert_eq!(kept.dropped_beyond_hole, 0);
        assert!((kept.points[0][0] - 1.02).abs() < 1e-12);
        assert_eq!(kept.points.len(), 3);
    }
}

//! "Formed" and "holds" for a tie on the [`World`] (`docs/hitch.md`): the checker's
//! diagram test on the ground-truth centreline, and a pull test.
//!
//! **Pull test** (`docs/hitch.md`). The rope's root is anchored in the hole, so the
//! load goes in where the standing part enters the turn ([`Load::StandingPart`], the default)
//! or on the turn itself ([`Load::Turn`], pulled radially): the rope is grasped and pulled at
//! `speed_m_s` for `distance_m` or until the grasp's force reaches `max_force_n` (hitch.md's
//! "about 10 cm … or up to ~5 N"; without a limit the weld's own ~600 N slip bounds it), held
//! `hold_s`, released, and the rope settles. Rope–table friction is lowered for the test
//! (`table_friction`, restored after) so the table cannot hold the knot. The turn either
//! tightens onto the pole with the end held in the nip (holds), or slides round and drags the
//! end out (does not hold). It passes when, under load and after release, the diagram is still
//! a half hitch, the winding (whole rope, or the turn up to the nip) changed less than
//! `max_winding_change` turns, the working end moved at most `max_end_move_m` relative to the
//! pole (or at most `max_tail_slip_m` of rope came through the nip), and the rope went taut
//! (the force reached `max_force_n`; without one, the grasp lagged its handle by
//! `min_taut_lag_m` or slipped) rather than sliding freely.

use crate::scripted::{down, polar_centreline, Executor, PoleFrame};
use crate::world::{GraspState, World, WorldError};
use hitch_checker::{check_diagram, CheckParams, DiagramReport, Pole};

/// The checker's diagram test on the world's current ground-truth centreline.
pub fn diagram(w: &World) -> DiagramReport {
    let mut cl = Vec::new();
    w.centreline(&mut cl);
    let lay = w.layout();
    let pole = Pole { x_m: lay.pole_xy_m[0], y_m: lay.pole_xy_m[1], radius_m: lay.pole_radius_m };
    check_diagram(&cl, &pole, w.rope().diameter_m, &CheckParams::default()).expect("a world centreline is a valid checker input")
}

/// Where the load goes in.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Load {
    /// The turn, grasped this far round from the exit (rad, wrap sense), pulled radially.
    Turn { alpha_rad: f64 },
    /// The standing part where it enters the turn: grasped `off_m` out from the pole surface
    /// before the rope first touches the pole, pulled away from the turn along it.
    StandingPart { off_m: f64 },
}

#[derive(Debug, Clone, Copy)]
pub struct PullTest {
    pub load: Load,
    /// Rope–table friction during the test (restored after); None keeps it.
    pub table_friction: Option<f64>,
    pub distance_m: f64,
    pub speed_m_s: f64,
    pub hold_s: f64,
    pub settle_s: f64,
    pub max_end_move_m: f64,
    pub max_winding_change: f64,
    pub min_taut_lag_m: f64,
    /// [`Load::StandingPart`] only: pull radially away from the pole (hitch.md's wording)
    /// instead of away from the turn along the rope.
    pub standing_radial: bool,
    /// When set, slip is judged by the rope drawn through the nip (the checker's tail before
    /// minus its least value under load or after) instead of by the end's displacement
    /// (`max_end_move_m`, the wrong gauge for a long tail that swings), m.
    pub max_tail_slip_m: Option<f64>,
    /// Judge the winding change on the turn up to the nip (the checker's
    /// `turn_winding_turns`) instead of the whole rope: with the table made slippery the tail
    /// beyond the nip swings round the pole without the hitch changing.
    pub winding_to_nip: bool,
    /// Load limit (`docs/hitch.md`: "about 10 cm … or up to ~5 N"): the hand stops
    /// where the grasp's force first reaches this and holds there; taut then means the force
    /// reached it (instead of the lag gauge). None pulls the full distance whatever the force
    /// (the grasp slips at its ~600 N limit).
    pub max_force_n: Option<f64>,
}

impl Default for PullTest {
    fn default() -> Self {
        PullTest {
            load: Load::StandingPart { off_m: 0.03 },
            table_friction: Some(0.05),
            distance_m: 0.10,
            speed_m_s: 0.02,
            hold_s: 2.0,
            settle_s: 1.0,
            max_end_move_m: 0.02,
            max_winding_change: 0.25,
            min_taut_lag_m: 0.003,
            standing_radial: false,
            max_tail_slip_m: None,
            winding_to_nip: false,
            max_force_n: Some(5.0),
        }
    }
}

impl PullTest {
    /// The pull test for the snug tie (docs/sim.md, "Pull test"): the turn grasped half a turn
    /// round and pulled radially ([`Load::Turn`]; with a snug turn the standing-part grasp lands
    /// on the hole leg) up to 10 cm or 5 N as `docs/hitch.md` asks, held 2 s; taut =
    /// the load reached 5 N; slip judged by the rope drawn through the nip (≤ 2 cm) and the
    /// winding by the turn up to the nip.
    pub fn snug() -> Self {
        PullTest {
            load: Load::Turn { alpha_rad: std::f64::consts::PI },
            max_tail_slip_m: Some(0.02),
            winding_to_nip: true,
            ..PullTest::default()
        }
    }
}

#[derive(Debug, Clone)]
pub struct PullReport {
    pub holds: bool,
    /// Why not, when it does not hold.
    pub reasons: Vec<String>,
    pub grasped_segment: Option<usize>,
    /// How far the hand pulled before the end of the pull or the grasp slipping, m.
    pub pulled_m: f64,
    pub slipped: bool,
    pub max_lag_m: f64,
    /// Largest force the grasp's weld transmitted during the pull and the hold, N.
    pub max_force_n: f64,
    /// Fewest trees MuJoCo had awake during the hold (the rope must stay awake under load).
    pub min_trees_awake: usize,
    /// Every 25 steps of the pull: hand travel (m), grasp lag (m), grasp force (N).
    pub trace: Vec<[f64; 3]>,
    /// Largest working-end displacement relative to the pole (under load or after), m.
    pub end_move_m: f64,
    pub winding_before: f64,
    pub winding_loaded: f64,
    pub winding_after: f64,
    /// The checker's turn winding (start to the nip) before, under load and after (None: no nip).
    pub turn_winding: [Option<f64>; 3],
    pub half_hitch_loaded: bool,
    pub half_hitch_after: bool,
    /// The checker's tail (nip to end) before, under load and after, m: how much rope came
    /// through the nip, apart from the tail swinging (None: no half hitch then).
    pub tail_m: [Option<f64>; 3],
    /// Rope drawn through the nip: tail before minus its least value under load or after, m.
    pub tail_slip_m: Option<f64>,
    pub min_segment_distance_m: f64,
}

fn end_xy(w: &World) -> [f64; 2] {
    let (_, b) = w.segment_ends(w.rope().segments - 1);
    let c = w.layout().pole_xy_m;
    [b.x - c[0], b.y - c[1]]
}

/// Runs the pull test on `w` (after a tie, gripper open) with the tie's pole frame `f`.
pub fn pull_test(w: &mut World, ex: &mut Executor, f: &PoleFrame, p: &PullTest) -> Result<PullReport, WorldError> {
    let before = diagram(w);
    let end0 = end_xy(w);
    let d = w.rope().diameter_m;
    let pc = polar_centreline(w, f);
    let n_seg = w.rope().segments;
    let lay = *w.layout();
    let mid = |k: usize| {
        let (a, b) = w.segment_ends(k);
        nalgebra::center(&a, &b)
    };
    let (g, (ux, uy)) = match p.load {
        Load::Turn { alpha_rad } => {
            // The rope's vertex nearest the wanted angle round the turn (unwrapped, so the
            // standing part near α = 0 is never taken), then the middle of the segment after it.
            let k = (0..n_seg).min_by(|&a, &b| (pc[a].1 - alpha_rad).abs().total_cmp(&(pc[b].1 - alpha_rad).abs())).unwrap_or(0);
            let g = mid(k);
            let (dx, dy) = (g.x - f.centre[0], g.y - f.centre[1]);
            let n = dx.hypot(dy).max(1e-9);
            (g, (dx / n, dy / n))
        }
        Load::StandingPart { off_m } => {
            // The turn's entry: the first vertex past the hole leg (α > 30°) on the pole.
            let touch = lay.pole_radius_m + d;
            let entry = (3..pc.len()).find(|&k| pc[k].0 < touch && pc[k].1 > 30f64.to_radians()).unwrap_or(n_seg / 2);
            // Back along the standing part to `off_m` out from the pole surface.
            let mut k = entry.min(n_seg - 1);
            while k > 2 && pc[k].0 < lay.pole_radius_m + off_m {
                k -= 1;
            }
            let g = mid(k);
            let e = mid(entry.min(n_seg - 1));
            let (dx, dy) = if p.standing_radial { (g.x - f.centre[0], g.y - f.centre[1]) } else { (g.x - e.x, g.y - e.y) };
            let n = dx.hypot(dy).max(1e-9);
            (g, (dx / n, dy / n))
        }
    };
    let yaw = ex.tcp.rotation.euler_angles().2;
    w.set_sleep_allowed(false);
    let hover = ex.params.hover_z_m;
    let saved = ex.params.speed_m_s;
    let t = ex.tcp.translation.vector;
    ex.move_to(w, &down(t.x, t.y, hover, yaw), false)?;
    ex.move_to(w, &down(g.x, g.y, hover, yaw), false)?;
    ex.move_to(w, &down(g.x, g.y, g.z, yaw), false)?;
    ex.step(w, true)?;
    let grasped_segment = match w.grasp() {
        GraspState::Holding { segment } => Some(segment),
        _ => None,
    };
    // The table goes slippery only once the rope is held: lowered before, the rope (bent, on a
    // frictionless table) creeps out from under the descending gripper before the jaws close.
    if p.table_friction.is_some() {
        w.set_test_table_friction(p.table_friction);
    }
    let slips0 = w.slips;
    let mut max_lag = 0.0f64;
    let mut max_force_n = 0.0f64;
    let mut trace = Vec::new();
    let mut end_move = 0.0f64;
    let mut pulled = 0.0;
    ex.params.speed_m_s = p.speed_m_s;
    let steps = (p.distance_m / (p.speed_m_s * crate::world::TIMESTEP_S)).ceil() as usize;
    let track = |w: &World, end_move: &mut f64| {
        let e = end_xy(w);
        *end_move = end_move.max((e[0] - end0[0]).hypot(e[1] - end0[1]));
    };
    let mut force_reached = false;
    for i in 1..=steps {
        if force_reached {
            // Hold where the load limit was reached (the hold below follows).
            break;
        }
        let s = p.distance_m * i as f64 / steps as f64;
        let goal = down(g.x + ux * s, g.y + uy * s, g.z, yaw);
        ex.tcp = goal;
        ex.step(w, true)?;
        max_lag = max_lag.max(w.grasp_lag_m);
        let force_n = w.grasp_force_n();
        max_force_n = max_force_n.max(force_n);
        track(w, &mut end_move);
        if i % 25 == 0 {
            trace.push([s, w.grasp_lag_m, force_n]);
        }
        if w.slips == slips0 {
            pulled = s;
        }
        force_reached = p.max_force_n.is_some_and(|lim| force_n >= lim);
    }
    let mut min_trees_awake = usize::MAX;
    for _ in 0..(p.hold_s / crate::world::TIMESTEP_S).round() as usize {
        ex.step(w, true)?;
        min_trees_awake = min_trees_awake.min(w.trees_awake());
        max_lag = max_lag.max(w.grasp_lag_m);
        max_force_n = max_force_n.max(w.grasp_force_n());
        track(w, &mut end_move);
    }
    let loaded = diagram(w);
    let slipped = w.slips > slips0;
    ex.step(w, false)?;
    let t = ex.tcp.translation.vector;
    ex.move_to(w, &down(t.x, t.y, hover, yaw), false)?;
    ex.params.speed_m_s = saved;
    ex.wait(w, p.settle_s, false)?;
    track(w, &mut end_move);
    w.set_test_table_friction(None);
    w.set_sleep_allowed(true);
    let after = diagram(w);
    let min_seg = ex.monitor.min_segment_distance_m;
    let mut reasons = Vec::new();
    if grasped_segment.is_none() {
        reasons.push("the turn could not be grasped".to_string());
    }
    if !before.half_hitch {
        reasons.push("no half hitch before the pull".into());
    }
    if !loaded.half_hitch {
        reasons.push("no half hitch under load".into());
    }
    if !after.half_hitch {
        reasons.push("no half hitch after the pull".into());
    }
    let turn_winding = [before.turn_winding_turns, loaded.turn_winding_turns, after.turn_winding_turns];
    let dw = if p.winding_to_nip {
        // Without a nip under load or after the test has failed already (no half hitch).
        match turn_winding {
            [Some(b), Some(l), Some(a)] => Some((l - b).abs().max((a - b).abs())),
            _ => None,
        }
    } else {
        Some((loaded.winding_turns - before.winding_turns).abs().max((after.winding_turns - before.winding_turns).abs()))
    };
    if let Some(dw) = dw.filter(|&dw| dw >= p.max_winding_change) {
        let what = if p.winding_to_nip { "the turn's winding (to the nip)" } else { "winding" };
        reasons.push(format!("{what} changed {dw:.2} turns"));
    }
    let tail_slip = match (before.tail_m, loaded.tail_m, after.tail_m) {
        (Some(b), Some(l), Some(a)) => Some(b - l.min(a)),
        _ => None,
    };
    match p.max_tail_slip_m {
        None => {
            if end_move > p.max_end_move_m {
                reasons.push(format!("the end moved {:.3} m", end_move));
            }
        }
        Some(max) => match tail_slip {
            Some(s) if s <= max => {}
            Some(s) => reasons.push(format!("{s:.3} m of rope came through the nip")),
            None => reasons.push("no tail to measure".into()),
        },
    }
    match p.max_force_n {
        Some(lim) if max_force_n < lim => {
            reasons.push(format!("the rope slid instead of going taut (force ≤ {max_force_n:.2} N < {lim} N)"));
        }
        Some(_) => {}
        None if !(slipped || max_lag >= p.min_taut_lag_m) => {
            reasons.push(format!("the rope slid instead of going taut (grasp lag ≤ {max_lag:.4} m)"));
        }
        None => {}
    }
    if min_seg <= 0.8 * d {
        reasons.push(format!("interpenetration: segments {min_seg:.4} m apart"));
    }
    Ok(PullReport {
        holds: reasons.is_empty(),
        reasons,
        grasped_segment,
        pulled_m: pulled,
        slipped,
        max_lag_m: max_lag,
        max_force_n,
        min_trees_awake,
        trace,
        end_move_m: end_move,
        winding_before: before.winding_turns,
        winding_loaded: loaded.winding_turns,
        winding_after: after.winding_turns,
        turn_winding,
        half_hitch_loaded: loaded.half_hitch,
        half_hitch_after: after.half_hitch,
        tail_m: [before.tail_m, loaded.tail_m, after.tail_m],
        tail_slip_m: tail_slip,
        min_segment_distance_m: min_seg,
    })
}

//! Diagram test on constructed rope shapes. Shapes are built in the pole frame (pole at the
//! origin, counter-clockwise turns) and then placed: optionally mirrored (reverses the winding
//! sense), translated to a pole away from the origin, and jittered.

use hitch_checker::{check_diagram, CheckError, CheckParams, DiagramReport, Pole};
use std::f64::consts::TAU;

/// Pole radius and rope diameter.
#[derive(Clone, Copy, Debug)]
struct Geom {
    radius_m: f64,
    d_m: f64,
}

const GEOMS: [Geom; 3] = [
    Geom {
        radius_m: 0.02,
        d_m: 0.006,
    },
    Geom {
        radius_m: 0.01,
        d_m: 0.004,
    },
    Geom {
        radius_m: 0.03,
        d_m: 0.010,
    },
];

/// How a pole-frame shape is put into the scene.
#[derive(Clone, Copy, Debug)]
struct Placement {
    pole_xy_m: [f64; 2],
    mirror: bool,
    jitter_m: f64,
    seed: u64,
}

/// Every combination of pole position, winding sense and jitter.
fn placements() -> Vec<Placement> {
    let mut out = Vec::new();
    let mut seed = 1;
    for pole_xy_m in [[0.0, 0.0], [0.37, -1.21]] {
        for mirror in [false, true] {
            for jitter_m in [0.0, 0.0003] {
                seed += 1;
                out.push(Placement {
                    pole_xy_m,
                    mirror,
                    jitter_m,
                    seed,
                });
            }
        }
    }
    out
}

/// Rope built piece by piece; the state (θ unwrapped, ρ, z) is the last point in the pole frame.
struct Rope {
    pts: Vec<[f64; 3]>,
    step_m: f64,
    th: f64,
    rho: f64,
    z: f64,
}

impl Rope {
    fn new(rho: f64, th: f64, z: f64, step_m: f64) -> Self {
        Rope {
            pts: vec![[rho * th.cos(), rho * th.sin(), z]],
            step_m,
            th,
            rho,
            z,
        }
    }

    /// Sample f(t) for t in (0, 1] with about `step_m` between points.
    fn sampled(mut self, f: impl Fn(f64) -> [f64; 3]) -> Self {
        let fine = 200;
        let mut len = 0.0;
        for k in 0..fine {
            let (a, b) = (f(k as f64 / fine as f64), f((k + 1) as f64 / fine as f64));
            len += ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2) + (b[2] - a[2]).powi(2)).sqrt();
        }
        let n = ((len / self.step_m).ceil() as usize).max(1);
        for k in 1..=n {
            self.pts.push(f(k as f64 / n as f64));
        }
        let last = self.pts[self.pts.len() - 1];
        self.rho = last[0].hypot(last[1]);
        self.z = last[2];
        self
    }

    /// Linear in (θ, ρ, z): a radial run, an arc or a spiral.
    fn polar_to(mut self, th1: f64, rho1: f64, z1: f64) -> Self {
        let (th0, rho0, z0) = (self.th, self.rho, self.z);
        self = self.sampled(|t| {
            let (th, rho) = (th0 + t * (th1 - th0), rho0 + t * (rho1 - rho0));
            [rho * th.cos(), rho * th.sin(), z0 + t * (z1 - z0)]
        });
        self.th = th1;
        self
    }

    /// Any curve starting at the current point (θ is not tracked afterwards).
    fn curve(self, f: impl Fn(f64) -> [f64; 3]) -> Self {
        self.sampled(f)
    }

    fn line_to(self, p: [f64; 3]) -> Self {
        let a = self.pts[self.pts.len() - 1];
        self.sampled(move |t| {
            [
                a[0] + t * (p[0] - a[0]),
                a[1] + t * (p[1] - a[1]),
                a[2] + t * (p[2] - a[2]),
            ]
        })
    }

    fn last(&self) -> [f64; 3] {
        self.pts[self.pts.len() - 1]
    }
}

/// Deterministic uniform noise in [-1, 1] (xorshift64*), so failures reproduce.
struct Noise(u64);

impl Noise {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        let v = self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11;
        v as f64 / (1u64 << 52) as f64 - 1.0
    }
}

fn place(pts: &[[f64; 3]], pl: &Placement) -> Vec<[f64; 3]> {
    let mut noise = Noise(pl.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
    pts.iter()
        .map(|p| {
            let y = if pl.mirror { -p[1] } else { p[1] };
            [
                p[0] + pl.pole_xy_m[0] + pl.jitter_m * noise.next(),
                y + pl.pole_xy_m[1] + pl.jitter_m * noise.next(),
                p[2] + pl.jitter_m * noise.next(),
            ]
        })
        .collect()
}

fn check(
    pts_pole_frame: &[[f64; 3]],
    g: Geom,
    pl: &Placement,
    params: &CheckParams,
) -> DiagramReport {
    let pole = Pole {
        x_m: pl.pole_xy_m[0],
        y_m: pl.pole_xy_m[1],
        radius_m: g.radius_m,
    };
    match check_diagram(&place(pts_pole_frame, pl), &pole, g.d_m, params) {
        Ok(r) => r,
        Err(e) => panic!("check failed on {g:?} {pl:?}: {e}"),
    }
}

/// The winding sense a pole-frame counter-clockwise turn has after placing.
fn sense(pl: &Placement) -> f64 {
    if pl.mirror {
        -1.0
    } else {
        1.0
    }
}

/// Heights of the two strands at the single crossing of a one-turn wrap.
#[derive(Clone, Copy)]
struct WrapHeights {
    /// Standing part, in diameters above the table.
    standing_d: f64,
    /// Working strand as it passes the standing part.
    crossing_d: f64,
}

const NIP: WrapHeights = WrapHeights {
    standing_d: 1.5,
    crossing_d: 0.5,
}; // standing part lifted, end under
const TUCK_SKIPPED: WrapHeights = WrapHeights {
    standing_d: 0.5,
    crossing_d: 1.5,
}; // end drapes over
const END_LAID_OVER: WrapHeights = WrapHeights {
    standing_d: 1.5,
    crossing_d: 2.5,
}; // end lifted over
const SQUASHED: WrapHeights = WrapHeights {
    standing_d: 0.8,
    crossing_d: 0.5,
}; // gap 0.3 d

/// The rope leaves the hole at the pole surface, runs radially out to R + 4d (the standing
/// part), then spirals once round the pole, inward to R + 1.5d, so that it crosses the standing
/// part at angle 2π; the tail continues at that radius for `tail_m`.
fn wrap(g: Geom, h: WrapHeights, tail_m: f64, step_m: f64) -> Vec<[f64; 3]> {
    let (r, d) = (g.radius_m, g.d_m);
    let zt = 0.5 * d;
    let (r1, rc) = (r + 4.0 * d, r + 1.5 * d);
    let rho = |th: f64| r1 + (rc - r1) * th / TAU;
    let (b, e) = (0.5, 0.6); // where the height changes, well away from the crossing
    Rope::new(r, 0.0, h.standing_d * d, step_m)
        .polar_to(0.0, r1, h.standing_d * d)
        .polar_to(b, rho(b), zt)
        .polar_to(TAU - e, rho(TAU - e), zt)
        .polar_to(TAU, rc, h.crossing_d * d)
        .polar_to(TAU + tail_m / rc, rc, h.crossing_d * d)
        .pts
}

/// Three quarters of the same wrap, then the end leaves radially: no crossing.
fn three_quarter_wrap(g: Geom, step_m: f64) -> Vec<[f64; 3]> {
    let (r, d) = (g.radius_m, g.d_m);
    let (r1, rc) = (r + 4.0 * d, r + 1.5 * d);
    let rho = |th: f64| r1 + (rc - r1) * th / TAU;
    let th_end = 0.75 * TAU;
    Rope::new(r, 0.0, 1.5 * d, step_m)
        .polar_to(0.0, r1, 1.5 * d)
        .polar_to(0.5, rho(0.5), 0.5 * d)
        .polar_to(th_end, rho(th_end), 0.5 * d)
        .polar_to(th_end, rho(th_end) + 0.05, 0.5 * d)
        .pts
}

fn straight(g: Geom, step_m: f64) -> Vec<[f64; 3]> {
    Rope::new(g.radius_m, 0.3, 0.5 * g.d_m, step_m)
        .polar_to(0.3, g.radius_m + 0.3, 0.5 * g.d_m)
        .pts
}

/// Radially out 3 cm, then a sinusoid of two periods beside the pole.
fn s_curve(g: Geom, step_m: f64) -> Vec<[f64; 3]> {
    let (x0, z) = (g.radius_m + 0.03, 0.5 * g.d_m);
    Rope::new(g.radius_m, 0.0, z, step_m)
        .polar_to(0.0, x0, z)
        .curve(|t| [x0 + 0.2 * t, 0.02 * (2.0 * TAU * t).sin(), z])
        .pts
}

/// Radially out 4 cm with the strand lifted, then a curl (a prolate trochoid loop) beside the
/// pole whose later strand passes under the earlier one: a nip that does not enclose the pole.
fn curl_beside_pole(g: Geom, step_m: f64) -> Vec<[f64; 3]> {
    let d = g.d_m;
    let k = d.max(0.005); // loop size ~ 4k
    let (t0, t1) = (-3.5f64, 3.5f64);
    let tro = |t: f64| [k * (t - 2.0 * t.sin()), 2.0 * k * (1.0 - t.cos())];
    let z_of = |t: f64| 0.5 * d + d * (0.5 - t).clamp(0.0, 1.0); // 1.5d before the loop, 0.5d after
    let rope =
        Rope::new(g.radius_m, 0.0, 1.5 * d, step_m).polar_to(0.0, g.radius_m + 0.04, 1.5 * d);
    let a = rope.last();
    let start = tro(t0);
    let rope = rope.curve(|u| {
        let t = t0 + u * (t1 - t0);
        let p = tro(t);
        [a[0] + p[0] - start[0], a[1] + p[1] - start[1], z_of(t)]
    });
    // Tail: 4 cm along the end tangent.
    let e = rope.last();
    let tan = [1.0 - 2.0 * t1.cos(), 2.0 * t1.sin()];
    let n = tan[0].hypot(tan[1]);
    rope.line_to([e[0] + 0.04 * tan[0] / n, e[1] + 0.04 * tan[1] / n, e[2]])
        .pts
}

/// A lifted strand out from the pole, a U-turn, and a return that dips under it twice in the
/// same order (Gauss code 1 2 1 2): a bigon beside the pole that only R2 can remove.
fn bigon_beside_pole(g: Geom, step_m: f64) -> Vec<[f64; 3]> {
    let (r, d) = (g.radius_m, g.d_m);
    let (zh, zt) = (1.5 * d, 0.5 * d);
    let rope = Rope::new(r, 0.0, zh, step_m).polar_to(0.0, r + 0.12, zh);
    let c = [r + 0.12, 0.02];
    rope.curve(|t| {
        let a = -0.5 * TAU / 2.0 + t * TAU / 2.0;
        [
            c[0] + 0.02 * a.cos(),
            c[1] + 0.02 * a.sin(),
            zh + t * (zt - zh),
        ]
    })
    .line_to([r + 0.03, 0.04, zt])
    .line_to([r + 0.04, -0.015, zt])
    .line_to([r + 0.08, -0.015, zt])
    .line_to([r + 0.09, 0.025, zt])
    .pts
}

/// Two half hitches in series. Standing part radially out to r1 = R + 4d (lifted); turn 1
/// spirals in to R + 1.5d and nips under the standing part at angle 2π (crossing a); the rope
/// then rises and runs radially out at angle α as the riding strand (lifted; it crosses over
/// turn 1, crossing c); turn 2 spirals from r1 + 4d in to r1 + 1.5d outside everything and nips
/// under the riding strand (crossing b). `opposite` makes turn 2 go clockwise.
fn two_hitches(g: Geom, opposite: bool, tail_m: f64, step_m: f64) -> Vec<[f64; 3]> {
    let (r, d) = (g.radius_m, g.d_m);
    let (zh, zt) = (1.5 * d, 0.5 * d);
    let (r1, ra) = (r + 4.0 * d, r + 1.5 * d);
    let (r3, rb) = (r1 + 4.0 * d, r1 + 1.5 * d);
    let rho1 = |th: f64| r1 + (ra - r1) * th / TAU;
    let rho2 = |u: f64| r3 + (rb - r3) * u;
    let (alpha, b) = (1.2, 0.4);
    let dir = if opposite { -1.0 } else { 1.0 };
    let th2 = TAU + alpha; // start of turn 2
    Rope::new(r, 0.0, zh, step_m)
        .polar_to(0.0, r1, zh)
        .polar_to(b, rho1(b), zt)
        .polar_to(TAU, ra, zt)
        .polar_to(TAU + 0.3, ra, zt)
        .polar_to(th2 - 0.3, ra, zh)
        .polar_to(th2, ra, zh)
        .polar_to(th2, r3, zh)
        .polar_to(th2 + dir * b, rho2(b / TAU), zt)
        .polar_to(th2 + dir * TAU, rb, zt)
        .polar_to(th2 + dir * (TAU + tail_m / rb), rb, zt)
        .pts
}

/// A round turn: the wrap keeps spiralling inward for a second turn and nips under the
/// standing part again, closer to the pole.
fn round_turn(g: Geom, step_m: f64) -> Vec<[f64; 3]> {
    let (r, d) = (g.radius_m, g.d_m);
    let (r1, rb) = (r + 5.0 * d, r + 1.2 * d);
    let rho = |th: f64| r1 + (rb - r1) * th / (2.0 * TAU);
    Rope::new(r, 0.0, 1.5 * d, step_m)
        .polar_to(0.0, r1, 1.5 * d)
        .polar_to(0.5, rho(0.5), 0.5 * d)
        .polar_to(2.0 * TAU, rb, 0.5 * d)
        .polar_to(2.0 * TAU + 0.05 / rb, rb, 0.5 * d)
        .pts
}

/// A wrap that nips under the standing part, then hooks back and passes under it again the
/// other way, closer to the pole. The two unders form a bigon that misses the pole, so R2
/// slides the hook out and nothing is left: the end never really went round.
fn hooked_back(g: Geom, step_m: f64) -> Vec<[f64; 3]> {
    let (r, d) = (g.radius_m, g.d_m);
    let (r1, ra, rb) = (r + 4.0 * d, r + 2.5 * d, r + 1.0 * d);
    let rho = |th: f64| r1 + (ra - r1) * th / TAU;
    Rope::new(r, 0.0, 1.5 * d, step_m)
        .polar_to(0.0, r1, 1.5 * d)
        .polar_to(0.5, rho(0.5), 0.5 * d)
        .polar_to(TAU, ra, 0.5 * d)
        .polar_to(TAU + 0.6, ra, 0.5 * d)
        .polar_to(TAU - 0.5, rb, 0.5 * d)
        .polar_to(TAU - 0.5 - 0.04 / rb, rb, 0.5 * d)
        .pts
}

const STEP_M: f64 = 0.002;

#[test]
fn half_hitch_positive() {
    let params = CheckParams::default();
    for g in GEOMS {
        let shape = wrap(g, NIP, 0.05, STEP_M);
        for pl in placements() {
            let r = check(&shape, g, &pl, &params);
            assert!(r.valid, "{g:?} {pl:?}: {:?}", r.reason);
            assert!(r.half_hitch, "{g:?} {pl:?}: {r:?}");
            assert!(!r.clove_hitch, "{g:?} {pl:?}");
            assert_eq!(r.crossings_raw, 1);
            assert_eq!(r.crossings.len(), 1);
            let c = &r.crossings[0];
            assert!(c.is_nip());
            assert!((c.winding - sense(&pl)).abs() < 0.02, "{c:?}");
            assert!((c.gap_m - g.d_m).abs() < 0.25 * g.d_m, "{c:?}");
            let tail = r.tail_m.unwrap_or(0.0);
            assert!((tail - 0.05).abs() < 0.005, "tail {tail}");
            let turns = r.winding_turns * sense(&pl);
            assert!(turns > 1.0 && turns < 2.0, "winding {}", r.winding_turns);
            // The turn up to the nip: more than the closed turn, no more than the whole rope.
            let turn = r.turn_winding_turns.expect("a nip has a turn winding") * sense(&pl);
            assert!(turn > 0.99 && turn <= turns + 1e-9, "turn {turn}, whole {turns}");
            // Mirroring flips the crossing sign too.
            let sign_ccw = if pl.mirror { -c.sign } else { c.sign };
            assert_eq!(sign_ccw, 1, "{c:?}");
        }
    }
}

/// A longer tail winds the whole rope further round the pole but not the turn up to the nip
/// (what the pull test judges, so that a tail swinging on a slippery table is not a slip).
#[test]
fn the_turn_winding_ignores_the_tail() {
    let params = CheckParams::default();
    for g in GEOMS {
        for pl in placements() {
            let short = check(&wrap(g, NIP, 0.05, STEP_M), g, &pl, &params);
            // One radian more of tail round the pole (the tail follows the pole at r + 1.5 d).
            let long = check(&wrap(g, NIP, 0.05 + g.radius_m + 1.5 * g.d_m, STEP_M), g, &pl, &params);
            assert!(short.half_hitch && long.half_hitch, "{g:?} {pl:?}");
            assert!(
                (long.winding_turns - short.winding_turns).abs() > 0.02,
                "the whole-rope winding counts the tail: {} vs {}",
                long.winding_turns,
                short.winding_turns
            );
            let (a, b) = (short.turn_winding_turns.unwrap_or(f64::NAN), long.turn_winding_turns.unwrap_or(f64::NAN));
            assert!((a - b).abs() < 0.01, "{g:?} {pl:?}: turn winding {a} vs {b}");
        }
    }
}

#[test]
fn untucked_wraps_are_not_half_hitches() {
    let params = CheckParams::default();
    for g in GEOMS {
        for (name, h) in [
            ("tuck skipped", TUCK_SKIPPED),
            ("end laid over", END_LAID_OVER),
        ] {
            let shape = wrap(g, h, 0.05, STEP_M);
            for pl in placements() {
                let r = check(&shape, g, &pl, &params);
                assert!(r.valid, "{name} {g:?} {pl:?}: {:?}", r.reason);
                assert!(!r.half_hitch, "{name} {g:?} {pl:?}");
                // The turn itself survives simplification: it encloses the pole.
                assert_eq!(r.crossings.len(), 1, "{name}");
                assert!(r.crossings[0].over_is_later, "{name}");
                assert_eq!(r.nip, None);
                assert_eq!(r.tail_m, None);
            }
        }
    }
}

#[test]
fn three_quarter_wrap_has_no_crossing() {
    let params = CheckParams::default();
    for g in GEOMS {
        let shape = three_quarter_wrap(g, STEP_M);
        for pl in placements() {
            let r = check(&shape, g, &pl, &params);
            assert!(r.valid && !r.half_hitch && !r.clove_hitch, "{g:?} {pl:?}");
            assert_eq!(r.crossings_raw, 0);
            assert!(
                (r.winding_turns * sense(&pl) - 0.75).abs() < 0.05,
                "{}",
                r.winding_turns
            );
        }
    }
}

#[test]
fn plain_shapes_are_not_hitches() {
    let params = CheckParams::default();
    for g in GEOMS {
        for (name, shape) in [
            ("straight", straight(g, STEP_M)),
            ("s-curve", s_curve(g, STEP_M)),
        ] {
            for pl in placements() {
                let r = check(&shape, g, &pl, &params);
                assert!(
                    r.valid && !r.half_hitch && !r.clove_hitch,
                    "{name} {g:?} {pl:?}"
                );
                assert_eq!(r.crossings_raw, 0, "{name}");
                assert!(r.winding_turns.abs() < 0.25, "{name} {}", r.winding_turns);
            }
        }
    }
}

#[test]
fn curl_beside_the_pole_reduces_away() {
    let params = CheckParams::default();
    for g in GEOMS {
        let shape = curl_beside_pole(g, STEP_M);
        for pl in placements() {
            let r = check(&shape, g, &pl, &params);
            assert!(r.valid, "{g:?} {pl:?}: {:?}", r.reason);
            assert_eq!(r.crossings_raw, 1, "{g:?} {pl:?}");
            assert!(r.crossings.is_empty(), "R1 should remove the curl: {r:?}");
            assert!(!r.half_hitch && !r.clove_hitch);
        }
    }
}

#[test]
fn bigon_beside_the_pole_reduces_away() {
    let params = CheckParams::default();
    for g in GEOMS {
        let shape = bigon_beside_pole(g, STEP_M);
        for pl in placements() {
            let r = check(&shape, g, &pl, &params);
            assert!(r.valid, "{g:?} {pl:?}: {:?}", r.reason);
            assert_eq!(r.crossings_raw, 2, "{g:?} {pl:?}");
            assert!(r.crossings.is_empty(), "R2 should remove the bigon: {r:?}");
            assert!(!r.half_hitch);
        }
    }
}

#[test]
fn hook_back_under_the_standing_part_reduces_away() {
    let params = CheckParams::default();
    for g in GEOMS {
        let shape = hooked_back(g, STEP_M);
        for pl in placements() {
            let r = check(&shape, g, &pl, &params);
            assert!(r.valid, "{g:?} {pl:?}: {:?}", r.reason);
            assert_eq!(r.crossings_raw, 2, "{g:?} {pl:?}");
            assert!(r.crossings.is_empty(), "R2 should remove the hook: {r:?}");
            assert!(!r.half_hitch && !r.clove_hitch);
        }
    }
}

#[test]
fn short_tail_is_not_a_half_hitch() {
    let params = CheckParams::default();
    for g in GEOMS {
        let shape = wrap(g, NIP, 0.015, STEP_M);
        for pl in placements() {
            let r = check(&shape, g, &pl, &params);
            assert!(r.valid && !r.half_hitch, "{g:?} {pl:?}");
            // The nip is there; only the tail is missing, and the report says how much there is.
            let tail = r.tail_m.unwrap_or(f64::NAN);
            assert!((tail - 0.015).abs() < 0.004, "tail {tail}");
        }
    }
}

#[test]
fn interpenetration_invalidates_the_frame() {
    let params = CheckParams::default();
    for g in GEOMS {
        let shape = wrap(g, SQUASHED, 0.05, STEP_M);
        for pl in placements() {
            let r = check(&shape, g, &pl, &params);
            assert!(!r.valid, "{g:?} {pl:?}");
            assert!(
                r.reason
                    .as_deref()
                    .unwrap_or("")
                    .contains("interpenetration"),
                "{:?}",
                r.reason
            );
            assert!(!r.half_hitch, "verdicts are withheld on invalid frames");
        }
    }
}

#[test]
fn clove_hitch_positive() {
    let params = CheckParams::default();
    for g in GEOMS {
        let shape = two_hitches(g, false, 0.05, STEP_M);
        for pl in placements() {
            let r = check(&shape, g, &pl, &params);
            assert!(r.valid, "{g:?} {pl:?}: {:?}", r.reason);
            assert!(r.clove_hitch && r.half_hitch, "{g:?} {pl:?}: {r:?}");
            assert_eq!(r.crossings.len(), 3, "{r:?}");
            for c in &r.crossings {
                assert!((c.winding - sense(&pl)).abs() < 0.02, "{c:?}");
            }
            let turns = r.winding_turns * sense(&pl);
            assert!(turns > 2.0 && turns < 3.0, "winding {}", r.winding_turns);
        }
    }
}

#[test]
fn opposite_sense_turns_are_not_a_clove_hitch() {
    let params = CheckParams::default();
    for g in GEOMS {
        let shape = two_hitches(g, true, 0.05, STEP_M);
        for pl in placements() {
            let r = check(&shape, g, &pl, &params);
            assert!(r.valid, "{g:?} {pl:?}: {:?}", r.reason);
            assert!(!r.clove_hitch, "{g:?} {pl:?}: {r:?}");
            assert!(r.half_hitch, "each turn is still a half hitch");
            let windings: Vec<f64> = r
                .crossings
                .iter()
                .map(|c| (c.winding * sense(&pl)).round())
                .collect();
            assert_eq!(windings, vec![1.0, 1.0, -1.0]);
        }
    }
}

#[test]
fn round_turn_is_not_a_clove_hitch() {
    let params = CheckParams::default();
    for g in GEOMS {
        let shape = round_turn(g, STEP_M);
        for pl in placements() {
            let r = check(&shape, g, &pl, &params);
            assert!(
                r.valid && r.half_hitch && !r.clove_hitch,
                "{g:?} {pl:?}: {r:?}"
            );
            assert_eq!(r.crossings.len(), 2);
        }
    }
}

/// Verdicts do not depend on how densely the centreline is sampled or resampled.
#[test]
fn verdicts_independent_of_density() {
    let g = GEOMS[0];
    let pl = Placement {
        pole_xy_m: [-0.4, 0.25],
        mirror: false,
        jitter_m: 0.0002,
        seed: 77,
    };
    for step_m in [0.001, 0.003, 0.008] {
        for resample_m in [0.003, 0.004, 0.006] {
            let params = CheckParams {
                resample_m,
                ..CheckParams::default()
            };
            let cases: [(&str, Vec<[f64; 3]>, bool, bool); 6] = [
                ("nip", wrap(g, NIP, 0.05, step_m), true, false),
                ("over", wrap(g, END_LAID_OVER, 0.05, step_m), false, false),
                ("3/4", three_quarter_wrap(g, step_m), false, false),
                ("curl", curl_beside_pole(g, step_m), false, false),
                ("clove", two_hitches(g, false, 0.05, step_m), true, true),
                ("opposite", two_hitches(g, true, 0.05, step_m), true, false),
            ];
            for (name, shape, half, clove) in cases {
                let r = check(&shape, g, &pl, &params);
                assert!(
                    r.valid,
                    "{name} step {step_m} resample {resample_m}: {:?}",
                    r.reason
                );
                assert_eq!(
                    (r.half_hitch, r.clove_hitch),
                    (half, clove),
                    "{name} step {step_m} resample {resample_m}"
                );
            }
        }
    }
}

/// A centreline that starts inside the hole is cut at the pole surface; verdicts unchanged.
#[test]
fn rope_inside_the_hole_is_dropped() {
    let g = GEOMS[0];
    let params = CheckParams::default();
    let mut shape = vec![
        [0.0, 0.0, 1.5 * g.d_m],
        [0.5 * g.radius_m, 0.0, 1.5 * g.d_m],
    ];
    shape.extend(wrap(g, NIP, 0.05, STEP_M).into_iter().skip(1));
    for pl in placements() {
        let r = check(&shape, g, &pl, &params);
        assert!(r.valid && r.half_hitch, "{pl:?}: {r:?}");
        assert!(r.dropped_inside_pole >= 2);
    }
}

/// Rope inside the pole past the hole means it went through the pole: invalid.
#[test]
fn rope_through_the_pole_is_invalid() {
    let g = GEOMS[0];
    let params = CheckParams::default();
    let mut shape = wrap(g, NIP, 0.05, STEP_M);
    shape.insert(shape.len() / 2, [0.0, 0.0, 0.5 * g.d_m]);
    let r = check(&shape, g, &placements()[0], &params);
    assert!(!r.valid && !r.half_hitch);
    assert!(
        r.reason
            .as_deref()
            .unwrap_or("")
            .contains("inside the pole"),
        "{:?}",
        r.reason
    );
}

#[test]
fn report_serialises() {
    let g = GEOMS[0];
    let r = check(
        &wrap(g, NIP, 0.05, STEP_M),
        g,
        &placements()[0],
        &CheckParams::default(),
    );
    let json = serde_json::to_value(&r).expect("serialise");
    assert_eq!(json["half_hitch"], true);
    assert_eq!(json["crossings"][0]["over_is_later"], false);
    assert!(json["crossings"][0]["gap_m"].as_f64().is_some());
}

#[test]
fn bad_input_is_an_error() {
    let pole = Pole {
        x_m: 0.0,
        y_m: 0.0,
        radius_m: 0.02,
    };
    let p = CheckParams::default();
    let line = [[0.03, 0.0, 0.0], [0.1, 0.0, 0.0]];
    let d = 0.006;
    assert_eq!(
        check_diagram(&[], &pole, d, &p),
        Err(CheckError::TooFewPoints(0))
    );
    assert_eq!(
        check_diagram(&line[..1], &pole, d, &p),
        Err(CheckError::TooFewPoints(1))
    );
    let nan = [[0.03, 0.0, 0.0], [0.1, f64::NAN, 0.0]];
    assert_eq!(
        check_diagram(&nan, &pole, d, &p),
        Err(CheckError::NonFinitePoint(1))
    );
    let inf = [[f64::INFINITY, 0.0, 0.0], [0.1, 0.0, 0.0]];
    assert_eq!(
        check_diagram(&inf, &pole, d, &p),
        Err(CheckError::NonFinitePoint(0))
    );
    let inside = [[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.015, 0.0]];
    assert_eq!(
        check_diagram(&inside, &pole, d, &p),
        Err(CheckError::AllInsidePole)
    );
    let one_out = [[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.05, 0.0, 0.0]];
    assert_eq!(
        check_diagram(&one_out, &pole, d, &p),
        Err(CheckError::TooFewOutsidePole(1))
    );
    let same = [[0.05, 0.0, 0.0], [0.05, 0.0, 0.0], [0.05, 0.0, 0.0]];
    assert_eq!(
        check_diagram(&same, &pole, d, &p),
        Err(CheckError::ZeroLength)
    );
    assert_eq!(
        check_diagram(&line, &pole, 0.0, &p),
        Err(CheckError::BadDiameter(0.0))
    );
    assert!(matches!(
        check_diagram(&line, &pole, f64::NAN, &p),
        Err(CheckError::BadDiameter(_))
    ));
    let flat = Pole {
        radius_m: 0.0,
        ..pole
    };
    assert_eq!(
        check_diagram(&line, &flat, d, &p),
        Err(CheckError::NonPositiveRadius(0.0))
    );
    let neg = Pole {
        radius_m: -0.01,
        ..pole
    };
    assert_eq!(
        check_diagram(&line, &neg, d, &p),
        Err(CheckError::NonPositiveRadius(-0.01))
    );
    let lost = Pole {
        x_m: f64::NAN,
        ..pole
    };
    assert_eq!(
        check_diagram(&line, &lost, d, &p),
        Err(CheckError::NonFinitePole)
    );
    let bad = CheckParams {
        resample_m: 0.0,
        ..p
    };
    assert_eq!(
        check_diagram(&line, &pole, d, &bad),
        Err(CheckError::BadParam("resample_m"))
    );
    let bad = CheckParams {
        winding_tol: 0.7,
        ..p
    };
    assert_eq!(
        check_diagram(&line, &pole, d, &bad),
        Err(CheckError::BadParam("winding_tol"))
    );
    let bad = CheckParams {
        resample_m: 1e-9,
        ..p
    };
    assert!(matches!(
        check_diagram(&line, &pole, d, &bad),
        Err(CheckError::TooManySamples(_))
    ));
    let huge = [[0.03, 0.0, 0.0], [1e300, 1e300, 0.0]];
    assert!(matches!(
        check_diagram(&huge, &pole, d, &p),
        Err(CheckError::TooManySamples(_))
    ));
}

//! Runs the scripted half hitch on one seed and writes the final centreline (for `hitch check`).
//! usage: cargo run --release -p hitch_sim --example scripted_hitch -- SEED OUT.npy [end-over|tuck-skipped|three-quarter]
//! Then the pull test. Environment: SHOW=1 prints the rope in pole coordinates after each action;
//! NOPULL=1 skips the pull test; CROSSED=1 uses the crossed initial stratum; HOLE=m, DRESS=m,
//! FIRST=arc,rho,alpha_deg, PULL_ALPHA_DEG (turn load), PULL_OFF (standing-part grasp offset),
//! TABLE_MU (pull-test table friction; negative keeps it), PULL_DIST override the world's hole
//! height and the plan's / pull test's parameters (for calibration); TURN=arc1,deg1,arc2,deg2,...
//! and THROUGH=lag_m switch on the experimental turn-first lay and pull-through dress
//! (THROUGH_MAX=m its limit, TANGENT=1 pulls along the wrap instead of radially out);
//! ROPE_LEN=m, SEGS=n override the rope; TUCK_PAST=deg the tuck; EXIT_OVER=rho,z the end's lifted exit; PULL_RADIAL=1 pulls the
//! standing part radially away from the pole instead of along the rope. STIFF=iterations: stiff
//! rope–rope contact (`PhysicsOptions`), ROPE_MU=mu the rope's friction; HUG=m the tuck's clearance from the pole; TAIL_SLIP=m judges slip by
//! the tail drawn through the nip instead of the end's displacement.
use hitch_sim::scripted::{ExecParams, Executor, HalfHitchPlan};
use hitch_sim::world::World;
use rt_config::SimConfig;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let seed: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(1);
    let cfg = SimConfig { mujoco_plugin_dir: concat!(env!("CARGO_MANIFEST_DIR"), "/../.native/mujoco_plugin").into(), ..SimConfig::default() };
    let mut cfg = cfg;
    if std::env::var_os("CROSSED").is_some() {
        cfg.initial_state = rt_config::InitialStratum::Crossed;
    }
    if let Some(h) = std::env::var("HOLE").ok().and_then(|v| v.parse().ok()) {
        cfg.hole_height_m = h;
    }
    if let Some(l) = std::env::var("ROPE_LEN").ok().and_then(|v| v.parse().ok()) {
        cfg.rope_length_m = l;
    }
    if let Some(n) = std::env::var("SEGS").ok().and_then(|v| v.parse().ok()) {
        cfg.rope_segments = n;
    }
    let mut phys = hitch_sim::world::PhysicsOptions::default();
    if let Some(n) = std::env::var("STIFF").ok().and_then(|v| v.parse().ok()) {
        // STIFF=iterations: stiff rope–rope contact only, that many CG iterations
        phys.stiff_rope_rope = true;
        phys.iterations = n;
    }
    phys.rope_friction = std::env::var("ROPE_MU").ok().and_then(|v| v.parse().ok());
    // SNUG=1: the snug tie exactly as `sim/tests/hitch.rs` runs it (world, plan and pull test).
    let snug = std::env::var_os("SNUG").is_some();
    if snug {
        cfg = hitch_sim::world::snug_config(cfg);
        phys = hitch_sim::world::PhysicsOptions::from_config(&cfg);
    }
    let mut w = World::new_with(&cfg, seed, 1.0, &phys).expect("world");
    if std::env::var_os("SHOWSOL").is_some() {
        let m = w.model();
        eprintln!("geom solref {:?}\n solimp {:?}\n friction {:?}", &m.geom_solref()[..6], &m.geom_solimp()[..15], &m.geom_friction()[..9]);
    }
    let mut plan = if snug { HalfHitchPlan::snug() } else { HalfHitchPlan::default() };
    if let Some(d) = std::env::var("FIRST").ok() {
        let v: Vec<f64> = d.split(',').map(|x| x.parse().unwrap()).collect();
        plan.standing_m = v[0];
        plan.first_place = (v[1], v[2].to_radians());
    }
    if let Some(d) = std::env::var("TURN").ok() {
        // TURN=arc1,alpha1_deg,arc2,alpha2_deg,... (any number of points)
        let v: Vec<f64> = d.split(',').map(|x| x.parse().unwrap()).collect();
        let pts: Vec<(f64, f64)> = v.chunks(2).map(|c| (c[0], c[1].to_radians())).collect();
        plan.lay_turn = Some(Box::leak(pts.into_boxed_slice()));
    }
    if let Some(l) = std::env::var("THROUGH").ok().and_then(|v| v.parse().ok()) {
        // THROUGH=lag_m: pull the end through until the grasp lags this much
        plan.pull_through_lag_m = Some(l);
    }
    if let Some(d) = std::env::var("TUCK_PAST").ok().and_then(|v| v.parse::<f64>().ok()) {
        plan.tuck_past_rad = d.to_radians();
    }
    if let Some(d) = std::env::var("EXIT_OVER").ok() {
        let v: Vec<f64> = d.split(',').map(|x| x.parse().unwrap()).collect();
        plan.exit_over = Some((v[0], v[1]));
    }
    if let Some(d) = std::env::var("HUG").ok().and_then(|v| v.parse().ok()) {
        plan.hug_clearance_m = d;
    }
    if std::env::var_os("TANGENT").is_some() {
        plan.pull_through_tangent = true;
    }
    if let Some(d) = std::env::var("THROUGH_MAX").ok().and_then(|v| v.parse().ok()) {
        plan.pull_through_max_m = d;
    }
    if let Some(d) = std::env::var("DRESS").ok().and_then(|v| v.parse().ok()) {
        plan.dress_m = d;
    }
    plan.variant = match args.get(3).map(String::as_str) {
        Some("end-over") => hitch_sim::scripted::TieVariant::EndOver,
        Some("three-quarter") => hitch_sim::scripted::TieVariant::ThreeQuarter,
        Some("tuck-skipped") => hitch_sim::scripted::TieVariant::TuckSkipped,
        _ => hitch_sim::scripted::TieVariant::HalfHitch,
    };
    let t0 = std::time::Instant::now();
    let mut ex = Executor::new([0.6, 0.0], ExecParams::default());
    let show = |w: &World| {
        let lay = w.layout();
        let mut cl = Vec::new();
        w.centreline(&mut cl);
        let (cx, cy) = (lay.pole_xy_m[0], lay.pole_xy_m[1]);
        let mut a0 = None;
        let mut prev = 0.0f64;
        let mut out = String::new();
        for (i, p) in cl.iter().enumerate() {
            let mut a = (p[1] - cy).atan2(p[0] - cx);
            if let Some(_) = a0 {
                while a - prev > std::f64::consts::PI { a -= std::f64::consts::TAU; }
                while prev - a > std::f64::consts::PI { a += std::f64::consts::TAU; }
            } else {
                a0 = Some(a);
            }
            prev = a;
            if i % 2 == 0 {
                out += &format!("{i}:{:.3}/{:.0}/{:.0} ", (p[0] - cx).hypot(p[1] - cy), (a - a0.unwrap_or(0.0)).to_degrees(), p[2] * 1e3);
            }
        }
        out
    };
    let out = plan
        .execute_observed(&mut w, &mut ex, &mut |i, w| {
            if std::env::var_os("SHOW").is_some() {
                eprintln!("after action {i}: grasp {:?} slips {}\n  {}", w.grasp(), w.slips, show(w));
            }
        })
        .expect("execute");
    let (n, held) = (out.actions, out.all_held);
    eprintln!("pulled through {:.3} m", out.pulled_through_m);
    let mut cl = Vec::new();
    w.centreline(&mut cl);
    let flat: Vec<f32> = cl.iter().flat_map(|p| p.iter().map(|&v| v as f32)).collect();
    if let Some(out) = args.get(2) {
        let mut bytes = Vec::new();
        let hdr = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({}, 3), }}", cl.len());
        let pad = 64 - (10 + hdr.len() + 1) % 64;
        bytes.extend_from_slice(b"\x93NUMPY\x01\x00");
        let hl = (hdr.len() + pad + 1) as u16;
        bytes.extend_from_slice(&hl.to_le_bytes());
        bytes.extend_from_slice(hdr.as_bytes());
        bytes.extend(std::iter::repeat_n(b' ', pad));
        bytes.push(b'\n');
        for v in &flat {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        std::fs::write(out, bytes).expect("write");
    }
    let lay = w.layout();
    eprintln!(
        "seed {seed}: {n} actions, held {held}, sim {:.1} s in {:.1} s wall, min seg dist {:.4} m, slips {}, pole {:.4},{:.4},{}",
        w.time_s(),
        t0.elapsed().as_secs_f64(),
        ex.monitor.min_segment_distance_m,
        ex.monitor.slips,
        lay.pole_xy_m[0],
        lay.pole_xy_m[1],
        lay.pole_radius_m
    );
    let report = hitch_checker::check_diagram(&cl, &hitch_checker::Pole { x_m: lay.pole_xy_m[0], y_m: lay.pole_xy_m[1], radius_m: lay.pole_radius_m }, w.rope().diameter_m, &Default::default());
    println!("{report:?}");
    if std::env::var_os("NOPULL").is_none() {
        let env = |k: &str, d: f64| std::env::var(k).ok().and_then(|v| v.parse().ok()).unwrap_or(d);
        let def = if snug { hitch_sim::hitch_test::PullTest::snug() } else { hitch_sim::hitch_test::PullTest::default() };
        let p = hitch_sim::hitch_test::PullTest {
            load: match std::env::var("PULL_ALPHA_DEG").ok().and_then(|v| v.parse::<f64>().ok()) {
                Some(a) => hitch_sim::hitch_test::Load::Turn { alpha_rad: a.to_radians() },
                None => match std::env::var("PULL_OFF").ok().and_then(|v| v.parse().ok()) {
                    Some(off_m) => hitch_sim::hitch_test::Load::StandingPart { off_m },
                    None => def.load,
                },
            },
            table_friction: match std::env::var("TABLE_MU").ok().and_then(|v| v.parse::<f64>().ok()) {
                Some(m) if m < 0.0 => None,
                Some(m) => Some(m),
                None => def.table_friction,
            },
            distance_m: env("PULL_DIST", def.distance_m),
            standing_radial: std::env::var_os("PULL_RADIAL").is_some(),
            max_tail_slip_m: std::env::var("TAIL_SLIP").ok().and_then(|v| v.parse().ok()).or(def.max_tail_slip_m),
            winding_to_nip: def.winding_to_nip || std::env::var_os("TURN_WINDING").is_some(),
            // PULL_FORCE=N: stop the hand at this grasp force (negative: no limit).
            max_force_n: match std::env::var("PULL_FORCE").ok().and_then(|v| v.parse::<f64>().ok()) {
                Some(f) if f < 0.0 => None,
                Some(f) => Some(f),
                None => def.max_force_n,
            },
            ..def
        };
        let t1 = std::time::Instant::now();
        let f = plan.frame_with_sense(&w, out.sense);
        let r = hitch_sim::hitch_test::pull_test(&mut w, &mut ex, &f, &p).expect("pull");
        eprintln!("pull test {:.1} s wall", t1.elapsed().as_secs_f64());
        if std::env::var_os("TRACE").is_some() {
            for t in &r.trace {
                println!("trace {:.4} m lag {:.5} m force {:.3} N", t[0], t[1], t[2]);
            }
        }
        println!("PULL holds {} {:?} seg {:?} pulled {:.3} slipped {} lag {:.4} force {:.2} N awake {} end_move {:.4} w {:.2}/{:.2}/{:.2} hh {}/{} minseg {:.4} tail {:?} turn w {:?}", r.holds, r.reasons, r.grasped_segment, r.pulled_m, r.slipped, r.max_lag_m, r.max_force_n, r.min_trees_awake, r.end_move_m, r.winding_before, r.winding_loaded, r.winding_after, r.half_hitch_loaded, r.half_hitch_after, r.min_segment_distance_m, r.tail_m, r.turn_winding);
    }
}

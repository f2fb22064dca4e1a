//! Runs the action-space expert kinematically on seeds and prints each action and the outcome.
//! usage: cargo run --release -p hitch_demos --example expert_tie -- FIRST_SEED COUNT [crossed]
//! (RTDE=1: each seed as `hitch demos` runs it, through the servo and RTDE; EPDIR=D writes them)
use hitch_demos::cell::{view, KinematicCell};
use hitch_demos::expert::{diagram, Expert, ExpertParams};
use hitch_servo::motion::DownPose;
use hitch_sim::world::World;
use rt_config::SimConfig;

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let first: u64 = a.get(1).and_then(|s| s.parse().ok()).unwrap_or(1);
    let count: u64 = a.get(2).and_then(|s| s.parse().ok()).unwrap_or(1);
    let mut cfg = SimConfig { mujoco_plugin_dir: concat!(env!("CARGO_MANIFEST_DIR"), "/../.native/mujoco_plugin").into(), ..SimConfig::default() };
    if a.get(3).map(String::as_str) == Some("crossed") {
        cfg.initial_state = rt_config::InitialStratum::Crossed;
    }
    // SNUGWORLD=1: the snug scenario (hitch_sim::world::snug_config). Expert geometry from env:
    // WRAP_RHO, WRAP_FROM_DEG, WRAP_TO_DEG, TUCK=rho,deg,rho,deg,rho,deg, LAY=arc,rho, CHORD_DEG,
    // DRESS (m out), DRESS_ROUND_DEG, BACKOUTS, ROPE_MU; PULL=1 runs the pull test (SNUGPULL=1:
    // `PullTest::snug()`); CROSSINGS=1 prints the checker's crossings and the rope in pole
    // coordinates after each action.
    if std::env::var_os("SNUGWORLD").is_some() {
        cfg = hitch_sim::world::snug_config(cfg);
    }
    // STIFF=iterations: stiff rope–rope contact with that many CG iterations.
    if let Some(n) = std::env::var("STIFF").ok().and_then(|v| v.parse().ok()) {
        cfg.rope_contact = rt_config::RopeContact::Stiff;
        cfg.solver_iterations = n;
    }
    // REST=straight | initial: the rope's stress-free shape (`sim.rope_rest`). Unset: the
    // kinematic cell's snug_config keeps the initial shape, RTDE=1 takes configs/*.toml's.
    let rest = match std::env::var("REST").as_deref() {
        Ok("straight") => Some(rt_config::RopeRest::Straight),
        Ok("initial") => Some(rt_config::RopeRest::Initial),
        Ok(v) => panic!("REST={v}: straight or initial"),
        Err(_) => None,
    };
    if let Some(r) = rest {
        cfg.rope_rest = r;
    }
    let envf = |k: &str| std::env::var(k).ok().and_then(|v| v.parse::<f64>().ok());
    if let Some(v) = envf("ROPE_MU") {
        cfg.rope_friction = Some(v);
    }
    // The tie for this world (stiff contact: the snug tie), then the env's overrides.
    let mut params = ExpertParams::for_sim(&cfg);
    if let Some(v) = envf("DRESS") {
        params.dress_m = v;
    }
    if let Some(v) = envf("DRESS_ROUND_DEG") {
        params.dress_round_rad = v.to_radians();
    }
    if let Some(v) = envf("DRESSES") {
        params.dresses = v as u32;
    }
    if let Some(v) = envf("DRESS_UNTIL_DEG") {
        params.dress_until_rad = v.to_radians();
    }
    if let Some(v) = envf("BACKOUTS") {
        params.back_outs = v as u32;
    }
    if let Some(v) = envf("WRAP_RHO") {
        params.wrap_rho_m = v;
    }
    if let Some(v) = envf("WRAP_FROM_DEG") {
        params.wrap_from_rad = v.to_radians();
    }
    if let Some(v) = envf("WRAP_TO_DEG") {
        params.wrap_to_rad = v.to_radians();
    }
    if let Some(v) = envf("CHORD_DEG") {
        params.max_chord_rad = v.to_radians();
    }
    if let Ok(t) = std::env::var("TUCK") {
        let v: Vec<f64> = t.split(',').filter_map(|x| x.parse().ok()).collect();
        for (i, c) in v.chunks(2).take(3).enumerate() {
            params.tuck[i] = (c[0], c[1].to_radians());
        }
    }
    if let Ok(t) = std::env::var("LAY") {
        let v: Vec<f64> = t.split(',').filter_map(|x| x.parse().ok()).collect();
        params.lay_arc_m = v[0];
        params.lay_rho_m = v[1];
    }
    // RTDE=1: each seed as `hitch demos` runs it (servo, RTDE, perception, pull test), not
    // in the kinematic cell.
    if std::env::var_os("RTDE").is_some() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        // [sim] and [perception] of configs/sim.toml (the snug world; SNUGWORLD changes nothing
        // here), as `hitch demos --config` reads them; `crossed`, STIFF and ROPE_MU still apply,
        // and the expert's env (TUCK, DRESS, …) as above. Without `crossed` the stratum is the
        // config's ("random": odd seeds uncrossed, even crossed, as in `hitch demos`).
        let full = rt_config::Config::load(&root.join("configs/sim.toml")).expect("config");
        let mut sim = SimConfig { mujoco_plugin_dir: cfg.mujoco_plugin_dir.clone(), ..full.sim.clone() };
        if a.get(3).map(String::as_str) == Some("crossed") {
            sim.initial_state = rt_config::InitialStratum::Crossed;
        }
        if std::env::var_os("STIFF").is_some() {
            (sim.rope_contact, sim.solver_iterations) = (cfg.rope_contact, cfg.solver_iterations);
        }
        if std::env::var_os("ROPE_MU").is_some() {
            sim.rope_friction = cfg.rope_friction;
        }
        if let Some(r) = rest {
            sim.rope_rest = r;
        }
        cfg = sim;
        let mut dc = hitch_demos::episode::DemoConfig { expert: params, ..hitch_demos::episode::DemoConfig::new(cfg.clone(), full.perception, &full.policy) };
        // PULL_ALPHA_DEG: the snug pull's load point round the turn.
        if let Some(v) = envf("PULL_ALPHA_DEG") {
            dc.pull.load = hitch_sim::hitch_test::Load::Turn { alpha_rad: v.to_radians() };
        }
        let mut ok = 0;
        for seed in first..first + count {
            let st = hitch_demos::episode::stratum_of(&cfg, seed);
            // EPDIR=D: the episode is written to D/seed_N (episode.json, as `hitch demos` writes it).
            let dir = std::env::var_os("EPDIR").map(|d| std::path::PathBuf::from(d).join(format!("seed_{seed}")));
            if let Some(d) = &dir {
                std::fs::create_dir_all(d).expect("EPDIR");
            }
            let e = hitch_demos::episode::run_episode(&dc, 0, seed, st, dir.as_deref()).expect("episode");
            ok += usize::from(e.formed && e.holds == Some(true));
            println!("seed {seed}: formed {} holds {:?} {:?} actions {} stop {:?} ({:.0} s)", e.formed, e.holds, e.holds_reasons, e.actions, e.stop, e.timing.total_s);
        }
        println!("formed and holds {ok}/{count}");
        return;
    }
    let model = hitch_sim::robot_model();
    let obs = DownPose::from_iso(&model.fk(&cfg.q_initial_rad));
    let mut formed = 0;
    for seed in first..first + count {
        let t0 = std::time::Instant::now();
        let w = World::new(&cfg, seed, 1.0).expect("world");
        let mut cell = KinematicCell::new(w, obs);
        let mut ex = Expert::new(params, seed);
        let mut stop = None;
        loop {
            let v = view(&cell.world);
            match ex.next_action(&v) {
                Ok(Some(act)) => {
                    let o = cell.run(&act, 0.5).expect("run");
                    let v = view(&cell.world);
                    let r = ex.observe(&v);
                    let d = diagram(&v);
                    let end = ex.sense().map(|sense| {
                        let lay = *cell.world.layout();
                        let f = hitch_sim::scripted::PoleFrame { centre: lay.pole_xy_m, radius_m: lay.pole_radius_m, exit_rad: lay.exit_angle_rad, sense };
                        hitch_demos::expert::unwrapped_alpha(&v, &f).last().map(|(r, a)| (*r, a.to_degrees())).unwrap_or_default()
                    });
                    eprintln!(
                        "  seed {seed} #{:2} {:5} pick arc {:.2} θ {:+4.0}° held {} min d {:.1} mm | end {:.3?} hh {} w {:.2} {:?}",
                        ex.actions,
                        act.phase.name(),
                        act.pick_arc_m,
                        act.theta_rad.to_degrees(),
                        o.held,
                        o.min_segment_distance_m * 1e3,
                        end,
                        d.as_ref().map(|d| d.half_hitch).unwrap_or(false),
                        d.as_ref().map(|d| d.winding_turns).unwrap_or(f64::NAN),
                        r.as_ref().err()
                    );
                    // CROSSINGS=1: the checker's crossings after each action (arc of the
                    // earlier and later visit, nip or not, winding between them).
                    if let (Some(d), true) = (&d, std::env::var_os("CROSSINGS").is_some()) {
                        let cs: Vec<String> = d.crossings.iter().map(|c| format!("{:.3}/{:.3} {} w {:+.2}", c.s_earlier_m(), c.s_later_m(), if c.is_nip() { "nip" } else { "over" }, c.winding)).collect();
                        eprintln!("      raw {} kept [{}]", d.crossings_raw, cs.join(", "));
                        if let Some(sense) = ex.sense() {
                            let lay = *cell.world.layout();
                            let f = hitch_sim::scripted::PoleFrame { centre: lay.pole_xy_m, radius_m: lay.pole_radius_m, exit_rad: lay.exit_angle_rad, sense };
                            let pol = hitch_demos::expert::unwrapped_alpha(&v, &f);
                            let all: Vec<String> = pol.iter().zip(&v.centreline_m).map(|((r, a), p)| format!("{:.0},{:.0},{:.0}", r * 1e3, a.to_degrees(), p[2] * 1e3)).collect();
                            eprintln!("      (ρ mm, α°, z mm): {}", all.join(" "));
                        }
                    }
                    if let Err(e) = r {
                        stop = Some(format!("{e:?}"));
                        break;
                    }
                }
                Ok(None) => break,
                Err(e) => {
                    if let Some(sense) = ex.sense() {
                        let lay = *cell.world.layout();
                        let f = hitch_sim::scripted::PoleFrame { centre: lay.pole_xy_m, radius_m: lay.pole_radius_m, exit_rad: lay.exit_angle_rad, sense };
                        let pol = hitch_demos::expert::unwrapped_alpha(&v, &f);
                        let tail: Vec<String> = pol.iter().rev().take(6).map(|(r, a)| format!("({:.3}, {:.0}°)", r, a.to_degrees())).collect();
                        eprintln!("  end (ρ, α), tip first: {}", tail.join(" "));
                    }
                    stop = Some(format!("{e:?}"));
                    break;
                }
            }
        }
        let d = diagram(&view(&cell.world));
        let ok = d.as_ref().map(|d| d.valid && d.half_hitch).unwrap_or(false);
        if ok && std::env::var_os("PULL").is_some() {
            let lay = *cell.world.layout();
            let f = hitch_sim::scripted::PoleFrame { centre: lay.pole_xy_m, radius_m: lay.pole_radius_m, exit_rad: lay.exit_angle_rad, sense: ex.sense().unwrap_or(1.0) };
            let mut exe = hitch_sim::scripted::Executor::new([lay.pole_xy_m[0], lay.pole_xy_m[1]], hitch_sim::scripted::ExecParams::default());
            let mut pt = if std::env::var_os("SNUGPULL").is_some() { hitch_sim::hitch_test::PullTest::snug() } else { hitch_sim::hitch_test::PullTest::default() };
            if let Some(x) = std::env::var("TAILSLIP").ok().and_then(|v| v.parse().ok()) {
                pt.max_tail_slip_m = Some(x);
            }
            let rep = hitch_sim::hitch_test::pull_test(&mut cell.world, &mut exe, &f, &pt).expect("pull");
            println!("  pull: holds {} {:?} pulled {:.3} lag {:.4} end {:.3} w {:.2}/{:.2}/{:.2} tail {:?} slip {:?} min d {:.1} mm", rep.holds, rep.reasons, rep.pulled_m, rep.max_lag_m, rep.end_move_m, rep.winding_before, rep.winding_loaded, rep.winding_after, rep.tail_m, rep.tail_slip_m, rep.min_segment_distance_m * 1e3);
        }
        formed += usize::from(ok);
        println!(
            "seed {seed}: formed {ok} actions {} retries {} min d {:.1} mm tail {:?} stop {:?} ({:.1} s sim, {:.1} s wall)",
            ex.actions,
            ex.retries,
            cell.min_segment_distance_m * 1e3,
            d.as_ref().and_then(|d| d.tail_m),
            stop,
            cell.world.time_s(),
            t0.elapsed().as_secs_f64()
        );
    }
    println!("formed {formed}/{count}");
}

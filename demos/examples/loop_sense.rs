//! Diagnostic: for crossed seeds of configs/sim.toml, the initial crossing's sign (the
//! later strand's tangent × the earlier's, seen from above), the checker's crossings and the
//! expert's wrap sense. usage: `loop_sense SEED...` (docs/sim.md, "the rope remembers its loop")
use hitch_demos::cell::view;
use hitch_demos::expert::{diagram, Expert, ExpertParams};
use hitch_sim::world::World;
use rt_config::SimConfig;

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let seeds: Vec<u64> = a[1..].iter().filter_map(|s| s.parse().ok()).collect();
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let full = rt_config::Config::load(&root.join("configs/sim.toml")).expect("config");
    let mut cfg = SimConfig { mujoco_plugin_dir: concat!(env!("CARGO_MANIFEST_DIR"), "/../.native/mujoco_plugin").into(), ..full.sim.clone() };
    cfg.initial_state = rt_config::InitialStratum::Crossed;
    for seed in seeds {
        let w = World::new(&cfg, seed, 1.0).expect("world");
        let v = view(&w);
        let d = diagram(&v);
        let mut ex = Expert::new(ExpertParams::for_sim(&cfg), seed);
        let _ = ex.next_action(&v);
        let cs: Vec<String> = d.as_ref().map(|d| d.crossings.iter().map(|c| format!("sign {:+} over_later {} w {:+.2} s {:.3}/{:.3}", c.sign, c.over_is_later, c.winding, c.s_earlier_m(), c.s_later_m())).collect()).unwrap_or_default();
        let c = &v.centreline_m;
        let mut raw = Vec::new();
        for i in 0..c.len() - 1 {
            for j in i + 2..c.len() - 1 {
                let (p, r) = ([c[i][0], c[i][1]], [c[i + 1][0] - c[i][0], c[i + 1][1] - c[i][1]]);
                let (q, s) = ([c[j][0], c[j][1]], [c[j + 1][0] - c[j][0], c[j + 1][1] - c[j][1]]);
                let den = r[0] * s[1] - r[1] * s[0];
                if den.abs() < 1e-12 { continue; }
                let qp = [q[0] - p[0], q[1] - p[1]];
                let t = (qp[0] * s[1] - qp[1] * s[0]) / den;
                let u = (qp[0] * r[1] - qp[1] * r[0]) / den;
                if (0.0..1.0).contains(&t) && (0.0..1.0).contains(&u) {
                    let zi = c[i][2] + t * (c[i + 1][2] - c[i][2]);
                    let zj = c[j][2] + u * (c[j + 1][2] - c[j][2]);
                    // sign = cross(t_over, t_under)
                    let (to, tu) = if zj > zi { (s, r) } else { (r, s) };
                    let sg = (to[0] * tu[1] - to[1] * tu[0]).signum();
                    raw.push(format!("seg {i}/{j} later_over {} sign {:+}", zj > zi, sg));
                }
            }
        }
        println!("seed {seed} raw2 [{}]", raw.join("; "));
        println!("seed {seed} sense {:?} raw {:?} [{}]", ex.sense(), d.as_ref().map(|d| d.crossings_raw), cs.join("; "));
    }
}

//! Simulated-cell benchmark, one core: physics speed (× real time) of the default rope at rest and
//! while a grasped point is dragged round a circle on the table, and the wrist camera's render
//! time per 640×480 RGB-D frame (scene build + ray cast + noise), p50/p99/p99.9/max.
//!
//! `./target/release/bench-sim [--steps N] [--frames N] [--segments N] [--iterations N]`

use clap::Parser;
use hdrhistogram::Histogram;
use hitch_sim::camera::{CameraSetup, DepthNoise, Renderer, Scene};
use hitch_sim::world::{World, TIMESTEP_S};
use hitch_sim::wrist_camera;
use hitch_telemetry::{fmt_ns, summarize};
use nalgebra::{Isometry3, Vector3};
use rt_config::clock::monotonic_ns;
use rt_config::SimConfig;

#[derive(Debug, Parser)]
struct Args {
    /// Physics steps (2 ms each) per scenario.
    #[arg(long, default_value_t = 2500)]
    steps: usize,
    /// Camera frames.
    #[arg(long, default_value_t = 100)]
    frames: usize,
    /// Rope segments (config default 60).
    #[arg(long)]
    segments: Option<usize>,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[arg(long, default_value = ".native/mujoco_plugin")]
    plugins: std::path::PathBuf,
    /// The snug scenario (`hitch_sim::world::snug_config`: 0.5 m rope, stiff rope–rope contact,
    /// 100 CG iterations), the one whose half hitch holds under the pull test.
    #[arg(long)]
    snug: bool,
}

fn row(name: &str, h: &Histogram<u64>, extra: &str) {
    let (n, p50, _p90, p99, p999, max) = summarize(h);
    println!("{name:<28} {n:>6} {:>10} {:>10} {:>10} {:>10}  {extra}", fmt_ns(p50), fmt_ns(p99), fmt_ns(p999), fmt_ns(max));
}

fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    let mut cfg = SimConfig { mujoco_plugin_dir: a.plugins.clone(), ..SimConfig::default() };
    if a.snug {
        cfg = hitch_sim::world::snug_config(cfg);
    }
    if let Some(n) = a.segments {
        cfg.rope_segments = n;
    }
    // One core: the render thread count is 1 and this process is pinned when the OS allows.
    let _ = rt_config::rt::apply(&rt_config::RtConfig { priority: 0, cpus: vec![0], lock_memory: false });
    println!(
        "bench-sim: {} m rope, {} segments, {:?} rope–rope contact, {} CG iterations, seed {}, {} steps per scenario, one core",
        cfg.rope_length_m, cfg.rope_segments, cfg.rope_contact, cfg.solver_iterations, a.seed, a.steps
    );
    println!("{:<28} {:>6} {:>10} {:>10} {:>10} {:>10}", "stage", "n", "p50", "p99", "p99.9", "max");
    let mut w = World::new(&cfg, a.seed, 1.0)?;
    let park = Isometry3::translation(0.0, 0.0, 1.5);
    let mut rest = Histogram::<u64>::new(3)?;
    for _ in 0..a.steps {
        let t0 = monotonic_ns();
        w.step(&park, false)?;
        rest.record(monotonic_ns() - t0)?;
    }
    let rt = |h: &Histogram<u64>| (TIMESTEP_S * 1e9) / h.mean();
    row("physics step, rope at rest", &rest, &format!("{:.2}× real time (mean)", rt(&rest)));

    // Drag: grasp a segment three quarters along and pull it round a 10 cm circle at 0.15 m/s.
    let k = w.rope().segments * 3 / 4;
    let (p0, p1) = w.segment_ends(k);
    let c = nalgebra::center(&p0, &p1);
    let mut drag = Histogram::<u64>::new(3)?;
    let (r, v) = (0.10, 0.15);
    let centre = [c.x - r, c.y];
    let mut tcp = Isometry3::translation(c.x, c.y, c.z);
    w.step(&tcp, true)?;
    for i in 0..a.steps {
        let phi = v * TIMESTEP_S * i as f64 / r;
        tcp.translation.vector = Vector3::new(centre[0] + r * phi.cos(), centre[1] + r * phi.sin(), c.z + 0.01);
        let t0 = monotonic_ns();
        w.step(&tcp, true)?;
        drag.record(monotonic_ns() - t0)?;
    }
    let note = if w.slips > 0 { " — the grasp slipped: not a loaded drag, do not quote" } else { "" };
    row("physics step, dragging", &drag, &format!("{:.2}× real time (mean), slips {}{note}", rt(&drag), w.slips));
    for _ in 0..200 {
        w.step(&tcp, false)?;
    }

    let model = hitch_sim::robot_model();
    let q = cfg.q_initial_rad;
    let mut scene = Scene::new([25, 25, 28], Vector3::new(0.3, -0.2, 1.0), 0.35);
    let mut renderer = Renderer::new(640, 480, 1)?;
    let mut rgb = vec![0u8; 640 * 480 * 3];
    let mut depth = vec![0u16; 640 * 480];
    let setup = CameraSetup::l515_640x480(wrist_camera::base_from_camera(&model, &q));
    let noise = DepthNoise::l515();
    let (mut h_scene, mut h_render) = (Histogram::<u64>::new(3)?, Histogram::<u64>::new(3)?);
    for f in 0..a.frames {
        let t0 = monotonic_ns();
        wrist_camera::build_scene(&mut scene, &w, &model, &q, false, cfg.background);
        let t1 = monotonic_ns();
        let stats = renderer.render(&scene, &setup, &noise, f as u64, &mut rgb, &mut depth, None)?;
        let t2 = monotonic_ns();
        h_scene.record(t1 - t0)?;
        h_render.record(t2 - t1)?;
        if f == 0 {
            println!("  ({} primitives, {} rays cast)", scene.prims.len(), stats.rays_cast);
        }
    }
    row("camera scene build", &h_scene, "");
    row("camera render 640×480 RGB-D", &h_render, "target ≤ 20 ms");
    Ok(())
}

//! The simulated cell on one core: physics speed (× real time) of the configured world's rope at
//! rest and while a grasped point is dragged round a circle on the table, and the wrist camera's
//! scene build and render per 640×480 RGB-D frame.

use crate::harness::{Results, Series};
use crate::Opts;
use hitch_sim::camera::{CameraSetup, DepthNoise, Renderer, Scene};
use hitch_sim::world::{World, TIMESTEP_S};
use hitch_sim::wrist_camera;
use nalgebra::{Isometry3, Vector3};
use rt_config::clock::monotonic_ns;
use serde_json::Map;

fn rtf(h: &Series) -> f64 {
    (TIMESTEP_S * 1e9) / h.total.mean().max(1.0)
}

pub fn run(res: &mut Results, opts: &Opts) -> anyhow::Result<()> {
    let cfg = rt_config::Config::load(&opts.config)?.sim;
    let (steps, frames) = if opts.quick { (250, 5) } else { (2500, 100) };
    let _ = rt_config::rt::apply(&rt_config::RtConfig { priority: 0, cpus: vec![0], lock_memory: false });
    res.notes.push(format!(
        "sim: {} ({} m rope, {} segments, {:?} rope–rope contact, {} iterations), seed {}, {steps} steps of {} ms per scenario, {frames} camera frames, one core; real_time_factor = step period ÷ mean step time",
        opts.config.display(),
        cfg.rope_length_m,
        cfg.rope_segments,
        cfg.rope_contact,
        cfg.solver_iterations,
        cfg.seed,
        TIMESTEP_S * 1e3
    ));
    let mut w = World::new(&cfg, cfg.seed, 1.0)?;
    let park = Isometry3::translation(0.0, 0.0, 1.5);
    let mut rest = Series::new();
    for _ in 0..steps {
        let t0 = monotonic_ns();
        w.step(&park, false)?;
        rest.record(monotonic_ns() - t0);
    }
    let mut m = Map::new();
    m.insert("real_time_factor".into(), rtf(&rest).into());
    res.add("sim/physics_step/rest", "ours", rest, m);

    // Drag: grasp a segment three quarters along and pull it round a 10 cm circle at 0.15 m/s.
    let k = w.rope().segments * 3 / 4;
    let (p0, p1) = w.segment_ends(k);
    let c = nalgebra::center(&p0, &p1);
    let mut drag = Series::new();
    let (r, v) = (0.10, 0.15);
    let centre = [c.x - r, c.y];
    let mut tcp = Isometry3::translation(c.x, c.y, c.z);
    w.step(&tcp, true)?;
    for i in 0..steps {
        let phi = v * TIMESTEP_S * i as f64 / r;
        tcp.translation.vector = Vector3::new(centre[0] + r * phi.cos(), centre[1] + r * phi.sin(), c.z + 0.01);
        let t0 = monotonic_ns();
        w.step(&tcp, true)?;
        drag.record(monotonic_ns() - t0);
    }
    let mut m = Map::new();
    m.insert("real_time_factor".into(), rtf(&drag).into());
    m.insert("grasp_slips".into(), w.slips.into());
    if w.slips > 0 {
        res.notes.push("sim: the drag's grasp slipped — not a loaded drag".into());
    }
    res.add("sim/physics_step/drag", "ours", drag, m);
    for _ in 0..50 {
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
    let (mut h_scene, mut h_render) = (Series::new(), Series::new());
    for f in 0..frames {
        let t0 = monotonic_ns();
        wrist_camera::build_scene(&mut scene, &w, &model, &q, false, cfg.background);
        let t1 = monotonic_ns();
        renderer.render(&scene, &setup, &noise, f as u64, &mut rgb, &mut depth, None)?;
        let t2 = monotonic_ns();
        h_scene.record(t1 - t0);
        h_render.record(t2 - t1);
    }
    res.add("sim/camera/scene_build", "ours", h_scene, Map::new());
    res.add("sim/camera/render_640x480", "ours", h_render, Map::new());
    Ok(())
}

//! The simulated cell: what stands in for the UR controller, the arm, the rope and the camera so
//! that the unchanged pipeline can run here.
//!
//! One loop, one 2 ms controller cycle per iteration: the RTDE server hands the controller the
//! clients' inputs ([`hitch_rtde::server::Server::cycle`]), the controller moves the kinematic
//! UR10e, the physics world follows the arm and steps the rope, and the camera renders at its
//! rate. `realtime` paces the loop to the wall clock with an absolute-deadline timer; otherwise it
//! runs as fast as it can (sim time still advances 2 ms per cycle).

pub mod camera;
pub mod controller;
pub mod hitch_test;
pub mod scripted;
pub mod world;
pub mod wrist_camera;

use anyhow::Context as _;
use controller::{Controller, ControllerConfig};
use hitch_rtde::server::{Server, ServerConfig};
use hitch_runtime::Context;
use rt_config::clock::monotonic_ns;
use rt_config::timer::PeriodicTimer;
use rt_config::SimConfig;
use shared_types::{services, HealthState, SimGroundTruthV2, SIM_CENTRELINE_CAP};
use ur_kinematics::UrModel;

pub const CYCLE_NS: u64 = 2_000_000;
/// Sim time the rope is left to settle before the controller starts serving.
pub const SETTLE_S: f64 = 1.0;

/// The gripper follows tool digital output 0 (high = closed), as a Robotiq 2F-140 wired to the
/// wrist's tool I/O does; any RTDE client (`RTDEIOInterface.setToolDigitalOut(0, True)`) or URScript
/// (`set_tool_digital_out(0, True)`) drives it.
pub fn gripper_closed(t: &hitch_rtde::fields::Table) -> bool {
    t.u64(hitch_rtde::fields::slot::ACTUAL_DIGITAL_OUTPUT_BITS) & (1 << 16) != 0
}

/// Flange → TCP of the gripper: the Robotiq 2F-140's fingertip centre is ~0.23 m out.
pub fn tcp_offset_m() -> f64 {
    0.232
}

pub fn robot_model() -> UrModel {
    UrModel::ur10e().with_tool(nalgebra::Isometry3::translation(0.0, 0.0, tcp_offset_m()))
}

pub fn server_config(sim: &SimConfig) -> anyhow::Result<ServerConfig> {
    Ok(ServerConfig {
        bind_ip: sim.bind_ip.parse().with_context(|| format!("sim.bind_ip {:?}", sim.bind_ip))?,
        rtde_port: sim.rtde_port,
        dashboard_port: sim.dashboard_port,
        script_port: sim.script_port,
        ..ServerConfig::default()
    })
}

/// Ground truth goes out at 50 Hz of sim time.
pub const GROUND_TRUTH_EVERY_CYCLES: u64 = 10;

fn publish_ground_truth(
    p: &mut hitch_bus::Publisher<SimGroundTruthV2>,
    w: &world::World,
    ctl: &Controller,
    seed: u64,
    gripper_closed: bool,
    centreline: &mut Vec<[f64; 3]>,
) -> anyhow::Result<()> {
    w.centreline(centreline);
    let q = ctl.q_rad();
    let tcp = ur_kinematics::pose_to_vec(&ctl.model().fk(&q));
    let lay = *w.layout();
    let min_d = w.min_nonadjacent_distance_m();
    p.publish(|m| {
        m.header.t_capture_ns = monotonic_ns();
        m.t_sim_s = w.time_s();
        m.seed = seed;
        m.stratum = u32::from(w.stratum == rt_config::InitialStratum::Crossed);
        let n = centreline.len().min(SIM_CENTRELINE_CAP);
        m.centreline_count = n as u32;
        for (dst, src) in m.centreline_m.iter_mut().zip(centreline.iter()) {
            *dst = [src[0] as f32, src[1] as f32, src[2] as f32];
        }
        m.rope_diameter_m = w.rope().diameter_m as f32;
        m.pole_x_m = lay.pole_xy_m[0] as f32;
        m.pole_y_m = lay.pole_xy_m[1] as f32;
        m.pole_radius_m = lay.pole_radius_m as f32;
        m.q_rad = q;
        m.tcp_pose = tcp;
        m.grasped_segment = match w.grasp() {
            world::GraspState::Holding { segment } => segment as i32,
            _ => -1,
        };
        m.gripper_closed = u32::from(gripper_closed);
        m.min_segment_distance_m = min_d as f32;
        m.protective_stop = u32::from(ctl.protective_stop());
    })?;
    Ok(())
}

/// The `hitch-sim` process (and `hitch sim`): serves RTDE until SIGTERM.
pub fn run(ctx: &mut Context) -> anyhow::Result<()> {
    let sim = ctx.config.sim.clone();
    let server = Server::start(server_config(&sim)?)?;
    let [rtde, dash, script] = server.addrs();
    eprintln!("hitch-sim: UR controller on {rtde} (RTDE), {dash} (dashboard), {script} (script); realtime {}", sim.realtime);
    let mut ctl = Controller::new(
        ControllerConfig { q_initial_rad: sim.q_initial_rad, ..ControllerConfig::default() },
        robot_model(),
    );
    let mut world = if sim.physics {
        let t0 = monotonic_ns();
        let w = world::World::new(&sim, sim.seed, SETTLE_S)?;
        eprintln!(
            "hitch-sim: rope of {} segments ({:?}, {:?}) settled for {SETTLE_S} s of sim time in {:.2} s",
            w.rope().segments,
            sim.rope_material,
            w.stratum,
            (monotonic_ns() - t0) as f64 * 1e-9
        );
        Some(w)
    } else {
        None
    };
    let mut hb = ctx.heartbeat()?;
    hb.set(HealthState::Ok, if world.is_some() { "serving RTDE, rope physics" } else { "serving RTDE, arm only" });
    let h_physics = ctx.hist.stage("physics_step")?;
    let mut camera = match (&world, sim.camera_rate_hz > 0.0) {
        (Some(_), true) => Some(wrist_camera::CameraThread::start(ctx.config.bus.clone(), sim.seed, camera::DepthNoise::l515())?),
        _ => None,
    };
    let camera_every = if sim.camera_rate_hz > 0.0 { ((1.0 / sim.camera_rate_hz) / 0.002).round().max(1.0) as u64 } else { u64::MAX };
    let h_scene = ctx.hist.stage("camera_scene")?;
    let mut frames: u64 = 0;
    let mut gt_pub = ctx.bus.publisher::<SimGroundTruthV2>(services::SIM_GROUND_TRUTH)?;
    let mut centreline: Vec<[f64; 3]> = Vec::with_capacity(SIM_CENTRELINE_CAP);
    let mut cycle: u64 = 0;
    // `realtime_factor` < 1: each 2 ms cycle takes longer on the wall clock.
    let mut timer = if sim.realtime { Some(PeriodicTimer::new((CYCLE_NS as f64 / sim.realtime_factor).round() as u64)?) } else { None };
    let mut flush = ctx.flush_schedule();
    let h_cycle = ctx.hist.stage("controller_cycle")?;
    let h_late = ctx.hist.stage("cycle_lateness")?;
    let mut t_prev_cycle_ns = 0u64;
    while !hitch_bus::shutdown_requested() {
        let t0 = monotonic_ns();
        if sim.realtime && t_prev_cycle_ns != 0 {
            ctl.note_wall_elapsed((t0 - t_prev_cycle_ns) as f64 * 1e-9);
        }
        t_prev_cycle_ns = t0;
        let gripper_closed = server.cycle(|io| {
            ctl.step(io);
            gripper_closed(io.table)
        });
        let t1 = monotonic_ns();
        ctx.hist.record(h_cycle, t1 - t0);
        if let Some(w) = world.as_mut() {
            let tcp = ctl.model().fk(&ctl.q_rad());
            w.step(&tcp, gripper_closed)?;
            ctx.hist.record(h_physics, monotonic_ns() - t1);
            if let Some(cam) = camera.as_mut().filter(|_| cycle % camera_every == 0) {
                let t2 = monotonic_ns();
                if let Some(mut job) = cam.free_job() {
                    let q = ctl.q_rad();
                    wrist_camera::build_scene(&mut job.scene, w, ctl.model(), &q, gripper_closed, sim.background);
                    job.base_from_camera = wrist_camera::base_from_camera(ctl.model(), &q);
                    job.t_capture_ns = t2;
                    job.t_device_ns = (w.time_s() * 1e9) as u64;
                    job.frame_index = frames;
                    frames += 1;
                    cam.submit(job)?;
                }
                ctx.hist.record(h_scene, monotonic_ns() - t2);
            }
            if cycle % GROUND_TRUTH_EVERY_CYCLES == 0 {
                publish_ground_truth(&mut gt_pub, w, &ctl, sim.seed, gripper_closed, &mut centreline)?;
            }
        }
        cycle += 1;
        let now = monotonic_ns();
        if hb.tick(now).is_err() {
            hb.errors += 1;
        }
        if flush.due(now) {
            let _ = ctx.hist.flush();
        }
        if let Some(t) = timer.as_mut() {
            match t.wait() {
                Ok(tick) => ctx.hist.record(h_late, tick.late_ns),
                // SIGTERM: the loop condition ends the run; any other signal just resumes.
                Err(rt_config::timer::TimerError::Interrupted) => {}
                Err(e) => return Err(e.into()),
            }
        }
    }
    // The controller outlives its client, as a real one does: it keeps cycling (the arm obeying
    // the servo's last stop) until the servo's writes have stopped for 100 ms, 2 s at most, so a
    // set stopping all at once (SIGTERM to all, the launcher's death) still brings the arm to
    // rest on the controller's side.
    let t_end = monotonic_ns();
    let (mut inputs, mut t_input) = (server.inputs_applied(), t_end);
    loop {
        let now = monotonic_ns();
        if now - t_end > 2_000_000_000 || now - t_input > 100_000_000 {
            break;
        }
        let closed = server.cycle(|io| {
            ctl.step(io);
            gripper_closed(io.table)
        });
        if let Some(w) = world.as_mut() {
            let tcp = ctl.model().fk(&ctl.q_rad());
            w.step(&tcp, closed)?;
        }
        let n = server.inputs_applied();
        if n != inputs {
            (inputs, t_input) = (n, monotonic_ns());
        }
        match timer.as_mut() {
            Some(t) => {
                let _ = t.wait();
            }
            None => std::thread::sleep(std::time::Duration::from_millis(2)),
        }
    }
    server.shutdown();
    if let Some(mut cam) = camera.take() {
        eprintln!("hitch-sim: {frames} camera frames, {} skipped (renderer busy)", cam.skipped);
        cam.finish()?;
    }
    Ok(())
}

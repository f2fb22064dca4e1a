//! The simulated cell driven through the real robot interface, in lock-step: the sim's UR
//! controller behind its RTDE server (TCP on 127.0.0.1, ephemeral ports), and on the other side
//! of the socket the servo's own RTDE client and motion execution (`hitch_servo::robot`:
//! `RobotLink` uploads robohitch's control program, `Execution` plans and checks every 2 ms
//! joint target). Sim time waits for the client: after each controller cycle the sim blocks
//! until the servo side has answered that cycle's state package, so an episode is the same
//! whatever the machine's load (the process set in real time is not; this is for recording
//! demonstrations and for tests).

use crate::cell::ActionOutcome;
use crate::episode::Executed;
use hitch_rtde::server::{Server, ServerConfig};
use hitch_servo::motion::MotionParams;
use hitch_servo::robot::{Command, LinkError, RobotLink};
use hitch_servo::servo_core::{CoreConfig, Offer, PlanRequest, ServoCore};
use shared_types::ExecOutcome;
use hitch_sim::controller::{Controller, ControllerConfig};
use hitch_sim::world::{GraspState, World, WorldError};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{channel, Receiver, Sender};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;
use thiserror::Error;
use ur_kinematics::UrModel;

#[derive(Debug, Error)]
pub enum RtdeCellError {
    #[error("RTDE server: {0}")]
    Server(#[from] hitch_rtde::server::ServerError),
    #[error("servo link: {0}")]
    Link(String),
    #[error("the servo refused or aborted the action: {0}")]
    Action(String),
    #[error(transparent)]
    World(#[from] WorldError),
    #[error("the servo side stopped answering ({0})")]
    ClientGone(&'static str),
}

enum ToServo {
    Execute { pick_m: [f64; 3], grasp_yaw_rad: f64, theta_rad: f64, place_m: [f64; 3] },
    Quit,
}

/// The source id the cell's servo side offers its actions under (it is their only source).
const CELL_SOURCE: usize = shared_types::ProcessId::Tool as usize;

/// The servo side: connects, then answers every state package with the command of the servo
/// core ([`ServoCore`], the servo process's own), planning inline (the sim waits for it).
#[allow(clippy::too_many_arguments)]
fn servo_side(
    rtde_port: u16,
    script_port: u16,
    model: UrModel,
    motion: MotionParams,
    cmds: Receiver<ToServo>,
    done: Sender<Result<(), String>>,
    ready: Sender<Result<(), String>>,
    stop: Arc<AtomicBool>,
) {
    let mut link = match RobotLink::connect("127.0.0.1", rtde_port, script_port, Duration::from_secs(10)) {
        Ok(l) => l,
        Err(e) => {
            let _ = ready.send(Err(e.to_string()));
            return;
        }
    };
    let _ = ready.send(Ok(()));
    let mut core = ServoCore::new(
        model,
        CoreConfig {
            dt_s: 0.002,
            max_observation_age_ns: u64::MAX,
            // The cell beats for its source every cycle: lock-step, never silent.
            heartbeat_timeout_ns: 10_000_000_000,
            stop_decel_rad_s2: hitch_servo::STOP_DECEL_RAD_S2,
        },
    );
    let mut seq = 0u64;
    // The seq whose outcome the episode waits for.
    let mut waiting: Option<u64> = None;
    let mut ending = false;
    while !stop.load(Ordering::Relaxed) {
        match link.wait_state(Duration::from_millis(200)) {
            Ok(()) => {}
            Err(LinkError::Rtde(hitch_rtde::client::ClientError::Timeout(_))) => continue,
            Err(_) => return,
        }
        let now = rt_config::clock::monotonic_ns();
        core.heartbeat(CELL_SOURCE, 1, now);
        if !link.state.program_running {
            core.link_lost();
        }
        // A command sent before this cycle ran is in the channel now (lock-step).
        if waiting.is_none() && !ending {
            match cmds.try_recv() {
                Ok(ToServo::Execute { pick_m, grasp_yaw_rad, theta_rad, place_m }) => {
                    seq += 1;
                    // SAFETY: all-zero is a valid ActionV2 (plain numbers and text).
                    let mut a: shared_types::ActionV2 = unsafe { core::mem::zeroed() };
                    a.header.seq = seq;
                    a.header.source = CELL_SOURCE as u32;
                    a.header.incarnation = 1;
                    a.header.t_capture_ns = now.max(1);
                    a.status = shared_types::ActionStatus::Valid as u32;
                    a.kind = shared_types::ActionKind::PickPlace as u32;
                    a.pick_position_base_m = pick_m.map(|v| v as f32);
                    a.grasp_yaw_rad = grasp_yaw_rad as f32;
                    a.rotation_theta_rad = theta_rad as f32;
                    a.place_position_base_m = place_m.map(|v| v as f32);
                    let state = (link.state.program_running).then_some(&link.state);
                    if let Offer::Plan(PlanRequest::Action { state, .. }) = core.offer(&a, state, now) {
                        // The checks on the message; the plan from the episode's own f64 numbers
                        // (the message carries f32, as on the bus).
                        let req = PlanRequest::Action { state, pick_m, grasp_yaw_rad, theta_rad, place_m };
                        core.planned(req.plan(&model, &motion), &link.state, now);
                    }
                    waiting = Some(seq);
                }
                Ok(ToServo::Quit) => ending = true,
                Err(_) => {}
            }
        }
        let cmd = if link.state.program_running { core.step(&link.state, true, now).cmd } else { Command::hold(link.state.gripper_closed()) };
        if let Some(w) = waiting {
            let last = core.last();
            let verdict = match (last.seq == w, last.outcome) {
                (true, ExecOutcome::Done) => Some(Ok(())),
                (true, o @ (ExecOutcome::Failed | ExecOutcome::Rejected)) => Some(Err(format!("{o:?}: {:?} in phase {:?}", last.reason, core.phase()))),
                (false, _) if last.seq < w => Some(Err(format!("action {w} was never handled"))),
                _ => None,
            };
            if let Some(v) = verdict {
                waiting = None;
                // Before the answer: the sim reads `done` once this cycle is answered.
                let _ = done.send(v);
            }
        }
        if ending {
            let _ = link.quit();
            return;
        }
        if link.send(&cmd).is_err() {
            return;
        }
    }
}

/// The cell: controller, server, world, and the servo side on its own thread.
pub struct RtdeCell {
    pub world: World,
    pub ctl: Controller,
    server: Server,
    to_servo: Sender<ToServo>,
    done: Receiver<Result<(), String>>,
    stop: Arc<AtomicBool>,
    servo: Option<JoinHandle<()>>,
    /// Least distance between non-adjacent rope segments seen (every 10th cycle).
    pub min_segment_distance_m: f64,
    pub cycles: u64,
    /// Wall time spent stepping the physics, s.
    pub physics_s: f64,
}

impl RtdeCell {
    /// Starts the server and the servo side and waits until robohitch's control program runs
    /// (the controller cycles meanwhile; the rope is not stepped, so it does not matter how
    /// long the connection takes).
    pub fn start(world: World, q_initial_rad: [f64; 6], motion: MotionParams) -> Result<RtdeCell, RtdeCellError> {
        let server = Server::start(ServerConfig { rtde_port: 0, dashboard_port: 0, script_port: 0, log_programs: false, ..ServerConfig::default() })?;
        let [rtde, _, script] = server.addrs();
        let model = hitch_sim::robot_model();
        let ctl = Controller::new(ControllerConfig { q_initial_rad, log_events: false, ..ControllerConfig::default() }, model.clone());
        let (to_servo, cmds) = channel();
        let (done_tx, done) = channel();
        let (ready_tx, ready) = channel();
        let stop = Arc::new(AtomicBool::new(false));
        let st = stop.clone();
        let servo = std::thread::Builder::new()
            .name("demo-servo".into())
            .spawn(move || servo_side(rtde.port(), script.port(), model, motion, cmds, done_tx, ready_tx, st))
            .map_err(|e| RtdeCellError::Link(e.to_string()))?;
        let mut cell = RtdeCell { world, ctl, server, to_servo, done, stop, servo: Some(servo), min_segment_distance_m: f64::INFINITY, cycles: 0, physics_s: 0.0 };
        let t0 = std::time::Instant::now();
        loop {
            cell.server.cycle(|io| cell.ctl.step(io));
            match ready.try_recv() {
                Ok(Ok(())) => break,
                Ok(Err(e)) => return Err(RtdeCellError::Link(e)),
                Err(_) if t0.elapsed() > Duration::from_secs(15) => return Err(RtdeCellError::Link("no control program after 15 s".into())),
                Err(_) => std::thread::sleep(Duration::from_millis(2)),
            }
        }
        Ok(cell)
    }

    /// One 2 ms controller cycle and physics step, then waits for the servo side's answer.
    pub fn cycle(&mut self) -> Result<(), RtdeCellError> {
        let n = self.server.inputs_applied();
        let ctl = &mut self.ctl;
        let closed = self.server.cycle(|io| {
            ctl.step(io);
            hitch_sim::gripper_closed(io.table)
        });
        let tcp = self.ctl.model().fk(&self.ctl.q_rad());
        let t0 = std::time::Instant::now();
        self.world.step(&tcp, closed)?;
        self.physics_s += t0.elapsed().as_secs_f64();
        self.cycles += 1;
        if self.cycles % 10 == 0 {
            self.min_segment_distance_m = self.min_segment_distance_m.min(self.world.min_nonadjacent_distance_m());
        }
        if self.server.wait_inputs_beyond(n, Duration::from_secs(5)) <= n {
            return Err(RtdeCellError::ClientGone("no answer to a state package within 5 s"));
        }
        Ok(())
    }

    pub fn settle(&mut self, s: f64) -> Result<(), RtdeCellError> {
        for _ in 0..(s / 0.002).round() as usize {
            self.cycle()?;
        }
        Ok(())
    }

    pub fn gripper_closed(&self) -> bool {
        matches!(self.world.grasp(), GraspState::Holding { .. } | GraspState::ClosedEmpty)
    }

    /// Executes one action through the servo side and RTDE, to completion (arm back at the
    /// observation pose and still), then lets the rope settle `settle_s`.
    pub fn run(&mut self, a: &Executed, settle_s: f64) -> Result<ActionOutcome, RtdeCellError> {
        let t0 = self.world.time_s();
        let slips0 = self.world.slips;
        let d0 = self.min_segment_distance_m;
        self.min_segment_distance_m = f64::INFINITY;
        self.to_servo
            .send(ToServo::Execute { pick_m: a.pick_m, grasp_yaw_rad: a.grasp_yaw_rad, theta_rad: a.theta_rad, place_m: a.place_m })
            .map_err(|_| RtdeCellError::ClientGone("servo side ended"))?;
        let mut grasped = false;
        // 120 s of sim time bounds any action the servo can plan.
        let result = loop {
            self.cycle()?;
            if matches!(self.world.grasp(), GraspState::Holding { .. }) {
                grasped = true;
            }
            match self.done.try_recv() {
                Ok(r) => break r,
                Err(_) if self.world.time_s() - t0 > 120.0 => break Err("action did not finish in 120 s of sim time".into()),
                Err(_) => {}
            }
        };
        result.map_err(RtdeCellError::Action)?;
        self.settle(settle_s)?;
        let min_d = self.min_segment_distance_m;
        self.min_segment_distance_m = d0.min(min_d);
        Ok(ActionOutcome { held: grasped && self.world.slips == slips0, min_segment_distance_m: min_d, sim_s: self.world.time_s() - t0 })
    }

    /// Ends the control program and the servo side.
    pub fn finish(mut self) -> World {
        let _ = self.to_servo.send(ToServo::Quit);
        for _ in 0..20 {
            if self.servo.as_ref().is_some_and(|h| h.is_finished()) {
                break;
            }
            let _ = self.cycle();
        }
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.servo.take() {
            let _ = h.join();
        }
        let RtdeCell { world, server, .. } = self;
        server.shutdown();
        world
    }
}

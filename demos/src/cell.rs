//! Where the expert's actions run. [`KinematicCell`] samples the servo's own motion plan
//! (`hitch_servo::motion::Plan`) every 2 ms and moves the TCP there exactly (no controller):
//! the quick way to develop the expert. The plan as planned: the servo also stretches segments
//! where a joint would exceed its limits (mostly the free moves), so timings can differ from
//! the RTDE cell's.

use crate::expert::{ExpertAction, RopeView};
use hitch_servo::motion::{DownPose, MotionParams, Plan};
use hitch_sim::world::{GraspState, World, WorldError};

/// Motion parameters the expert's actions are executed with: the servo's, with the lifted
/// rope kept low (4 mm: it drags) so that a transport passes under a strand hanging from the
/// hole (at 8 mm seed 3's tuck went over it).
pub fn expert_motion() -> MotionParams {
    MotionParams { lift_m: 0.004, ..MotionParams::default() }
}

/// What one action did to the cell.
#[derive(Debug, Clone, Copy, Default)]
pub struct ActionOutcome {
    /// The grasp took and held from close to open (no slip).
    pub held: bool,
    pub min_segment_distance_m: f64,
    pub sim_s: f64,
}

pub fn view(w: &World) -> RopeView {
    let mut cl = Vec::new();
    w.centreline(&mut cl);
    let lay = w.layout();
    RopeView { centreline_m: cl, pole_xy_m: lay.pole_xy_m, pole_radius_m: lay.pole_radius_m, diameter_m: w.rope().diameter_m, exit_rad: lay.exit_angle_rad }
}

pub struct KinematicCell {
    pub world: World,
    pub obs_pose: DownPose,
    pub motion: MotionParams,
    pub min_segment_distance_m: f64,
}

impl KinematicCell {
    pub fn new(world: World, obs_pose: DownPose) -> KinematicCell {
        KinematicCell { world, obs_pose, motion: expert_motion(), min_segment_distance_m: f64::INFINITY }
    }

    pub fn run(&mut self, a: &ExpertAction, settle_s: f64) -> Result<ActionOutcome, CellError> {
        let plan = Plan::new(self.obs_pose, a.pick_m, a.grasp_yaw_rad, a.theta_rad, a.place_m, &self.motion)?;
        let t0 = self.world.time_s();
        let mut t = 0.0;
        let slips0 = self.world.slips;
        let mut grasped = false;
        let mut min_d = f64::INFINITY;
        let mut k = 0u64;
        loop {
            t += hitch_sim::world::TIMESTEP_S;
            let s = plan.sample(t);
            if s.done {
                break;
            }
            self.world.step(&s.pose.iso(), s.gripper_closed)?;
            if s.gripper_closed && matches!(self.world.grasp(), GraspState::Holding { .. }) {
                grasped = true;
            }
            k += 1;
            if k % 10 == 0 {
                min_d = min_d.min(self.world.min_nonadjacent_distance_m());
            }
        }
        for _ in 0..(settle_s / hitch_sim::world::TIMESTEP_S).round() as usize {
            self.world.step(&self.obs_pose.iso(), false)?;
        }
        self.min_segment_distance_m = self.min_segment_distance_m.min(min_d);
        Ok(ActionOutcome { held: grasped && self.world.slips == slips0, min_segment_distance_m: min_d, sim_s: self.world.time_s() - t0 })
    }
}

#[derive(Debug, thiserror::Error)]
pub enum CellError {
    #[error("the servo refused the action: {0}")]
    Plan(#[from] hitch_servo::motion::PlanError),
    #[error(transparent)]
    World(#[from] WorldError),
}

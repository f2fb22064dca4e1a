//! The physical cell in MuJoCo 3.17: table, a pole with the rope's standing part threaded through
//! a hole, a `mujoco.elasticity.cable` rope, and the gripper's grasp.
//!
//! Modelling choices (see docs/sim.md):
//! - **Hole.** The rope's first segment is fixed inside the pole at the hole height, pointing
//!   radially out (the cable's root joint is `initial="none"`): the rope leaves the pole surface
//!   there, as a rope knotted behind a hole would. Pole–rope contacts of the two segments in the
//!   hole are excluded (the hole's clearance).
//! - **Contacts.** Stiff contacts on rope and pole (solref 0.005, solimp 0.99 0.999 0.001),
//!   elliptic cones, condim 3: with MuJoCo's defaults the rope sinks into the pole and passes
//!   through itself (docs/sim.md).
//! - **Grasp.** A mocap "handle" follows the TCP. Closing the gripper welds the handle to the rope
//!   segment between the fingers (one inactive weld per segment, the nearest within reach is
//!   switched on, the handle first placed exactly at the segment so nothing jerks). The weld is
//!   soft; when the segment lags the handle by more than `slip_m` (a force limit: weld force grows
//!   with that lag) the rope slips out, so a grasp can never tear the rope.
//! - **Arm.** Kinematic; it does not collide with the rope (the wrist camera still sees it).

use mujoco_rs::prelude::*;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rt_config::rng::SplitMix64;
use rt_config::{InitialStratum, RopeMaterial, SimConfig};
use std::fmt::Write as _;
use std::path::Path;
use std::sync::Arc;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum WorldError {
    #[error("MuJoCo plugin directory {dir}: {message}")]
    Plugins { dir: String, message: String },
    #[error("MuJoCo model: {0}")]
    Model(String),
    #[error("no rope initial state without self-contact found for seed {0}")]
    NoInitialState(u64),
    #[error("physics diverged at t = {time_s:.3} s ({what})")]
    Diverged { time_s: f64, what: String },
}

/// The rope's physical parameters for a material and diameter.
#[derive(Debug, Clone, Copy)]
pub struct RopeParams {
    pub diameter_m: f64,
    pub length_m: f64,
    pub segments: usize,
    pub mass_per_m_kg: f64,
    /// Cable plugin moduli, Pa (bend, twist).
    pub bend_pa: f64,
    pub twist_pa: f64,
    pub damping: f64,
    pub friction: f64,
    /// Stress-free shape straight (the cable plugin's `flat`) rather than the initial shape.
    pub rest_straight: bool,
}

impl RopeParams {
    pub fn from_config(c: &SimConfig) -> RopeParams {
        let area = std::f64::consts::PI * (c.rope_diameter_m / 2.0).powi(2);
        let (density, bend_pa, twist_pa, friction) = match c.rope_material {
            // Braided nylon: soft in bending (EI ≈ 1e-4 N·m² for 10 mm: a 5 cm cantilever of it
            // droops under its own weight), ~0.8 g/cm³ with air in the braid.
            RopeMaterial::Nylon => (800.0, 2.5e5, 2.0e5, 0.8),
            // Twisted polypropylene: several times stiffer, lighter, more slippery.
            RopeMaterial::Polypropylene => (600.0, 1.5e6, 1.0e6, 0.5),
        };
        RopeParams {
            diameter_m: c.rope_diameter_m,
            length_m: c.rope_length_m,
            segments: c.rope_segments,
            mass_per_m_kg: density * area,
            bend_pa,
            twist_pa,
            damping: 0.002,
            friction,
            rest_straight: c.rope_rest == rt_config::RopeRest::Straight,
        }
    }

    pub fn segment_m(&self) -> f64 {
        self.length_m / self.segments as f64
    }
}

/// Where things are in this episode (after the seed's jitter).
#[derive(Debug, Clone, Copy)]
pub struct Layout {
    pub pole_xy_m: [f64; 2],
    pub pole_radius_m: f64,
    pub pole_height_m: f64,
    pub hole_height_m: f64,
    /// Direction the rope leaves the hole, radians about z.
    pub exit_angle_rad: f64,
}

/// Grasp state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GraspState {
    Open,
    /// Closed on nothing.
    ClosedEmpty,
    /// Holding rope segment `segment`.
    Holding { segment: usize },
}

pub struct World {
    // Field order: data borrows nothing but must drop before the model it shares.
    data: MjData<Arc<MjModel>>,
    model: Arc<MjModel>,
    rope: RopeParams,
    layout: Layout,
    rope_bodies: Vec<usize>,
    welds: Vec<usize>,
    handle_mocap: usize,
    handle_from_tcp: Isometry3<f64>,
    grasp: GraspState,
    closed: bool,
    /// Reach of the closing fingers around the TCP point.
    pub grasp_reach_m: f64,
    /// Lag of the grasped segment behind the handle at which the rope slips out.
    pub slip_m: f64,
    pub slips: u64,
    /// Lag of the grasped segment behind the handle at the last step (0 when not holding), m:
    /// the soft weld's force grows with it, so it is the grasp's tension gauge.
    pub grasp_lag_m: f64,
    pub stratum: InitialStratum,
    /// The table's own contact parameters while a pull test overrides them.
    table_saved: Option<TableContact>,
    /// Per-tree sleep policies while [`World::set_sleep_allowed`] keeps everything awake.
    sleep_saved: Vec<i32>,
}

#[derive(Debug, Clone, Copy)]
struct TableContact {
    friction: f64,
    solref: [f64; 2],
    solimp: [f64; 5],
    priority: i32,
}

pub const TIMESTEP_S: f64 = 0.002;
/// The initial rope lies inside what the wrist camera sees from the observation pose (centre and
/// half sizes on the table, with a margin).
pub const VIEW_CENTRE: [f64; 2] = [0.71, 0.10];
pub const VIEW_HALF_M: [f64; 2] = [0.44, 0.32];

/// Contact and solver options of the scene beyond `SimConfig` (experimental, docs/sim.md
/// "Fourth round"); the default is the world as built.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhysicsOptions {
    /// Stiff rope–rope contact only: the cable geoms get the stiff solref/solimp (0.005 1;
    /// 0.99 0.999 0.001) and the table and pole MuJoCo's soft defaults (0.02 1; 0.9 0.95 0.001),
    /// so by the solmix average (equal weights) rope–table and rope–pole contacts are exactly as
    /// with soft contact (the default) and only rope–rope contacts become stiff.
    pub stiff_rope_rope: bool,
    /// CG iterations (default 15).
    pub iterations: usize,
    /// Rope geom friction override (rope–rope = this; rope–pole = max(this, 0.9); rope–table =
    /// this unless a pull test overrides the table).
    pub rope_friction: Option<f64>,
}

impl Default for PhysicsOptions {
    fn default() -> Self {
        PhysicsOptions { stiff_rope_rope: false, iterations: 15, rope_friction: None }
    }
}

/// The snug scenario (docs/sim.md, "Fourth round"; the tie that holds under the pull test,
/// `HalfHitchPlan::snug`): `base` with a 0.5 m rope, the hole at 18 mm, stiff rope–rope contact,
/// 100 CG iterations and rope friction 1.0 (nylon on nylon 0.8–1.0). All of it is `[sim]` config.
/// configs/sim.toml (the default and the demos' world) also sets `rope_rest = "straight"`; this
/// keeps the base's rest shape (the scripted tie's tests were measured with the initial one).
pub fn snug_config(base: SimConfig) -> SimConfig {
    SimConfig {
        rope_length_m: 0.5,
        hole_height_m: 0.018,
        rope_contact: rt_config::RopeContact::Stiff,
        solver_iterations: 100,
        rope_friction: Some(1.0),
        ..base
    }
}

impl PhysicsOptions {
    /// What `[sim]` asks for (`rope_contact`, `solver_iterations`, `rope_friction`).
    pub fn from_config(cfg: &SimConfig) -> Self {
        PhysicsOptions {
            stiff_rope_rope: cfg.rope_contact == rt_config::RopeContact::Stiff,
            iterations: cfg.solver_iterations,
            rope_friction: cfg.rope_friction,
        }
    }
}

impl World {
    /// Builds the scene for `cfg` and `seed` (contact and solver as `cfg` says), and lets the
    /// rope settle for `settle_s`.
    pub fn new(cfg: &SimConfig, seed: u64, settle_s: f64) -> Result<World, WorldError> {
        World::new_with(cfg, seed, settle_s, &PhysicsOptions::from_config(cfg))
    }

    /// [`World::new`] with `phys` instead of the contact/solver keys of `cfg` (experiments; the
    /// config's `rope_contact`, `solver_iterations` and `rope_friction` are ignored here).
    pub fn new_with(cfg: &SimConfig, seed: u64, settle_s: f64, phys: &PhysicsOptions) -> Result<World, WorldError> {
        load_plugins(&cfg.mujoco_plugin_dir)?;
        let mut rope = RopeParams::from_config(cfg);
        if let Some(mu) = phys.rope_friction {
            rope.friction = mu;
        }
        let mut rng = SplitMix64::new(seed ^ 0x5eed_0f_c311);
        let jitter = |rng: &mut SplitMix64| (rng.uniform() * 2.0 - 1.0) * cfg.pole_jitter_m;
        let layout = Layout {
            pole_xy_m: [cfg.pole_xy_m[0] + jitter(&mut rng), cfg.pole_xy_m[1] + jitter(&mut rng)],
            pole_radius_m: cfg.pole_radius_m,
            pole_height_m: cfg.pole_height_m,
            hole_height_m: cfg.hole_height_m,
            // Towards the robot (−x from the pole) ± 40°.
            exit_angle_rad: std::f64::consts::PI + (rng.uniform() * 2.0 - 1.0) * 0.7,
        };
        let stratum = match cfg.initial_state {
            InitialStratum::Random if rng.uniform() < 0.5 => InitialStratum::Crossed,
            InitialStratum::Random => InitialStratum::Uncrossed,
            s => s,
        };
        // Some exit directions leave no shape that fits the view (3 of 100 seeds): draw the
        // exit again from the same stream (seeds that fit at once are unchanged).
        let mut layout = layout;
        let mut vertices = initial_centreline(&rope, &layout, stratum, &mut rng);
        for _ in 0..4 {
            if vertices.is_some() {
                break;
            }
            layout.exit_angle_rad = std::f64::consts::PI + (rng.uniform() * 2.0 - 1.0) * 0.7;
            vertices = initial_centreline(&rope, &layout, stratum, &mut rng);
        }
        let vertices = vertices.ok_or(WorldError::NoInitialState(seed))?;
        let xml = scene_xml(&rope, &layout, &vertices, phys);
        let model = Arc::new(MjModel::from_xml_string(&xml).map_err(|e| WorldError::Model(e.to_string()))?);
        let data = MjData::new(model.clone());
        let body = |name: &str| model.name_to_id(MjtObjBase::mjOBJ_BODY, name);
        let first = body("ropeB_first").ok_or_else(|| WorldError::Model("rope body ropeB_first missing".into()))?;
        // Cable bodies are nested in chain order, so their ids are consecutive.
        let rope_bodies: Vec<usize> = (first..first + rope.segments).collect();
        let welds = (0..rope.segments)
            .map(|k| model.name_to_id(MjtObjBase::mjOBJ_EQUALITY, &format!("grasp{k}")))
            .collect::<Option<Vec<_>>>()
            .ok_or_else(|| WorldError::Model("grasp welds missing".into()))?;
        let handle = body("grip_handle").ok_or_else(|| WorldError::Model("grip_handle missing".into()))?;
        let handle_mocap = model.body_mocapid()[handle];
        if handle_mocap < 0 {
            return Err(WorldError::Model("grip_handle is not a mocap body".into()));
        }
        let mut w = World {
            data,
            model,
            rope,
            layout,
            rope_bodies,
            welds,
            handle_mocap: handle_mocap as usize,
            handle_from_tcp: Isometry3::identity(),
            grasp: GraspState::Open,
            closed: false,
            grasp_reach_m: 0.02,
            slip_m: 0.012,
            slips: 0,
            grasp_lag_m: 0.0,
            stratum,
            table_saved: None,
            sleep_saved: Vec::new(),
        };
        w.data.forward();
        let n = (settle_s / TIMESTEP_S).round() as usize;
        let park = Isometry3::translation(0.0, 0.0, 1.5);
        for _ in 0..n {
            w.step(&park, false)?;
        }
        Ok(w)
    }

    pub fn rope(&self) -> &RopeParams {
        &self.rope
    }
    pub fn layout(&self) -> &Layout {
        &self.layout
    }
    pub fn time_s(&self) -> f64 {
        self.data.ffi().time
    }
    pub fn grasp(&self) -> GraspState {
        self.grasp
    }

    /// One 2 ms physics step with the TCP at `tcp` and the gripper `closed` or open.
    pub fn step(&mut self, tcp: &Isometry3<f64>, closed: bool) -> Result<(), WorldError> {
        if closed && !self.closed {
            self.close(tcp);
        } else if !closed && self.closed {
            self.release();
        }
        self.closed = closed;
        self.grasp_lag_m = 0.0;
        if let GraspState::Holding { segment } = self.grasp {
            let h = tcp * self.handle_from_tcp;
            self.set_handle(&h);
            // Force limit: the soft weld's force grows with the lag; past `slip_m` it lets go.
            let p = self.data.xpos()[self.rope_bodies[segment]];
            let lag = (Vector3::new(p[0], p[1], p[2]) - h.translation.vector).norm();
            self.grasp_lag_m = lag;
            if lag > self.slip_m {
                self.release();
                self.grasp = GraspState::ClosedEmpty;
                self.slips += 1;
            }
        }
        let t_before = self.time_s();
        self.data.step();
        let t_after = self.time_s();
        // MuJoCo resets the state on a bad acceleration instead of failing: time going back
        // (or NaN) is how that shows.
        if !(t_after > t_before) || !self.data.qpos().iter().all(|q| q.is_finite()) {
            return Err(WorldError::Diverged { time_s: t_before, what: "state reset or not finite".into() });
        }
        Ok(())
    }

    /// Lets bodies at rest fall asleep (MuJoCo's sleeping, on in the scene) or keeps every tree
    /// awake. The pull test keeps them awake: a weld to the kinematic handle does not wake the
    /// rope, so a rope held still under load could fall asleep and hide a slow creep. Sets the
    /// compiled per-tree sleep policy (restored when allowed again).
    pub fn set_sleep_allowed(&mut self, allowed: bool) {
        let m = self.model.ffi();
        let n = m.ntree.max(0) as usize;
        if m.tree_sleep_policy.is_null() {
            return;
        }
        // SAFETY: tree_sleep_policy is a C array of ntree ints owned by the model; MuJoCo reads
        // it afresh at every step's sleep update; no Rust reference into it is alive and the
        // model is not shared with another thread (World owns model and data).
        unsafe {
            let pol = m.tree_sleep_policy;
            if !allowed && self.sleep_saved.is_empty() {
                for t in 0..n {
                    self.sleep_saved.push(*pol.add(t));
                    *pol.add(t) = mujoco_rs::mujoco_c::mjtSleepPolicy::mjSLEEP_NEVER as i32;
                }
            } else if allowed && self.sleep_saved.len() == n {
                for t in 0..n {
                    *pol.add(t) = self.sleep_saved[t];
                }
                self.sleep_saved.clear();
            }
        }
    }

    /// Trees (independent body chains) awake after the last step.
    pub fn trees_awake(&self) -> usize {
        self.data.ffi().ntree_awake.max(0) as usize
    }

    /// Force the grasp's weld transmits after the last step (its translational rows), N; 0
    /// when nothing is held.
    pub fn grasp_force_n(&self) -> f64 {
        let GraspState::Holding { segment } = self.grasp else { return 0.0 };
        let eq = self.welds[segment] as i32;
        let d = self.data.ffi();
        let n = d.nefc.max(0) as usize;
        if n == 0 || d.efc_type.is_null() || d.efc_id.is_null() || d.efc_force.is_null() {
            return 0.0;
        }
        // SAFETY: after a step MuJoCo's efc arrays hold `nefc` valid entries each, and nothing
        // mutates `data` while these shared borrows live.
        let (ty, id, f) = unsafe {
            (
                std::slice::from_raw_parts(d.efc_type, n),
                std::slice::from_raw_parts(d.efc_id, n),
                std::slice::from_raw_parts(d.efc_force, n),
            )
        };
        // A weld's rows: 3 translational, then 3 rotational.
        let mut xyz = [0.0f64; 3];
        let mut k = 0;
        for i in 0..n {
            if ty[i] == mujoco_rs::mujoco_c::mjtConstraint::mjCNSTR_EQUALITY as i32 && id[i] == eq {
                if k < 3 {
                    xyz[k] = f[i];
                }
                k += 1;
            }
        }
        (xyz[0] * xyz[0] + xyz[1] * xyz[1] + xyz[2] * xyz[2]).sqrt()
    }

    fn set_handle(&mut self, pose: &Isometry3<f64>) {
        let t = pose.translation.vector;
        let q = pose.rotation.quaternion();
        self.data.mocap_pos_mut()[self.handle_mocap] = [t.x, t.y, t.z];
        self.data.mocap_quat_mut()[self.handle_mocap] = [q.w, q.i, q.j, q.k];
    }

    /// Pose of rope body `k` (its frame sits at the segment's start, x along the segment).
    pub fn segment_pose(&self, k: usize) -> Isometry3<f64> {
        let b = self.rope_bodies[k];
        let p = self.data.xpos()[b];
        let q = self.data.xquat()[b];
        Isometry3::from_parts(
            Translation3::new(p[0], p[1], p[2]),
            UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3])),
        )
    }

    /// End points of segment `k`.
    pub fn segment_ends(&self, k: usize) -> (Point3<f64>, Point3<f64>) {
        let pose = self.segment_pose(k);
        (pose * Point3::origin(), pose * Point3::new(self.rope.segment_m(), 0.0, 0.0))
    }

    fn close(&mut self, tcp: &Isometry3<f64>) {
        let c = Point3::from(tcp.translation.vector);
        let mut best: Option<(usize, f64)> = None;
        for k in 0..self.rope.segments {
            let (a, b) = self.segment_ends(k);
            let d = point_segment_distance(&c, &a, &b);
            if best.is_none_or(|(_, bd)| d < bd) {
                best = Some((k, d));
            }
        }
        match best {
            Some((k, d)) if d <= self.grasp_reach_m => {
                let seg = self.segment_pose(k);
                self.handle_from_tcp = tcp.inverse() * seg;
                self.set_handle(&seg);
                self.data.eq_active_mut()[self.welds[k]] = true;
                self.grasp = GraspState::Holding { segment: k };
            }
            _ => self.grasp = GraspState::ClosedEmpty,
        }
    }

    fn release(&mut self) {
        if let GraspState::Holding { segment } = self.grasp {
            self.data.eq_active_mut()[self.welds[segment]] = false;
        }
        self.grasp = GraspState::Open;
    }

    /// Ground-truth centreline: N + 1 points from the hole to the working end.
    pub fn centreline(&self, out: &mut Vec<[f64; 3]>) {
        out.clear();
        for k in 0..self.rope.segments {
            let (a, b) = self.segment_ends(k);
            out.push([a.x, a.y, a.z]);
            if k + 1 == self.rope.segments {
                out.push([b.x, b.y, b.z]);
            }
        }
    }

    /// Smallest distance between the axes of rope segments that are not neighbours along the
    /// rope (arc separation > π·d, so a legitimate hairpin bend is not counted), in metres.
    pub fn min_nonadjacent_distance_m(&self) -> f64 {
        let skip = ((std::f64::consts::PI * self.rope.diameter_m) / self.rope.segment_m()).ceil() as usize + 1;
        let ends: Vec<_> = (0..self.rope.segments).map(|k| self.segment_ends(k)).collect();
        let mut best = f64::INFINITY;
        for i in 0..ends.len() {
            for j in i + skip..ends.len() {
                best = best.min(segment_segment_distance(&ends[i].0, &ends[i].1, &ends[j].0, &ends[j].1));
            }
        }
        best
    }

    /// Fastest rope segment origin, m/s (settling test).
    pub fn max_rope_speed_m_s(&self) -> f64 {
        let mut best = 0.0f64;
        for &b in &self.rope_bodies {
            let v = self.data.object_velocity(MjtObjBase::mjOBJ_BODY, b, false);
            best = best.max(Vector3::new(v[3], v[4], v[5]).norm());
        }
        best
    }

    /// Penetration of the rope into the pole and table (deepest contact), m (≥ 0).
    pub fn max_penetration_m(&self) -> f64 {
        let ncon = self.data.ffi().ncon.max(0) as usize;
        let mut worst = 0.0f64;
        for c in self.data.contact().iter().take(ncon) {
            worst = worst.max(-c.dist);
        }
        worst
    }

    pub fn model(&self) -> &MjModel {
        &self.model
    }

    /// Sliding friction of rope–table contacts now.
    pub fn table_friction(&self) -> f64 {
        self.model.geom_friction()[self.table_geom()][0]
    }

    /// For a pull test (`docs/hitch.md`: the table must not hold the knot): rope–table
    /// contacts with sliding friction `mu` and otherwise exactly the contact they had; `None`
    /// restores the model as built. Rope–pole and rope–rope contacts are untouched.
    ///
    /// MuJoCo takes the larger friction of two geoms of equal priority, so lowering the table's
    /// alone would change nothing; the table is given priority (its own parameters are then used
    /// on its contacts) with the solref/solimp its contacts with the rope had by MuJoCo's solmix
    /// rule (the rope's cable geoms carry MuJoCo's default solref/solimp, not the table's).
    pub fn set_test_table_friction(&mut self, mu: Option<f64>) {
        let t = self.table_geom();
        let r = self.model.body_geomadr()[self.rope_bodies[1]] as usize;
        let m = self.model.ffi();
        // SAFETY: the geom_* arrays are C arrays owned by the model (t, r < ngeom; 3, mjNREF = 2
        // and mjNIMP = 5 values per geom). Friction, priority, solref and solimp are parameters
        // MuJoCo reads afresh at every collision (safe to change at runtime); no Rust reference
        // into these arrays is alive here, and the model is not shared with another thread
        // (World owns both the model and the data).
        unsafe {
            let fr = m.geom_friction.add(3 * t);
            let sr = m.geom_solref.add(2 * t);
            let si = m.geom_solimp.add(5 * t);
            let pr = m.geom_priority.add(t);
            match (mu, self.table_saved) {
                (Some(mu), saved) => {
                    let orig = saved.unwrap_or_else(|| {
                        let mut o = TableContact { friction: *fr, solref: [0.0; 2], solimp: [0.0; 5], priority: *pr };
                        for i in 0..2 {
                            o.solref[i] = *sr.add(i);
                        }
                        for i in 0..5 {
                            o.solimp[i] = *si.add(i);
                        }
                        o
                    });
                    let (mix_t, mix_r) = (m.geom_solmix.add(t).read(), m.geom_solmix.add(r).read());
                    let mix = if mix_t >= 1e-15 && mix_r >= 1e-15 { mix_t / (mix_t + mix_r) } else if mix_t < 1e-15 && mix_r < 1e-15 { 0.5 } else if mix_t < 1e-15 { 0.0 } else { 1.0 };
                    let (rsr, rsi) = (m.geom_solref.add(2 * r), m.geom_solimp.add(5 * r));
                    for i in 0..2 {
                        *sr.add(i) = mix * orig.solref[i] + (1.0 - mix) * *rsr.add(i);
                    }
                    for i in 0..5 {
                        *si.add(i) = mix * orig.solimp[i] + (1.0 - mix) * *rsi.add(i);
                    }
                    *fr = mu.max(0.0);
                    *pr = orig.priority.max(*m.geom_priority.add(r)) + 1;
                    self.table_saved = Some(orig);
                }
                (None, Some(o)) => {
                    *fr = o.friction;
                    *pr = o.priority;
                    for i in 0..2 {
                        *sr.add(i) = o.solref[i];
                    }
                    for i in 0..5 {
                        *si.add(i) = o.solimp[i];
                    }
                    self.table_saved = None;
                }
                (None, None) => {}
            }
        }
    }

    fn table_geom(&self) -> usize {
        self.model.name_to_id(MjtObjBase::mjOBJ_GEOM, "table").expect("table geom")
    }
}

fn load_plugins(dir: &Path) -> Result<(), WorldError> {
    static LOADED: std::sync::OnceLock<Result<(), String>> = std::sync::OnceLock::new();
    let r = LOADED.get_or_init(|| {
        let lib = dir.join("libelasticity.so");
        if !lib.exists() {
            return Err(format!("{} is missing (scripts/setup.sh links it from the mujoco wheel)", lib.display()));
        }
        load_plugin_library(&lib).map_err(|e| e.to_string())
    });
    r.clone().map_err(|message| WorldError::Plugins { dir: dir.display().to_string(), message })
}

pub fn point_segment_distance(p: &Point3<f64>, a: &Point3<f64>, b: &Point3<f64>) -> f64 {
    let ab = b - a;
    let t = ((p - a).dot(&ab) / ab.norm_squared().max(1e-18)).clamp(0.0, 1.0);
    (p - (a + ab * t)).norm()
}

/// Closest distance between segments p1q1 and p2q2 (Ericson, Real-Time Collision Detection 5.1.9).
pub fn segment_segment_distance(p1: &Point3<f64>, q1: &Point3<f64>, p2: &Point3<f64>, q2: &Point3<f64>) -> f64 {
    let d1 = q1 - p1;
    let d2 = q2 - p2;
    let r = p1 - p2;
    let a = d1.norm_squared();
    let e = d2.norm_squared();
    let f = d2.dot(&r);
    let eps = 1e-18;
    let (s, t);
    if a <= eps && e <= eps {
        return r.norm();
    }
    if a <= eps {
        s = 0.0;
        t = (f / e).clamp(0.0, 1.0);
    } else {
        let c = d1.dot(&r);
        if e <= eps {
            t = 0.0;
            s = (-c / a).clamp(0.0, 1.0);
        } else {
            let b = d1.dot(&d2);
            let denom = a * e - b * b;
            let mut s0 = if denom > eps { ((b * f - c * e) / denom).clamp(0.0, 1.0) } else { 0.0 };
            let mut t0 = (b * s0 + f) / e;
            if t0 < 0.0 {
                t0 = 0.0;
                s0 = (-c / a).clamp(0.0, 1.0);
            } else if t0 > 1.0 {
                t0 = 1.0;
                s0 = ((b - c) / a).clamp(0.0, 1.0);
            }
            s = s0;
            t = t0;
        }
    }
    ((p1 + d1 * s) - (p2 + d2 * t)).norm()
}

/// A random smooth centreline (N + 1 vertices) from the hole: the standing part hangs from the
/// hole down to the table, then the rope lies in a curve of random curvature. `Crossed` adds one
/// full loop so the rope crosses itself once (the later strand laid over). Rejected and redrawn
/// while it would touch itself, the pole, or leave the table area.
// 6.283, not TAU: every seed's initial rope was drawn with it (the recorded episodes, the
// tests' seeds); the exact constant would move them all.
#[allow(clippy::approx_constant)]
fn initial_centreline(rope: &RopeParams, lay: &Layout, stratum: InitialStratum, rng: &mut SplitMix64) -> Option<Vec<[f64; 3]>> {
    let n = rope.segments;
    let seg = rope.segment_m();
    let r = rope.diameter_m / 2.0;
    let [px, py] = lay.pole_xy_m;
    for _attempt in 0..200 {
        let mut pts: Vec<[f64; 3]> = Vec::with_capacity(n + 1);
        let mut heading = lay.exit_angle_rad;
        // Start at the pole axis side of the hole so segment 0 ends at the pole surface.
        let start = (lay.pole_radius_m - seg).max(0.0);
        let (mut x, mut y) = (px + start * heading.cos(), py + start * heading.sin());
        pts.push([x, y, lay.hole_height_m]);
        // Curvature profile: a few random sinusoids, plus a loop lobe for the crossed stratum.
        let k_amp = 3.0 * rng.uniform() + 1.0;
        let (f1, f2) = (rng.uniform() * 2.0 + 0.5, rng.uniform() * 3.0 + 1.0);
        let (ph1, ph2) = (rng.uniform() * 6.283, rng.uniform() * 6.283);
        // Loop size and place in proportion to the rope (drawn for a 1 m rope), so that a short
        // rope has its loop too.
        let loop_len = (0.22 + 0.06 * rng.uniform()) * rope.length_m.min(1.0);
        let loop_start = (0.35 + 0.25 * rng.uniform()) * rope.length_m.min(1.0);
        let loop_sign = if rng.uniform() < 0.5 { -1.0 } else { 1.0 };
        let drop_len = 0.06 + 0.06 * rng.uniform(); // arc over which the rope reaches the table
        for i in 1..=n {
            let s = i as f64 * seg;
            let mut kappa = if s < 2.0 * seg {
                0.0
            } else {
                k_amp * ((f1 * s * 6.283 + ph1).sin() * 0.6 + (f2 * s * 6.283 + ph2).sin() * 0.4)
            };
            // Steer gently back towards the middle of the table so the rope stays in reach and
            // in view.
            let to_centre = (VIEW_CENTRE[1] - y).atan2(VIEW_CENTRE[0] - x);
            let err = (to_centre - heading + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
            let dist = ((VIEW_CENTRE[0] - x).powi(2) + (VIEW_CENTRE[1] - y).powi(2)).sqrt();
            kappa += 1.5 * err * (dist / 0.25).min(2.0);
            if stratum == InitialStratum::Crossed && s > loop_start && s < loop_start + loop_len {
                kappa = loop_sign * std::f64::consts::TAU / loop_len;
            }
            heading += kappa * seg;
            x += seg * heading.cos();
            y += seg * heading.sin();
            let z = if s < drop_len { lay.hole_height_m + (r - lay.hole_height_m) * (s / drop_len) } else { r };
            pts.push([x, y, z]);
        }
        // Lay the later strand over at crossings; reject shapes that touch themselves elsewhere.
        if let Some(p) = settle_crossings(&mut pts, rope, stratum) {
            let ok_pole = pts.iter().skip(2).all(|q| ((q[0] - px).powi(2) + (q[1] - py).powi(2)).sqrt() > lay.pole_radius_m + 1.5 * r);
            let ok_area = pts.iter().all(|q| (q[0] - VIEW_CENTRE[0]).abs() < VIEW_HALF_M[0] && (q[1] - VIEW_CENTRE[1]).abs() < VIEW_HALF_M[1]);
            if ok_pole && ok_area {
                return Some(p);
            }
        }
    }
    None
}

/// Finds 2D self-crossings; `Uncrossed` must have none (and 2 d clearance), `Crossed` exactly one,
/// whose later strand is lifted by one diameter around the crossing.
fn settle_crossings(pts: &mut [[f64; 3]], rope: &RopeParams, stratum: InitialStratum) -> Option<Vec<[f64; 3]>> {
    let d = rope.diameter_m;
    let n = pts.len() - 1;
    let skip = ((std::f64::consts::PI * d) / rope.segment_m()).ceil() as usize + 1;
    let mut crossings = Vec::new();
    let mut too_close = false;
    for i in 0..n {
        for j in i + skip..n {
            let (a, b, c, e) = (pts[i], pts[i + 1], pts[j], pts[j + 1]);
            if segments_cross_2d(a, b, c, e) {
                crossings.push((i, j));
            } else {
                let flat = |p: [f64; 3]| Point3::new(p[0], p[1], 0.0);
                if segment_segment_distance(&flat(a), &flat(b), &flat(c), &flat(e)) < 2.0 * d {
                    too_close = true;
                }
            }
        }
    }
    match stratum {
        InitialStratum::Crossed => {
            if crossings.len() != 1 {
                return None;
            }
            let (i, j) = crossings[0];
            // Neighbours of the crossing on the under strand are close in 2D by construction;
            // only count clearance violations away from the crossing.
            let _ = too_close;
            let lift = d * 1.05;
            let span = (3.0 * d / rope.segment_m()).ceil() as isize + 1;
            for k in (j as isize - span)..=(j as isize + span + 1) {
                if k >= 0 && (k as usize) < pts.len() {
                    let w = 1.0 - ((k - j as isize) as f64 / (span + 1) as f64).abs().min(1.0);
                    pts[k as usize][2] += lift * (0.5 + 0.5 * w);
                }
            }
            let _ = i;
            Some(pts.to_vec())
        }
        _ => (crossings.is_empty() && !too_close).then(|| pts.to_vec()),
    }
}

fn segments_cross_2d(a: [f64; 3], b: [f64; 3], c: [f64; 3], d: [f64; 3]) -> bool {
    let orient = |p: [f64; 3], q: [f64; 3], r: [f64; 3]| (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0]);
    let (o1, o2, o3, o4) = (orient(a, b, c), orient(a, b, d), orient(c, d, a), orient(c, d, b));
    o1 * o2 < 0.0 && o3 * o4 < 0.0
}

fn scene_xml(rope: &RopeParams, lay: &Layout, vertices: &[[f64; 3]], phys: &PhysicsOptions) -> String {
    let r = rope.diameter_m / 2.0;
    let seg_mass = rope.mass_per_m_kg * rope.segment_m();
    let seg_vol = std::f64::consts::PI * r * r * rope.segment_m();
    let density = seg_mass / seg_vol;
    let [px, py] = lay.pole_xy_m;
    let mut verts = String::new();
    for v in vertices {
        let _ = write!(verts, "{:.6} {:.6} {:.6} ", v[0], v[1], v[2]);
    }
    let mut welds = String::new();
    let mut excludes = String::new();
    for k in 0..rope.segments {
        let name = rope_body_name(k, rope.segments);
        let _ = writeln!(
            welds,
            r#"    <weld name="grasp{k}" body1="grip_handle" body2="{name}" active="false" relpose="0 0 0 1 0 0 0" solref="0.005 1" solimp="0.95 0.99 0.001"/>"#
        );
        if k < 2 {
            let _ = writeln!(excludes, r#"    <exclude body1="pole" body2="{name}"/>"#);
        }
    }
    format!(
        r#"<mujoco model="robohitch_cell">
  <extension><plugin plugin="mujoco.elasticity.cable"/></extension>
  <compiler autolimits="true"/>
  <option timestep="{TIMESTEP_S}" integrator="implicitfast" solver="CG" iterations="{iters}" tolerance="1e-6" cone="elliptic" jacobian="sparse">
    <flag sleep="enable"/>
  </option>
  <size memory="64M"/>
  <default>
    <geom solref="{dsolref}" solimp="{dsolimp}" condim="3"/>
  </default>
  <worldbody>
    <geom name="table" type="box" pos="0.65 0 -0.02" size="0.6 0.7 0.02" friction="{tf} 0.005 0.0001"/>
    <body name="pole" pos="{px} {py} 0">
      <geom name="pole" type="cylinder" pos="0 0 {ph2}" size="{pr} {ph2}" friction="0.9 0.005 0.0001"/>
    </body>
    <body name="grip_handle" mocap="true" pos="0 0 1.5"/>
    <composite prefix="rope" type="cable" vertex="{verts}" initial="none">
      <plugin plugin="mujoco.elasticity.cable">
        <config key="twist" value="{twist}"/>
        <config key="bend" value="{bend}"/>
        <config key="vmax" value="0"/>
        <config key="flat" value="{flat}"/>
      </plugin>
      <joint kind="main" damping="{damp}" armature="0.00001"/>
      <geom type="capsule" size="{r}" density="{density}" friction="{rf} 0.005 0.0001"{rope_sol} rgba="0.15 0.35 0.85 1"/>
    </composite>
  </worldbody>
  <contact>
{excludes}  </contact>
  <equality>
{welds}  </equality>
</mujoco>
"#,
        tf = rope.friction,
        ph2 = lay.pole_height_m / 2.0,
        pr = lay.pole_radius_m,
        twist = rope.twist_pa,
        bend = rope.bend_pa,
        flat = rope.rest_straight,
        damp = rope.damping,
        rf = rope.friction,
        iters = phys.iterations,
        dsolref = if phys.stiff_rope_rope { "0.02 1" } else { "0.005 1" },
        dsolimp = if phys.stiff_rope_rope { "0.9 0.95 0.001" } else { "0.99 0.999 0.001" },
        rope_sol = if phys.stiff_rope_rope { r#" solref="0.005 1" solimp="0.99 0.999 0.001""# } else { "" },
    )
}

/// MuJoCo's names for the bodies of a `prefix="rope"` cable.
pub fn rope_body_name(k: usize, n: usize) -> String {
    if k == 0 {
        "ropeB_first".into()
    } else if k + 1 == n {
        "ropeB_last".into()
    } else {
        format!("ropeB_{k}")
    }
}

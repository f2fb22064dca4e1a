//! Message types of the robohitch bus.
//!
//! One `#[repr(C)]`, [`ZeroCopySend`] type per topic, each with an explicit, versioned iceoryx2
//! type name (`robohitch.<Name>V<n>`), so a refactor never silently changes the wire identity and a
//! subscriber built against another version is refused at open time (see `hitch_bus`).
//!
//! Conventions
//! - Every message starts with [`MsgHeader`]: `seq`, `t_capture_ns` (time of validity: when the
//!   camera exposed the frame the message derives from), `t_publish_ns`, `source`, `schema_version`, `incarnation`.
//!   All times are CLOCK_MONOTONIC nanoseconds of the robot PC.
//! - Every type is plain old data: integers, floats and arrays only. Enumerations travel as `u32`
//!   codes with a Rust `enum` next to them; booleans travel as `u32` 0/1. An all-zero message is
//!   always *invalid* (status/validity code 0 means "unset"), so a publisher that forgets a field
//!   can never produce something the servo would execute.
//! - Units are in the field names (`_m`, `_rad`, `_ns`, `_px`). Positions are in the robot base
//!   frame unless the name says otherwise.

use core::fmt;
use iceoryx2::prelude::ZeroCopySend;

pub mod services;
mod text;

pub use text::Text64;

/// Schema version carried in every header; bump together with the `V<n>` type names.
pub const SCHEMA_VERSION: u32 = 4;

/// Image geometry of every RGB-D frame on the bus (the paper's 640×480).
pub const IMAGE_WIDTH_PX: usize = 640;
pub const IMAGE_HEIGHT_PX: usize = 480;
pub const IMAGE_PIXELS: usize = IMAGE_WIDTH_PX * IMAGE_HEIGHT_PX;

/// Number of keypoints the paper's policy consumes (N_k).
pub const N_KEYPOINTS: usize = 20;
/// Fixed capacity of a keypoint set (≥ N_k so other estimators can publish more).
pub const KEYPOINT_CAPACITY: usize = 32;

/// Who published a message. Travels as `u32` in [`MsgHeader::source`].
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum ProcessId {
    Unknown = 0,
    Capture = 1,
    Perception = 2,
    Inference = 3,
    Servo = 4,
    Sim = 5,
    Launcher = 6,
    Tool = 7,
    Bench = 8,
    Expert = 9,
}

impl ProcessId {
    pub const ALL: [ProcessId; 10] = [
        ProcessId::Unknown,
        ProcessId::Capture,
        ProcessId::Perception,
        ProcessId::Inference,
        ProcessId::Servo,
        ProcessId::Sim,
        ProcessId::Launcher,
        ProcessId::Tool,
        ProcessId::Bench,
        ProcessId::Expert,
    ];

    pub fn from_u32(v: u32) -> ProcessId {
        Self::ALL.get(v as usize).copied().unwrap_or(ProcessId::Unknown)
    }

    pub fn name(self) -> &'static str {
        match self {
            ProcessId::Unknown => "unknown",
            ProcessId::Capture => "capture",
            ProcessId::Perception => "perception",
            ProcessId::Inference => "inference",
            ProcessId::Servo => "servo",
            ProcessId::Sim => "sim",
            ProcessId::Launcher => "launcher",
            ProcessId::Tool => "tool",
            ProcessId::Bench => "bench",
            ProcessId::Expert => "expert",
        }
    }
}

/// Common header of every message.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
pub struct MsgHeader {
    /// Per-publisher sequence number, starting at 1 and strictly increasing.
    pub seq: u64,
    /// Time of validity: capture time of the camera frame this message derives from
    /// (for robot state: the time the state was read). CLOCK_MONOTONIC ns.
    pub t_capture_ns: u64,
    /// When this message was handed to the bus. CLOCK_MONOTONIC ns.
    pub t_publish_ns: u64,
    /// [`ProcessId`] code of the publisher.
    pub source: u32,
    /// [`SCHEMA_VERSION`] the publisher was built with.
    pub schema_version: u32,
    /// The publishing process's incarnation: CLOCK_MONOTONIC ns when it opened the bus. A
    /// restarted process publishes under the same `source` with a new incarnation, so a reader
    /// can tell a sender's successor from the sender (the servo stops an action whose sender
    /// was replaced).
    pub incarnation: u64,
}

impl MsgHeader {
    pub fn source_id(&self) -> ProcessId {
        ProcessId::from_u32(self.source)
    }
}

/// Static identity of a message type: its iceoryx2 type name and queueing needs.
///
/// # Safety
/// Implementors must be `#[repr(C)]` plain old data for which the all-zero bit pattern is a valid
/// value (the bus hands out zero-initialised samples), with a [`MsgHeader`] at offset 0.
pub unsafe trait Message: ZeroCopySend + fmt::Debug + Sized + 'static {
    /// The explicit iceoryx2 type name (same string as the `#[type_name]` attribute).
    const TYPE_NAME: &'static str;
    /// How many samples a subscriber buffers before the oldest is overwritten.
    const SUBSCRIBER_BUFFER: usize;
    /// How many publishers may share one service of this type.
    const MAX_PUBLISHERS: usize;

    fn header(&self) -> &MsgHeader;
    fn header_mut(&mut self) -> &mut MsgHeader;
}

macro_rules! impl_message {
    ($t:ty, $name:literal, buffer = $buf:expr, publishers = $pubs:expr) => {
        unsafe impl Message for $t {
            const TYPE_NAME: &'static str = $name;
            const SUBSCRIBER_BUFFER: usize = $buf;
            const MAX_PUBLISHERS: usize = $pubs;
            fn header(&self) -> &MsgHeader {
                &self.header
            }
            fn header_mut(&mut self) -> &mut MsgHeader {
                &mut self.header
            }
        }
    };
}

/// Rigid transform `target ← source`: p_target = rotation · p_source + translation_m.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
pub struct Pose {
    /// Row-major 3×3 rotation matrix.
    pub rotation: [[f64; 3]; 3],
    pub translation_m: [f64; 3],
}

impl Default for Pose {
    fn default() -> Self {
        Pose::IDENTITY
    }
}

impl Pose {
    pub const IDENTITY: Pose = Pose {
        rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        translation_m: [0.0; 3],
    };

    pub fn transform_point(&self, p: [f64; 3]) -> [f64; 3] {
        let r = &self.rotation;
        let t = &self.translation_m;
        [
            r[0][0] * p[0] + r[0][1] * p[1] + r[0][2] * p[2] + t[0],
            r[1][0] * p[0] + r[1][1] * p[1] + r[1][2] * p[2] + t[1],
            r[2][0] * p[0] + r[2][1] * p[1] + r[2][2] * p[2] + t[2],
        ]
    }

    pub fn is_finite(&self) -> bool {
        self.rotation.iter().flatten().all(|v| v.is_finite())
            && self.translation_m.iter().all(|v| v.is_finite())
    }

    /// True when `rotation` is orthonormal with determinant +1 (within `tol`).
    pub fn is_rigid(&self, tol: f64) -> bool {
        if !self.is_finite() {
            return false;
        }
        let r = &self.rotation;
        for i in 0..3 {
            for j in 0..3 {
                let dot: f64 = (0..3).map(|k| r[i][k] * r[j][k]).sum();
                let want = if i == j { 1.0 } else { 0.0 };
                if (dot - want).abs() > tol {
                    return false;
                }
            }
        }
        let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
            - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
            + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
        (det - 1.0).abs() <= tol
    }
}

/// Pinhole intrinsics with Brown–Conrady distortion (as RealSense reports them).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
pub struct CameraIntrinsics {
    pub fx_px: f32,
    pub fy_px: f32,
    pub cx_px: f32,
    pub cy_px: f32,
    /// k1, k2, p1, p2, k3.
    pub distortion: [f32; 5],
    /// 0 = none, 1 = Brown–Conrady.
    pub distortion_model: u32,
}

impl CameraIntrinsics {
    pub fn is_valid(&self) -> bool {
        let all = [self.fx_px, self.fy_px, self.cx_px, self.cy_px];
        all.iter().all(|v| v.is_finite())
            && self.fx_px > 0.0
            && self.fy_px > 0.0
            && self.distortion.iter().all(|v| v.is_finite())
    }
}

/// Topic `robohitch/camera/rgbd` (and `robohitch/sim/camera/rgbd`): one RGB-D frame, ≈1.5 MB.
/// RGB and depth are registered to the same 640×480 pinhole camera.
#[repr(C)]
#[derive(Clone, ZeroCopySend)]
#[type_name("robohitch.RgbdFrameV2")]
pub struct RgbdFrameV2 {
    pub header: MsgHeader,
    /// The device's own timestamp (or the recorded capture time when replaying), ns.
    pub t_device_ns: u64,
    pub width_px: u32,
    pub height_px: u32,
    /// Metres per depth count (L515: 0.00025). Depth 0 = no return.
    pub depth_unit_m: f32,
    /// Bit 0: `base_from_camera` is valid (TCP pose known at capture).
    pub flags: u32,
    pub intrinsics: CameraIntrinsics,
    /// Camera → robot base at capture time (wrist camera: TCP pose at capture ∘ hand-eye).
    pub base_from_camera: Pose,
    /// Row-major RGB8, `IMAGE_HEIGHT_PX × IMAGE_WIDTH_PX × 3`.
    pub rgb: [u8; IMAGE_PIXELS * 3],
    /// Row-major depth counts, `IMAGE_HEIGHT_PX × IMAGE_WIDTH_PX`.
    pub depth: [u16; IMAGE_PIXELS],
}
impl_message!(RgbdFrameV2, "robohitch.RgbdFrameV2", buffer = 4, publishers = 2);

impl RgbdFrameV2 {
    pub const FLAG_POSE_VALID: u32 = 1;

    pub fn pose_valid(&self) -> bool {
        self.flags & Self::FLAG_POSE_VALID != 0
    }
}

impl fmt::Debug for RgbdFrameV2 {
    // The pixel arrays are 1.5 MB: print the metadata only.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("RgbdFrameV2")
            .field("header", &self.header)
            .field("t_device_ns", &self.t_device_ns)
            .field("width_px", &self.width_px)
            .field("height_px", &self.height_px)
            .field("depth_unit_m", &self.depth_unit_m)
            .field("flags", &self.flags)
            .field("intrinsics", &self.intrinsics)
            .field("base_from_camera", &self.base_from_camera)
            .finish_non_exhaustive()
    }
}

/// User header of the rope-cloud slice topic `robohitch/perception/rope_cloud`
/// (payload: `[RopePointV2]`, base frame).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("robohitch.RopeCloudHeaderV2")]
pub struct RopeCloudHeaderV2 {
    pub header: MsgHeader,
    pub frame_seq: u64,
    pub point_count: u32,
    /// 0 = camera frame, 1 = robot base frame.
    pub frame_id: u32,
}

impl_message!(RopeCloudHeaderV2, "robohitch.RopeCloudHeaderV2", buffer = 4, publishers = 2);

impl RopePointV2 {
    /// Views xyz triples as rope points without copying (same layout: `#[repr(C)]` over `[f32; 3]`).
    pub fn from_xyz_slice(xyz: &[[f32; 3]]) -> &[RopePointV2] {
        const _: () = assert!(
            core::mem::size_of::<RopePointV2>() == core::mem::size_of::<[f32; 3]>()
                && core::mem::align_of::<RopePointV2>() == core::mem::align_of::<[f32; 3]>()
        );
        // SAFETY: identical size and alignment, every bit pattern valid for both.
        unsafe { core::slice::from_raw_parts(xyz.as_ptr() as *const RopePointV2, xyz.len()) }
    }
}

/// One rope point of the rope-cloud slice.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("robohitch.RopePointV2")]
pub struct RopePointV2 {
    pub p_m: [f32; 3],
}

/// Why a keypoint set is (in)valid. Travels as `u32` in [`KeypointSetV2::status`].
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KeypointStatus {
    Unset = 0,
    Valid = 1,
    NotImplemented = 2,
    InvalidFrame = 3,
    NoRopePoints = 4,
    TooFewRopePoints = 5,
    OverCapacity = 6,
    NonFinite = 7,
    NoPose = 8,
    AllNoise = 9,
}

impl KeypointStatus {
    const ALL: [KeypointStatus; 10] = [
        KeypointStatus::Unset,
        KeypointStatus::Valid,
        KeypointStatus::NotImplemented,
        KeypointStatus::InvalidFrame,
        KeypointStatus::NoRopePoints,
        KeypointStatus::TooFewRopePoints,
        KeypointStatus::OverCapacity,
        KeypointStatus::NonFinite,
        KeypointStatus::NoPose,
        KeypointStatus::AllNoise,
    ];
    pub fn from_u32(v: u32) -> KeypointStatus {
        Self::ALL.get(v as usize).copied().unwrap_or(KeypointStatus::Unset)
    }
    pub fn describe(self) -> &'static str {
        match self {
            KeypointStatus::Unset => "unset",
            KeypointStatus::Valid => "valid",
            KeypointStatus::NotImplemented => "not implemented",
            KeypointStatus::InvalidFrame => "invalid frame",
            KeypointStatus::NoRopePoints => "no rope points",
            KeypointStatus::TooFewRopePoints => "fewer rope points than keypoints",
            KeypointStatus::OverCapacity => "more points than capacity",
            KeypointStatus::NonFinite => "non-finite values",
            KeypointStatus::NoPose => "no camera pose at capture",
            KeypointStatus::AllNoise => "all points are noise",
        }
    }
}

/// Topic `robohitch/perception/keypoints`: the disordered rope keypoint set of one frame.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("robohitch.KeypointSetV2")]
pub struct KeypointSetV2 {
    /// `t_capture_ns` is the frame's capture time.
    pub header: MsgHeader,
    /// `seq` of the RGB-D frame these keypoints were computed from.
    pub frame_seq: u64,
    /// [`KeypointStatus`] code; only `Valid` sets may drive the arm.
    pub status: u32,
    /// Number of used entries (0..=KEYPOINT_CAPACITY).
    pub count: u32,
    /// Rope points that survived segmentation (before clustering).
    pub rope_point_count: u32,
    pub cluster_count: u32,
    pub positions_base_m: [[f32; 3]; KEYPOINT_CAPACITY],
    /// Unit grasp axis (principal direction of the local rope, base frame).
    pub grasp_axis_base: [[f32; 3]; KEYPOINT_CAPACITY],
    /// σ2/σ1 of the local SVD: small = clear rope direction.
    pub axis_singular_ratio: [f32; KEYPOINT_CAPACITY],
    /// Gripper yaw about base z that puts the jaws across the rope, rad.
    pub grasp_yaw_rad: [f32; KEYPOINT_CAPACITY],
    /// Pixel of each keypoint in the frame, (u, v).
    pub pixel_uv: [[f32; 2]; KEYPOINT_CAPACITY],
    pub intrinsics: CameraIntrinsics,
    pub base_from_camera: Pose,
    pub detail: Text64,
}
impl_message!(KeypointSetV2, "robohitch.KeypointSetV2", buffer = 8, publishers = 2);

impl KeypointSetV2 {
    pub fn status_code(&self) -> KeypointStatus {
        KeypointStatus::from_u32(self.status)
    }
}

/// Validity of an action. Travels as `u32` in [`ActionV2::status`].
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActionStatus {
    Unset = 0,
    Valid = 1,
    NoModel = 2,
    InvalidObservation = 3,
    ModelError = 4,
}

impl ActionStatus {
    const ALL: [ActionStatus; 5] = [
        ActionStatus::Unset,
        ActionStatus::Valid,
        ActionStatus::NoModel,
        ActionStatus::InvalidObservation,
        ActionStatus::ModelError,
    ];
    pub fn from_u32(v: u32) -> ActionStatus {
        Self::ALL.get(v as usize).copied().unwrap_or(ActionStatus::Unset)
    }
    pub fn describe(self) -> &'static str {
        match self {
            ActionStatus::Unset => "unset",
            ActionStatus::Valid => "valid",
            ActionStatus::NoModel => "no model",
            ActionStatus::InvalidObservation => "invalid observation",
            ActionStatus::ModelError => "model error",
        }
    }
}

/// Topic `robohitch/policy/action`: one pick–rotate–place action (or the reason there is none).
///
/// Inference answers every keypoint set with exactly one `ActionV2`; only `status == Valid` ones
/// are executable.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("robohitch.ActionV2")]
pub struct ActionV2 {
    /// `seq` is the action seq; `t_capture_ns` is the observation frame's capture time.
    pub header: MsgHeader,
    /// Observation the action was computed from.
    pub frame_seq: u64,
    pub keypoints_seq: u64,
    /// [`ActionStatus`] code.
    pub status: u32,
    /// 1 when the done classifier fired (no motion requested).
    pub done: u32,
    pub pick_index: u32,
    /// [`ActionKind`] code: a pick–rotate–place (0, the zeroed default) or a return to the
    /// observation pose after a stop that left the arm off it.
    pub kind: u32,
    pub pick_position_base_m: [f32; 3],
    pub grasp_yaw_rad: f32,
    /// Rotation applied during transport, θ ∈ [−π/2, π/2].
    pub rotation_theta_rad: f32,
    pub place_pixel_uv: [f32; 2],
    pub place_position_base_m: [f32; 3],
    pub done_probability: f32,
    pub pick_confidence: f32,
    pub place_confidence: f32,
    pub detail: Text64,
}
impl_message!(ActionV2, "robohitch.ActionV2", buffer = 8, publishers = 2);

impl ActionV2 {
    pub fn status_code(&self) -> ActionStatus {
        ActionStatus::from_u32(self.status)
    }
    pub fn kind_code(&self) -> Option<ActionKind> {
        ActionKind::from_u32(self.kind)
    }

    /// Makes this (a publisher's sample, whatever it held) a request to recover
    /// ([`ActionKind::Recover`]) at `t_ns`: no observation behind it, no target.
    pub fn set_recover(&mut self, t_ns: u64) {
        self.header.t_capture_ns = t_ns;
        self.frame_seq = 0;
        self.keypoints_seq = 0;
        self.status = ActionStatus::Valid as u32;
        self.done = 0;
        self.pick_index = u32::MAX;
        self.kind = ActionKind::Recover as u32;
        self.pick_position_base_m = [0.0; 3];
        self.grasp_yaw_rad = 0.0;
        self.rotation_theta_rad = 0.0;
        self.place_pixel_uv = [0.0; 2];
        self.place_position_base_m = [0.0; 3];
        self.done_probability = 0.0;
        self.pick_confidence = 0.0;
        self.place_confidence = 0.0;
        self.detail.set("recover");
    }
}

/// What an action asks of the servo. Travels as `u32` in [`ActionV2::kind`].
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActionKind {
    /// Pick at the keypoint, rotate by θ, place (the policy's action).
    PickPlace = 0,
    /// Release the rope, rise, and return to the observation pose the interrupted action
    /// started from: asked by a source when the servo holds in [`ExecPhase::Holding`]. Its
    /// pick/place fields are unused.
    Recover = 1,
}

impl ActionKind {
    pub fn from_u32(v: u32) -> Option<ActionKind> {
        match v {
            0 => Some(ActionKind::PickPlace),
            1 => Some(ActionKind::Recover),
            _ => None,
        }
    }
}

/// Topic `robohitch/servo/robot_state`: controller state as the servo last read it over RTDE.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("robohitch.RobotStateV2")]
pub struct RobotStateV2 {
    /// `t_capture_ns`: when the state packet was received.
    pub header: MsgHeader,
    /// Controller timestamp (RTDE `timestamp`), s.
    pub t_controller_s: f64,
    pub q_rad: [f64; 6],
    pub qd_rad_s: [f64; 6],
    /// TCP pose (x, y, z m; rx, ry, rz axis-angle rad), UR convention, base frame.
    pub tcp_pose: [f64; 6],
    pub robot_mode: i32,
    pub safety_mode: i32,
    pub runtime_state: u32,
    pub safety_status_bits: u32,
    /// 1 when an RTDE session is up.
    pub connected: u32,
    /// 1 when the gripper is commanded closed.
    pub gripper_closed: u32,
    pub gripper_width_m: f32,
    pub _reserved: u32,
}
impl_message!(RobotStateV2, "robohitch.RobotStateV2", buffer = 16, publishers = 1);

/// Most centreline points a [`SimGroundTruthV2`] carries (rope segments + 1).
pub const SIM_CENTRELINE_CAP: usize = 256;

/// Topic `robohitch/sim/ground_truth`: what the simulated cell knows and a real cell does not
/// (for the hitch checker, the expert, tests and evaluation). Never an input of the policy path.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("robohitch.SimGroundTruthV2")]
pub struct SimGroundTruthV2 {
    /// `t_capture_ns`: wall time of the physics step this describes.
    pub header: MsgHeader,
    /// Sim time, s (advances 2 ms per controller cycle).
    pub t_sim_s: f64,
    pub seed: u64,
    /// Rope centreline from the pole's hole to the working end, base frame, m.
    pub centreline_count: u32,
    /// 0 uncrossed, 1 crossed (initial stratum).
    pub stratum: u32,
    pub centreline_m: [[f32; 3]; SIM_CENTRELINE_CAP],
    pub rope_diameter_m: f32,
    /// Pole centre x, y and radius, m; the pole axis is vertical from the table (z = 0).
    pub pole_x_m: f32,
    pub pole_y_m: f32,
    pub pole_radius_m: f32,
    pub q_rad: [f64; 6],
    /// Base → TCP (UR pose vector).
    pub tcp_pose: [f64; 6],
    /// Rope segment held by the gripper, −1 = none.
    pub grasped_segment: i32,
    pub gripper_closed: u32,
    /// Smallest distance between non-neighbouring rope segment axes, m (interpenetration monitor).
    pub min_segment_distance_m: f32,
    pub protective_stop: u32,
}
impl_message!(SimGroundTruthV2, "robohitch.SimGroundTruthV2", buffer = 8, publishers = 1);

/// Phase of the servo's action execution. Travels as `u32`.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExecPhase {
    Unset = 0,
    NoRobot = 1,
    Idle = 2,
    PreGrasp = 3,
    Descend = 4,
    Close = 5,
    Lift = 6,
    Transport = 7,
    Lower = 8,
    Open = 9,
    Retreat = 10,
    Settling = 11,
    Stopping = 12,
    Fault = 13,
    /// Moving back to the observation pose.
    Return = 14,
    /// Stopped off the observation pose (an action whose source died, or a servo restarted
    /// mid-action) and still: the arm holds until a source asks for an [`ActionKind::Recover`].
    Holding = 15,
}

impl ExecPhase {
    const ALL: [ExecPhase; 16] = [
        ExecPhase::Unset,
        ExecPhase::NoRobot,
        ExecPhase::Idle,
        ExecPhase::PreGrasp,
        ExecPhase::Descend,
        ExecPhase::Close,
        ExecPhase::Lift,
        ExecPhase::Transport,
        ExecPhase::Lower,
        ExecPhase::Open,
        ExecPhase::Retreat,
        ExecPhase::Settling,
        ExecPhase::Stopping,
        ExecPhase::Fault,
        ExecPhase::Return,
        ExecPhase::Holding,
    ];
    pub fn from_u32(v: u32) -> ExecPhase {
        Self::ALL.get(v as usize).copied().unwrap_or(ExecPhase::Unset)
    }
}

/// Outcome of the last action the servo handled. Travels as `u32`.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExecOutcome {
    None = 0,
    InProgress = 1,
    Done = 2,
    Rejected = 3,
    Failed = 4,
}

impl ExecOutcome {
    const ALL: [ExecOutcome; 5] = [
        ExecOutcome::None,
        ExecOutcome::InProgress,
        ExecOutcome::Done,
        ExecOutcome::Rejected,
        ExecOutcome::Failed,
    ];
    pub fn from_u32(v: u32) -> ExecOutcome {
        Self::ALL.get(v as usize).copied().unwrap_or(ExecOutcome::None)
    }
}

/// Why the servo rejected or failed an action. Travels as `u32`.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExecReason {
    None = 0,
    NoRobot = 1,
    ActionNotValid = 2,
    StaleSeq = 3,
    ObservationTooOld = 4,
    NonFinite = 5,
    OutsideWorkspace = 6,
    Unreachable = 7,
    HeartbeatTimeout = 8,
    RtdeLost = 9,
    ProtectiveStop = 10,
    Shutdown = 11,
    Busy = 12,
    ObservationBeforeSettle = 13,
    /// A heartbeat from another incarnation of the running action's source: its sender died
    /// and was restarted; stopped as on a heartbeat timeout.
    SourceRestarted = 14,
    /// A pick–rotate–place while the arm holds off the observation pose ([`ExecPhase::Holding`]):
    /// a [`ActionKind::Recover`] comes first.
    NotAtObservationPose = 15,
    /// An [`ActionV2::kind`] this servo does not know.
    UnknownKind = 16,
}

impl ExecReason {
    const ALL: [ExecReason; 17] = [
        ExecReason::None,
        ExecReason::NoRobot,
        ExecReason::ActionNotValid,
        ExecReason::StaleSeq,
        ExecReason::ObservationTooOld,
        ExecReason::NonFinite,
        ExecReason::OutsideWorkspace,
        ExecReason::Unreachable,
        ExecReason::HeartbeatTimeout,
        ExecReason::RtdeLost,
        ExecReason::ProtectiveStop,
        ExecReason::Shutdown,
        ExecReason::Busy,
        ExecReason::ObservationBeforeSettle,
        ExecReason::SourceRestarted,
        ExecReason::NotAtObservationPose,
        ExecReason::UnknownKind,
    ];
    pub fn from_u32(v: u32) -> ExecReason {
        Self::ALL.get(v as usize).copied().unwrap_or(ExecReason::None)
    }
}

/// Topic `robohitch/servo/exec_status`: what the servo is doing and what it did with each action.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("robohitch.ExecutionStatusV2")]
pub struct ExecutionStatusV2 {
    /// `t_capture_ns`: capture time of the observation behind `action_seq` (0 if none).
    pub header: MsgHeader,
    /// The action this status is about (0 = none yet).
    pub action_seq: u64,
    /// Observation frame of that action.
    pub frame_seq: u64,
    /// Last action that completed (exactly-once bookkeeping across restarts).
    pub last_completed_action_seq: u64,
    /// When the arm became settled at the observation pose (0 = not settled), ns.
    pub t_settled_ns: u64,
    /// [`ExecPhase`] code.
    pub phase: u32,
    /// [`ExecOutcome`] code for `action_seq`.
    pub outcome: u32,
    /// [`ExecReason`] code.
    pub reason: u32,
    /// 1 when the arm is at the observation pose and still: the next frame may be observed.
    pub settled: u32,
    pub detail: Text64,
}
impl_message!(ExecutionStatusV2, "robohitch.ExecutionStatusV2", buffer = 16, publishers = 1);

/// Health of a process. Travels as `u32` in [`HeartbeatV3::state`].
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HealthState {
    Unknown = 0,
    Starting = 1,
    Ok = 2,
    Degraded = 3,
    NoModel = 4,
    NoRobot = 5,
    NotImplemented = 6,
    Fault = 7,
    Stopping = 8,
}

impl HealthState {
    const ALL: [HealthState; 9] = [
        HealthState::Unknown,
        HealthState::Starting,
        HealthState::Ok,
        HealthState::Degraded,
        HealthState::NoModel,
        HealthState::NoRobot,
        HealthState::NotImplemented,
        HealthState::Fault,
        HealthState::Stopping,
    ];
    pub fn from_u32(v: u32) -> HealthState {
        Self::ALL.get(v as usize).copied().unwrap_or(HealthState::Unknown)
    }
    pub fn name(self) -> &'static str {
        match self {
            HealthState::Unknown => "unknown",
            HealthState::Starting => "starting",
            HealthState::Ok => "ok",
            HealthState::Degraded => "degraded",
            HealthState::NoModel => "no model",
            HealthState::NoRobot => "no robot",
            HealthState::NotImplemented => "not implemented",
            HealthState::Fault => "fault",
            HealthState::Stopping => "stopping",
        }
    }
}

/// Topic `robohitch/health/heartbeat`: every process publishes one at `heartbeat_period_ms`.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("robohitch.HeartbeatV3")]
pub struct HeartbeatV3 {
    /// `t_capture_ns` = `t_publish_ns` (a heartbeat is its own observation).
    pub header: MsgHeader,
    pub pid: u32,
    /// [`HealthState`] code.
    pub state: u32,
    pub inputs_received: u64,
    pub outputs_published: u64,
    pub errors: u64,
    /// Seq of the last input handled (0 = none).
    pub last_input_seq: u64,
    /// Frames over the stage's budget since this process started (`perception.budget_ms`,
    /// `inference.budget_ms`; 0 where a process has none).
    pub deadline_misses: u64,
    pub detail: Text64,
}
impl_message!(HeartbeatV3, "robohitch.HeartbeatV3", buffer = 32, publishers = 16);

#[cfg(test)]
mod tests {
    use super::*;
    use iceoryx2::prelude::ZeroCopySend;

    fn type_name_of<T: ZeroCopySend>() -> &'static str {
        unsafe { <T as ZeroCopySend>::type_name() }
    }

    #[test]
    fn trait_names_match_iceoryx2_type_names() {
        assert_eq!(type_name_of::<RgbdFrameV2>(), RgbdFrameV2::TYPE_NAME);
        assert_eq!(type_name_of::<KeypointSetV2>(), KeypointSetV2::TYPE_NAME);
        assert_eq!(type_name_of::<ActionV2>(), ActionV2::TYPE_NAME);
        assert_eq!(type_name_of::<RobotStateV2>(), RobotStateV2::TYPE_NAME);
        assert_eq!(type_name_of::<ExecutionStatusV2>(), ExecutionStatusV2::TYPE_NAME);
        assert_eq!(type_name_of::<HeartbeatV3>(), HeartbeatV3::TYPE_NAME);
        assert_eq!(type_name_of::<SimGroundTruthV2>(), SimGroundTruthV2::TYPE_NAME);
    }

    #[test]
    fn header_is_first_field() {
        // The bus stamps headers through `Message::header_mut`; external readers (recordings,
        // Python tools) rely on the header sitting at offset 0.
        assert_eq!(core::mem::offset_of!(RgbdFrameV2, header), 0);
        assert_eq!(core::mem::offset_of!(KeypointSetV2, header), 0);
        assert_eq!(core::mem::offset_of!(ActionV2, header), 0);
        assert_eq!(core::mem::size_of::<MsgHeader>(), 40);
    }

    #[test]
    fn frame_holds_full_resolution_rgb_and_depth() {
        let size = core::mem::size_of::<RgbdFrameV2>();
        assert!(size >= IMAGE_PIXELS * 5, "frame is {size} bytes");
        assert!(size < IMAGE_PIXELS * 5 + 1024);
    }

    #[test]
    fn zero_codes_mean_invalid() {
        assert_eq!(KeypointStatus::from_u32(0), KeypointStatus::Unset);
        assert_eq!(ActionStatus::from_u32(0), ActionStatus::Unset);
        assert_eq!(ActionStatus::from_u32(999), ActionStatus::Unset);
        assert_eq!(ExecPhase::from_u32(13), ExecPhase::Fault);
        assert_eq!(ExecReason::from_u32(13), ExecReason::ObservationBeforeSettle);
        assert_eq!(HealthState::from_u32(8), HealthState::Stopping);
        assert_eq!(ProcessId::from_u32(4), ProcessId::Servo);
    }

    #[test]
    fn pose_rigidity_check() {
        assert!(Pose::IDENTITY.is_rigid(1e-9));
        let mut p = Pose::IDENTITY;
        p.rotation[0][0] = 2.0;
        assert!(!p.is_rigid(1e-6));
        let mut q = Pose::IDENTITY;
        q.translation_m[1] = f64::NAN;
        assert!(!q.is_rigid(1e-6));
        let t = Pose { translation_m: [1.0, 2.0, 3.0], ..Pose::IDENTITY };
        assert_eq!(t.transform_point([1.0, 1.0, 1.0]), [2.0, 3.0, 4.0]);
    }
}

/// Metadata of a frame, everything but the pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameMeta {
    pub t_capture_ns: u64,
    pub t_device_ns: u64,
    pub depth_unit_m: f32,
    pub flags: u32,
    pub intrinsics: CameraIntrinsics,
    pub base_from_camera: Pose,
}

/// Pixel buffers of the wrong size for [`RgbdFrameV2::write_into`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameSizeError {
    pub rgb_len: usize,
    pub depth_len: usize,
}

impl fmt::Display for FrameSizeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "frame buffers are {} RGB bytes and {} depth values; need {} and {}",
            self.rgb_len,
            self.depth_len,
            IMAGE_PIXELS * 3,
            IMAGE_PIXELS
        )
    }
}

impl std::error::Error for FrameSizeError {}

impl RgbdFrameV2 {
    /// Initialises every field of an uninitialised frame in place (no 1.5 MB temporary, no
    /// zeroing pass): the header (seq and publish time are stamped by the bus), the metadata and
    /// both pixel buffers.
    pub fn write_into(
        dst: &mut core::mem::MaybeUninit<RgbdFrameV2>,
        meta: &FrameMeta,
        rgb: &[u8],
        depth: &[u16],
    ) -> Result<(), FrameSizeError> {
        if rgb.len() != IMAGE_PIXELS * 3 || depth.len() != IMAGE_PIXELS {
            return Err(FrameSizeError { rgb_len: rgb.len(), depth_len: depth.len() });
        }
        let p = dst.as_mut_ptr();
        // SAFETY: every field is written exactly once through raw field pointers of a valid
        // allocation; the pixel copies have exactly the array lengths checked above.
        unsafe {
            core::ptr::addr_of_mut!((*p).header).write(MsgHeader {
                seq: 0,
                t_capture_ns: meta.t_capture_ns,
                t_publish_ns: 0,
                source: 0,
                schema_version: SCHEMA_VERSION,
                incarnation: 0,
            });
            core::ptr::addr_of_mut!((*p).t_device_ns).write(meta.t_device_ns);
            core::ptr::addr_of_mut!((*p).width_px).write(IMAGE_WIDTH_PX as u32);
            core::ptr::addr_of_mut!((*p).height_px).write(IMAGE_HEIGHT_PX as u32);
            core::ptr::addr_of_mut!((*p).depth_unit_m).write(meta.depth_unit_m);
            core::ptr::addr_of_mut!((*p).flags).write(meta.flags);
            core::ptr::addr_of_mut!((*p).intrinsics).write(meta.intrinsics);
            core::ptr::addr_of_mut!((*p).base_from_camera).write(meta.base_from_camera);
            core::ptr::addr_of_mut!((*p).rgb).cast::<u8>().copy_from_nonoverlapping(rgb.as_ptr(), rgb.len());
            core::ptr::addr_of_mut!((*p).depth).cast::<u16>().copy_from_nonoverlapping(depth.as_ptr(), depth.len());
        }
        Ok(())
    }

    pub fn meta(&self) -> FrameMeta {
        FrameMeta {
            t_capture_ns: self.header.t_capture_ns,
            t_device_ns: self.t_device_ns,
            depth_unit_m: self.depth_unit_m,
            flags: self.flags,
            intrinsics: self.intrinsics,
            base_from_camera: self.base_from_camera,
        }
    }
}

//! The wrist camera of the simulated cell: builds the camera's scene (table, pole, rope capsules,
//! arm links, gripper fingers) from the world at one instant and renders it on a thread of its
//! own, straight into an iceoryx2 sample of `robohitch/sim/camera/rgbd`, so the 2 ms control loop
//! never waits for a frame. A frame that would find the renderer busy is skipped and counted.

use crate::camera::{CameraSetup, DepthNoise, Material, Primitive, Renderer, Scene, Shape, Texture};
use crate::world::World;
use crossbeam_channel::{bounded, Receiver, Sender, TrySendError};
use nalgebra::{Isometry3, Point3, Translation3, Vector3};
use rt_config::{Background, BusConfig};
use shared_types::{services, CameraIntrinsics, Pose, RgbdFrameV2, IMAGE_HEIGHT_PX, IMAGE_WIDTH_PX};
use std::thread::JoinHandle;
use ur_kinematics::UrModel;

/// TCP → camera (OpenCV optical frame): on the gripper body, 18 cm behind the fingertips and
/// 11 cm to the side, looking along the tool axis.
pub fn tcp_from_camera() -> Isometry3<f64> {
    Isometry3::translation(0.11, 0.0, -0.18)
}

pub fn intrinsics() -> CameraIntrinsics {
    CameraIntrinsics { fx_px: 605.0, fy_px: 605.0, cx_px: 319.5, cy_px: 239.5, distortion: [0.0; 5], distortion_model: 0 }
}

pub const ID_TABLE: u32 = 1_000;
pub const ID_POLE: u32 = 1_001;
pub const ID_ARM: u32 = 2_000;
pub const ID_FINGER: u32 = 3_000;

pub const ROPE_RGB: [u8; 3] = [40, 90, 235];

/// Fills `scene` with the cell as the camera sees it now. Rope segment k has id k.
pub fn build_scene(scene: &mut Scene, w: &World, model: &UrModel, q: &[f64; 6], gripper_closed: bool, background: Background) {
    scene.clear();
    let table = match background {
        Background::Seen => Material {
            rgb: [176, 134, 92],
            texture: Texture::WoodGrain { rgb2: [150, 108, 70], stripe_period_m: 0.012, wobble_m: 0.004, wobble_length_m: 0.15 },
        },
        Background::Unseen => Material { rgb: [120, 140, 110], texture: Texture::Checker { square_m: 0.05, rgb2: [150, 150, 140] } },
    };
    scene.push(Primitive {
        id: ID_TABLE,
        shape: Shape::Plane { pose: Isometry3::translation(0.65, 0.0, 0.0), half_size_m: Some([0.6, 0.7]) },
        material: table,
    });
    let lay = w.layout();
    scene.push(Primitive {
        id: ID_POLE,
        shape: Shape::Cylinder {
            a_m: Point3::new(lay.pole_xy_m[0], lay.pole_xy_m[1], 0.0),
            b_m: Point3::new(lay.pole_xy_m[0], lay.pole_xy_m[1], lay.pole_height_m),
            radius_m: lay.pole_radius_m,
        },
        material: Material::solid([165, 165, 160]),
    });
    let r = w.rope().diameter_m / 2.0;
    for k in 0..w.rope().segments {
        let (a, b) = w.segment_ends(k);
        scene.push(Primitive { id: k as u32, shape: Shape::Capsule { a_m: a, b_m: b, radius_m: r }, material: Material::solid(ROPE_RGB) });
    }
    // Arm links as capsules between consecutive DH frames (light grey, never rope-coloured).
    let frames = model.fk_all(q);
    let arm = Material::solid([205, 205, 210]);
    for (i, pair) in frames.windows(2).enumerate() {
        let (a, b) = (Point3::from(pair[0].translation.vector), Point3::from(pair[1].translation.vector));
        if (b - a).norm() > 1e-3 {
            scene.push(Primitive { id: ID_ARM + i as u32, shape: Shape::Capsule { a_m: a, b_m: b, radius_m: 0.045 }, material: arm });
        }
    }
    // Gripper: a body on the flange and two fingers at the TCP (2F-140: 140 mm stroke).
    let tcp = model.fk(q);
    let body_a = tcp * Point3::new(0.0, 0.0, -0.23);
    let body_b = tcp * Point3::new(0.0, 0.0, -0.09);
    scene.push(Primitive { id: ID_FINGER, shape: Shape::Cylinder { a_m: body_a, b_m: body_b, radius_m: 0.035 }, material: Material::solid([35, 35, 38]) });
    let half_open_m = if gripper_closed { 0.012 } else { 0.07 };
    for (i, s) in [-1.0f64, 1.0].iter().enumerate() {
        let base = tcp * Point3::new(0.0, s * half_open_m, -0.09);
        let tip = tcp * Point3::new(0.0, s * half_open_m, 0.0);
        scene.push(Primitive {
            id: ID_FINGER + 1 + i as u32,
            shape: Shape::Box {
                pose: Isometry3::from_parts(Translation3::from(nalgebra::center(&base, &tip).coords), tcp.rotation),
                half_extents_m: Vector3::new(0.012, 0.006, 0.045),
            },
            material: Material::solid([30, 30, 30]),
        });
    }
}

fn pose_of(iso: &Isometry3<f64>) -> Pose {
    let m = iso.rotation.to_rotation_matrix();
    let t = iso.translation.vector;
    Pose {
        rotation: [[m[(0, 0)], m[(0, 1)], m[(0, 2)]], [m[(1, 0)], m[(1, 1)], m[(1, 2)]], [m[(2, 0)], m[(2, 1)], m[(2, 2)]]],
        translation_m: [t.x, t.y, t.z],
    }
}

/// One frame to render: the scene at capture time and where the camera was.
pub struct FrameJob {
    pub scene: Scene,
    pub base_from_camera: Isometry3<f64>,
    pub t_capture_ns: u64,
    /// Sim time of capture, ns (the device clock of a simulated camera).
    pub t_device_ns: u64,
    pub frame_index: u64,
}

pub struct CameraThread {
    jobs: Sender<FrameJob>,
    free: Receiver<FrameJob>,
    handle: Option<JoinHandle<anyhow::Result<()>>>,
    pub skipped: u64,
}

impl CameraThread {
    /// Starts the render thread with its own bus node (iceoryx2 ports stay on one thread).
    pub fn start(bus_cfg: BusConfig, seed: u64, noise: DepthNoise) -> anyhow::Result<CameraThread> {
        let (jobs_tx, jobs_rx) = bounded::<FrameJob>(1);
        let (free_tx, free_rx) = bounded::<FrameJob>(2);
        for _ in 0..2 {
            let scene = Scene::new([25, 25, 28], Vector3::new(0.3, -0.2, 1.0), 0.35);
            let _ = free_tx.try_send(FrameJob { scene, base_from_camera: Isometry3::identity(), t_capture_ns: 0, t_device_ns: 0, frame_index: 0 });
        }
        let handle = std::thread::Builder::new().name("sim-camera".into()).spawn(move || -> anyhow::Result<()> {
            let bus = hitch_bus::Bus::open(&bus_cfg, &format!("sim-camera-{}", std::process::id()), shared_types::ProcessId::Sim)?;
            let mut publisher = bus.publisher::<RgbdFrameV2>(services::SIM_CAMERA_RGBD)?;
            let mut renderer = Renderer::new(IMAGE_WIDTH_PX, IMAGE_HEIGHT_PX, 1)?;
            while let Ok(job) = jobs_rx.recv() {
                let mut setup = CameraSetup::l515_640x480(job.base_from_camera);
                setup.intrinsics = intrinsics();
                let mut result = Ok(());
                publisher.publish(|m| {
                    m.header.t_capture_ns = job.t_capture_ns;
                    m.t_device_ns = job.t_device_ns;
                    m.width_px = IMAGE_WIDTH_PX as u32;
                    m.height_px = IMAGE_HEIGHT_PX as u32;
                    m.depth_unit_m = setup.depth_unit_m as f32;
                    m.flags = RgbdFrameV2::FLAG_POSE_VALID;
                    m.intrinsics = setup.intrinsics;
                    m.base_from_camera = pose_of(&job.base_from_camera);
                    result = renderer.render(&job.scene, &setup, &noise, seed ^ job.frame_index, &mut m.rgb, &mut m.depth, None).map(|_| ());
                })?;
                result?;
                // Give the buffers back; the loop reuses them (no allocation per frame).
                let _ = free_tx.try_send(job);
            }
            Ok(())
        })?;
        Ok(CameraThread { jobs: jobs_tx, free: free_rx, handle: Some(handle), skipped: 0 })
    }

    /// A job to fill, if the renderer has a free buffer (it is busy otherwise: skip the frame).
    pub fn free_job(&mut self) -> Option<FrameJob> {
        match self.free.try_recv() {
            Ok(j) => Some(j),
            Err(_) => {
                self.skipped += 1;
                None
            }
        }
    }

    pub fn submit(&mut self, job: FrameJob) -> anyhow::Result<()> {
        match self.jobs.try_send(job) {
            Ok(()) => Ok(()),
            Err(TrySendError::Full(_)) => {
                self.skipped += 1;
                Ok(())
            }
            Err(TrySendError::Disconnected(_)) => self.finish().and(Err(anyhow::anyhow!("camera thread ended"))),
        }
    }

    /// Stops the thread and returns its error, if it had one.
    pub fn finish(&mut self) -> anyhow::Result<()> {
        let (tx, _) = bounded(1);
        drop(std::mem::replace(&mut self.jobs, tx));
        match self.handle.take() {
            Some(h) => h.join().map_err(|_| anyhow::anyhow!("camera thread panicked"))?,
            None => Ok(()),
        }
    }
}

impl Drop for CameraThread {
    fn drop(&mut self) {
        let _ = self.finish();
    }
}

/// base ← camera at joint positions `q`.
pub fn base_from_camera(model: &UrModel, q: &[f64; 6]) -> Isometry3<f64> {
    model.fk(q) * tcp_from_camera()
}

/// Renders the cell as the wrist camera sees it now, synchronously, into `m` (the demonstration
/// recorder's path: the same scene, camera setup, noise and frame seed as [`CameraThread`]).
#[allow(clippy::too_many_arguments)]
pub fn render_into(
    renderer: &mut Renderer,
    scene: &mut Scene,
    w: &World,
    model: &UrModel,
    q: &[f64; 6],
    gripper_closed: bool,
    background: Background,
    noise: &DepthNoise,
    seed: u64,
    frame_index: u64,
    m: &mut RgbdFrameV2,
) -> Result<(), crate::camera::CameraError> {
    build_scene(scene, w, model, q, gripper_closed, background);
    let base = base_from_camera(model, q);
    let mut setup = CameraSetup::l515_640x480(base);
    setup.intrinsics = intrinsics();
    m.header.t_capture_ns = rt_config::clock::monotonic_ns();
    m.t_device_ns = (w.time_s() * 1e9) as u64;
    m.width_px = IMAGE_WIDTH_PX as u32;
    m.height_px = IMAGE_HEIGHT_PX as u32;
    m.depth_unit_m = setup.depth_unit_m as f32;
    m.flags = RgbdFrameV2::FLAG_POSE_VALID;
    m.intrinsics = setup.intrinsics;
    m.base_from_camera = pose_of(&base);
    renderer.render(scene, &setup, noise, seed ^ frame_index, &mut m.rgb, &mut m.depth, None).map(|_| ())
}

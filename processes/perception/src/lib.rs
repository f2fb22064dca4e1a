//! Perception process: RGB-D frame → keypoint set (`robohitch/perception/keypoints`).
//!
//! Every frame gets exactly one keypoint set with the frame's `seq` and capture time, valid or
//! with the reason it is not. Until the rope estimator lands (segmentation → DBSCAN → K-means →
//! SVD), frames that pass the input checks are answered `NotImplemented` with no keypoints: no
//! fake outputs.
//!
//! Only the newest frame is processed when several are waiting (a stale frame is worth less than
//! a fresh one); skipped frames are counted in the heartbeat's `errors`-free `inputs_received`.
//! Stages recorded: `input_age` (receive − capture), `total` (compute), `output_age`
//! (publish − capture).

use hitch_bus::shutdown_requested;
use hitch_runtime::Context;
use rt_config::clock::monotonic_ns;
use shared_types::{services, HealthState, KeypointSetV1, KeypointStatus, RgbdFrameV1, IMAGE_HEIGHT_PX, IMAGE_WIDTH_PX};
use std::time::Duration;

/// Input checks every estimator relies on. Returns the status and a reason for a bad frame.
pub fn check_frame(f: &RgbdFrameV1) -> Result<(), (KeypointStatus, &'static str)> {
    if f.width_px as usize != IMAGE_WIDTH_PX || f.height_px as usize != IMAGE_HEIGHT_PX {
        return Err((KeypointStatus::InvalidFrame, "frame is not 640x480"));
    }
    if !(f.depth_unit_m.is_finite() && f.depth_unit_m > 0.0) {
        return Err((KeypointStatus::InvalidFrame, "depth unit is not a positive number"));
    }
    if !f.intrinsics.is_valid() {
        return Err((KeypointStatus::InvalidFrame, "camera intrinsics are not valid"));
    }
    if !f.pose_valid() || !f.base_from_camera.is_rigid(1e-4) {
        return Err((KeypointStatus::NoPose, "no valid camera pose at capture"));
    }
    Ok(())
}

/// Fills the keypoint answer for one frame (allocation-free).
pub fn answer_frame(f: &RgbdFrameV1, out: &mut KeypointSetV1) {
    out.header.t_capture_ns = f.header.t_capture_ns;
    out.frame_seq = f.header.seq;
    out.intrinsics = f.intrinsics;
    out.base_from_camera = f.base_from_camera;
    out.count = 0;
    match check_frame(f) {
        Err((status, why)) => {
            out.status = status as u32;
            out.detail.set(why);
        }
        Ok(()) => {
            out.status = KeypointStatus::NotImplemented as u32;
            out.detail.set("rope keypoint estimator not implemented yet");
        }
    }
}

pub mod dbscan;
pub mod keypoints;
pub mod kmeans;

pub fn run(ctx: &mut Context) -> anyhow::Result<()> {
    let frames = ctx.bus.subscriber::<RgbdFrameV1>(services::CAMERA_RGBD)?;
    let mut publisher = ctx.bus.publisher::<KeypointSetV1>(services::KEYPOINTS)?;
    let mut heartbeat = ctx.heartbeat()?;
    let mut flush = ctx.flush_schedule();
    let st_in = ctx.hist.stage("input_age")?;
    let st_total = ctx.hist.stage("total")?;
    let st_out = ctx.hist.stage("output_age")?;
    heartbeat.set(HealthState::NotImplemented, "frames checked; keypoint estimator not implemented");
    let wait = Duration::from_millis(ctx.config.run.heartbeat_period_ms);

    while !shutdown_requested() {
        frames.wait(wait)?;
        if let Some(frame) = frames.receive_latest()? {
            let t_in = monotonic_ns();
            ctx.hist.record(st_in, t_in.saturating_sub(frame.header.t_capture_ns));
            heartbeat.inputs_received += 1;
            heartbeat.last_input_seq = frame.header.seq;
            match publisher.publish(|out| answer_frame(&frame, out)) {
                Ok(_) => {
                    let t_out = monotonic_ns();
                    ctx.hist.record(st_total, t_out - t_in);
                    ctx.hist.record(st_out, t_out.saturating_sub(frame.header.t_capture_ns));
                    heartbeat.outputs_published += 1;
                }
                Err(_) => heartbeat.errors += 1,
            }
        }
        let now = monotonic_ns();
        let _ = heartbeat.tick(now);
        if flush.due(now) {
            ctx.hist.flush()?;
        }
    }
    heartbeat.set(HealthState::Stopping, "termination requested");
    let _ = heartbeat.send_now();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared_types::{CameraIntrinsics, Pose};

    fn frame() -> Box<RgbdFrameV1> {
        // SAFETY: all-zero is a valid RgbdFrameV1 (plain data).
        let mut f: Box<RgbdFrameV1> = unsafe { Box::new_zeroed().assume_init() };
        f.header.seq = 7;
        f.header.t_capture_ns = 123;
        f.width_px = 640;
        f.height_px = 480;
        f.depth_unit_m = 0.00025;
        f.intrinsics = CameraIntrinsics { fx_px: 600.0, fy_px: 600.0, cx_px: 320.0, cy_px: 240.0, ..Default::default() };
        f.flags = RgbdFrameV1::FLAG_POSE_VALID;
        f.base_from_camera = Pose::IDENTITY;
        f
    }

    fn answer(f: &RgbdFrameV1) -> KeypointSetV1 {
        // SAFETY: all-zero is a valid KeypointSetV1.
        let mut out: KeypointSetV1 = unsafe { core::mem::zeroed() };
        answer_frame(f, &mut out);
        out
    }

    #[test]
    fn good_frame_is_answered_not_implemented_with_its_seq_and_time() {
        let out = answer(&frame());
        assert_eq!(out.status_code(), KeypointStatus::NotImplemented);
        assert_eq!(out.count, 0);
        assert_eq!(out.frame_seq, 7);
        assert_eq!(out.header.t_capture_ns, 123);
    }

    #[test]
    fn bad_frames_are_answered_invalid_with_a_reason() {
        let mut f = frame();
        f.depth_unit_m = f32::NAN;
        assert_eq!(answer(&f).status_code(), KeypointStatus::InvalidFrame);
        let mut f = frame();
        f.intrinsics.fx_px = f32::INFINITY;
        let out = answer(&f);
        assert_eq!(out.status_code(), KeypointStatus::InvalidFrame);
        assert!(out.detail.as_str().contains("intrinsics"));
        let mut f = frame();
        f.flags = 0;
        assert_eq!(answer(&f).status_code(), KeypointStatus::NoPose);
        let mut f = frame();
        f.base_from_camera.rotation[0][0] = 3.0;
        assert_eq!(answer(&f).status_code(), KeypointStatus::NoPose);
        let mut f = frame();
        f.width_px = 320;
        assert_eq!(answer(&f).status_code(), KeypointStatus::InvalidFrame);
    }
}

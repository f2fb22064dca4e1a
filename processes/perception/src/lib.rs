//! Perception process: RGB-D frame → keypoint set (`robohitch/perception/keypoints`).
//!
//! The paper's rope state estimation (section IV): segmentation ([`segment`]) → base-frame rope
//! cloud → DBSCAN ([`dbscan`]) → K-means per cluster ([`kmeans`]) → N_k = 20 disordered keypoints
//! → SVD grasp axis per keypoint ([`keypoints`]). Every frame gets exactly one keypoint set with
//! the frame's `seq` and capture time: valid, or invalid with the reason (bad frame, no rope,
//! too few rope points, all noise, over capacity) and no keypoints — never a stale set.
//!
//! With `publish_cloud = true` the base-frame rope cloud (decimated by `pixel_stride`, as the
//! stages see it) of every valid frame goes out as a slice
//! on `robohitch/perception/rope_cloud` (header: frame seq, capture time, point count).
//!
//! Only the newest frame is processed when several are waiting (a stale frame is worth less than
//! a fresh one). Stages recorded: `input_age` (receive − capture), `segment`, `dbscan`, `kmeans`,
//! `svd`, `total` (compute), `output_age` (publish − capture).

pub mod dbscan;
pub mod keypoints;
pub mod kmeans;
pub mod segment;

use hitch_bus::shutdown_requested;
use hitch_runtime::Context;
use keypoints::{grasp_yaw, ClusterParams, KeypointError, Keypoints, RopeClusterer};
use rt_config::clock::monotonic_ns;
use rt_config::PerceptionConfig;
use segment::{RayTable, SegmentParams};
use shared_types::{
    services, HealthState, KeypointSetV2, KeypointStatus, RgbdFrameV2, RopeCloudHeaderV2, RopePointV2, IMAGE_HEIGHT_PX,
    IMAGE_WIDTH_PX,
};
use std::time::Duration;

/// Input checks every estimator relies on. Returns the status and a reason for a bad frame.
pub fn check_frame(f: &RgbdFrameV2) -> Result<(), (KeypointStatus, &'static str)> {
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

/// Per-stage compute times of one frame, ns.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FrameTimes {
    pub segment_ns: u64,
    pub dbscan_ns: u64,
    pub kmeans_ns: u64,
    pub svd_ns: u64,
    pub total_ns: u64,
}

/// Frame → keypoint set, with every buffer allocated up front.
pub struct RopeEstimator {
    seg: SegmentParams,
    params: ClusterParams,
    rays: RayTable,
    cloud: Vec<[f32; 3]>,
    clusterer: RopeClusterer,
    kps: Keypoints,
}

impl RopeEstimator {
    pub fn new(cfg: &PerceptionConfig) -> RopeEstimator {
        RopeEstimator {
            seg: SegmentParams::from_config(cfg),
            params: ClusterParams::from_config(cfg).decimated(cfg.pixel_stride),
            rays: RayTable::new(),
            cloud: Vec::with_capacity(cfg.max_points),
            clusterer: RopeClusterer::new(cfg.max_points),
            kps: Keypoints::default(),
        }
    }

    /// The base-frame rope cloud of the last frame.
    pub fn cloud(&self) -> &[[f32; 3]] {
        &self.cloud
    }

    pub fn keypoints(&self) -> &Keypoints {
        &self.kps
    }

    /// Fills `out` (a zeroed sample) for `f`. Allocation-free after the first frame of a camera.
    pub fn estimate(&mut self, f: &RgbdFrameV2, out: &mut KeypointSetV2) -> FrameTimes {
        let t0 = monotonic_ns();
        out.header.t_capture_ns = f.header.t_capture_ns;
        out.frame_seq = f.header.seq;
        out.intrinsics = f.intrinsics;
        out.base_from_camera = f.base_from_camera;
        out.count = 0;
        let mut times = FrameTimes::default();
        let fail = |out: &mut KeypointSetV2, status: KeypointStatus, why: &str| {
            out.status = status as u32;
            out.count = 0;
            out.detail.set(why);
        };
        if let Err((status, why)) = check_frame(f) {
            fail(out, status, why);
            times.total_ns = monotonic_ns() - t0;
            return times;
        }
        self.rays.ensure(&f.intrinsics);
        let seg = segment::segment(f, &self.rays, &self.seg, &mut self.cloud);
        let t1 = monotonic_ns();
        times.segment_ns = t1 - t0;
        out.rope_point_count = seg.points;
        if seg.over_capacity {
            fail(out, KeypointStatus::OverCapacity, "more rope points than perception.max_points");
            times.total_ns = t1 - t0;
            return times;
        }
        let result = self.clusterer.run(&self.cloud, &self.params, &mut self.kps);
        let st = self.clusterer.times();
        times.dbscan_ns = st.dbscan_ns;
        times.kmeans_ns = st.kmeans_ns;
        times.svd_ns = st.svd_ns;
        match result {
            Ok(summary) => {
                out.cluster_count = summary.kept_clusters as u32;
                let k = self.kps.count;
                for i in 0..k {
                    let p = self.kps.position[i];
                    out.positions_base_m[i] = [p[0] as f32, p[1] as f32, p[2] as f32];
                    let a = self.kps.axis[i];
                    out.grasp_axis_base[i] = [a[0] as f32, a[1] as f32, a[2] as f32];
                    out.axis_singular_ratio[i] = self.kps.singular_ratio(i) as f32;
                    out.grasp_yaw_rad[i] = grasp_yaw(&a) as f32;
                    let pc = segment::to_camera(&f.base_from_camera, p);
                    let uv = segment::project(&f.intrinsics, pc).unwrap_or([-1.0, -1.0]);
                    out.pixel_uv[i] = [uv[0] as f32, uv[1] as f32];
                }
                out.count = k as u32;
                out.status = KeypointStatus::Valid as u32;
                out.detail.set("");
            }
            Err(e) => {
                let (status, why) = match e {
                    KeypointError::Empty => (KeypointStatus::NoRopePoints, "no rope pixels in the frame"),
                    KeypointError::TooFewPoints(..) => (KeypointStatus::TooFewRopePoints, "fewer rope points than keypoints"),
                    KeypointError::AllNoise => (KeypointStatus::AllNoise, "rope points are all noise or tiny clusters"),
                    KeypointError::Dbscan(dbscan::DbscanError::OverCapacity { .. }) => {
                        (KeypointStatus::OverCapacity, "more rope points than capacity")
                    }
                    KeypointError::Dbscan(dbscan::DbscanError::NonFinite { .. }) => {
                        (KeypointStatus::NonFinite, "non-finite rope points")
                    }
                    _ => (KeypointStatus::InvalidFrame, "clustering failed (grid too fine for the extent)"),
                };
                fail(out, status, why);
            }
        }
        times.total_ns = monotonic_ns() - t0;
        times
    }
}

pub fn run(ctx: &mut Context) -> anyhow::Result<()> {
    let frames = ctx.bus.subscriber::<RgbdFrameV2>(services::CAMERA_RGBD)?;
    let mut publisher = ctx.bus.publisher::<KeypointSetV2>(services::KEYPOINTS)?;
    let mut heartbeat = ctx.heartbeat()?;
    let mut flush = ctx.flush_schedule();
    let st_in = ctx.hist.stage("input_age")?;
    let st_seg = ctx.hist.stage("segment")?;
    let st_db = ctx.hist.stage("dbscan")?;
    let st_km = ctx.hist.stage("kmeans")?;
    let st_svd = ctx.hist.stage("svd")?;
    let st_total = ctx.hist.stage("total")?;
    let st_out = ctx.hist.stage("output_age")?;
    let budget_ns = (ctx.config.perception.budget_ms * 1e6) as u64;
    let mut deadline = hitch_telemetry::Deadline::new(&mut ctx.hist, "total", budget_ns)?;
    let mut estimator = RopeEstimator::new(&ctx.config.perception);
    // The segmented base-frame cloud of every valid frame, when asked for (tools, recording).
    let mut cloud_pub = match ctx.config.perception.publish_cloud {
        true => Some(ctx.bus.slice_publisher::<RopePointV2, RopeCloudHeaderV2>(
            services::ROPE_CLOUD,
            ctx.config.perception.max_points,
        )?),
        false => None,
    };
    heartbeat.set(HealthState::Ok, "waiting for frames");
    let wait = Duration::from_millis(ctx.config.run.heartbeat_period_ms);

    while !shutdown_requested() {
        frames.wait(wait)?;
        if let Some(frame) = frames.receive_latest()? {
            let t_in = monotonic_ns();
            ctx.hist.record(st_in, t_in.saturating_sub(frame.header.t_capture_ns));
            heartbeat.inputs_received += 1;
            heartbeat.last_input_seq = frame.header.seq;
            let mut times = FrameTimes::default();
            let mut status = KeypointStatus::Unset;
            match publisher.publish(|out| {
                times = estimator.estimate(&frame, out);
                status = out.status_code();
            }) {
                Ok(_) => {
                    let t_out = monotonic_ns();
                    if status == KeypointStatus::Valid {
                        ctx.hist.record(st_seg, times.segment_ns);
                        ctx.hist.record(st_db, times.dbscan_ns);
                        ctx.hist.record(st_km, times.kmeans_ns);
                        ctx.hist.record(st_svd, times.svd_ns);
                        heartbeat.set(HealthState::Ok, "keypoints valid");
                    } else {
                        heartbeat.set(HealthState::Degraded, status.describe());
                    }
                    ctx.hist.record(st_total, times.total_ns);
                    if deadline.check(&mut ctx.hist, times.total_ns) {
                        heartbeat.deadline_misses = deadline.misses;
                    }
                    ctx.hist.record(st_out, t_out.saturating_sub(frame.header.t_capture_ns));
                    heartbeat.outputs_published += 1;
                    if let (Some(cp), KeypointStatus::Valid) = (cloud_pub.as_mut(), status) {
                        let cloud = estimator.cloud();
                        let sent = cp.publish(RopePointV2::from_xyz_slice(cloud), |h| {
                            h.header.t_capture_ns = frame.header.t_capture_ns;
                            h.frame_seq = frame.header.seq;
                            h.point_count = cloud.len() as u32;
                            h.frame_id = 1;
                        });
                        if sent.is_err() {
                            heartbeat.errors += 1;
                        }
                    }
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

    fn frame() -> Box<RgbdFrameV2> {
        // SAFETY: all-zero is a valid RgbdFrameV2 (plain data).
        let mut f: Box<RgbdFrameV2> = unsafe { Box::new_zeroed().assume_init() };
        f.header.seq = 7;
        f.header.t_capture_ns = 123;
        f.width_px = 640;
        f.height_px = 480;
        f.depth_unit_m = 0.00025;
        f.intrinsics = CameraIntrinsics { fx_px: 600.0, fy_px: 600.0, cx_px: 320.0, cy_px: 240.0, ..Default::default() };
        f.flags = RgbdFrameV2::FLAG_POSE_VALID;
        f.base_from_camera = Pose::IDENTITY;
        f
    }

    /// A synthetic rope-on-table frame (the recording generator's renderer).
    fn rope_frame(seed: u64) -> Box<RgbdFrameV2> {
        let mut f = frame();
        let mut rgb = vec![0u8; shared_types::IMAGE_PIXELS * 3];
        let mut depth = vec![0u16; shared_types::IMAGE_PIXELS];
        synthetic_render(seed, &mut rgb, &mut depth, &mut f);
        f
    }

    fn synthetic_render(seed: u64, rgb: &mut [u8], depth: &mut [u16], f: &mut RgbdFrameV2) {
        // Local copy of the capture crate's synthetic scene: camera 0.6 m above a table, looking
        // down, a 10 mm blue rope in a smooth curve.
        let k = f.intrinsics;
        f.base_from_camera =
            Pose { rotation: [[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]], translation_m: [0.55, 0.0, 0.6] };
        let h = 0.6f64;
        let table = (h / 0.00025) as u16;
        for i in 0..shared_types::IMAGE_PIXELS {
            rgb[3 * i..3 * i + 3].copy_from_slice(&[180, 145, 100]);
            depth[i] = table;
        }
        let a = 0.1 + 0.01 * (seed % 5) as f64;
        for s in 0..2000 {
            let t = s as f64 / 2000.0;
            let (x, y) = (0.55 + a * (t * 7.0).sin(), -0.18 + 0.36 * t);
            // camera coords of the base point (x, y, 0.005): x_c = −(y − 0), y_c = −(x − 0.55)
            let (xc, yc, zc) = (-(y), -(x - 0.55), h - 0.008);
            let u = (k.fx_px as f64 * xc / zc + k.cx_px as f64).round() as i64;
            let v = (k.fy_px as f64 * yc / zc + k.cy_px as f64).round() as i64;
            for dv in -4..=4i64 {
                for du in -4..=4i64 {
                    if du * du + dv * dv > 16 {
                        continue;
                    }
                    let (uu, vv) = (u + du, v + dv);
                    if uu < 0 || vv < 0 || uu >= 640 || vv >= 480 {
                        continue;
                    }
                    let i = vv as usize * 640 + uu as usize;
                    rgb[3 * i..3 * i + 3].copy_from_slice(&[40, 90, 210]);
                    depth[i] = (zc / 0.00025) as u16;
                }
            }
        }
        f.rgb.copy_from_slice(rgb);
        f.depth.copy_from_slice(depth);
    }

    fn estimate(f: &RgbdFrameV2, cfg: &PerceptionConfig) -> KeypointSetV2 {
        let mut e = RopeEstimator::new(cfg);
        // SAFETY: all-zero is a valid KeypointSetV2.
        let mut out: KeypointSetV2 = unsafe { core::mem::zeroed() };
        e.estimate(f, &mut out);
        out
    }

    #[test]
    fn rope_frame_gives_20_keypoints_on_the_rope_with_axes() {
        for stride in [1, 2] {
            rope_frame_at(stride);
        }
    }

    fn rope_frame_at(stride: usize) {
        let f = rope_frame(1);
        let out = estimate(&f, &PerceptionConfig { pixel_stride: stride, ..PerceptionConfig::default() });
        assert_eq!(out.status_code(), KeypointStatus::Valid, "stride {stride}: {}", out.detail);
        assert_eq!(out.count, 20);
        assert_eq!(out.frame_seq, 7);
        assert_eq!(out.header.t_capture_ns, 123);
        for i in 0..20 {
            let p = out.positions_base_m[i];
            assert!((p[2] - 0.008).abs() < 0.003, "stride {stride}: keypoint {i} height {}", p[2]);
            assert!(p[0] > 0.4 && p[0] < 0.7 && p[1].abs() < 0.2, "{p:?}");
            let a = out.grasp_axis_base[i];
            assert!(((a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt() - 1.0).abs() < 1e-4);
            assert!(out.grasp_yaw_rad[i].abs() <= core::f32::consts::FRAC_PI_2 + 1e-6);
            let uv = out.pixel_uv[i];
            assert!(uv[0] >= 0.0 && uv[0] < 640.0 && uv[1] >= 0.0 && uv[1] < 480.0, "{uv:?}");
        }
    }

    #[test]
    fn bad_frames_are_answered_invalid_with_a_reason() {
        let cfg = PerceptionConfig::default();
        let mut f = rope_frame(2);
        f.depth_unit_m = f32::NAN;
        assert_eq!(estimate(&f, &cfg).status_code(), KeypointStatus::InvalidFrame);
        let mut f = rope_frame(2);
        f.intrinsics.fx_px = f32::INFINITY;
        let out = estimate(&f, &cfg);
        assert_eq!(out.status_code(), KeypointStatus::InvalidFrame);
        assert!(out.detail.as_str().contains("intrinsics"));
        let mut f = rope_frame(2);
        f.flags = 0;
        assert_eq!(estimate(&f, &cfg).status_code(), KeypointStatus::NoPose);
        let mut f = rope_frame(2);
        f.base_from_camera.translation_m[0] = f64::NAN;
        assert_eq!(estimate(&f, &cfg).status_code(), KeypointStatus::NoPose);
        let mut f = rope_frame(2);
        f.width_px = 320;
        assert_eq!(estimate(&f, &cfg).status_code(), KeypointStatus::InvalidFrame);
        // All depth missing (zero = no return): no rope points.
        let mut f = rope_frame(2);
        f.depth.fill(0);
        let out = estimate(&f, &cfg);
        assert_eq!(out.status_code(), KeypointStatus::NoRopePoints);
        assert_eq!(out.count, 0);
        // Empty scene.
        let f = frame();
        assert_eq!(estimate(&f, &cfg).status_code(), KeypointStatus::NoRopePoints);
        // Only a few rope pixels.
        let mut f = rope_frame(2);
        let keep = 12;
        let mut seen = 0;
        for i in 0..shared_types::IMAGE_PIXELS {
            if f.rgb[3 * i + 2] == 210 {
                seen += 1;
                if seen > keep {
                    f.rgb[3 * i..3 * i + 3].copy_from_slice(&[180, 145, 100]);
                }
            }
        }
        assert_eq!(estimate(&f, &cfg).status_code(), KeypointStatus::TooFewRopePoints);
        // More rope points than capacity.
        let small = PerceptionConfig { max_points: 500, ..cfg.clone() };
        let out = estimate(&rope_frame(2), &small);
        assert_eq!(out.status_code(), KeypointStatus::OverCapacity);
        assert_eq!(out.count, 0);
        // Speckle only: isolated rope-coloured pixels far apart → all noise.
        let mut f = frame();
        f.base_from_camera = rope_frame(2).base_from_camera;
        for i in 0..shared_types::IMAGE_PIXELS {
            f.depth[i] = 2360;
            if i % 4099 == 0 {
                f.rgb[3 * i..3 * i + 3].copy_from_slice(&[40, 90, 210]);
            }
        }
        assert_eq!(estimate(&f, &cfg).status_code(), KeypointStatus::AllNoise);
    }

    fn cloud_at(f: &RgbdFrameV2, stride: usize) -> Vec<[f32; 3]> {
        let cfg = PerceptionConfig { pixel_stride: stride, ..PerceptionConfig::default() };
        let mut rays = RayTable::new();
        rays.ensure(&f.intrinsics);
        let mut cloud = Vec::with_capacity(cfg.max_points);
        segment::segment(f, &rays, &SegmentParams::from_config(&cfg), &mut cloud);
        cloud
    }

    #[test]
    fn a_pixel_stride_keeps_exactly_the_top_left_pixel_of_each_block() {
        let stride = 2usize;
        let f = rope_frame(4);
        // Reference: the full-resolution pass on a frame whose other pixels are table.
        let mut only = rope_frame(4);
        for i in 0..shared_types::IMAGE_PIXELS {
            let (u, v) = (i % IMAGE_WIDTH_PX, i / IMAGE_WIDTH_PX);
            if u % stride != 0 || v % stride != 0 {
                only.rgb[3 * i..3 * i + 3].copy_from_slice(&[180, 145, 100]);
            }
        }
        let want = cloud_at(&only, 1);
        let got = cloud_at(&f, stride);
        let full = cloud_at(&f, 1).len() as f64;
        let expect = full / (stride * stride) as f64;
        assert!((want.len() as f64 - expect).abs() < 0.2 * expect, "stride {stride}: {} of {full}", want.len());
        assert_eq!(got, want, "stride {stride}");
    }

    #[test]
    fn keypoints_of_a_decimated_frame_fit_the_full_resolution_cloud_as_well() {
        // Keypoints are one k-means optimum among several (centres slide along the rope), so
        // they are compared by the inertia of the full-resolution cloud about them.
        let inertia = |cloud: &[[f32; 3]], kp: &KeypointSetV2| keypoints::cover(cloud, &kp.positions_base_m[..kp.count as usize]).0;
        for seed in 1..=4 {
            let f = rope_frame(seed);
            let full = cloud_at(&f, 1);
            let at = |stride| estimate(&f, &PerceptionConfig { pixel_stride: stride, ..PerceptionConfig::default() });
            let (k1, k2) = (at(1), at(2));
            assert_eq!((k1.status_code(), k2.status_code()), (KeypointStatus::Valid, KeypointStatus::Valid));
            assert_eq!(k2.count, 20);
            let quarter = k1.rope_point_count as f64 / 4.0;
            assert!((k2.rope_point_count as f64 - quarter).abs() < 0.2 * quarter, "{} of {}", k2.rope_point_count, k1.rope_point_count);
            let (i1, i2) = (inertia(&full, &k1), inertia(&full, &k2));
            // Measured 0.993–1.008× on seeds 1–4 (k-means' own spread over seeds is ±2 %).
            assert!(i2 <= 1.02 * i1, "seed {seed}: inertia {i2} against {i1} at full resolution");
        }
    }

    #[test]
    fn a_small_cluster_survives_decimation() {
        // A separate 6×6 px piece of rope (36 points at full resolution, 9 at stride 2) far from
        // the rope: all core and above min_cluster_points (30) at full resolution, so it must be
        // kept at stride 2 too, where both thresholds are densities (min_samples 10 / 4 → 3,
        // min_cluster_points 30 / 4 → 8): unscaled, its 9 points would be noise (< 10) and too
        // few for a cluster (< 30).
        let mut f = rope_frame(1);
        let rope_depth = f.depth[(0..shared_types::IMAGE_PIXELS).find(|&i| f.rgb[3 * i + 2] == 210).unwrap()];
        for v in 20..26 {
            for u in 600..606 {
                let i = v * IMAGE_WIDTH_PX + u;
                f.rgb[3 * i..3 * i + 3].copy_from_slice(&[40, 90, 210]);
                f.depth[i] = rope_depth;
            }
        }
        for stride in [1usize, 2] {
            let out = estimate(&f, &PerceptionConfig { pixel_stride: stride, ..PerceptionConfig::default() });
            assert_eq!(out.status_code(), KeypointStatus::Valid, "stride {stride}: {}", out.detail);
            assert_eq!((out.cluster_count, out.count), (2, 20), "stride {stride}");
            let on_piece = out.pixel_uv[..20].iter().filter(|uv| uv[0] > 590.0 && uv[1] < 40.0).count();
            assert!(on_piece >= 1, "stride {stride}: no keypoint on the small piece");
        }
    }

    #[test]
    fn after_a_bad_frame_the_next_good_frame_is_served_fresh() {
        let cfg = PerceptionConfig::default();
        let mut e = RopeEstimator::new(&cfg);
        let mut out: KeypointSetV2 = unsafe { core::mem::zeroed() };
        let mut bad = rope_frame(3);
        bad.depth.fill(0);
        bad.header.seq = 1;
        e.estimate(&bad, &mut out);
        assert_eq!(out.status_code(), KeypointStatus::NoRopePoints);
        let mut good = rope_frame(3);
        good.header.seq = 2;
        let mut out2: KeypointSetV2 = unsafe { core::mem::zeroed() };
        e.estimate(&good, &mut out2);
        assert_eq!((out2.status_code(), out2.frame_seq, out2.count), (KeypointStatus::Valid, 2, 20));
        // And a bad one after a good one never reuses the old keypoints.
        let mut out3: KeypointSetV2 = unsafe { core::mem::zeroed() };
        e.estimate(&bad, &mut out3);
        assert_eq!((out3.status_code(), out3.count), (KeypointStatus::NoRopePoints, 0));
    }
}

//! A small synthetic RGB-D sequence: a 10 mm rope lying in a smooth random curve on a textured
//! table, seen from a wrist camera 0.6 m above, with L515-like intrinsics, depth noise and holes.
//! It stands in for real recordings until the simulated cell records its own; deterministic per
//! seed.

use crate::recording::{Manifest, RecordingError, Writer};
use shared_types::{CameraIntrinsics, FrameMeta, Pose, RgbdFrameV2, IMAGE_HEIGHT_PX, IMAGE_PIXELS, IMAGE_WIDTH_PX};
use std::path::Path;

pub const DEPTH_UNIT_M: f32 = 0.000_25;
pub const CAMERA_HEIGHT_M: f64 = 0.60;
pub const ROPE_RADIUS_M: f64 = 0.005;

/// L515-like 640×480 colour-aligned intrinsics.
pub fn intrinsics() -> CameraIntrinsics {
    CameraIntrinsics {
        fx_px: 600.0,
        fy_px: 600.0,
        cx_px: 319.5,
        cy_px: 239.5,
        distortion: [0.0; 5],
        distortion_model: 0,
    }
}

/// Camera looking straight down from `CAMERA_HEIGHT_M` above base (0.55, 0, 0).
pub fn base_from_camera() -> Pose {
    Pose {
        // Columns: camera x → base −y, camera y → base −x, camera z (optical axis) → base −z.
        rotation: [[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]],
        translation_m: [0.55, 0.0, CAMERA_HEIGHT_M],
    }
}

use rt_config::rng::SplitMix64 as Rng;

/// Rope centreline (base frame, on the table) for frame `k` of a sequence with `seed`.
// The rounded 6.28 and 3.14 are part of the frame's definition: the exact constants would move
// every synthetic frame the benchmarks and tests were measured on.
#[allow(clippy::approx_constant)]
pub fn centreline(seed: u64, k: usize) -> Vec<[f64; 3]> {
    let mut rng = Rng::new(seed);
    let (a1, a2) = (0.10 + 0.05 * rng.uniform(), 0.03 + 0.03 * rng.uniform());
    let (p1, p2) = (rng.uniform() * 6.28, rng.uniform() * 6.28);
    let drift = 0.002 * k as f64; // the rope creeps slowly, so frames differ
    let n = 700; // 1 mm spacing over ~0.7 m in view
    (0..n)
        .map(|i| {
            let s = i as f64 / (n - 1) as f64; // 0..1 along the rope
            let y = -0.20 + 0.40 * s;
            let x = 0.55 + a1 * (2.2 * s * 3.14 + p1 + drift * 5.0).sin() + a2 * (5.0 * s * 3.14 + p2).sin();
            [x, y + drift, ROPE_RADIUS_M]
        })
        .collect()
}

/// Renders frame `k`: RGB8 and depth counts.
pub fn render(seed: u64, k: usize, rgb: &mut [u8], depth: &mut [u16]) {
    let kk = intrinsics();
    let pose = base_from_camera();
    let mut rng = Rng::new(seed.wrapping_mul(31).wrapping_add(k as u64));
    let mut zbuf = vec![f32::INFINITY; IMAGE_PIXELS];
    // Table: plane at base z = 0, i.e. camera depth = camera height for every pixel.
    for v in 0..IMAGE_HEIGHT_PX {
        for u in 0..IMAGE_WIDTH_PX {
            let i = v * IMAGE_WIDTH_PX + u;
            zbuf[i] = CAMERA_HEIGHT_M as f32;
            let grain = (((u as f64) * 0.05).sin() * 12.0 + ((v as f64 * 0.9 + u as f64 * 0.1) * 0.21).sin() * 6.0) as i32;
            rgb[3 * i] = (182 + grain).clamp(0, 255) as u8;
            rgb[3 * i + 1] = (146 + grain).clamp(0, 255) as u8;
            rgb[3 * i + 2] = (104 + grain / 2).clamp(0, 255) as u8;
        }
    }
    // Rope: splat every centreline sample as a shaded disc with the tube's surface depth.
    let inv = |p: [f64; 3]| -> [f64; 3] {
        // camera ← base = Rᵀ (p − t)
        let d = [p[0] - pose.translation_m[0], p[1] - pose.translation_m[1], p[2] - pose.translation_m[2]];
        let r = &pose.rotation;
        [
            r[0][0] * d[0] + r[1][0] * d[1] + r[2][0] * d[2],
            r[0][1] * d[0] + r[1][1] * d[1] + r[2][1] * d[2],
            r[0][2] * d[0] + r[1][2] * d[1] + r[2][2] * d[2],
        ]
    };
    for c in centreline(seed, k) {
        let pc = inv(c);
        if pc[2] <= 0.0 {
            continue;
        }
        let u0 = kk.fx_px as f64 * pc[0] / pc[2] + kk.cx_px as f64;
        let v0 = kk.fy_px as f64 * pc[1] / pc[2] + kk.cy_px as f64;
        let r_px = kk.fx_px as f64 * ROPE_RADIUS_M / pc[2];
        let reach = r_px.ceil() as i64 + 1;
        for dv in -reach..=reach {
            for du in -reach..=reach {
                let (u, v) = (u0.round() as i64 + du, v0.round() as i64 + dv);
                if u < 0 || v < 0 || u >= IMAGE_WIDTH_PX as i64 || v >= IMAGE_HEIGHT_PX as i64 {
                    continue;
                }
                let rho = (((u as f64 - u0).powi(2) + (v as f64 - v0).powi(2)).sqrt()) / r_px;
                if rho >= 1.0 {
                    continue;
                }
                let height = ROPE_RADIUS_M * (1.0 + (1.0 - rho * rho).sqrt());
                let z = (CAMERA_HEIGHT_M - height) as f32;
                let i = v as usize * IMAGE_WIDTH_PX + u as usize;
                if z < zbuf[i] {
                    zbuf[i] = z;
                    let shade = 0.55 + 0.45 * (1.0 - rho * rho).sqrt();
                    rgb[3 * i] = (40.0 * shade) as u8;
                    rgb[3 * i + 1] = (90.0 * shade) as u8;
                    rgb[3 * i + 2] = (215.0 * shade) as u8;
                }
            }
        }
    }
    // Depth noise (σ ≈ 1.5 mm at 0.6 m) and ~0.3% holes, as a time-of-flight camera shows.
    for i in 0..IMAGE_PIXELS {
        if rng.uniform() < 0.003 {
            depth[i] = 0;
            continue;
        }
        let z = zbuf[i] as f64 + 0.0015 * rng.normal();
        depth[i] = (z / DEPTH_UNIT_M as f64).round().clamp(1.0, 65535.0) as u16;
    }
}

/// Writes a synthetic recording of `frames` frames at `rate_hz` into `dir`.
pub fn write_recording(dir: &Path, frames: usize, seed: u64, rate_hz: f64) -> Result<Manifest, RecordingError> {
    let period_ns = (1e9 / rate_hz) as u64;
    let mut w = Writer::create(dir, "synthetic", period_ns)?;
    let mut rgb = vec![0u8; IMAGE_PIXELS * 3];
    let mut depth = vec![0u16; IMAGE_PIXELS];
    for k in 0..frames {
        render(seed, k, &mut rgb, &mut depth);
        let t = 1_000_000_000 + k as u64 * period_ns;
        let meta = FrameMeta {
            t_capture_ns: t,
            t_device_ns: t,
            depth_unit_m: DEPTH_UNIT_M,
            flags: RgbdFrameV2::FLAG_POSE_VALID,
            intrinsics: intrinsics(),
            base_from_camera: base_from_camera(),
        };
        w.add(k as u64 + 1, &meta, &rgb, &depth)?;
    }
    w.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_pose_is_rigid_and_sees_the_rope() {
        assert!(base_from_camera().is_rigid(1e-12));
        let mut rgb = vec![0u8; IMAGE_PIXELS * 3];
        let mut depth = vec![0u16; IMAGE_PIXELS];
        render(3, 0, &mut rgb, &mut depth);
        // Rope pixels are blue and closer than the table.
        let rope: Vec<usize> = (0..IMAGE_PIXELS).filter(|&i| rgb[3 * i + 2] > 150 && rgb[3 * i] < 60).collect();
        assert!(rope.len() > 2000, "{} rope pixels", rope.len());
        let table_counts = (CAMERA_HEIGHT_M / DEPTH_UNIT_M as f64) as i64;
        let closer = rope.iter().filter(|&&i| depth[i] != 0 && (depth[i] as i64) < table_counts - 10).count();
        assert!(closer as f64 > 0.8 * rope.len() as f64);
    }

    #[test]
    fn deterministic_per_seed_and_frames_differ() {
        let mut a = (vec![0u8; IMAGE_PIXELS * 3], vec![0u16; IMAGE_PIXELS]);
        let mut b = a.clone();
        render(5, 2, &mut a.0, &mut a.1);
        render(5, 2, &mut b.0, &mut b.1);
        assert!(a == b);
        render(5, 3, &mut b.0, &mut b.1);
        assert!(a.0 != b.0);
    }

    #[test]
    fn recording_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let m = write_recording(dir.path(), 3, 1, 15.0).unwrap();
        assert_eq!(m.frame_count, 3);
        let (m2, frames) = crate::recording::load(dir.path()).unwrap();
        assert_eq!(m, m2);
        assert_eq!(frames.len(), 3);
        assert_eq!(frames[2].entry.seq, 3);
        let mut rgb = vec![0u8; IMAGE_PIXELS * 3];
        let mut depth = vec![0u16; IMAGE_PIXELS];
        render(1, 1, &mut rgb, &mut depth);
        assert!(frames[1].rgb == rgb && frames[1].depth == depth);
        let meta = frames[0].meta(&m2);
        assert!(meta.base_from_camera.is_rigid(1e-12));
        assert_eq!(meta.flags, RgbdFrameV2::FLAG_POSE_VALID);
    }

    #[test]
    fn broken_recordings_are_clear_errors() {
        let dir = tempfile::tempdir().unwrap();
        write_recording(dir.path(), 2, 1, 15.0).unwrap();
        // Missing frame file.
        std::fs::remove_file(dir.path().join("depth/000001.npy")).unwrap();
        let e = crate::recording::load(dir.path()).unwrap_err().to_string();
        assert!(e.contains("000001.npy"), "{e}");
        // Wrong version.
        let p = dir.path().join("recording.json");
        let t = std::fs::read_to_string(&p).unwrap().replace("\"version\": 1", "\"version\": 9");
        std::fs::write(&p, t).unwrap();
        let e = crate::recording::load(dir.path()).unwrap_err().to_string();
        assert!(e.contains("version 9"), "{e}");
        // Not a recording at all.
        let empty = tempfile::tempdir().unwrap();
        assert!(crate::recording::load(empty.path()).is_err());
    }
}

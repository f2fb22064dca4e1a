//! RGB-D frame → rope point cloud in the robot base frame.
//!
//! A pixel is rope when its colour lies in the configured RGB box, its depth is a valid return in
//! `[depth_min_m, depth_max_m]`, and, back-projected through the intrinsics (Brown–Conrady
//! distortion removed through a per-camera ray table) and moved into the base frame with the
//! camera pose at capture (wrist camera: TCP pose ∘ hand-eye), it lies between `min_height_m` and
//! `max_height_m` above the calibrated table plane z = `table_z_m`. The height test removes the
//! table (and anything rope-coloured on it); the colour test removes the pole, gripper and
//! background.

use shared_types::{CameraIntrinsics, Pose, RgbdFrameV1, IMAGE_HEIGHT_PX, IMAGE_PIXELS, IMAGE_WIDTH_PX};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SegmentParams {
    pub depth_min_m: f32,
    pub depth_max_m: f32,
    pub rope_rgb_min: [u8; 3],
    pub rope_rgb_max: [u8; 3],
    pub table_z_m: f64,
    pub min_height_m: f64,
    pub max_height_m: f64,
}

impl SegmentParams {
    pub fn from_config(c: &rt_config::PerceptionConfig) -> SegmentParams {
        SegmentParams {
            depth_min_m: c.depth_min_m,
            depth_max_m: c.depth_max_m,
            rope_rgb_min: c.rope_rgb_min,
            rope_rgb_max: c.rope_rgb_max,
            table_z_m: c.table_z_m,
            min_height_m: c.min_height_m,
            max_height_m: c.max_height_m,
        }
    }
}

/// The defaults of `[perception]` (one place for them: rt_config).
impl Default for SegmentParams {
    fn default() -> Self {
        SegmentParams::from_config(&rt_config::PerceptionConfig::default())
    }
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SegmentSummary {
    /// Pixels whose colour matched.
    pub colour_pixels: u32,
    /// Of those, without a valid depth return.
    pub no_depth: u32,
    /// Of those, outside the height band above the table.
    pub off_table_band: u32,
    /// Points in the cloud.
    pub points: u32,
    /// True when more rope points than the cloud's capacity were found (cloud incomplete).
    pub over_capacity: bool,
}

/// Per-pixel normalised rays (x/z, y/z) of a camera, distortion removed.
pub struct RayTable {
    rays: Vec<[f32; 2]>,
    for_intrinsics: Option<CameraIntrinsics>,
}

impl Default for RayTable {
    fn default() -> Self {
        Self::new()
    }
}

impl RayTable {
    pub fn new() -> RayTable {
        RayTable { rays: vec![[0.0; 2]; IMAGE_PIXELS], for_intrinsics: None }
    }

    /// Rebuilds the table when the intrinsics changed (once per camera, not per frame).
    pub fn ensure(&mut self, k: &CameraIntrinsics) {
        if self.for_intrinsics == Some(*k) {
            return;
        }
        for v in 0..IMAGE_HEIGHT_PX {
            for u in 0..IMAGE_WIDTH_PX {
                self.rays[v * IMAGE_WIDTH_PX + u] = undistort(k, u as f64, v as f64);
            }
        }
        self.for_intrinsics = Some(*k);
    }

    pub fn ray(&self, i: usize) -> [f32; 2] {
        self.rays[i]
    }
}

fn has_distortion(k: &CameraIntrinsics) -> bool {
    k.distortion_model == 1 && k.distortion.iter().any(|&c| c != 0.0)
}

/// Brown–Conrady forward model on normalised coordinates.
pub fn distort(k: &CameraIntrinsics, x: f64, y: f64) -> (f64, f64) {
    if !has_distortion(k) {
        return (x, y);
    }
    let [k1, k2, p1, p2, k3] = k.distortion.map(|c| c as f64);
    let r2 = x * x + y * y;
    let radial = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2;
    (
        x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
        y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
    )
}

/// Normalised ray of pixel (u, v): inverse of [`distort`] by fixed-point iteration.
pub fn undistort(k: &CameraIntrinsics, u: f64, v: f64) -> [f32; 2] {
    let xd = (u - k.cx_px as f64) / k.fx_px as f64;
    let yd = (v - k.cy_px as f64) / k.fy_px as f64;
    if !has_distortion(k) {
        return [xd as f32, yd as f32];
    }
    let (mut x, mut y) = (xd, yd);
    for _ in 0..20 {
        let (dx, dy) = distort(k, x, y);
        x += xd - dx;
        y += yd - dy;
    }
    [x as f32, y as f32]
}

/// Pixel of a camera-frame point (None behind the camera).
pub fn project(k: &CameraIntrinsics, p_cam: [f64; 3]) -> Option<[f64; 2]> {
    if p_cam[2] <= 1e-6 {
        return None;
    }
    let (x, y) = distort(k, p_cam[0] / p_cam[2], p_cam[1] / p_cam[2]);
    Some([k.fx_px as f64 * x + k.cx_px as f64, k.fy_px as f64 * y + k.cy_px as f64])
}

/// camera ← base for a base ← camera pose.
pub fn to_camera(pose: &Pose, p: [f64; 3]) -> [f64; 3] {
    let d = [p[0] - pose.translation_m[0], p[1] - pose.translation_m[1], p[2] - pose.translation_m[2]];
    let r = &pose.rotation;
    [
        r[0][0] * d[0] + r[1][0] * d[1] + r[2][0] * d[2],
        r[0][1] * d[0] + r[1][1] * d[1] + r[2][1] * d[2],
        r[0][2] * d[0] + r[1][2] * d[1] + r[2][2] * d[2],
    ]
}

/// Segments `frame` into `cloud` (cleared first; never grows past its capacity).
pub fn segment(frame: &RgbdFrameV1, rays: &RayTable, p: &SegmentParams, cloud: &mut Vec<[f32; 3]>) -> SegmentSummary {
    cloud.clear();
    let cap = cloud.capacity();
    let mut s = SegmentSummary::default();
    let unit = frame.depth_unit_m;
    let (dmin, dmax) = (p.depth_min_m, p.depth_max_m);
    let r = frame.base_from_camera.rotation;
    let t = frame.base_from_camera.translation_m;
    let (lo, hi) = (p.rope_rgb_min, p.rope_rgb_max);
    let (zlo, zhi) = (p.table_z_m + p.min_height_m, p.table_z_m + p.max_height_m);
    for i in 0..IMAGE_PIXELS {
        let (cr, cg, cb) = (frame.rgb[3 * i], frame.rgb[3 * i + 1], frame.rgb[3 * i + 2]);
        if cr < lo[0] || cr > hi[0] || cg < lo[1] || cg > hi[1] || cb < lo[2] || cb > hi[2] {
            continue;
        }
        s.colour_pixels += 1;
        let raw = frame.depth[i];
        let d = raw as f32 * unit;
        if raw == 0 || d < dmin || d > dmax {
            s.no_depth += 1;
            continue;
        }
        let ray = rays.ray(i);
        let (xc, yc, zc) = ((ray[0] * d) as f64, (ray[1] * d) as f64, d as f64);
        let zb = r[2][0] * xc + r[2][1] * yc + r[2][2] * zc + t[2];
        if zb < zlo || zb > zhi {
            s.off_table_band += 1;
            continue;
        }
        if cloud.len() == cap {
            s.over_capacity = true;
            break;
        }
        let xb = r[0][0] * xc + r[0][1] * yc + r[0][2] * zc + t[0];
        let yb = r[1][0] * xc + r[1][1] * yc + r[1][2] * zc + t[1];
        cloud.push([xb as f32, yb as f32, zb as f32]);
    }
    s.points = cloud.len() as u32;
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn undistort_inverts_distort() {
        let k = CameraIntrinsics {
            fx_px: 600.0,
            fy_px: 601.0,
            cx_px: 320.0,
            cy_px: 240.0,
            distortion: [0.1, -0.05, 0.001, -0.002, 0.01],
            distortion_model: 1,
        };
        for (u, v) in [(0.0, 0.0), (320.0, 240.0), (639.0, 479.0), (100.0, 400.0)] {
            let [x, y] = undistort(&k, u, v);
            let px = project(&k, [x as f64, y as f64, 1.0]).unwrap();
            assert!((px[0] - u).abs() < 1e-3 && (px[1] - v).abs() < 1e-3, "{u},{v} → {px:?}");
        }
        let plain = CameraIntrinsics { distortion_model: 0, ..k };
        assert_eq!(undistort(&plain, 320.0, 240.0), [0.0, 0.0]);
    }

    #[test]
    fn camera_base_round_trip() {
        let pose = Pose { rotation: [[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]], translation_m: [0.5, 0.1, 0.6] };
        let p = [0.3, -0.2, 0.01];
        let c = to_camera(&pose, p);
        let back = pose.transform_point(c);
        for d in 0..3 {
            assert!((back[d] - p[d]).abs() < 1e-12);
        }
    }
}

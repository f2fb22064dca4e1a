//! RGB-D frame → rope point cloud in the robot base frame.
//!
//! A pixel is rope when its colour lies in the configured RGB box, its depth is a valid return in
//! `[depth_min_m, depth_max_m]`, and, back-projected through the intrinsics (Brown–Conrady
//! distortion removed through a per-camera ray table) and moved into the base frame with the
//! camera pose at capture (wrist camera: TCP pose ∘ hand-eye), it lies between `min_height_m` and
//! `max_height_m` above the calibrated table plane z = `table_z_m`. The height test removes the
//! table (and anything rope-coloured on it); the colour test removes the pole, gripper and
//! background. With `pixel_stride` s > 1 only the top-left pixel of each s × s block is tested
//! (rows the stride skips are never read): the rope is 6–10 px wide at the working distances,
//! far denser than 20 keypoints need, and every later stage costs in proportion to the points.

use shared_types::{CameraIntrinsics, Pose, RgbdFrameV2, IMAGE_HEIGHT_PX, IMAGE_PIXELS, IMAGE_WIDTH_PX};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SegmentParams {
    pub depth_min_m: f32,
    pub depth_max_m: f32,
    pub rope_rgb_min: [u8; 3],
    pub rope_rgb_max: [u8; 3],
    pub table_z_m: f64,
    pub min_height_m: f64,
    pub max_height_m: f64,
    /// Decimation: one pixel of every `pixel_stride`² block (its top-left) is tested, 1 or 2
    /// ([`effective_stride`]).
    pub pixel_stride: usize,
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
            pixel_stride: c.pixel_stride,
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
    /// Pixels (of those the stride samples) whose colour matched.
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

/// The stride segmentation uses for a configured one: 1 or 2, anything else (which validation
/// refuses) read as 1. The cluster sizes are scaled with the same value
/// ([`crate::keypoints::ClusterParams::decimated`]). Not 4: a quarter of `min_samples` = 10 is 1,
/// which would make every point core and let two speckles form a cluster.
pub fn effective_stride(pixel_stride: usize) -> usize {
    if pixel_stride == 2 {
        2
    } else {
        1
    }
}

/// Segments `frame` into `cloud` (cleared first; never grows past its capacity).
pub fn segment(frame: &RgbdFrameV2, rays: &RayTable, p: &SegmentParams, cloud: &mut Vec<[f32; 3]>) -> SegmentSummary {
    cloud.clear();
    let cap = cloud.capacity();
    let mut s = SegmentSummary::default();
    let unit = frame.depth_unit_m;
    let (dmin, dmax) = (p.depth_min_m, p.depth_max_m);
    let r = frame.base_from_camera.rotation;
    let t = frame.base_from_camera.translation_m;
    let (lo, hi) = (p.rope_rgb_min, p.rope_rgb_max);
    let (zlo, zhi) = (p.table_z_m + p.min_height_m, p.table_z_m + p.max_height_m);
    let thresholds = ColourRange::new(lo, hi);
    const _: () = assert!(IMAGE_WIDTH_PX % 16 == 0);
    const BLOCKS_PER_ROW: usize = IMAGE_WIDTH_PX / 16;
    // Rows the stride skips are never read; in a sampled row, the pixels whose column is a
    // multiple of the stride (a block starts at a multiple of 16, so the mask is the same for
    // every block).
    let stride = effective_stride(p.pixel_stride);
    let keep = (0..16).filter(|j| j % stride == 0).fold(0u64, |m, j| m | 1 << (3 * j));
    'blocks: for b in (0..IMAGE_HEIGHT_PX).step_by(stride).flat_map(|v| v * BLOCKS_PER_ROW..(v + 1) * BLOCKS_PER_ROW) {
        // Colour test for 16 pixels at once (most pixels are not rope); then only the rope
        // coloured ones, in order.
        let block: &[u8; 48] = frame.rgb[48 * b..48 * b + 48].try_into().unwrap_or(&[0; 48]);
        let mut m = thresholds.mask16(block) & keep;
        while m != 0 {
            let i = 16 * b + m.trailing_zeros() as usize / 3;
            m &= m - 1;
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
                break 'blocks;
            }
            let xb = r[0][0] * xc + r[0][1] * yc + r[0][2] * zc + t[0];
            let yb = r[1][0] * xc + r[1][1] * yc + r[1][2] * zc + t[1];
            cloud.push([xb as f32, yb as f32, zb as f32]);
        }
    }
    s.points = cloud.len() as u32;
    s
}

/// The configured RGB box, laid out for 16 interleaved RGB pixels (48 bytes: byte o is channel
/// o mod 3).
struct ColourRange {
    lo: [[u8; 16]; 3],
    hi: [[u8; 16]; 3],
}

/// Bits 0, 3, 6, …, 45: the first byte of each of 16 pixels in a 48-bit byte mask.
const PIXEL_BITS: u64 = {
    let mut m = 0u64;
    let mut j = 0;
    while j < 16 {
        m |= 1 << (3 * j);
        j += 1;
    }
    m
};

impl ColourRange {
    fn new(lo: [u8; 3], hi: [u8; 3]) -> ColourRange {
        let mut r = ColourRange { lo: [[0; 16]; 3], hi: [[0; 16]; 3] };
        for v in 0..3 {
            for i in 0..16 {
                r.lo[v][i] = lo[(16 * v + i) % 3];
                r.hi[v][i] = hi[(16 * v + i) % 3];
            }
        }
        r
    }

    /// Bit 3j set when pixel j of the block is inside the box (all three channels).
    #[inline]
    fn mask16(&self, rgb: &[u8; 48]) -> u64 {
        let bytes = self.byte_mask(rgb);
        bytes & (bytes >> 1) & (bytes >> 2) & PIXEL_BITS
    }

    /// Bit o set when byte o is inside its channel's range (SSE2: saturating differences).
    #[cfg(target_arch = "x86_64")]
    #[inline]
    fn byte_mask(&self, rgb: &[u8; 48]) -> u64 {
        use core::arch::x86_64::*;
        let mut out = 0u64;
        for v in 0..3 {
            // SAFETY: SSE2 is part of x86_64; every load reads 16 bytes inside its array.
            let bits = unsafe {
                let x = _mm_loadu_si128(rgb.as_ptr().add(16 * v) as *const __m128i);
                let lo = _mm_loadu_si128(self.lo[v].as_ptr() as *const __m128i);
                let hi = _mm_loadu_si128(self.hi[v].as_ptr() as *const __m128i);
                let outside = _mm_or_si128(_mm_subs_epu8(x, hi), _mm_subs_epu8(lo, x));
                _mm_movemask_epi8(_mm_cmpeq_epi8(outside, _mm_setzero_si128())) as u32 as u64
            };
            out |= bits << (16 * v);
        }
        out
    }

    #[cfg(not(target_arch = "x86_64"))]
    #[inline]
    fn byte_mask(&self, rgb: &[u8; 48]) -> u64 {
        self.byte_mask_scalar(rgb)
    }

    #[cfg_attr(target_arch = "x86_64", allow(dead_code))]
    fn byte_mask_scalar(&self, rgb: &[u8; 48]) -> u64 {
        let mut out = 0u64;
        for (o, &x) in rgb.iter().enumerate() {
            let (v, i) = (o / 16, o % 16);
            out |= ((x >= self.lo[v][i] && x <= self.hi[v][i]) as u64) << o;
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn block_colour_mask_matches_the_per_pixel_test() {
        let (lo, hi) = ([10u8, 0, 200], [60u8, 255, 255]);
        let c = ColourRange::new(lo, hi);
        let mut s = 12345u64;
        for round in 0..2000 {
            let mut rgb = [0u8; 48];
            for x in rgb.iter_mut() {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                // Values at and around the bounds, and anywhere.
                let pick = [9u8, 10, 11, 59, 60, 61, 199, 200, 201, 0, 255, (s >> 56) as u8];
                *x = pick[(s >> 33) as usize % pick.len()];
            }
            let mut want = 0u64;
            for j in 0..16 {
                let px = &rgb[3 * j..3 * j + 3];
                if (0..3).all(|k| px[k] >= lo[k] && px[k] <= hi[k]) {
                    want |= 1 << (3 * j);
                }
            }
            assert_eq!(c.mask16(&rgb), want, "round {round}");
            assert_eq!(c.byte_mask(&rgb), c.byte_mask_scalar(&rgb), "round {round}");
        }
    }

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

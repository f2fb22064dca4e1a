//! The policy's action space (i, θ, p) and the one mapping between it and the arm's action.
//!
//! - pick: one of the observation's keypoints, grasped `pick_depth_m` below it (a keypoint lies
//!   on the rope's visible upper surface; the jaws close on its axis) with perception's SVD grasp
//!   yaw;
//! - rotation: bin `b` of N_r over [−90°, 90°], executed as its centre −90° + b·180°/(N_r − 1)
//!   (the end bins are centred on ±90°, where the expert's clamped rotations lie);
//! - place: cell (row i, column j) of a grid of W × H cells of s pixels whose top-left corner is
//!   pixel (u0, v0) — it reaches beyond the image, where some expert places lie — executed at the
//!   point where the camera ray through the cell centre (u0 + (j + ½)·s, v0 + (i + ½)·s) meets
//!   the plane `place_height_m` above the table (where the expert puts rope down; never the depth
//!   at the pixel, which may be a strand or the pole).
//!
//! The inference process decodes model outputs with it, and the demonstration recorder and the
//! live expert quantize the expert's actions with it, so the expert executes exactly what the
//! policy could output.

use hitch_perception::segment::{project, to_camera, undistort};
use rt_config::PolicyConfig;
use shared_types::{CameraIntrinsics, Pose};
use std::f64::consts::{FRAC_PI_2, PI};
use thiserror::Error;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActionSpace {
    pub rotation_bins: u32,
    pub cell_px: f64,
    pub origin_px: [f64; 2],
    /// W (columns), H (rows).
    pub cells: [u32; 2],
    pub place_height_m: f64,
    pub pick_depth_m: f64,
}

/// A place cell: row i (down), column j (right).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Cell {
    pub row: u32,
    pub col: u32,
}

/// Where an observation was taken: the camera and the table, for the place ray.
#[derive(Debug, Clone, Copy)]
pub struct Camera<'a> {
    pub intrinsics: &'a CameraIntrinsics,
    pub base_from_camera: &'a Pose,
    pub table_z_m: f64,
}

/// An action in the policy's space, with what the arm executes for it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PolicyAction {
    pub pick_index: u32,
    /// Where the jaws close: `pick_depth_m` below the keypoint, base frame, m.
    pub pick_m: [f64; 3],
    /// Perception's grasp yaw at that keypoint, rad.
    pub grasp_yaw_rad: f64,
    pub rotation_bin: u32,
    pub theta_rad: f64,
    pub place_cell: Cell,
    /// The cell centre's pixel.
    pub place_uv: [f64; 2],
    /// The place point on the table, base frame, m.
    pub place_m: [f64; 3],
}

#[derive(Debug, Clone, PartialEq, Error)]
pub enum ActionSpaceError {
    #[error("no keypoints to pick from")]
    NoKeypoints,
    #[error("keypoint {0} is not finite")]
    BadKeypoint(usize),
    #[error("pick index {index} is not one of the {count} keypoints")]
    PickOutOfRange { index: u32, count: usize },
    #[error("rotation bin {bin} is not one of the {bins} bins")]
    BinOutOfRange { bin: u32, bins: u32 },
    #[error("place cell ({row}, {col}) is outside the {w}×{h} grid")]
    CellOutOfRange { row: u32, col: u32, w: u32, h: u32 },
    #[error("place pixel ({u:.1}, {v:.1}) is outside the place grid")]
    PlaceOutsideGrid { u: f64, v: f64 },
    #[error("place point is behind the camera or off the image plane")]
    PlaceNotVisible,
    #[error("the camera ray through pixel ({u:.1}, {v:.1}) does not meet the place plane")]
    PlaceRayMissesTable { u: f64, v: f64 },
}

impl ActionSpace {
    pub fn from_config(c: &PolicyConfig) -> ActionSpace {
        ActionSpace {
            rotation_bins: c.rotation_bins,
            cell_px: c.place_cell_px,
            origin_px: c.place_origin_px,
            cells: c.place_cells,
            place_height_m: c.place_height_m,
            pick_depth_m: c.pick_depth_m,
        }
    }

    /// The rotation bin's centre, rad (what the arm executes for it).
    pub fn theta_of_bin(&self, b: u32) -> f64 {
        let n = self.rotation_bins.max(2);
        -FRAC_PI_2 + b.min(n - 1) as f64 * PI / (n - 1) as f64
    }

    /// The bin whose centre is nearest θ (clamped to [−90°, 90°]).
    pub fn bin_of_theta(&self, theta_rad: f64) -> u32 {
        let n = self.rotation_bins.max(2);
        let t = if theta_rad.is_finite() { theta_rad.clamp(-FRAC_PI_2, FRAC_PI_2) } else { 0.0 };
        (((t + FRAC_PI_2) / PI * (n - 1) as f64).round() as u32).min(n - 1)
    }

    /// The cell containing pixel (u, v); None outside the grid.
    pub fn cell_of_pixel(&self, uv: [f64; 2]) -> Option<Cell> {
        let j = ((uv[0] - self.origin_px[0]) / self.cell_px).floor();
        let i = ((uv[1] - self.origin_px[1]) / self.cell_px).floor();
        let inside = |x: f64, n: u32| x.is_finite() && x >= 0.0 && x < n as f64;
        (inside(j, self.cells[0]) && inside(i, self.cells[1])).then_some(Cell { row: i as u32, col: j as u32 })
    }

    /// The cell centre's pixel.
    pub fn pixel_of_cell(&self, c: Cell) -> [f64; 2] {
        [self.origin_px[0] + (c.col as f64 + 0.5) * self.cell_px, self.origin_px[1] + (c.row as f64 + 0.5) * self.cell_px]
    }

    /// Row-major index of a cell in the place heatmap (H × W).
    pub fn cell_index(&self, c: Cell) -> usize {
        c.row as usize * self.cells[0] as usize + c.col as usize
    }

    pub fn cell_of_index(&self, k: usize) -> Cell {
        let w = self.cells[0] as usize;
        Cell { row: (k / w) as u32, col: (k % w) as u32 }
    }

    pub fn cell_count(&self) -> usize {
        self.cells[0] as usize * self.cells[1] as usize
    }

    /// Where the camera ray through pixel (u, v) meets the place plane, base frame.
    pub fn table_point(&self, cam: &Camera, uv: [f64; 2]) -> Result<[f64; 3], ActionSpaceError> {
        let r = undistort(cam.intrinsics, uv[0], uv[1]);
        let d_cam = [r[0] as f64, r[1] as f64, 1.0];
        let m = &cam.base_from_camera.rotation;
        let d = [0, 1, 2].map(|k| m[k][0] * d_cam[0] + m[k][1] * d_cam[1] + m[k][2] * d_cam[2]);
        let o = cam.base_from_camera.translation_m;
        let z = cam.table_z_m + self.place_height_m;
        let t = (z - o[2]) / d[2];
        if !(t.is_finite() && t > 0.0) {
            return Err(ActionSpaceError::PlaceRayMissesTable { u: uv[0], v: uv[1] });
        }
        Ok([o[0] + t * d[0], o[1] + t * d[1], z])
    }

    /// The arm's action for (pick index, rotation bin, place cell) in an observation with these
    /// keypoints (positions, grasp yaws).
    pub fn action(&self, cam: &Camera, keypoints_m: &[[f32; 3]], grasp_yaw_rad: &[f32], pick_index: u32, rotation_bin: u32, cell: Cell) -> Result<PolicyAction, ActionSpaceError> {
        let n = keypoints_m.len().min(grasp_yaw_rad.len());
        if n == 0 {
            return Err(ActionSpaceError::NoKeypoints);
        }
        let i = pick_index as usize;
        if i >= n {
            return Err(ActionSpaceError::PickOutOfRange { index: pick_index, count: n });
        }
        if rotation_bin >= self.rotation_bins {
            return Err(ActionSpaceError::BinOutOfRange { bin: rotation_bin, bins: self.rotation_bins });
        }
        if cell.col >= self.cells[0] || cell.row >= self.cells[1] {
            return Err(ActionSpaceError::CellOutOfRange { row: cell.row, col: cell.col, w: self.cells[0], h: self.cells[1] });
        }
        let k = keypoints_m[i];
        let yaw = grasp_yaw_rad[i];
        if !(k.iter().all(|v| v.is_finite()) && yaw.is_finite()) {
            return Err(ActionSpaceError::BadKeypoint(i));
        }
        let uv = self.pixel_of_cell(cell);
        Ok(PolicyAction {
            pick_index,
            pick_m: [k[0] as f64, k[1] as f64, k[2] as f64 - self.pick_depth_m],
            grasp_yaw_rad: yaw as f64,
            rotation_bin,
            theta_rad: self.theta_of_bin(rotation_bin),
            place_cell: cell,
            place_uv: uv,
            place_m: self.table_point(cam, uv)?,
        })
    }

    /// The expert's continuous action (pick point, θ, place point) as the policy would output
    /// it: the keypoint nearest the pick point, the nearest rotation bin, the cell of the place
    /// point's pixel.
    pub fn quantize(&self, cam: &Camera, keypoints_m: &[[f32; 3]], grasp_yaw_rad: &[f32], pick_m: [f64; 3], theta_rad: f64, place_m: [f64; 3]) -> Result<PolicyAction, ActionSpaceError> {
        let (i, _) = nearest(keypoints_m, pick_m).ok_or(ActionSpaceError::NoKeypoints)?;
        let uv = project(cam.intrinsics, to_camera(cam.base_from_camera, place_m)).ok_or(ActionSpaceError::PlaceNotVisible)?;
        let cell = self.cell_of_pixel(uv).ok_or(ActionSpaceError::PlaceOutsideGrid { u: uv[0], v: uv[1] })?;
        self.action(cam, keypoints_m, grasp_yaw_rad, i as u32, self.bin_of_theta(theta_rad), cell)
    }
}

/// The keypoint nearest `p` and its distance (non-finite keypoints never win).
pub fn nearest(keypoints_m: &[[f32; 3]], p: [f64; 3]) -> Option<(usize, f64)> {
    keypoints_m
        .iter()
        .enumerate()
        .map(|(i, k)| (i, ((k[0] as f64 - p[0]).powi(2) + (k[1] as f64 - p[1]).powi(2) + (k[2] as f64 - p[2]).powi(2)).sqrt()))
        .filter(|(_, d)| d.is_finite())
        .min_by(|a, b| a.1.total_cmp(&b.1))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn space() -> ActionSpace {
        ActionSpace::from_config(&PolicyConfig::default())
    }

    fn camera_pose() -> (CameraIntrinsics, Pose) {
        let k = CameraIntrinsics { fx_px: 605.0, fy_px: 605.0, cx_px: 319.5, cy_px: 239.5, distortion: [0.0; 5], distortion_model: 0 };
        // 0.6 m above (0.7, 0.2, 0) looking straight down: camera x = base x, camera y = −base y.
        let pose = Pose { rotation: [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]], translation_m: [0.7, 0.2, 0.6] };
        (k, pose)
    }

    #[test]
    fn rotation_bins_are_centred_on_both_ends_and_round_trip() {
        for n in [3u32, 9, 13, 19] {
            let s = ActionSpace { rotation_bins: n, ..space() };
            assert!((s.theta_of_bin(0) + FRAC_PI_2).abs() < 1e-12);
            assert!((s.theta_of_bin(n - 1) - FRAC_PI_2).abs() < 1e-12);
            assert_eq!(s.bin_of_theta(-FRAC_PI_2), 0);
            assert_eq!(s.bin_of_theta(FRAC_PI_2), n - 1);
            for b in 0..n {
                assert_eq!(s.bin_of_theta(s.theta_of_bin(b)), b);
            }
            // Any θ is within half a bin of its bin's centre.
            let half = PI / (n - 1) as f64 / 2.0;
            for k in 0..=1000 {
                let t = -FRAC_PI_2 + PI * k as f64 / 1000.0;
                assert!((s.theta_of_bin(s.bin_of_theta(t)) - t).abs() <= half + 1e-12);
            }
        }
        assert_eq!(space().bin_of_theta(7.0), 12, "clamped");
        assert_eq!(space().bin_of_theta(f64::NAN), 6, "NaN → the middle bin, never a panic");
    }

    #[test]
    fn cells_cover_the_grid_and_pixels_map_back() {
        let s = space();
        let c = s.cell_of_pixel([0.0, 0.0]).unwrap();
        assert_eq!(s.pixel_of_cell(c), [2.0, 2.0]);
        assert_eq!(s.cell_of_pixel(s.origin_px), Some(Cell { row: 0, col: 0 }));
        let far = [s.origin_px[0] + s.cells[0] as f64 * s.cell_px, s.origin_px[1]];
        assert_eq!(s.cell_of_pixel(far), None, "one past the last column");
        assert_eq!(s.cell_of_pixel([s.origin_px[0] - 0.01, 0.0]), None);
        assert_eq!(s.cell_of_pixel([f64::NAN, 0.0]), None);
        for k in [0, 1, 319, 320, s.cell_count() - 1] {
            assert_eq!(s.cell_index(s.cell_of_index(k)), k);
            assert_eq!(s.cell_of_pixel(s.pixel_of_cell(s.cell_of_index(k))), Some(s.cell_of_index(k)));
        }
    }

    #[test]
    fn the_place_ray_lands_on_the_place_plane_under_its_pixel() {
        let s = space();
        let (k, pose) = camera_pose();
        let cam = Camera { intrinsics: &k, base_from_camera: &pose, table_z_m: 0.01 };
        let p = s.table_point(&cam, [319.5, 239.5]).unwrap();
        assert!((p[0] - 0.7).abs() < 1e-9 && (p[1] - 0.2).abs() < 1e-9 && (p[2] - 0.015).abs() < 1e-12, "{p:?}");
        // A pixel outside the image still has a ray (the grid reaches beyond the image).
        let uv = [-100.0, 700.0];
        let q = s.table_point(&cam, uv).unwrap();
        let back = project(&k, to_camera(&pose, q)).unwrap();
        // The ray is perception's (f32 normalised coordinates): 1e-7 relative, ~1e-4 px.
        assert!((back[0] - uv[0]).abs() < 1e-3 && (back[1] - uv[1]).abs() < 1e-3, "{back:?}");
        // A camera looking up never meets the table.
        let up = Pose { rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], translation_m: [0.7, 0.2, 0.6] };
        let cam = Camera { intrinsics: &k, base_from_camera: &up, table_z_m: 0.0 };
        assert!(matches!(s.table_point(&cam, [319.5, 239.5]), Err(ActionSpaceError::PlaceRayMissesTable { .. })));
    }

    #[test]
    fn an_expert_action_quantizes_to_what_the_policy_executes() {
        let s = space();
        let (k, pose) = camera_pose();
        let cam = Camera { intrinsics: &k, base_from_camera: &pose, table_z_m: 0.0 };
        let kps = [[0.6f32, 0.2, 0.008], [0.65, 0.25, 0.007], [0.8, 0.1, 0.006]];
        let yaws = [0.1f32, -0.4, 1.2];
        let a = s.quantize(&cam, &kps, &yaws, [0.652, 0.247, 0.005], 0.3, [0.71, 0.18, 0.005]).unwrap();
        assert_eq!(a.pick_index, 1);
        assert_eq!(a.pick_m, [0.65f32 as f64, 0.25f32 as f64, 0.007f32 as f64 - s.pick_depth_m], "grasped under the keypoint");
        assert_eq!(a.grasp_yaw_rad, -0.4f32 as f64, "with perception's yaw");
        assert_eq!(a.rotation_bin, s.bin_of_theta(0.3));
        assert!((a.theta_rad - 0.3).abs() <= PI / 24.0 + 1e-12);
        // The cell centre is within half a cell of the place pixel: a couple of mm on the table.
        let d = ((a.place_m[0] - 0.71).powi(2) + (a.place_m[1] - 0.18).powi(2)).sqrt();
        assert!(d < 0.6 * s.cell_px * 0.595 / 605.0 * 2.0_f64.sqrt() + 1e-9, "{d}");
        assert!((a.place_m[2] - 0.005).abs() < 1e-12);
        // Re-decoding the quantized action gives the same action.
        let b = s.action(&cam, &kps, &yaws, a.pick_index, a.rotation_bin, a.place_cell).unwrap();
        assert_eq!(a, b);
    }

    #[test]
    fn bad_actions_are_errors_never_panics() {
        let s = space();
        let (k, pose) = camera_pose();
        let cam = Camera { intrinsics: &k, base_from_camera: &pose, table_z_m: 0.0 };
        let kps = [[0.6f32, 0.2, 0.008], [f32::NAN, 0.0, 0.0]];
        let yaws = [0.0f32, 0.0];
        let c = Cell { row: 10, col: 10 };
        assert_eq!(s.action(&cam, &[], &[], 0, 0, c), Err(ActionSpaceError::NoKeypoints));
        assert_eq!(s.action(&cam, &kps, &yaws, 2, 0, c), Err(ActionSpaceError::PickOutOfRange { index: 2, count: 2 }));
        assert_eq!(s.action(&cam, &kps, &yaws, 1, 0, c), Err(ActionSpaceError::BadKeypoint(1)));
        assert!(matches!(s.action(&cam, &kps, &yaws, 0, 13, c), Err(ActionSpaceError::BinOutOfRange { .. })));
        assert!(matches!(s.action(&cam, &kps, &yaws, 0, 0, Cell { row: 240, col: 0 }), Err(ActionSpaceError::CellOutOfRange { .. })));
        // A place far outside the grid is refused, not clamped.
        assert!(matches!(s.quantize(&cam, &kps, &yaws, [0.6, 0.2, 0.0], 0.0, [2.5, 0.2, 0.005]), Err(ActionSpaceError::PlaceOutsideGrid { .. })));
        assert_eq!(nearest(&kps, [0.0, 0.0, 0.0]).map(|n| n.0), Some(0), "a NaN keypoint is never nearest");
    }
}

//! `hitch policy`: one recorded observation through the inference process's policy code.

use anyhow::{bail, Context as _};
use hitch_npy::npz::read_member;
use hitch_policy::model::{Decision, Inference, Observation, N_KEYPOINTS};
use hitch_policy::{ActionSpace, Camera};
use rt_config::Config;
use shared_types::{CameraIntrinsics, Pose};
use std::path::Path;

/// A `step_NNN.npz` as the model takes it.
pub struct StepObservation {
    pub rgb: Vec<u8>,
    pub keypoints: Vec<[f32; 3]>,
    pub uv: Vec<[f32; 2]>,
    pub yaw: Vec<f32>,
    pub intrinsics: CameraIntrinsics,
    pub pose: Pose,
}

impl StepObservation {
    pub fn read(path: &Path, cfg: &Config) -> anyhow::Result<StepObservation> {
        let rgb = read_member::<u8>(path, "rgb").with_context(|| format!("{}: rgb", path.display()))?;
        if rgb.shape != [480, 640, 3] {
            bail!("{}: rgb has shape {:?}, expected [480, 640, 3]", path.display(), rgb.shape);
        }
        let kp = read_member::<f32>(path, "keypoints").with_context(|| format!("{}: keypoints", path.display()))?;
        let uv = read_member::<f32>(path, "keypoint_pixels").with_context(|| format!("{}: keypoint_pixels", path.display()))?;
        let yaw = read_member::<f32>(path, "keypoint_grasp_yaw").with_context(|| format!("{}: keypoint_grasp_yaw", path.display()))?;
        let t = read_member::<f64>(path, "base_from_camera").with_context(|| format!("{}: base_from_camera", path.display()))?;
        if kp.shape != [N_KEYPOINTS, 3] || uv.shape != [N_KEYPOINTS, 2] || yaw.shape != [N_KEYPOINTS] || t.shape != [4, 4] {
            bail!("{}: {} keypoints (shapes {:?} {:?} {:?}), base_from_camera {:?}: the policy needs {N_KEYPOINTS} keypoints and a 4×4 pose", path.display(), kp.shape.first().copied().unwrap_or(0), kp.shape, uv.shape, yaw.shape, t.shape);
        }
        let mut pose = Pose::default();
        for r in 0..3 {
            for c in 0..3 {
                pose.rotation[r][c] = t.data[r * 4 + c];
            }
            pose.translation_m[r] = t.data[r * 4 + 3];
        }
        let ep = path.parent().map(|d| d.join("episode.json"));
        let intrinsics = match ep.filter(|p| p.is_file()) {
            Some(p) => {
                let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p)?).with_context(|| format!("{}", p.display()))?;
                let k = &v["image"]["intrinsics"];
                let f = |key: &str| k[key].as_f64().map(|x| x as f32).with_context(|| format!("{}: image.intrinsics.{key}", p.display()));
                CameraIntrinsics { fx_px: f("fx_px")?, fy_px: f("fy_px")?, cx_px: f("cx_px")?, cy_px: f("cy_px")?, distortion: [0.0; 5], distortion_model: 0 }
            }
            None if cfg.sim.enabled => hitch_sim::wrist_camera::intrinsics(),
            None => bail!("{}: no episode.json beside it and no [sim] camera in the config: the camera intrinsics are unknown", path.display()),
        };
        Ok(StepObservation {
            rgb: rgb.data,
            keypoints: kp.data.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
            uv: uv.data.chunks_exact(2).map(|c| [c[0], c[1]]).collect(),
            yaw: yaw.data,
            intrinsics,
            pose,
        })
    }

    pub fn observation(&self, table_z_m: f64) -> Observation<'_> {
        Observation {
            rgb: &self.rgb,
            keypoints_m: &self.keypoints,
            keypoint_uv: &self.uv,
            grasp_yaw_rad: &self.yaw,
            camera: Camera { intrinsics: &self.intrinsics, base_from_camera: &self.pose, table_z_m },
        }
    }
}

/// The JSON line `hitch policy` prints.
pub fn answer(space: &ActionSpace, out: &Inference, d: &Decision) -> serde_json::Value {
    let cell = space.cell_of_index(out.place_index());
    let (place_uv, place_m, theta_deg) = match d {
        Decision::Act { action, .. } => (Some(action.place_uv), Some(action.place_m), action.theta_rad.to_degrees()),
        Decision::Done { .. } => (Some(space.pixel_of_cell(cell)), None, space.theta_of_bin(out.rotation_bin()).to_degrees()),
    };
    serde_json::json!({
        "pick_index": out.pick_index(),
        "rotation_bin": out.rotation_bin(),
        "place_cell": [cell.row, cell.col],
        "pick_probs": out.pick_probs().to_vec(),
        "theta_deg": theta_deg,
        "place_uv": place_uv,
        "place_m": place_m,
        "done_prob": out.done_prob(),
        "done": matches!(d, Decision::Done { .. }),
    })
}

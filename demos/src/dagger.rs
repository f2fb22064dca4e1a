//! DAgger's labelling step (`hitch dagger`): every state a learned policy visited in `hitch eval`
//! is labelled with what the expert would do there — an expert resumed from that state alone
//! ([`Expert::resume`]: the recorded ground-truth centreline and the pole; no seed history, no
//! plan), its action quantized against that observation's keypoints exactly as in the
//! demonstrations. The result is a demonstration directory (docs/demos-format.md, version 2;
//! `relabelled_by` = `expert`) the training reads beside the demonstrations: every labelled state
//! counts, whatever the trial's outcome.

use crate::episode::{ActionLabel, FORMAT, FORMAT_VERSION};
use crate::expert::{Expert, ExpertParams, RopeView};
use hitch_npy::npz::read_member;
use hitch_policy::{ActionSpace, Camera};
use shared_types::{CameraIntrinsics, Pose};
use std::path::Path;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum DaggerError {
    #[error("{path}: {message}")]
    Read { path: String, message: String },
    #[error("writing {path}: {message}")]
    Write { path: String, message: String },
}

#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct RelabelSummary {
    pub episodes: u32,
    pub steps: u32,
    pub labelled_actions: u32,
    pub labelled_done: u32,
    /// States the expert could not act from (no clear chord, a failed phase) or that the policy's
    /// action space cannot express: no label.
    pub skipped: u32,
}

fn read_err(p: &Path, m: impl ToString) -> DaggerError {
    DaggerError::Read { path: p.display().to_string(), message: m.to_string() }
}

fn write_err(p: &Path, m: impl ToString) -> DaggerError {
    DaggerError::Write { path: p.display().to_string(), message: m.to_string() }
}

/// Relabels one trial directory `src` (an episode of `hitch eval`) into `dst`.
pub fn relabel_episode(p: &ExpertParams, space: &ActionSpace, pick_label_max_m: f64, src: &Path, dst: &Path, sum: &mut RelabelSummary) -> Result<(), DaggerError> {
    let ep_path = src.join("episode.json");
    let text = std::fs::read_to_string(&ep_path).map_err(|e| read_err(&ep_path, e))?;
    let mut ep: serde_json::Value = serde_json::from_str(&text).map_err(|e| read_err(&ep_path, e))?;
    let f = |v: &serde_json::Value, what: &str| v.as_f64().ok_or_else(|| read_err(&ep_path, format!("{what} missing")));
    let pole = &ep["scenario"]["pole"];
    let pole_xy = [f(&pole["xy_m"][0], "scenario.pole.xy_m")?, f(&pole["xy_m"][1], "scenario.pole.xy_m")?];
    let pole_r = f(&pole["radius_m"], "scenario.pole.radius_m")?;
    let exit = f(&pole["exit_rad"], "scenario.pole.exit_rad")?;
    let diameter = f(&ep["scenario"]["rope_diameter_m"], "scenario.rope_diameter_m")?;
    let table_z = ep["action_space"]["table_z_m"].as_f64().unwrap_or(0.0);
    let k = &ep["image"]["intrinsics"];
    let intr = CameraIntrinsics { fx_px: f(&k["fx_px"], "fx_px")? as f32, fy_px: f(&k["fy_px"], "fy_px")? as f32, cx_px: f(&k["cx_px"], "cx_px")? as f32, cy_px: f(&k["cy_px"], "cy_px")? as f32, distortion: [0.0; 5], distortion_model: 0 };
    let seed = ep["summary"]["seed"].as_u64().unwrap_or(0);
    std::fs::create_dir_all(dst).map_err(|e| write_err(dst, e))?;
    let steps = ep["steps"].as_array().cloned().unwrap_or_default();
    let mut out_steps = Vec::with_capacity(steps.len());
    for mut s in steps {
        sum.steps += 1;
        let name = s["observation"].as_str().unwrap_or_default().to_string();
        let z = src.join(&name);
        let member = |m: &str| read_member::<f32>(&z, m).map_err(|e| read_err(&z, e));
        let cl = member("centreline")?;
        let kp = member("keypoints")?;
        let yaw = member("keypoint_grasp_yaw")?;
        let t = read_member::<f64>(&z, "base_from_camera").map_err(|e| read_err(&z, e))?;
        let link = dst.join(&name);
        let _ = std::fs::remove_file(&link);
        if std::fs::hard_link(&z, &link).is_err() {
            std::fs::copy(&z, &link).map_err(|e| write_err(&link, e))?;
        }
        let view = RopeView {
            centreline_m: cl.data.chunks_exact(3).map(|c| [c[0] as f64, c[1] as f64, c[2] as f64]).collect(),
            pole_xy_m: pole_xy,
            pole_radius_m: pole_r,
            diameter_m: diameter,
            exit_rad: exit,
        };
        let kps: Vec<[f32; 3]> = kp.data.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
        let mut pose = Pose::default();
        for r in 0..3 {
            for c in 0..3 {
                pose.rotation[r][c] = t.data[r * 4 + c];
            }
            pose.translation_m[r] = t.data[r * 4 + 3];
        }
        s["decision_of_policy"] = s["decision"].take();
        s["action"] = serde_json::Value::Null;
        s["done"] = serde_json::Value::Bool(false);
        let usable = kps.len() == 20 && view.centreline_m.len() >= 3;
        let mut expert = Expert::resume(*p, seed, &view);
        let kps64: Vec<[f64; 3]> = kps.iter().map(|k| [k[0] as f64, k[1] as f64, k[2] as f64]).collect();
        match usable.then(|| expert.next_action_with(&view, Some(&kps64))) {
            Some(Ok(None)) => {
                s["done"] = serde_json::Value::Bool(true);
                sum.labelled_done += 1;
            }
            Some(Ok(Some(a))) => {
                let cam = Camera { intrinsics: &intr, base_from_camera: &pose, table_z_m: table_z };
                let near = hitch_policy::action_space::nearest(&kps, a.pick_m);
                match space.quantize(&cam, &kps, &yaw.data, a.pick_m, a.theta_rad, a.place_m) {
                    Ok(q) => {
                        let label = ActionLabel {
                            phase: a.phase.name(),
                            quantized: true,
                            quantize_error: None,
                            pick_index: Some(q.pick_index),
                            pick_keypoint_distance_m: near.map(|n| n.1),
                            pick_flagged: near.is_none_or(|n| n.1 > pick_label_max_m),
                            pick_m: q.pick_m,
                            expert_pick_m: a.pick_m,
                            pick_arc_m: a.pick_arc_m,
                            grasp_yaw_rad: q.grasp_yaw_rad,
                            theta_rad: q.theta_rad,
                            expert_theta_rad: a.theta_rad,
                            rotation_bin: q.rotation_bin,
                            place_m: q.place_m,
                            expert_place_m: a.place_m,
                            place_pixel_uv: Some(q.place_uv),
                            expert_place_pixel_uv: hitch_perception::segment::project(&intr, hitch_perception::segment::to_camera(&pose, a.place_m)),
                            place_cell: Some([q.place_cell.row, q.place_cell.col]),
                            held: true,
                            min_segment_distance_m: f64::NAN,
                        };
                        s["action"] = serde_json::to_value(&label).map_err(|e| write_err(dst, e))?;
                        sum.labelled_actions += 1;
                    }
                    Err(_) => sum.skipped += 1,
                }
            }
            _ => sum.skipped += 1,
        }
        out_steps.push(s);
    }
    ep["steps"] = serde_json::Value::Array(out_steps);
    ep["relabelled_by"] = serde_json::Value::String("expert".into());
    ep["format"] = serde_json::Value::String(FORMAT.into());
    ep["version"] = serde_json::Value::from(FORMAT_VERSION);
    let tmp = dst.join("episode.json.tmp");
    std::fs::write(&tmp, serde_json::to_string_pretty(&ep).map_err(|e| write_err(&tmp, e))?).map_err(|e| write_err(&tmp, e))?;
    std::fs::rename(&tmp, dst.join("episode.json")).map_err(|e| write_err(dst, e))?;
    sum.episodes += 1;
    Ok(())
}

/// Relabels every trial of an evaluation directory `from` into `out`.
pub fn relabel(p: &ExpertParams, space: &ActionSpace, pick_label_max_m: f64, from: &Path, out: &Path) -> Result<RelabelSummary, DaggerError> {
    let mut sum = RelabelSummary::default();
    let mut dirs: Vec<_> = std::fs::read_dir(from).map_err(|e| read_err(from, e))?.flatten().map(|e| e.path()).filter(|p| p.join("episode.json").is_file()).collect();
    dirs.sort();
    if dirs.is_empty() {
        return Err(read_err(from, "no trial directories (episode_*/episode.json)"));
    }
    for d in dirs {
        let name = d.file_name().map(|n| n.to_os_string()).unwrap_or_default();
        relabel_episode(p, space, pick_label_max_m, &d, &out.join(name), &mut sum)?;
    }
    std::fs::write(out.join("relabel.json"), serde_json::to_string_pretty(&sum).map_err(|e| write_err(out, e))?).map_err(|e| write_err(out, e))?;
    Ok(sum)
}

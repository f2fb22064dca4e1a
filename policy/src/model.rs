//! The exported policy (`training/`: `robohitch_training.export`) run with ONNX Runtime through
//! `ort` (the library loaded at run time from the pinned wheel's `libonnxruntime.so`).
//!
//! Interface (checked at load, every mismatch an error naming it):
//! - inputs `rgb` uint8 [1, 480, 640, 3], `keypoints` float32 [1, 20, 3] (base frame, m),
//!   `keypoint_uv` float32 [1, 20, 2] (px);
//! - outputs `pick_logits` [1, 20], `rotation_logits` [1, N_r] (for the arg-max pick),
//!   `place_logits` [1, H, W] (for the arg-max pick and rotation), `done_logit` [1];
//! - metadata `format` = `robohitch-policy`, and the action space (N_r, W, H, s, u0, v0), which
//!   must equal the config's `[policy]`.
//!
//! Sessions run sequentially on one intra-op and one inter-op thread without spinning: the
//! process shares two cores with a 500 Hz loop. [`PolicyModel::infer`] writes into buffers sized
//! at load, so a decision allocates nothing of ours (ONNX Runtime uses its own arena).

use crate::action_space::{ActionSpace, ActionSpaceError, Camera, Cell, PolicyAction};
use ort::session::Session;
use ort::value::{TensorElementType, TensorRef, ValueType};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use thiserror::Error;

pub const N_KEYPOINTS: usize = 20;
pub const IMAGE_H: usize = 480;
pub const IMAGE_W: usize = 640;
pub const METADATA_FORMAT: &str = "robohitch-policy";
pub const INPUTS: [&str; 3] = ["rgb", "keypoints", "keypoint_uv"];
pub const OUTPUTS: [&str; 4] = ["pick_logits", "rotation_logits", "place_logits", "done_logit"];

#[derive(Debug, Clone, PartialEq, Error)]
pub enum ModelError {
    #[error("ONNX Runtime library {path}: {message}")]
    Library { path: PathBuf, message: String },
    #[error("no model at {0}")]
    Missing(PathBuf),
    #[error("cannot load model {path}: {message}")]
    Load { path: PathBuf, message: String },
    #[error("{message} (model {path})")]
    Interface { path: PathBuf, message: String },
    #[error("metadata `{key}`: {message} (model {path})")]
    Metadata { path: PathBuf, key: String, message: String },
    #[error("the model's {what} is {model}, the config's [policy] says {config} (model {path})")]
    Mismatch { path: PathBuf, what: &'static str, model: String, config: String },
    #[error("inference failed: {0}")]
    Run(String),
    #[error("the model's {0} are not finite")]
    NonFinite(&'static str),
    #[error("input: {0}")]
    Input(String),
}

static ENV: OnceLock<Result<ort::environment::Environment, ModelError>> = OnceLock::new();

/// The process's ONNX Runtime environment, loading the library once (later calls get the first
/// one's result, whatever path they give).
pub fn environment(library: &Path) -> Result<&'static ort::environment::Environment, ModelError> {
    ENV.get_or_init(|| {
        let lib_err = |m: String| ModelError::Library { path: library.to_path_buf(), message: m };
        if !library.is_file() {
            return Err(lib_err("not found (scripts/setup.sh links it from the onnxruntime wheel)".into()));
        }
        ort::init_from(library).map_err(|e| lib_err(e.to_string()))?.with_name("robohitch").with_telemetry(false).build().map_err(|e| lib_err(e.to_string()))
    })
    .as_ref()
    .map_err(Clone::clone)
}

/// The outputs of one run, in buffers sized once.
#[derive(Debug, Clone)]
pub struct Inference {
    pub pick_logits: [f32; N_KEYPOINTS],
    pub rotation_logits: Vec<f32>,
    /// Row-major H × W.
    pub place_logits: Vec<f32>,
    pub done_logit: f32,
}

fn argmax(v: &[f32]) -> usize {
    // First maximum (as ONNX ArgMax and torch.argmax): the model's own conditioning choice.
    let mut best = 0;
    for (i, &x) in v.iter().enumerate() {
        if x > v[best] {
            best = i;
        }
    }
    best
}

/// Softmax of `v` into `out` (same length).
pub fn softmax_into(v: &[f32], out: &mut [f32]) {
    let m = v.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut s = 0.0f32;
    for (o, &x) in out.iter_mut().zip(v) {
        *o = (x - m).exp();
        s += *o;
    }
    for o in out.iter_mut() {
        *o /= s;
    }
}

impl Inference {
    pub fn new(space: &ActionSpace) -> Inference {
        Inference { pick_logits: [0.0; N_KEYPOINTS], rotation_logits: vec![0.0; space.rotation_bins as usize], place_logits: vec![0.0; space.cell_count()], done_logit: 0.0 }
    }
    pub fn pick_index(&self) -> u32 {
        argmax(&self.pick_logits) as u32
    }
    pub fn rotation_bin(&self) -> u32 {
        argmax(&self.rotation_logits) as u32
    }
    pub fn place_index(&self) -> usize {
        argmax(&self.place_logits)
    }
    pub fn pick_probs(&self) -> [f32; N_KEYPOINTS] {
        let mut p = [0.0; N_KEYPOINTS];
        softmax_into(&self.pick_logits, &mut p);
        p
    }
    pub fn done_prob(&self) -> f32 {
        1.0 / (1.0 + (-self.done_logit).exp())
    }
    /// Probability of the chosen place cell under the heatmap's softmax.
    pub fn place_prob(&self) -> f32 {
        let m = self.place_logits[self.place_index()];
        1.0 / self.place_logits.iter().map(|&x| (x - m).exp()).sum::<f32>()
    }
}

/// What the policy decided for one observation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Decision {
    /// The done classifier fired: no motion.
    Done { done_prob: f32 },
    Act { action: PolicyAction, pick_prob: f32, place_prob: f32, done_prob: f32 },
}

/// One observation as the model takes it.
pub struct Observation<'a> {
    pub rgb: &'a [u8],
    pub keypoints_m: &'a [[f32; 3]],
    pub keypoint_uv: &'a [[f32; 2]],
    pub grasp_yaw_rad: &'a [f32],
    pub camera: Camera<'a>,
}

pub struct PolicyModel {
    session: Session,
    pub space: ActionSpace,
    pub path: PathBuf,
    pub variant: String,
}

fn dims(t: &ValueType) -> Option<(TensorElementType, Vec<i64>)> {
    Some((t.tensor_type()?, t.tensor_shape()?.iter().copied().collect()))
}

impl PolicyModel {
    /// Loads and checks the model against the interface and the config's action space.
    pub fn load(path: &Path, library: &Path, space: &ActionSpace) -> Result<PolicyModel, ModelError> {
        if !path.is_file() {
            return Err(ModelError::Missing(path.to_path_buf()));
        }
        let env = environment(library)?;
        let load = |m: String| ModelError::Load { path: path.to_path_buf(), message: m };
        let builder = || -> Result<ort::session::builder::SessionBuilder, String> {
            let e = |e: ort::Error<ort::session::builder::SessionBuilder>| e.to_string();
            Session::builder(env)
                .map_err(|e| e.to_string())?
                .with_intra_threads(1)
                .map_err(e)?
                .with_inter_threads(1)
                .map_err(e)?
                .with_parallel_execution(false)
                .map_err(e)?
                .with_intra_op_spinning(false)
                .map_err(e)?
                .with_inter_op_spinning(false)
                .map_err(e)
        };
        let session = builder().map_err(load)?.commit_from_file(path).map_err(|e| load(e.to_string()))?;
        let iface = |m: String| ModelError::Interface { path: path.to_path_buf(), message: m };
        let (nr, w, h) = (space.rotation_bins as i64, space.cells[0] as i64, space.cells[1] as i64);
        let want_in: [(&str, TensorElementType, Vec<i64>); 3] = [
            ("rgb", TensorElementType::Uint8, vec![1, IMAGE_H as i64, IMAGE_W as i64, 3]),
            ("keypoints", TensorElementType::Float32, vec![1, N_KEYPOINTS as i64, 3]),
            ("keypoint_uv", TensorElementType::Float32, vec![1, N_KEYPOINTS as i64, 2]),
        ];
        let got_in: Vec<&str> = session.inputs().iter().map(|o| o.name()).collect();
        if got_in != INPUTS {
            return Err(iface(format!("inputs are {got_in:?}, expected {INPUTS:?}")));
        }
        for (o, (name, ty, shape)) in session.inputs().iter().zip(&want_in) {
            let got = dims(o.dtype());
            if got.as_ref() != Some(&(*ty, shape.clone())) {
                return Err(iface(format!("input `{name}` is {got:?}, expected {ty:?} {shape:?}")));
            }
        }
        let want_out: [(&str, Vec<i64>); 4] = [("pick_logits", vec![1, N_KEYPOINTS as i64]), ("rotation_logits", vec![1, nr]), ("place_logits", vec![1, h, w]), ("done_logit", vec![1])];
        for (name, shape) in &want_out {
            let Some(o) = session.outputs().iter().find(|o| o.name() == *name) else {
                return Err(iface(format!("no output `{name}` (outputs: {:?})", session.outputs().iter().map(|o| o.name()).collect::<Vec<_>>())));
            };
            let got = dims(o.dtype());
            if got.as_ref() != Some(&(TensorElementType::Float32, shape.clone())) {
                return Err(iface(format!("output `{name}` is {got:?}, expected Float32 {shape:?} (the config's [policy] action space)")));
            }
        }
        let meta = session.metadata().map_err(|e| load(e.to_string()))?;
        let get = |key: &str| -> Result<String, ModelError> { meta.custom(key).ok_or_else(|| ModelError::Metadata { path: path.to_path_buf(), key: key.into(), message: "missing".into() }) };
        let num = |key: &str| -> Result<f64, ModelError> {
            get(key)?.trim().parse::<f64>().map_err(|e| ModelError::Metadata { path: path.to_path_buf(), key: key.into(), message: e.to_string() })
        };
        let format = get("format")?;
        if format != METADATA_FORMAT {
            return Err(ModelError::Metadata { path: path.to_path_buf(), key: "format".into(), message: format!("{format:?}, expected {METADATA_FORMAT:?}") });
        }
        let mismatch = |what: &'static str, model: f64, config: f64| -> Result<(), ModelError> {
            if (model - config).abs() > 1e-9 {
                Err(ModelError::Mismatch { path: path.to_path_buf(), what, model: model.to_string(), config: config.to_string() })
            } else {
                Ok(())
            }
        };
        mismatch("rotation bin count N_r", num("rotation_bins")?, space.rotation_bins as f64)?;
        mismatch("place grid width", num("place_cells_w")?, space.cells[0] as f64)?;
        mismatch("place grid height", num("place_cells_h")?, space.cells[1] as f64)?;
        mismatch("place cell size (px)", num("place_cell_px")?, space.cell_px)?;
        mismatch("place grid origin u0 (px)", num("place_origin_u_px")?, space.origin_px[0])?;
        mismatch("place grid origin v0 (px)", num("place_origin_v_px")?, space.origin_px[1])?;
        let variant = meta.custom("variant").unwrap_or_default();
        drop(meta);
        Ok(PolicyModel { session, space: *space, path: path.to_path_buf(), variant })
    }

    /// Runs the model on one observation into `out` (sized by [`Inference::new`]).
    pub fn infer(&mut self, rgb: &[u8], keypoints_m: &[[f32; 3]], keypoint_uv: &[[f32; 2]], out: &mut Inference) -> Result<(), ModelError> {
        if rgb.len() != IMAGE_H * IMAGE_W * 3 {
            return Err(ModelError::Input(format!("rgb has {} bytes, expected {}", rgb.len(), IMAGE_H * IMAGE_W * 3)));
        }
        if keypoints_m.len() != N_KEYPOINTS || keypoint_uv.len() != N_KEYPOINTS {
            return Err(ModelError::Input(format!("{} keypoints ({} pixels), the model takes {N_KEYPOINTS}", keypoints_m.len(), keypoint_uv.len())));
        }
        if !keypoints_m.iter().flatten().chain(keypoint_uv.iter().flatten()).all(|v| v.is_finite()) {
            return Err(ModelError::Input("a keypoint is not finite".into()));
        }
        if out.rotation_logits.len() != self.space.rotation_bins as usize || out.place_logits.len() != self.space.cell_count() {
            return Err(ModelError::Input("output buffers not sized for this model's action space".into()));
        }
        let run = |e: ort::Error| ModelError::Run(e.to_string());
        let kp = keypoints_m.as_flattened();
        let uv = keypoint_uv.as_flattened();
        let t_rgb = TensorRef::from_array_view(([1usize, IMAGE_H, IMAGE_W, 3], rgb)).map_err(run)?;
        let t_kp = TensorRef::from_array_view(([1usize, N_KEYPOINTS, 3], kp)).map_err(run)?;
        let t_uv = TensorRef::from_array_view(([1usize, N_KEYPOINTS, 2], uv)).map_err(run)?;
        let outputs = self.session.run(ort::inputs!["rgb" => t_rgb, "keypoints" => t_kp, "keypoint_uv" => t_uv]).map_err(run)?;
        let take = |name: &'static str, dst: &mut [f32]| -> Result<(), ModelError> {
            let v = outputs.get(name).ok_or_else(|| ModelError::Run(format!("no output {name}")))?;
            let (_, data) = v.try_extract_tensor::<f32>().map_err(|e| ModelError::Run(e.to_string()))?;
            if data.len() != dst.len() {
                return Err(ModelError::Run(format!("{name} has {} values, expected {}", data.len(), dst.len())));
            }
            if !data.iter().all(|x| x.is_finite()) {
                return Err(ModelError::NonFinite(name));
            }
            dst.copy_from_slice(data);
            Ok(())
        };
        take("pick_logits", &mut out.pick_logits)?;
        take("rotation_logits", &mut out.rotation_logits)?;
        take("place_logits", &mut out.place_logits)?;
        let mut d = [0.0f32];
        take("done_logit", &mut d)?;
        out.done_logit = d[0];
        Ok(())
    }

    /// Runs the model and turns its outputs into an action (or done) in the observation.
    pub fn decide(&mut self, obs: &Observation, out: &mut Inference) -> Result<Decision, DecideError> {
        self.infer(obs.rgb, obs.keypoints_m, obs.keypoint_uv, out)?;
        Ok(decision(&self.space, obs, out)?)
    }
}

#[derive(Debug, Clone, PartialEq, Error)]
pub enum DecideError {
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error("the model's action: {0}")]
    Action(#[from] ActionSpaceError),
}

/// The decision for a run's outputs: done when the classifier says so (p > 0.5), else the arg-max
/// pick, rotation and place decoded in the observation.
pub fn decision(space: &ActionSpace, obs: &Observation, out: &Inference) -> Result<Decision, ActionSpaceError> {
    let done_prob = out.done_prob();
    if done_prob > 0.5 {
        return Ok(Decision::Done { done_prob });
    }
    let cell: Cell = space.cell_of_index(out.place_index());
    let action = space.action(&obs.camera, obs.keypoints_m, obs.grasp_yaw_rad, out.pick_index(), out.rotation_bin(), cell)?;
    Ok(Decision::Act { action, pick_prob: out.pick_probs()[action.pick_index as usize], place_prob: out.place_prob(), done_prob })
}

//! The ONNX policy through `ort`: the committed tiny model gives what ONNX Runtime's Python binding
//! gave for the same inputs (models/tiny/reference.npz); bad models are refused with an error that
//! names the problem; outputs decode into actions in the policy's action space.

use hitch_npy::npz::read_member;
use hitch_policy::model::{decision, Inference, ModelError, Observation, PolicyModel};
use hitch_policy::{ActionSpace, Camera, Decision};
use rt_config::PolicyConfig;
use shared_types::{CameraIntrinsics, Pose};
use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}
fn lib() -> PathBuf {
    repo().join(".native/lib/libonnxruntime.so")
}
fn space() -> ActionSpace {
    ActionSpace::from_config(&PolicyConfig::default())
}
fn tiny() -> PathBuf {
    repo().join("models/tiny/robohitch_tiny.onnx")
}

struct Reference {
    rgb: Vec<u8>,
    kp: Vec<[f32; 3]>,
    uv: Vec<[f32; 2]>,
    out: [Vec<f32>; 4],
}

fn reference() -> Reference {
    let z = repo().join("models/tiny/reference.npz");
    let f = |n: &str| read_member::<f32>(&z, n).unwrap_or_else(|e| panic!("{n}: {e}")).data;
    let kp = f("keypoints");
    let uv = f("keypoint_uv");
    Reference {
        rgb: read_member::<u8>(&z, "rgb").unwrap().data,
        kp: kp.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
        uv: uv.chunks_exact(2).map(|c| [c[0], c[1]]).collect(),
        out: [f("pick_logits"), f("rotation_logits"), f("place_logits"), f("done_logit")],
    }
}

#[test]
fn the_tiny_model_gives_what_onnx_runtime_python_gave() {
    let mut m = PolicyModel::load(&tiny(), &lib(), &space()).unwrap();
    let r = reference();
    let mut out = Inference::new(&m.space);
    m.infer(&r.rgb, &r.kp, &r.uv, &mut out).unwrap();
    let got: [&[f32]; 4] = [&out.pick_logits, &out.rotation_logits, &out.place_logits, std::slice::from_ref(&out.done_logit)];
    for (name, (g, w)) in ["pick_logits", "rotation_logits", "place_logits", "done_logit"].iter().zip(got.iter().zip(&r.out)) {
        assert_eq!(g.len(), w.len(), "{name}");
        let worst = g.iter().zip(w).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(worst <= 1e-5, "{name}: {worst}");
    }
    // Running again on the same buffers gives the same answer (no state between runs).
    let first = out.clone();
    m.infer(&r.rgb, &r.kp, &r.uv, &mut out).unwrap();
    assert_eq!(first.place_logits, out.place_logits);
    assert_eq!(out.pick_index() as usize, r.out[0].iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).unwrap().0);
}

#[test]
fn outputs_decode_into_an_action_in_the_observation() {
    let mut m = PolicyModel::load(&tiny(), &lib(), &space()).unwrap();
    let r = reference();
    let mut out = Inference::new(&m.space);
    m.infer(&r.rgb, &r.kp, &r.uv, &mut out).unwrap();
    let k = CameraIntrinsics { fx_px: 605.0, fy_px: 605.0, cx_px: 319.5, cy_px: 239.5, distortion: [0.0; 5], distortion_model: 0 };
    let pose = Pose { rotation: [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]], translation_m: [0.7, 0.2, 0.6] };
    let yaws = [0.25f32; 20];
    let obs = Observation { rgb: &r.rgb, keypoints_m: &r.kp, keypoint_uv: &r.uv, grasp_yaw_rad: &yaws, camera: Camera { intrinsics: &k, base_from_camera: &pose, table_z_m: 0.0 } };
    out.done_logit = -3.0;
    let Decision::Act { action, .. } = decision(&m.space, &obs, &out).unwrap() else { panic!("not done at p = 0.05") };
    assert_eq!(action.pick_index, out.pick_index());
    let want = r.kp[action.pick_index as usize];
    assert_eq!(action.pick_m, [want[0] as f64, want[1] as f64, want[2] as f64 - m.space.pick_depth_m]);
    assert_eq!(action.rotation_bin, out.rotation_bin());
    assert_eq!(action.theta_rad, m.space.theta_of_bin(out.rotation_bin()));
    assert_eq!(m.space.cell_index(action.place_cell), out.place_index());
    assert!((action.place_m[2] - m.space.place_height_m).abs() < 1e-12);
    out.done_logit = 3.0;
    assert!(matches!(decision(&m.space, &obs, &out).unwrap(), Decision::Done { .. }));
}

fn bad_models() -> tempfile::TempDir {
    let d = tempfile::tempdir().unwrap();
    let out = Command::new(repo().join(".venv/bin/python"))
        .args(["-m", "robohitch_training.export", "--bad-models"])
        .arg(repo().join("training/configs/tiny.toml"))
        .arg("--out")
        .arg(d.path())
        .output()
        .expect("the training package (scripts/setup.sh)");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    d
}

#[test]
fn bad_models_are_refused_naming_the_problem() {
    let s = space();
    let err = |p: &Path| PolicyModel::load(p, &lib(), &s).err().unwrap_or_else(|| panic!("{} loaded", p.display()));
    let d = tempfile::tempdir().unwrap();
    assert!(matches!(err(&d.path().join("none.onnx")), ModelError::Missing(_)));
    let corrupt = d.path().join("corrupt.onnx");
    std::fs::write(&corrupt, b"\x08\x07garbage, not a protobuf").unwrap();
    assert!(matches!(err(&corrupt), ModelError::Load { .. }), "{}", err(&corrupt));
    let bad = bad_models();
    let e = err(&bad.path().join("wrong_names.onnx"));
    assert!(matches!(e, ModelError::Interface { .. }) && e.to_string().contains("image"), "{e}");
    let e = err(&bad.path().join("wrong_nr.onnx"));
    assert!(e.to_string().contains("rotation_logits") || e.to_string().contains("N_r"), "{e}");
    let e = err(&bad.path().join("wrong_format.onnx"));
    assert!(matches!(&e, ModelError::Metadata { key, .. } if key == "format"), "{e}");
    // The tiny model itself, against a config with another action space.
    let nine = ActionSpace { rotation_bins: 9, ..s };
    let e = PolicyModel::load(&tiny(), &lib(), &nine).err().unwrap();
    assert!(e.to_string().contains("rotation_logits"), "{e}");
    let moved = ActionSpace { origin_px: [-32.0, -64.0], ..s };
    let e = PolicyModel::load(&tiny(), &lib(), &moved).err().unwrap();
    assert!(matches!(&e, ModelError::Mismatch { what, .. } if what.contains("u0")), "{e}");
    // NaN outputs load but never make an action.
    let mut m = PolicyModel::load(&bad.path().join("nan.onnx"), &lib(), &s).unwrap();
    let r = reference();
    let mut out = Inference::new(&s);
    assert_eq!(m.infer(&r.rgb, &r.kp, &r.uv, &mut out), Err(ModelError::NonFinite("pick_logits")));
}

#[test]
fn bad_inputs_are_refused_before_the_run() {
    let mut m = PolicyModel::load(&tiny(), &lib(), &space()).unwrap();
    let r = reference();
    let mut out = Inference::new(&m.space);
    assert!(matches!(m.infer(&r.rgb[..100], &r.kp, &r.uv, &mut out), Err(ModelError::Input(_))));
    assert!(matches!(m.infer(&r.rgb, &r.kp[..19], &r.uv[..19], &mut out), Err(ModelError::Input(_))));
    let mut kp = r.kp.clone();
    kp[3][1] = f32::NAN;
    assert!(matches!(m.infer(&r.rgb, &kp, &r.uv, &mut out), Err(ModelError::Input(_))));
}

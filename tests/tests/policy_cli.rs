//! `hitch policy` runs the inference process's policy code (ort, Rust) on one recorded
//! observation and agrees with ONNX Runtime's Python binding on the same observation and model
//! (the committed tiny model and fixture step).

use hitch_tests::bin;
use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

const PYTHON_ORT: &str = r#"
import json, sys
import numpy as np
import onnxruntime as ort
z = np.load(sys.argv[2])
so = ort.SessionOptions(); so.intra_op_num_threads = 1; so.inter_op_num_threads = 1
s = ort.InferenceSession(sys.argv[1], so, providers=["CPUExecutionProvider"])
p, r, pl, d = s.run(None, {"rgb": z["rgb"][None], "keypoints": z["keypoints"][None].astype(np.float32), "keypoint_uv": z["keypoint_pixels"][None].astype(np.float32)})
e = np.exp(p[0] - p[0].max()); e /= e.sum()
cell = int(np.argmax(pl[0]))
print(json.dumps({"pick_index": int(np.argmax(p[0])), "rotation_bin": int(np.argmax(r[0])), "place_cell": [cell // pl.shape[2], cell % pl.shape[2]], "pick_probs": e.tolist(), "done_prob": float(1 / (1 + np.exp(-d[0])))}))
"#;

fn last_json_line(out: &std::process::Output) -> serde_json::Value {
    assert!(out.status.success(), "{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    serde_json::from_str(text.lines().last().expect("a line")).expect("JSON")
}

#[test]
fn hitch_policy_agrees_with_onnx_runtime_python_on_a_recorded_observation() {
    let model = repo().join("models/tiny/robohitch_tiny.onnx");
    let step = repo().join("tests/fixtures/demos/episode_0000/step_003.npz");
    let rust = last_json_line(
        &Command::new(bin("hitch")).current_dir(repo()).args(["policy", "--observation"]).arg(&step).arg("--model").arg(&model).output().unwrap(),
    );
    let py = last_json_line(&Command::new(repo().join(".venv/bin/python")).args(["-c", PYTHON_ORT]).arg(&model).arg(&step).output().unwrap());
    for k in ["pick_index", "rotation_bin", "place_cell"] {
        assert_eq!(rust[k], py[k], "{k}");
    }
    let (a, b) = (rust["pick_probs"].as_array().unwrap(), py["pick_probs"].as_array().unwrap());
    assert_eq!(a.len(), 20);
    for (x, y) in a.iter().zip(b) {
        assert!((x.as_f64().unwrap() - y.as_f64().unwrap()).abs() < 1e-5, "{x} vs {y}");
    }
    assert!((rust["done_prob"].as_f64().unwrap() - py["done_prob"].as_f64().unwrap()).abs() < 1e-5);
    // θ is the bin's centre; the place pixel is the cell's centre (configs/sim.toml's [policy]).
    let bin = rust["rotation_bin"].as_f64().unwrap();
    if rust["done"] == false {
        assert!((rust["theta_deg"].as_f64().unwrap() - (-90.0 + 15.0 * bin)).abs() < 1e-9);
        let cell = rust["place_cell"].as_array().unwrap();
        let uv = rust["place_uv"].as_array().unwrap();
        assert!((uv[0].as_f64().unwrap() - (-64.0 + 4.0 * (cell[1].as_f64().unwrap() + 0.5))).abs() < 1e-9);
        assert!((rust["place_m"][2].as_f64().unwrap() - 0.005).abs() < 1e-9, "on the place plane");
    }
}

#[test]
fn hitch_policy_refuses_a_corrupt_model_and_a_missing_step_naming_them() {
    let tmp = tempfile::tempdir().unwrap();
    let bad = tmp.path().join("bad.onnx");
    std::fs::write(&bad, b"not a model").unwrap();
    let step = repo().join("tests/fixtures/demos/episode_0000/step_000.npz");
    let out = Command::new(bin("hitch")).current_dir(repo()).args(["policy", "--observation"]).arg(&step).arg("--model").arg(&bad).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("bad.onnx"), "{}", String::from_utf8_lossy(&out.stderr));
    let missing = tmp.path().join("step_009.npz");
    let out = Command::new(bin("hitch")).current_dir(repo()).args(["policy", "--observation"]).arg(&missing).arg("--model").arg(repo().join("models/tiny/robohitch_tiny.onnx")).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("step_009.npz"), "{}", String::from_utf8_lossy(&out.stderr));
}

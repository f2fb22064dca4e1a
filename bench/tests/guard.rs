//! The regression guard trips on a real slowdown: ours made to do its inference twice per sample
//! against a baseline this test records first on the same machine, while a rerun without the
//! slowdown passes the same baseline. (Inference: ONNX Runtime's own optimised library on both
//! sides, so the ratio means the same in a debug build.)

use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

fn bench(args: &[&str]) -> std::process::Output {
    let out = Command::new(env!("CARGO_BIN_EXE_hitch-bench"))
        .current_dir(root())
        .args(["--quick", "--only", "inference", "--no-plots", "--rounds", "3"])
        .args(args)
        .output()
        .unwrap();
    eprintln!("{}", String::from_utf8_lossy(&out.stderr));
    out
}

fn ratio(dir: &Path) -> f64 {
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("results.json")).unwrap()).unwrap();
    let r = v["ratios"].as_array().unwrap().iter().find(|r| r["stage"] == "inference/policy" && r["peer"] == "onnxruntime-python").expect("the ratio against onnxruntime-python");
    r["ratio_p50"].as_f64().unwrap()
}

#[test]
fn a_doubled_stage_trips_the_guard_and_an_unchanged_one_does_not() {
    if !root().join(".venv/bin/python").is_file() || !root().join("models/robohitch.onnx").is_file() {
        panic!("needs scripts/setup.sh's .venv and the shipped model");
    }
    let tmp = tempfile::tempdir().unwrap();
    let (base_dir, slow_dir, again_dir) = (tmp.path().join("base"), tmp.path().join("slow"), tmp.path().join("again"));
    let baseline = tmp.path().join("baseline.json");
    let o = bench(&["--no-guard", "--out", base_dir.to_str().unwrap(), "--save-baseline", baseline.to_str().unwrap()]);
    assert!(o.status.success(), "baseline run failed");
    let r0 = ratio(&base_dir);

    let o = bench(&["--inject-slowdown", "inference=2", "--baseline", baseline.to_str().unwrap(), "--out", slow_dir.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(3), "the doubled stage must trip the guard (exit 3)");
    let r1 = ratio(&slow_dir);
    assert!(r1 / r0 > 1.5, "the injected 2× slowdown moved the ratio only {r0:.3} → {r1:.3}");
    let md = std::fs::read_to_string(slow_dir.join("report.md")).unwrap();
    assert!(md.contains("REGRESSION") && md.contains("inference/policy vs onnxruntime-python"), "{md}");
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(slow_dir.join("results.json")).unwrap()).unwrap();
    assert!(v["guard"]["checks"].as_array().unwrap().iter().any(|c| c["stage"] == "inference/policy" && c["flagged"] == true));

    let o = bench(&["--baseline", baseline.to_str().unwrap(), "--out", again_dir.to_str().unwrap()]);
    assert!(o.status.success(), "an unchanged rerun must pass its own baseline (ratio {r0:.3} → {:.3})", ratio(&again_dir));
}

#[test]
fn bad_arguments_and_baselines_are_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_hitch-bench")).current_dir(root()).args(["--inject-slowdown", "gpu=2", "--out"]).arg(tmp.path()).output().unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("not a stage family"));
    let bad = tmp.path().join("bad.json");
    std::fs::write(&bad, r#"{"ratios": [{"stage": "x", "peer": "y", "ratio_p50": -1}], "machine": "", "commit": "", "date": "", "command": ""}"#).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_hitch-bench")).current_dir(root()).args(["--quick", "--only", "servo", "--baseline"]).arg(&bad).arg("--out").arg(tmp.path().join("o")).output().unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("ratio x / y is -1"), "{}", String::from_utf8_lossy(&o.stderr));
    std::fs::write(&bad, "{not json").unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_hitch-bench")).current_dir(root()).args(["--quick", "--only", "servo", "--baseline"]).arg(&bad).arg("--out").arg(tmp.path().join("o")).output().unwrap();
    assert!(String::from_utf8_lossy(&o.stderr).contains("is not a baseline"));
}

//! The committed demonstration fixture (tests/fixtures/demos, written by
//! `hitch demos --episodes 2 --seed 1 --out tests/fixtures/demos --workers 1`) reads from Python
//! with json + numpy alone and is self-consistent (tests/python/check_demos.py); the check
//! catches a wrong label.

use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn check(dir: &Path) -> (bool, String) {
    let py = repo().join(".venv/bin/python");
    assert!(py.is_file(), "{} is missing: run scripts/setup.sh (make test does)", py.display());
    let out = Command::new(py).arg(repo().join("tests/python/check_demos.py")).arg(dir).output().unwrap();
    (out.status.success(), format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)))
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            copy_dir(&p, &to.join(e.file_name()));
        } else {
            std::fs::copy(&p, to.join(e.file_name())).unwrap();
        }
    }
}

#[test]
fn the_fixture_reads_from_python_and_its_labels_are_consistent() {
    let fixture = repo().join("tests/fixtures/demos");
    let (ok, report) = check(&fixture);
    assert!(ok, "{report}");
    assert!(report.starts_with("ok: 2 episodes"), "{report}");

    // A pick label pointing at another keypoint is caught.
    let tmp = tempfile::tempdir().unwrap();
    copy_dir(&fixture, tmp.path());
    let ep = tmp.path().join("episode_0000/episode.json");
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&ep).unwrap()).unwrap();
    let k = v["steps"][1]["action"]["pick_index"].as_u64().unwrap();
    v["steps"][1]["action"]["pick_index"] = serde_json::json!((k + 1) % 20);
    std::fs::write(&ep, serde_json::to_string(&v).unwrap()).unwrap();
    let (ok, report) = check(tmp.path());
    assert!(!ok && report.contains("pick_index"), "{report}");
}

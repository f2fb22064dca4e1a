//! Parity of `hitch cluster` with scikit-learn (DBSCAN, KMeans) and numpy (SVD), pinned in
//! scripts/requirements.txt, on the fixture rope clouds (tests/fixtures/clouds) and on random clouds. The comparison is
//! tests/python/check_clustering.py, run with the project's .venv (scripts/setup.sh).

use hitch_tests::bin;
use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn python() -> PathBuf {
    let p = repo().join(".venv/bin/python");
    assert!(p.is_file(), "{} is missing: run scripts/setup.sh (make test does)", p.display());
    p
}

fn check(cloud: &Path, eps: f64, min_samples: usize, with_keypoints: bool) {
    let dir = tempfile::tempdir().unwrap();
    let f = |n: &str| dir.path().join(n);
    let mut cmd = Command::new(bin("hitch"));
    cmd.args(["cluster", "--eps", &eps.to_string(), "--min-samples", &min_samples.to_string()])
        .arg("--cloud")
        .arg(cloud)
        .arg("--labels-out")
        .arg(f("labels.npy"))
        .arg("--core-out")
        .arg(f("core.npy"));
    if with_keypoints {
        cmd.arg("--keypoints-out").arg(f("kp.npy")).arg("--axes-out").arg(f("axes.npy"));
        cmd.arg("--keypoint-clusters-out").arg(f("kpc.npy"));
    }
    let out = cmd.output().unwrap();
    assert!(out.status.success(), "hitch cluster: {}", String::from_utf8_lossy(&out.stderr));
    let mut py = Command::new(python());
    py.arg(repo().join("tests/python/check_clustering.py"))
        .arg("--cloud")
        .arg(cloud)
        .arg("--labels")
        .arg(f("labels.npy"))
        .arg("--core")
        .arg(f("core.npy"))
        .args(["--eps", &eps.to_string(), "--min-samples", &min_samples.to_string()]);
    if with_keypoints {
        py.arg("--keypoints").arg(f("kp.npy")).arg("--axes").arg(f("axes.npy"));
        py.arg("--keypoint-clusters").arg(f("kpc.npy"));
    }
    let out = py.output().unwrap();
    let report = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}: {report}{}", cloud.display(), String::from_utf8_lossy(&out.stderr));
    eprintln!("{report}");
}

fn fixture_cloud(name: &str) -> PathBuf {
    let p = repo().join("tests/fixtures/clouds").join(name);
    assert!(p.is_file(), "{} is missing", p.display());
    p
}

#[test]
fn fixture_5k_cloud_matches_sklearn_and_numpy() {
    check(&fixture_cloud("rope_5k.npy"), 0.015, 10, true);
}

#[test]
fn fixture_native640_cloud_matches_sklearn_and_numpy() {
    check(&fixture_cloud("rope_native640.npy"), 0.015, 10, true);
}

#[test]
fn fixture_20k_cloud_matches_sklearn_and_numpy() {
    check(&fixture_cloud("rope_20k.npy"), 0.015, 10, true);
}

#[test]
fn fixture_60k_cloud_matches_sklearn_and_numpy() {
    check(&fixture_cloud("rope_60k.npy"), 0.015, 10, true);
}

/// Random clouds: uniform clutter, dense blobs and curves, at several eps / min_samples.
#[test]
fn random_clouds_match_sklearn() {
    let dir = tempfile::tempdir().unwrap();
    let mut s = 7u64;
    let mut r = move || {
        s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (s >> 40) as f32 / (1u64 << 24) as f32
    };
    for (i, (n, eps, ms)) in [(3000usize, 0.02, 5usize), (6000, 0.01, 8), (2000, 0.05, 20)].into_iter().enumerate() {
        let mut data = Vec::with_capacity(n * 3);
        for j in 0..n {
            let p = match j % 4 {
                0 => [r() * 0.8, r() * 0.6, r() * 0.3],
                1 => [0.2 + r() * 0.05, 0.2 + r() * 0.05, 0.1 + r() * 0.05],
                _ => {
                    let t = r();
                    [0.1 + 0.6 * t + 0.01 * r(), 0.3 + 0.2 * (t * 9.0).sin() + 0.01 * r(), 0.05 + 0.01 * r()]
                }
            };
            data.extend_from_slice(&p);
        }
        let path = dir.path().join(format!("random{i}.npy"));
        hitch_npy_write(&path, n, &data);
        check(&path, eps, ms, i == 1);
    }
}

fn hitch_npy_write(path: &Path, n: usize, data: &[f32]) {
    // Minimal .npy v1 writer (float32, C order) so this test does not depend on our reader.
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({n}, 3), }}");
    let pad = (64 - (10 + header.len() + 1) % 64) % 64;
    header.push_str(&" ".repeat(pad));
    header.push('\n');
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    for v in data {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    std::fs::write(path, bytes).unwrap();
}

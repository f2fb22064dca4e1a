//! The command-line contract others rely on: config checks, status without a set, recordings,
//! latency on bad input.

use hitch_bus::testing::TestDomain;
use hitch_tests::{bin, write_config};
use std::process::{Command, Output};

fn run(exe: &str, args: &[&str]) -> Output {
    Command::new(bin(exe)).args(args).output().expect("run")
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

#[test]
fn every_binary_checks_the_config_and_names_the_bad_key() {
    let domain = TestDomain::new("cfg");
    let tmp = tempfile::tempdir().unwrap();
    let good = write_config(tmp.path(), &domain.cfg, &tmp.path().join("rec"), 15.0, "");
    let good_text = std::fs::read_to_string(&good).unwrap();
    let unknown = tmp.path().join("unknown.toml");
    std::fs::write(&unknown, good_text.replace("robot_host = \"none\"", "robot_host = \"none\"\nspeed_max = 3")).unwrap();
    let range = tmp.path().join("range.toml");
    std::fs::write(&range, good_text.replace("rate_hz = 500", "rate_hz = 250")).unwrap();

    let g = good.to_str().unwrap();
    let o = run("hitch", &["up", "--config", g, "--check-config"]);
    assert!(o.status.success(), "{}", text(&o));
    let o = run("hitch", &["up", "--config", unknown.to_str().unwrap(), "--check-config"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("speed_max"), "{}", text(&o));
    let o = run("hitch", &["up", "--config", range.to_str().unwrap(), "--check-config"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).contains("servo.rate_hz") && text(&o).contains("250"), "{}", text(&o));

    for p in ["hitch-capture", "hitch-perception", "hitch-inference", "hitch-servo"] {
        let o = run(p, &["--config", g, "--check-config"]);
        assert!(o.status.success(), "{p}: {}", text(&o));
        let o = run(p, &["--config", unknown.to_str().unwrap(), "--check-config"]);
        assert_eq!(o.status.code(), Some(2), "{p}");
        assert!(text(&o).contains("speed_max"), "{p}: {}", text(&o));
        let o = run(p, &["--config", range.to_str().unwrap()]);
        assert_eq!(o.status.code(), Some(2), "{p} must refuse to start on a bad config");
    }
    let o = run("hitch", &["up", "--config", "/nonexistent.toml", "--check-config"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).contains("/nonexistent.toml"));
}

#[test]
fn shipped_configs_pass_the_check() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    for c in ["configs/sim.toml", "configs/robot.toml"] {
        let o = run("hitch", &["up", "--config", root.join(c).to_str().unwrap(), "--check-config"]);
        assert!(o.status.success(), "{c}: {}", text(&o));
    }
}

#[test]
fn status_without_a_running_set_says_so() {
    let domain = TestDomain::new("sts");
    let tmp = tempfile::tempdir().unwrap();
    let cfg = write_config(tmp.path(), &domain.cfg, &tmp.path().join("rec"), 15.0, "");
    let o = run("hitch", &["status", "--config", cfg.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    assert!(text(&o).contains("no process set is running"), "{}", text(&o));
}

#[test]
fn synthetic_recording_and_latency_on_bad_input() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("rec");
    let o = run("hitch", &["record", "--synthetic", "--frames", "3", "--seed", "9", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    let (m, frames) = hitch_capture::recording::load(&out).unwrap();
    assert_eq!((m.frame_count, frames.len()), (3, 3));
    let o = run("hitch", &["record", "--synthetic", "--frames", "0", "--out", out.to_str().unwrap()]);
    assert!(!o.status.success());

    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let o = run("hitch", &["latency", empty.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    assert!(text(&o).contains("no histograms"), "{}", text(&o));
    let o = run("hitch", &["latency", "/nonexistent-run-dir"]);
    assert_eq!(o.status.code(), Some(1));
}

#[test]
fn capture_refuses_a_source_it_cannot_serve() {
    let domain = TestDomain::new("rs");
    let tmp = tempfile::tempdir().unwrap();
    let cfg = write_config(tmp.path(), &domain.cfg, &tmp.path().join("rec"), 15.0, "");
    let t = std::fs::read_to_string(&cfg).unwrap().replace("source = \"replay\"", "source = \"realsense\"");
    std::fs::write(&cfg, t).unwrap();
    let o = run("hitch-capture", &["--config", cfg.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    assert!(text(&o).contains("librealsense"), "{}", text(&o));
    // A missing recording is named.
    let cfg2 = write_config(tmp.path(), &domain.cfg, &tmp.path().join("nope"), 15.0, "");
    let o = run("hitch-capture", &["--config", cfg2.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    assert!(text(&o).contains("nope"), "{}", text(&o));
}

/// A rope leaving the pole's hole radially (lifted to `z_standing`), wrapping once round the pole
/// inwards at `z_wrap`, crossing its standing part and running on for 5 cm.
fn wrap_centreline(pole: [f64; 3], d: f64, z_standing: f64, z_wrap: f64) -> Vec<f32> {
    let [px, py, r] = pole;
    let mut pts = Vec::new();
    let mut push = |rho: f64, th: f64, z: f64| pts.extend([(px + rho * th.cos()) as f32, (py + rho * th.sin()) as f32, z as f32]);
    for i in 0..=40 {
        let t = i as f64 / 40.0;
        push(r + t * 4.0 * d, 0.0, z_standing);
    }
    let (rho0, rho1) = (r + 4.0 * d, r + 1.5 * d);
    let tail_rad = 0.05 / rho1;
    let n = 400;
    for i in 1..=n {
        let th = (std::f64::consts::TAU + tail_rad) * i as f64 / n as f64;
        let rho = rho0 + (rho1 - rho0) * (th / std::f64::consts::TAU).min(1.0);
        push(rho, th, z_wrap);
    }
    pts
}

#[test]
fn hitch_check_accepts_a_tucked_wrap_and_rejects_the_untucked_one() {
    let tmp = tempfile::tempdir().unwrap();
    let pole = [0.62, -0.11, 0.03];
    let d = 0.01;
    let cases = [("tucked", 1.5 * d, 0.5 * d, true), ("end-over", 0.5 * d, 1.5 * d, false)];
    for (name, z_standing, z_wrap, expect) in cases {
        let pts = wrap_centreline(pole, d, z_standing, z_wrap);
        let f = tmp.path().join(format!("{name}.npy"));
        hitch_npy::write(&f, &[pts.len() / 3, 3], &pts).unwrap();
        let o = run("hitch", &["check", "--centreline", f.to_str().unwrap(), "--pole", "0.62,-0.11,0.03", "--diameter", "0.01"]);
        assert!(o.status.success(), "{name}: {}", text(&o));
        let out = String::from_utf8_lossy(&o.stdout);
        assert_eq!(out.lines().count(), 1, "one JSON line: {out}");
        let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
        assert_eq!(v["half_hitch"], expect, "{name}: {v}");
        assert_eq!(v["clove_hitch"], false, "{name}: {v}");
        assert_eq!(v["valid"], true, "{name}: {v}");
    }
    // Bad input: NaN coordinates and a malformed pole are refused with a clear message.
    let mut pts = wrap_centreline(pole, d, 1.5 * d, 0.5 * d);
    pts[30] = f32::NAN;
    let f = tmp.path().join("nan.npy");
    hitch_npy::write(&f, &[pts.len() / 3, 3], &pts).unwrap();
    let o = run("hitch", &["check", "--centreline", f.to_str().unwrap(), "--pole", "0.62,-0.11,0.03", "--diameter", "0.01"]);
    assert!(!o.status.success());
    assert!(text(&o).to_lowercase().contains("finite") || text(&o).contains("NaN"), "{}", text(&o));
    let o = run("hitch", &["check", "--centreline", f.to_str().unwrap(), "--pole", "0.62,-0.11", "--diameter", "0.01"]);
    assert!(!o.status.success());
    assert!(text(&o).contains("X,Y,R"), "{}", text(&o));
}

#[test]
fn faults_refuses_unknown_faults_and_judges_a_bad_config_run() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("faults");
    let o = run("hitch", &["faults", "--runs", "1", "--out", out.to_str().unwrap(), "--only", "kill-everything"]);
    assert!(!o.status.success());
    assert!(text(&o).contains("unknown fault \"kill-everything\"") && text(&o).contains("rtde-cut"), "{}", text(&o));
    // The one fault that needs no running set: the report says it passed, with the key named.
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf();
    let o = Command::new(bin("hitch"))
        .current_dir(&root)
        .args(["faults", "--runs", "2", "--out", out.to_str().unwrap(), "--only", "bad-config"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(report.contains("| bad-config |") && report.contains("| 2/2 |"), "{report}");
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let runs = v["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 2);
    assert!(runs[0]["notes"][0].as_str().unwrap().contains("unknown key"), "{}", runs[0]);
    assert!(runs[1]["notes"][0].as_str().unwrap().contains("rate out of range"), "{}", runs[1]);
}

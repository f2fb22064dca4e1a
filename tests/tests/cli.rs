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

//! Deployment: the systemd unit set `hitch units` generates from a config verifies cleanly with
//! `systemd-analyze verify` on a staged root and carries the config's settings; every process
//! binary, started alone with the default config, sends READY=1 within 1 s and WATCHDOG=1 while
//! its loop runs to a NOTIFY_SOCKET; children of `hitch up` stop when the launcher is SIGKILLed.

use hitch_bus::testing::TestDomain;
use hitch_tests::{bin, launch, write_config};
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

const PROCESSES: [&str; 6] = ["sim", "capture", "perception", "inference", "expert", "servo"];

fn unit(dir: &Path, name: &str) -> String {
    std::fs::read_to_string(dir.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"))
}

fn key<'a>(text: &'a str, k: &str) -> Vec<&'a str> {
    text.lines().filter_map(|l| l.strip_prefix(k).and_then(|r| r.strip_prefix('='))).collect()
}

#[test]
fn the_unit_set_of_the_robot_config_verifies_and_carries_its_settings() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("root");
    let units = root.join("etc/systemd/system");
    let out = Command::new(bin("hitch"))
        .args(["units", "--config"])
        .arg(repo().join("configs/robot.toml"))
        .arg("--out")
        .arg(&units)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let cfg = rt_config::Config::load(&repo().join("configs/robot.toml")).unwrap();
    let enabled: Vec<&str> = PROCESSES.iter().copied().filter(|p| cfg.enabled(p)).collect();
    assert_eq!(enabled, ["capture", "perception", "inference", "servo"]);

    // What the units say is what the config says.
    let target = unit(&units, "robohitch.target");
    for p in &enabled {
        assert!(target.contains(&format!("robohitch-{p}.service")), "{target}");
        let u = unit(&units, &format!("robohitch-{p}.service"));
        assert_eq!(key(&u, "Type"), ["notify"], "{p}");
        assert_eq!(key(&u, "WatchdogSec"), [if *p == "servo" { "1s" } else { "2s" }], "{p}");
        assert_eq!(key(&u, "KillMode"), ["mixed"], "{p}");
        assert_eq!(key(&u, "RemoveIPC"), ["no"], "{p}");
        assert!(key(&u, "DynamicUser").is_empty() && key(&u, "PrivateTmp") == ["no"], "{p}");
        assert_eq!(key(&u, "User"), ["robohitch"], "{p}");
        assert_eq!(key(&u, "TimeoutStopSec"), [format!("{}ms", cfg.launcher.grace_period_ms).as_str()], "{p}");
        let pol = cfg.restart_policy(p);
        assert_eq!(key(&u, "Restart"), ["on-failure"], "{p}");
        assert_eq!(key(&u, "StartLimitBurst"), [(pol.max_restarts + 1).to_string().as_str()], "{p}");
        assert_eq!(key(&u, "RestartPreventExitStatus"), ["2"], "{p}");
        let rt = hitch_runtime::rt_settings(&cfg, p);
        assert_eq!(key(&u, "CPUSchedulingPriority"), [rt.priority.to_string().as_str()], "{p}");
        assert_eq!(key(&u, "LimitRTPRIO"), [rt.priority.to_string().as_str()], "{p}");
        let cpus: Vec<String> = rt.cpus.iter().map(|c| c.to_string()).collect();
        assert_eq!(key(&u, "CPUAffinity"), [cpus.join(" ").as_str()], "{p}");
        assert_eq!(key(&u, "LimitMEMLOCK"), ["infinity"], "{p}");
        for cmd in key(&u, "ExecStart").into_iter().chain(key(&u, "ExecStartPre")) {
            assert!(cmd.starts_with(&format!("/opt/robohitch/bin/hitch-{p} --config /etc/robohitch/robot.toml")), "{cmd}");
        }
        assert!(key(&u, "ExecStartPre")[0].ends_with("--check-config"));
    }
    // The servo starts last, so it stops first.
    let servo = unit(&units, "robohitch-servo.service");
    let after = key(&servo, "After")[0];
    for p in ["capture", "perception", "inference"] {
        assert!(after.contains(&format!("robohitch-{p}.service")), "{after}");
    }

    // systemd-analyze verify on a staged root: the binaries where ExecStart points, the user.
    let bin_dir = root.join("opt/robohitch/bin");
    std::fs::create_dir_all(&bin_dir).unwrap();
    for b in ["hitch", "hitch-capture", "hitch-perception", "hitch-inference", "hitch-servo"] {
        if std::fs::hard_link(bin(b), bin_dir.join(b)).is_err() {
            std::fs::copy(bin(b), bin_dir.join(b)).unwrap();
        }
    }
    std::fs::create_dir_all(root.join("etc/robohitch")).unwrap();
    std::fs::copy(repo().join("configs/robot.toml"), root.join("etc/robohitch/robot.toml")).unwrap();
    let names: Vec<PathBuf> = std::fs::read_dir(&units).unwrap().map(|e| e.unwrap().path()).collect();
    let v = Command::new("systemd-analyze")
        .arg("verify")
        .arg(format!("--root={}", root.display()))
        .arg("--recursive-errors=no")
        .args(&names)
        .output()
        .expect("systemd-analyze (Debian's systemd package) runs this check");
    let stderr = String::from_utf8_lossy(&v.stderr);
    assert!(v.status.success() && stderr.trim().is_empty(), "systemd-analyze verify: {}\n{stderr}", v.status);
}

#[test]
fn units_refuse_a_config_they_cannot_express() {
    let tmp = tempfile::tempdir().unwrap();
    let out = Command::new(bin("hitch"))
        .args(["units", "--config"])
        .arg(repo().join("configs/robot.toml"))
        .arg("--out")
        .arg(tmp.path())
        .args(["--prefix", "opt/relative"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("not an absolute path"), "{}", String::from_utf8_lossy(&out.stderr));
}

/// configs/sim.toml on an isolated bus domain (nothing else changed).
fn sim_config(dir: &Path, domain: &TestDomain) -> PathBuf {
    let text = std::fs::read_to_string(repo().join("configs/sim.toml")).unwrap();
    let text = text
        .replacen("prefix = \"robohitch_\"", &format!("prefix = \"{}\"", domain.cfg.prefix), 1)
        .replacen("root_path = \"/tmp/robohitch/iox2\"", &format!("root_path = \"{}\"", domain.cfg.root_path.display()), 1)
        .replacen("dir = \"runs\"", &format!("dir = \"{}\"", dir.join("runs").display()), 1);
    assert!(text.contains(&domain.cfg.prefix), "configs/sim.toml's [bus] changed: update this test");
    let p = dir.join("sim.toml");
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn every_process_sends_ready_within_a_second_and_watchdog_from_its_loop() {
    let domain = TestDomain::new("sdnotify");
    let tmp = tempfile::tempdir().unwrap();
    let cfg = sim_config(tmp.path(), &domain);
    for p in PROCESSES {
        let sock_path = tmp.path().join(format!("notify-{p}"));
        let sock = UnixDatagram::bind(&sock_path).unwrap();
        sock.set_read_timeout(Some(Duration::from_millis(50))).unwrap();
        let log = std::fs::File::create(tmp.path().join(format!("{p}.log"))).unwrap();
        let t0 = Instant::now();
        let mut child = Command::new(bin(&format!("hitch-{p}")))
            .arg("--config")
            .arg(&cfg)
            .current_dir(repo())
            .env("NOTIFY_SOCKET", &sock_path)
            .env("WATCHDOG_USEC", "400000")
            .env("IOX2_LOG_LEVEL", "Error")
            .stdin(Stdio::null())
            .stdout(log.try_clone().unwrap())
            .stderr(log)
            .spawn()
            .unwrap();
        let (mut ready, mut watchdogs) = (None, 0);
        let mut buf = [0u8; 256];
        while t0.elapsed() < Duration::from_secs(4) && watchdogs < 3 {
            if let Ok(n) = sock.recv(&mut buf) {
                match std::str::from_utf8(&buf[..n]).unwrap() {
                    "READY=1" => ready = ready.or(Some(t0.elapsed())),
                    "WATCHDOG=1" => watchdogs += 1,
                    _ => {}
                }
            }
        }
        let _ = hitch_tests::terminate(&mut child, Duration::from_secs(10));
        let log = std::fs::read_to_string(tmp.path().join(format!("{p}.log"))).unwrap_or_default();
        let ready = ready.unwrap_or_else(|| panic!("hitch-{p}: no READY=1 within 4 s\n{log}"));
        assert!(ready < Duration::from_secs(1), "hitch-{p}: READY=1 after {ready:?}\n{log}");
        assert!(watchdogs >= 3, "hitch-{p}: {watchdogs} WATCHDOG=1 in 4 s at WATCHDOG_USEC 400000 (one due every 200 ms)\n{log}");
    }
}

#[test]
fn the_set_stops_when_the_launcher_is_killed() {
    let domain = TestDomain::new("pdeath");
    let tmp = tempfile::tempdir().unwrap();
    let rec = tmp.path().join("rec");
    hitch_capture::synthetic::write_recording(&rec, 8, 7, 30.0).unwrap();
    let config = write_config(tmp.path(), &domain.cfg, &rec, 20.0, "");
    let run_dir = tmp.path().join("run");
    let mut up = launch(&config, &run_dir);
    // Wait for the whole set to be up (the launcher's status names every child's pid).
    let t0 = Instant::now();
    let pids: Vec<i32> = loop {
        assert!(t0.elapsed() < Duration::from_secs(20), "the set did not come up");
        std::thread::sleep(Duration::from_millis(100));
        let Ok(text) = std::fs::read_to_string(run_dir.join("status.json")) else { continue };
        let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) else { continue };
        let ps = v["processes"].as_array().cloned().unwrap_or_default();
        if ps.len() == 4 && ps.iter().all(|p| p["state"] == "running" && p["pid"].as_i64().unwrap_or(0) > 0) {
            break ps.iter().map(|p| p["pid"].as_i64().unwrap() as i32).collect();
        }
    };
    // SAFETY: our own child.
    unsafe { libc::kill(up.id() as i32, libc::SIGKILL) };
    let _ = up.wait();
    let t_kill = Instant::now();
    let alive = |pid: i32| {
        // A zombie (exited, unreaped: its parent is gone and init has not reaped it yet) counts as
        // stopped.
        std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|s| !s.rsplit(')').next().unwrap_or("").trim_start().starts_with('Z'))
    };
    while t_kill.elapsed() < Duration::from_secs(5) && pids.iter().any(|&p| alive(p)) {
        std::thread::sleep(Duration::from_millis(20));
    }
    let left: Vec<i32> = pids.iter().copied().filter(|&p| alive(p)).collect();
    for &p in &left {
        // SAFETY: cleanup of processes this test started.
        unsafe { libc::kill(p, libc::SIGKILL) };
    }
    assert!(left.is_empty(), "children still running 5 s after the launcher died: {left:?}");
    let _ = hitch_bus::remove_idle_domain(&domain.cfg);
}

#[test]
fn a_hung_process_is_killed_and_restarted_and_the_next_hang_past_the_policy_stops_the_set() {
    let domain = TestDomain::new("hang");
    let tmp = tempfile::tempdir().unwrap();
    let rec = tmp.path().join("rec");
    hitch_capture::synthetic::write_recording(&rec, 8, 7, 30.0).unwrap();
    let config = write_config(tmp.path(), &domain.cfg, &rec, 20.0, "");
    // One restart allowed: K = 1 hang gives 2 incarnations, the second hang gives up.
    let text = std::fs::read_to_string(&config).unwrap().replacen("max_restarts = 3", "max_restarts = 1", 1);
    assert!(text.contains("max_restarts = 1"));
    std::fs::write(&config, text).unwrap();
    let cfg = rt_config::Config::load(&config).unwrap();
    let run_dir = tmp.path().join("run");
    let mut up = launch(&config, &run_dir);
    let status = || -> Option<serde_json::Value> {
        let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(run_dir.join("status.json")).ok()?).ok()?;
        v["processes"].as_array()?.iter().find(|p| p["name"] == "perception").cloned()
    };
    // perception up and heartbeating, under its first pid.
    let wait_for = |what: &str, limit: Duration, f: &dyn Fn(&serde_json::Value) -> bool| -> serde_json::Value {
        let t0 = Instant::now();
        loop {
            if let Some(p) = status().filter(|p| f(p)) {
                return p;
            }
            assert!(t0.elapsed() < limit, "{what}: not within {limit:?}; last {:?}", status());
            std::thread::sleep(Duration::from_millis(20));
        }
    };
    let first = wait_for("perception healthy", Duration::from_secs(20), &|p| p["healthy"] == true);
    let pid1 = first["pid"].as_i64().unwrap() as i32;
    // SAFETY: a process of the set this test started.
    unsafe { libc::kill(pid1, libc::SIGSTOP) };
    let t_stop = Instant::now();
    let limit = Duration::from_millis(cfg.launcher.health_timeout_ms + cfg.run.heartbeat_period_ms) + Duration::from_secs(10);
    let second = wait_for("perception restarted after the hang", limit, &|p| p["pid"].as_i64() != Some(pid1 as i64) && p["healthy"] == true);
    let took = t_stop.elapsed();
    assert_eq!(second["restarts"], 1, "{second}");
    assert_eq!(second["hangs"], 1, "{second}");
    assert_eq!(second["last_exit"], "signal 9", "SIGKILLed as hung: {second}");
    eprintln!(
        "hang → healthy again in {took:?} (health timeout {} ms + heartbeat {} ms + back-off {} ms)",
        cfg.launcher.health_timeout_ms, cfg.run.heartbeat_period_ms, cfg.launcher.restart.backoff_ms
    );
    // The second hang exceeds the policy: given up, the set stops, hitch up exits non-zero.
    let pid2 = second["pid"].as_i64().unwrap() as i32;
    // SAFETY: as above.
    unsafe { libc::kill(pid2, libc::SIGSTOP) };
    let t0 = Instant::now();
    let exit = loop {
        if let Ok(Some(st)) = up.try_wait() {
            break st;
        }
        assert!(t0.elapsed() < limit + Duration::from_secs(10), "hitch up did not give up and stop");
        std::thread::sleep(Duration::from_millis(50));
    };
    // 4: the give-up status (hitch::launcher::GAVE_UP_EXIT).
    assert_eq!(exit.code(), Some(4), "hitch up must exit with the give-up status when it gives up: {exit}");
    let last = status().unwrap();
    assert_eq!(last["state"], "gave-up", "{last}");
    assert_eq!(last["hangs"], 2, "{last}");
    assert_eq!(hitch_bus::domain_nodes(&domain.cfg).unwrap(), (0, 0), "nodes left after the set stopped");
}

//! The servo's loop is clocked by the controller (`servo.clock = "controller"`): a controller
//! that runs slower than the wall clock — here the simulated cell at half speed
//! (`sim.realtime_factor = 0.5`), as a loaded host makes it — slows the servo with it, so one
//! pick–place takes as long in the controller's time as on a cell that keeps up. The control: the
//! timer-clocked servo on the same slow cell runs the motion about twice as fast in controller
//! time (the late controller receives the targets of the cycles it missed at once), so the test
//! can tell the two apart. Three process sets (sim + servo) in parallel; ~1 min.

use hitch_bus::testing::TestDomain;
use hitch_bus::Bus;
use hitch_tests::{bin, drain, launch, logs, pick_place, sim_servo_config, wait_settled, Guard};
use shared_types::{services, ExecOutcome, ExecutionStatusV2, ProcessId, SimGroundTruthV2};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Runs one pick–place on a cell at `factor` with the servo on `clock`; returns the motion's
/// span in sim time (first to last ground-truth sample where the arm moved), s.
fn motion_sim_s(name: &str, host: &str, factor: f64, clock: &str) -> f64 {
    let domain = TestDomain::new(name);
    let tmp = tempfile::tempdir().unwrap();
    // A half-speed controller sends a package every 4 ms; the shared VM adds its stalls.
    let servo = format!("clock = \"{clock}\"\nrtde_timeout_ms = 500\nheartbeat_timeout_ms = 1000");
    let cfg = sim_servo_config(tmp.path(), &domain.cfg, host, &format!("realtime_factor = {factor}"), &servo);
    let run_dir = tmp.path().join("run");
    let tap = Bus::open(&domain.cfg, &format!("{name}-tap"), ProcessId::Tool).unwrap();
    let gt = tap.subscriber::<SimGroundTruthV2>(services::SIM_GROUND_TRUTH).unwrap();
    let st = tap.subscriber::<ExecutionStatusV2>(services::EXEC_STATUS).unwrap();
    let _up = Guard(launch(&cfg, &run_dir));
    let mut truth: Vec<SimGroundTruthV2> = Vec::new();
    let mut statuses: Vec<ExecutionStatusV2> = Vec::new();
    let pump = |truth: &mut Vec<SimGroundTruthV2>, statuses: &mut Vec<ExecutionStatusV2>| drain(&gt, &st, truth, statuses);
    wait_settled(&gt, &st, &mut truth, &mut statuses, Duration::from_secs(60), &run_dir);
    let (pick, place) = pick_place(truth.last().unwrap());
    let xyz = |p: [f32; 3]| format!("{},{},{}", p[0], p[1], p[2]);
    truth.clear();
    statuses.clear();
    let mut src = Command::new(bin("fault-action-source"))
        .arg("--config")
        .arg(&cfg)
        .args(["--pick", &xyz(pick), "--place", &xyz(place)])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let t1 = Instant::now();
    loop {
        assert!(t1.elapsed() < Duration::from_secs(120), "{name}: action never completed\n{}", logs(&run_dir));
        std::thread::sleep(Duration::from_millis(10));
        pump(&mut truth, &mut statuses);
        if statuses.iter().any(|s| s.outcome == ExecOutcome::Done as u32 && s.settled == 1) {
            break;
        }
        assert!(
            !statuses.iter().any(|s| s.outcome == ExecOutcome::Failed as u32 || s.outcome == ExecOutcome::Rejected as u32),
            "{name}: action failed: {:?}\n{}",
            statuses.last(),
            logs(&run_dir)
        );
    }
    let _ = src.kill();
    let _ = src.wait();
    let moved: Vec<f64> = truth
        .windows(2)
        .filter(|w| (0..6).any(|j| (w[1].q_rad[j] - w[0].q_rad[j]).abs() > 1e-5))
        .map(|w| w[1].t_sim_s)
        .collect();
    assert!(moved.len() > 20, "{name}: the arm hardly moved ({} samples)", moved.len());
    moved[moved.len() - 1] - moved[0]
}

#[test]
fn a_late_controller_slows_the_servo_so_a_motion_keeps_its_timing_in_controller_time() {
    let runs = [("clockfull", "127.0.0.47", 1.0, "controller"), ("clockhalf", "127.0.0.48", 0.5, "controller"), ("clocktimer", "127.0.0.49", 0.5, "timer")];
    let spans: Vec<f64> = std::thread::scope(|s| {
        let hs: Vec<_> = runs.iter().map(|&(n, h, f, c)| s.spawn(move || motion_sim_s(n, h, f, c))).collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let (full, half, timer) = (spans[0], spans[1], spans[2]);
    eprintln!("motion in sim time: {full:.3} s at full speed, {half:.3} s at half speed (controller clock), {timer:.3} s (timer)");
    // The same plan: the same duration in controller time, whatever the controller's pace.
    assert!((half / full - 1.0).abs() < 0.05, "controller clock: {half:.2} s at half speed vs {full:.2} s");
    // The timer's targets outrun the half-speed controller: the motion is squeezed.
    assert!(timer / full < 0.75, "timer clock: {timer:.2} s at half speed vs {full:.2} s");
}

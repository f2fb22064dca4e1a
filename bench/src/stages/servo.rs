//! The servo loop's timing: a 500 Hz loop doing the servo's per-cycle work (IK nearest the last
//! target for a moving TCP) on the absolute-deadline timer (`clock_nanosleep(TIMER_ABSTIME)`, what
//! hitch-servo uses), the same timer sleeping to `spin_us` before each deadline and spinning the
//! rest (`servo.spin_us`), and a plain `sleep(period)` loop (the peer), idle and with the other
//! cores loaded. Period error = wake-up time − ideal deadline (timer) or actual − nominal period
//! (sleep loop); missed = whole periods lost.

use crate::harness::{Results, Series};
use crate::Opts;
use rt_config::clock::monotonic_ns;
use rt_config::timer::PeriodicTimer;
use serde_json::Map;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

#[derive(Debug, Clone, Copy)]
enum Loop {
    Timer { spin_ns: u64 },
    Sleep,
}

const PERIOD_NS: u64 = 2_000_000;
const SPIN_US: u64 = 150;
const CPU: usize = 0;
const PRIORITY: i32 = 80;

struct Work {
    model: ur_kinematics::UrModel,
    q: [f64; 6],
    t: f64,
}

impl Work {
    fn cycle(&mut self) {
        self.t += 0.002;
        let x = 0.6 + 0.1 * (self.t * 0.5).sin();
        let target = nalgebra::Isometry3::from_parts(
            nalgebra::Translation3::new(x, 0.1, 0.3),
            nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Vector3::x_axis(), std::f64::consts::PI),
        );
        if let Ok(q) = self.model.ik_nearest(&target, &self.q) {
            self.q = q;
        }
    }
}

fn run_loop(kind: Loop, seconds: f64, work: &mut Work) -> anyhow::Result<(Series, u64)> {
    let mut h = Series::new();
    let n = (seconds * 500.0) as u64;
    let mut missed = 0u64;
    if let Loop::Timer { spin_ns } = kind {
        let mut timer = PeriodicTimer::new(PERIOD_NS)?.with_spin_ns(spin_ns);
        for _ in 0..n {
            let tick = loop {
                match timer.wait() {
                    Ok(t) => break t,
                    Err(rt_config::timer::TimerError::Interrupted) => continue,
                    Err(e) => return Err(e.into()),
                }
            };
            h.record(tick.late_ns);
            missed += tick.missed;
            work.cycle();
        }
    } else {
        let mut last = monotonic_ns();
        for _ in 0..n {
            std::thread::sleep(std::time::Duration::from_nanos(PERIOD_NS));
            let now = monotonic_ns();
            let period = now - last;
            last = now;
            h.record(period.saturating_sub(PERIOD_NS));
            missed += (period / PERIOD_NS).saturating_sub(1);
            work.cycle();
        }
    }
    Ok((h, missed))
}

pub fn run(res: &mut Results, opts: &Opts) -> anyhow::Result<()> {
    let seconds = if opts.quick { 1.0 } else { 6.0 };
    // The loop runs on its own thread so that the harness's other settings stay as they were.
    type Row = (String, &'static str, Series, Map<String, serde_json::Value>);
    let handle = std::thread::spawn(move || -> anyhow::Result<(String, Vec<Row>)> {
        let rep = rt_config::rt::apply(&rt_config::RtConfig { priority: PRIORITY, cpus: vec![CPU], lock_memory: false });
        let note = format!(
            "servo: 500 Hz, {seconds} s per loop and round, spin variant {SPIN_US} µs; SCHED_FIFO {PRIORITY} on CPU {CPU}{}",
            if rep.warnings.is_empty() { String::new() } else { format!(" (not applied: {})", rep.warnings.join("; ")) }
        );
        let mut rows = Vec::new();
        let mut work = Work {
            model: ur_kinematics::UrModel::ur10e().with_tool(nalgebra::Isometry3::translation(0.0, 0.0, 0.232)),
            q: rt_config::SimConfig::default().q_initial_rad,
            t: 0.0,
        };
        for loaded in [false, true] {
            let stop = Arc::new(AtomicBool::new(false));
            let mut burners = Vec::new();
            if loaded {
                let cpus = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(2);
                for c in (0..cpus).filter(|c| *c != CPU) {
                    let s = stop.clone();
                    burners.push(std::thread::spawn(move || {
                        let _ = rt_config::rt::apply(&rt_config::RtConfig { priority: 0, cpus: vec![c], lock_memory: false });
                        let mut x = 0u64;
                        while !s.load(Ordering::Relaxed) {
                            x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
                            std::hint::black_box(x);
                        }
                    }));
                }
            }
            let suffix = if loaded { "/loaded" } else { "" };
            for kind in [Loop::Timer { spin_ns: 0 }, Loop::Timer { spin_ns: SPIN_US * 1_000 }, Loop::Sleep] {
                let (h, missed) = run_loop(kind, seconds, &mut work)?;
                let (name, imp) = match kind {
                    Loop::Timer { spin_ns: 0 } => (format!("servo/period_error{suffix}"), "ours"),
                    Loop::Timer { .. } => (format!("servo/period_error{suffix}/spin{SPIN_US}us"), "ours"),
                    Loop::Sleep => (format!("servo/period_error{suffix}"), "sleep-period"),
                };
                let mut m = Map::new();
                m.insert("missed_cycles".into(), missed.into());
                rows.push((name, imp, h, m));
            }
            stop.store(true, Ordering::Relaxed);
            for b in burners {
                let _ = b.join();
            }
        }
        Ok((note, rows))
    });
    let (note, rows) = handle.join().map_err(|_| anyhow::anyhow!("the servo loop thread panicked"))??;
    res.notes.push(note);
    for (name, imp, h, m) in rows {
        res.add(&name, imp, h, m);
    }
    for suffix in ["", "/loaded"] {
        let n = format!("servo/period_error{suffix}");
        res.pair(&n, &n, "sleep-period");
        res.pair(&format!("{n}/spin{SPIN_US}us"), &n, "sleep-period");
    }
    Ok(())
}

//! Servo loop timing: a 500 Hz loop doing the servo's per-cycle work (IK nearest the last target
//! for a moving TCP), on the absolute-deadline timer (`clock_nanosleep(TIMER_ABSTIME)`, what
//! hitch-servo uses), the same timer sleeping to `--spin-us` before each deadline and spinning
//! the rest (`servo.spin_us`), and a plain `sleep(period)` loop, idle and with the other core
//! loaded.
//! Period error = wake-up time − ideal deadline (timer) or actual − nominal period (sleep loop);
//! missed = whole periods lost. Reports p50/p99/p99.9/max.
//!
//! `./target/release/bench-servo-loop [--seconds 60] [--priority 80] [--cpu 0] [--spin-us 150]`

use clap::Parser;
use hdrhistogram::Histogram;
use hitch_telemetry::{fmt_ns, summarize};
use rt_config::clock::monotonic_ns;
use rt_config::timer::PeriodicTimer;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

#[derive(Debug, Parser)]
struct Args {
    /// Seconds per loop and scenario (6 runs in all).
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
    /// SCHED_FIFO priority for the loop thread (0 = SCHED_OTHER).
    #[arg(long, default_value_t = 80)]
    priority: i32,
    /// CPU the loop is pinned to; the load runs on the others.
    #[arg(long, default_value_t = 0)]
    cpu: usize,
    /// Spin before each deadline for the spinning variant, µs.
    #[arg(long, default_value_t = 150)]
    spin_us: u64,
}

#[derive(Debug, Clone, Copy)]
enum Loop {
    Timer { spin_ns: u64 },
    Sleep,
}

const PERIOD_NS: u64 = 2_000_000;

struct Work {
    model: ur_kinematics::UrModel,
    q: [f64; 6],
    t: f64,
}

impl Work {
    fn cycle(&mut self) {
        // The servo's per-cycle cost: one IK nearest the last target on a moving path.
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

fn run(kind: Loop, seconds: f64, work: &mut Work) -> anyhow::Result<(Histogram<u64>, u64)> {
    let mut h = Histogram::<u64>::new_with_bounds(1, 1_000_000_000, 3)?;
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
            h.record(tick.late_ns.max(1))?;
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
            h.record(period.saturating_sub(PERIOD_NS).max(1))?;
            missed += period / PERIOD_NS - 1;
            work.cycle();
        }
    }
    Ok((h, missed))
}

fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    let rep = rt_config::rt::apply(&rt_config::RtConfig { priority: a.priority, cpus: vec![a.cpu], lock_memory: true });
    println!("bench-servo-loop: 500 Hz, {} s per run; rt settings: {rep:?}", a.seconds);
    println!("{:<10} {:<16} {:>7} {:>10} {:>10} {:>10} {:>10} {:>7}", "load", "loop", "cycles", "p50", "p99", "p99.9", "max", "missed");
    let mut work = Work { model: ur_kinematics::UrModel::ur10e().with_tool(nalgebra::Isometry3::translation(0.0, 0.0, 0.232)), q: rt_config::SimConfig::default().q_initial_rad, t: 0.0 };
    for loaded in [false, true] {
        let stop = Arc::new(AtomicBool::new(false));
        let mut burners = Vec::new();
        if loaded {
            let cpus = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(2);
            for c in (0..cpus).filter(|c| *c != a.cpu) {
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
        for kind in [Loop::Timer { spin_ns: 0 }, Loop::Timer { spin_ns: a.spin_us * 1_000 }, Loop::Sleep] {
            let (h, missed) = run(kind, a.seconds, &mut work)?;
            let name = match kind {
                Loop::Timer { spin_ns: 0 } => "abs-deadline".to_string(),
                Loop::Timer { spin_ns } => format!("abs+spin {} µs", spin_ns / 1_000),
                Loop::Sleep => "sleep(period)".to_string(),
            };
            let (n, p50, _p90, p99, p999, max) = summarize(&h);
            println!(
                "{:<10} {:<16} {n:>7} {:>10} {:>10} {:>10} {:>10} {missed:>7}",
                if loaded { "other core" } else { "idle" },
                name,
                fmt_ns(p50),
                fmt_ns(p99),
                fmt_ns(p999),
                fmt_ns(max)
            );
        }
        stop.store(true, Ordering::Relaxed);
        for b in burners {
            let _ = b.join();
        }
    }
    Ok(())
}

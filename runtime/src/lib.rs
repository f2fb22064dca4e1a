//! What every robohitch process does before and around its loop.
//!
//! A process binary is `fn main() -> ExitCode { hitch_runtime::main("servo", ProcessId::Servo, run) }`:
//! this parses `--config F [--run-dir D] [--check-config]`, loads and validates the config (a bad
//! one exits 2 naming the key), applies the process's `[<name>.rt]` settings (warnings, never
//! fatal), opens the bus (dead-node cleanup) and the histogram set, then calls `run(&mut Context)`.
//! `run` returns when the bus reports a termination request; histograms are flushed on the way out.

use clap::Parser;
use hitch_bus::{Bus, Publisher};
use hitch_telemetry::StageHistograms;
use rt_config::clock::monotonic_ns;
use rt_config::{Config, RtConfig};
use shared_types::{services, HealthState, HeartbeatV3, ProcessId, Text64};
use std::path::PathBuf;

pub mod recovery;
pub mod sd_notify;
use std::process::ExitCode;

/// Command line shared by every process binary.
#[derive(Debug, Parser)]
pub struct ProcessArgs {
    /// The process set's TOML config.
    #[arg(long, default_value = "configs/sim.toml")]
    pub config: PathBuf,
    /// Run directory for histograms (set by `hitch up`); none = keep them in memory.
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Validate the config and exit (0 = valid).
    #[arg(long)]
    pub check_config: bool,
}

/// Everything a process loop needs.
pub struct Context {
    pub name: &'static str,
    pub id: ProcessId,
    pub config: Config,
    pub config_path: PathBuf,
    pub run_dir: Option<PathBuf>,
    pub bus: Bus,
    pub hist: StageHistograms,
}

impl Context {
    /// A context for tests and tools: given config, no run directory unless set.
    pub fn new(
        name: &'static str,
        id: ProcessId,
        config: Config,
        run_dir: Option<PathBuf>,
    ) -> anyhow::Result<Context> {
        let bus = Bus::open(&config.bus, &format!("{name}-{}", std::process::id()), id)?;
        let hist = StageHistograms::new(name, run_dir.as_deref())?;
        Ok(Context { name, id, config, config_path: PathBuf::new(), run_dir, bus, hist })
    }

    /// Periodic heartbeat publisher for this process.
    pub fn heartbeat(&self) -> anyhow::Result<Heartbeat> {
        Heartbeat::new(&self.bus, self.config.run.heartbeat_period_ms * 1_000_000)
    }

    /// Histogram flush schedule from `[run] histogram_flush_ms`.
    pub fn flush_schedule(&self) -> Every {
        Every::new(self.config.run.histogram_flush_ms * 1_000_000)
    }
}

/// The RT settings of process `name`.
pub fn rt_settings<'a>(config: &'a Config, name: &str) -> &'a RtConfig {
    match name {
        "capture" => &config.capture.rt,
        "perception" => &config.perception.rt,
        "inference" => &config.inference.rt,
        "sim" => &config.sim.rt,
        "expert" => &config.expert.rt,
        _ => &config.servo.rt,
    }
}

/// A deadline that repeats every `period_ns` (heartbeats, flushes, status).
#[derive(Debug, Clone, Copy)]
pub struct Every {
    period_ns: u64,
    next_ns: u64,
}

impl Every {
    pub fn new(period_ns: u64) -> Every {
        Every { period_ns, next_ns: 0 }
    }
    /// True at most once per period (and on the first call).
    pub fn due(&mut self, now_ns: u64) -> bool {
        if now_ns >= self.next_ns {
            self.next_ns = now_ns + self.period_ns;
            true
        } else {
            false
        }
    }
}

/// A process's heartbeat: state, detail and counters, published every period.
pub struct Heartbeat {
    publisher: Publisher<HeartbeatV3>,
    every: Every,
    pub state: HealthState,
    pub detail: Text64,
    pub inputs_received: u64,
    pub outputs_published: u64,
    pub errors: u64,
    pub last_input_seq: u64,
    pub deadline_misses: u64,
    /// systemd's watchdog: pinged from [`tick`](Self::tick), i.e. only while the loop that ticks
    /// makes progress.
    notifier: sd_notify::Notifier,
}

impl Heartbeat {
    pub fn new(bus: &Bus, period_ns: u64) -> anyhow::Result<Heartbeat> {
        Ok(Heartbeat {
            publisher: bus.publisher::<HeartbeatV3>(services::HEARTBEAT)?,
            every: Every::new(period_ns),
            state: HealthState::Starting,
            detail: Text64::default(),
            inputs_received: 0,
            outputs_published: 0,
            errors: 0,
            last_input_seq: 0,
            deadline_misses: 0,
            notifier: sd_notify::Notifier::from_env().unwrap_or_else(|_| sd_notify::Notifier::disabled()),
        })
    }

    pub fn set(&mut self, state: HealthState, detail: &str) {
        self.state = state;
        self.detail.set(detail);
    }

    /// Publishes when due, and pings systemd's watchdog when that is due. Allocation-free,
    /// non-blocking.
    pub fn tick(&mut self, now_ns: u64) -> Result<(), hitch_bus::PublishError> {
        self.notifier.watchdog(now_ns);
        if self.every.due(now_ns) {
            self.send_now()?;
        }
        Ok(())
    }

    pub fn send_now(&mut self) -> Result<(), hitch_bus::PublishError> {
        let (state, detail) = (self.state as u32, self.detail);
        let (i, o, e, l, d) = (self.inputs_received, self.outputs_published, self.errors, self.last_input_seq, self.deadline_misses);
        self.publisher.publish(|m| {
            m.header.t_capture_ns = monotonic_ns();
            m.pid = std::process::id();
            m.state = state;
            m.detail = detail;
            m.inputs_received = i;
            m.outputs_published = o;
            m.errors = e;
            m.last_input_seq = l;
            m.deadline_misses = d;
        })?;
        Ok(())
    }
}

/// Set by `hitch up` in every child's environment: the launcher's pid.
pub const LAUNCHER_PID_ENV: &str = "HITCH_LAUNCHER_PID";

/// Under `hitch up`: SIGTERM to this process when the launcher dies (PR_SET_PDEATHSIG), so the
/// set stops as on a normal shutdown (the servo stops the arm) instead of running unsupervised.
/// Errs when the launcher is already gone. Elsewhere (systemd, by hand): nothing.
pub fn stop_with_launcher() -> anyhow::Result<()> {
    let Ok(pid) = std::env::var(LAUNCHER_PID_ENV) else { return Ok(()) };
    let launcher: i32 = pid.trim().parse().map_err(|_| anyhow::anyhow!("{LAUNCHER_PID_ENV}={pid:?} is not a pid"))?;
    // SAFETY: prctl(PR_SET_PDEATHSIG) takes a signal number and changes only this process.
    if unsafe { libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM as libc::c_ulong, 0, 0, 0) } != 0 {
        anyhow::bail!("PR_SET_PDEATHSIG: {}", std::io::Error::last_os_error());
    }
    // The launcher may have died between fork and prctl: then no signal will ever come.
    // SAFETY: getppid has no preconditions.
    let parent = unsafe { libc::getppid() };
    if parent != launcher {
        anyhow::bail!("the launcher (pid {launcher}) is gone (parent now {parent}): not starting unsupervised");
    }
    Ok(())
}

/// The whole life of a process binary. Exit codes: 0 clean stop, 1 runtime failure, 2 bad
/// config or arguments.
pub fn main(
    name: &'static str,
    id: ProcessId,
    run: impl FnOnce(&mut Context) -> anyhow::Result<()>,
) -> ExitCode {
    let args = ProcessArgs::parse();
    let config = match Config::load(&args.config) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("hitch-{name}: {e}");
            return ExitCode::from(2);
        }
    };
    if args.check_config {
        println!("{}: config ok", args.config.display());
        return ExitCode::SUCCESS;
    }
    if let Err(e) = stop_with_launcher() {
        eprintln!("hitch-{name}: {e}");
        return ExitCode::from(1);
    }
    let report = rt_config::rt::apply(rt_settings(&config, name));
    for w in &report.warnings {
        eprintln!("hitch-{name}: warning: {w}");
    }
    let mut ctx = match Context::new(name, id, config, args.run_dir.clone()) {
        Ok(mut c) => {
            c.config_path = args.config.clone();
            c
        }
        Err(e) => {
            eprintln!("hitch-{name}: start-up failed: {e:#}");
            return ExitCode::from(1);
        }
    };
    // systemd (Type=notify): ready once the config, the bus and the histograms are up.
    let notifier = match sd_notify::Notifier::from_env() {
        Ok(n) => n,
        Err(e) => {
            eprintln!("hitch-{name}: warning: no systemd notifications: {e}");
            sd_notify::Notifier::disabled()
        }
    };
    notifier.notify("READY=1");
    if ctx.bus.dead_nodes_cleaned() > 0 {
        eprintln!("hitch-{name}: cleaned up {} dead node(s) of an earlier run", ctx.bus.dead_nodes_cleaned());
    }
    eprintln!(
        "hitch-{name}: started (pid {}, sched {}, cpus {:?}, mlock {})",
        std::process::id(),
        report.fifo_priority.map(|p| format!("FIFO {p}")).unwrap_or_else(|| "OTHER".into()),
        report.cpus,
        report.memory_locked
    );
    let result = run(&mut ctx);
    notifier.notify("STOPPING=1");
    if let Err(e) = ctx.hist.flush() {
        eprintln!("hitch-{name}: cannot write histograms: {e}");
    }
    match result {
        Ok(()) => {
            eprintln!("hitch-{name}: stopped");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("hitch-{name}: failed: {e:#}");
            ExitCode::from(1)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_fires_once_per_period() {
        let mut e = Every::new(100);
        assert!(e.due(0));
        assert!(!e.due(50));
        assert!(e.due(100));
        assert!(!e.due(199));
        assert!(e.due(250));
    }
}

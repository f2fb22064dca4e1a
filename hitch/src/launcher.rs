//! `hitch up`: starts the process set as child processes and supervises it.
//!
//! Semantics (the systemd units of `hitch units` have the same): each enabled process is started
//! in the order of `PROCESS_NAMES`; when one exits, its restart policy (`[launcher.restart]` or
//! its own `[<name>.restart]`) decides: `on-failure` restarts after a non-zero exit or a signal,
//! `always` after any exit, up to `max_restarts` within `restart_window_ms`, after an exponential
//! back-off; a process given up on stops the set (exit non-zero). A child whose heartbeats stop
//! for longer than `health_timeout_ms` (after its first) is hung: SIGKILLed, and its exit goes to
//! the restart policy (systemd's watchdog does the same with WATCHDOG=1). SIGTERM/SIGINT to the
//! launcher (or `--duration-s` running out) sends SIGTERM to every child (servo first: it is the
//! one that must bring the arm to rest), SIGKILL after `grace_period_ms`, then removes what dead
//! nodes left in shared memory. Health comes from the children's heartbeats.

use anyhow::{bail, Context as _};
use hitch_bus::{request_shutdown, shutdown_requested, Bus};
use rt_config::{Config, RestartPolicy, PROCESS_NAMES};
use serde::Serialize;
use shared_types::{services, HealthState, HeartbeatV3, ProcessId};
use std::collections::BTreeMap;
use std::fs::OpenOptions;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

#[derive(Debug, Clone)]
pub struct UpOptions {
    pub config_path: PathBuf,
    /// Use this run directory instead of `<run.dir>/<stamp>`.
    pub run_dir: Option<PathBuf>,
    /// Stop by itself after this long.
    pub duration: Option<Duration>,
    /// Print status lines and the latency summary.
    pub verbose: bool,
    /// Where the `hitch-<process>` binaries are (default: next to `hitch`).
    pub bin_dir: PathBuf,
    /// Stop the set when this process exits with status 0 by itself.
    pub until_exit: Option<String>,
    /// Override the config's action source (which of `[inference]` and `[expert]` is enabled).
    pub action_source: Option<ActionSource>,
    /// Dotted `KEY=VALUE` settings on top of the config (e.g. `sim.seed=10001`).
    pub sets: Vec<String>,
}

/// Who chooses the actions: the learned policy (`hitch-inference`) or the scripted expert.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActionSource {
    Model,
    Expert,
}

/// The config the set runs with: the file's, with the action source overridden and `sets`
/// applied when asked, written to `<run_dir>/config.toml` (the run directory records what ran)
/// and validated.
pub fn effective_config(path: &Path, source: Option<ActionSource>, sets: &[String], run_dir: &Path) -> anyhow::Result<(Config, PathBuf)> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let text = if source.is_none() && sets.is_empty() {
        text
    } else {
        let mut v: toml::Table = toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        if let Some(src) = source {
            for (section, on) in [("inference", src == ActionSource::Model), ("expert", src == ActionSource::Expert)] {
                let t = v.entry(section).or_insert_with(|| toml::Value::Table(toml::Table::new()));
                if let Some(t) = t.as_table_mut() {
                    t.insert("enabled".into(), toml::Value::Boolean(on));
                }
            }
        }
        crate::apply_sets(&mut v, sets)?;
        format!("# {} with `hitch up` settings: action source {source:?}, {sets:?}.\n{}", path.display(), toml::to_string(&v)?)
    };
    let out = run_dir.join("config.toml");
    std::fs::write(&out, &text).with_context(|| format!("writing {}", out.display()))?;
    let cfg = Config::parse(&text, path)?;
    Ok((cfg, std::fs::canonicalize(&out)?))
}

/// The hitch as the simulated cell's ground truth shows it when the action source is done
/// (`<run_dir>/verdict.json`): the checker's diagram on the rope's centreline.
#[derive(Debug, Clone, Serialize)]
pub struct Verdict {
    pub formed: bool,
    pub valid: bool,
    pub winding_turns: Option<f64>,
    pub tail_m: Option<f64>,
    pub crossings: Option<usize>,
    pub sim_time_s: f64,
}

/// Reads the newest ground truth (waiting up to `timeout` for one) and checks the hitch.
fn verdict(bus: &Bus, timeout: Duration) -> anyhow::Result<Option<Verdict>> {
    let sub = bus.subscriber::<shared_types::SimGroundTruthV2>(services::SIM_GROUND_TRUTH)?;
    let t0 = Instant::now();
    let mut gt: Box<shared_types::SimGroundTruthV2> = Box::new(unsafe { std::mem::zeroed() });
    let mut got = false;
    while t0.elapsed() < timeout {
        sub.wait(Duration::from_millis(50))?;
        while let Some(g) = sub.receive()? {
            *gt = *g;
            got = true;
        }
        if got {
            break;
        }
    }
    if !got {
        return Ok(None);
    }
    let d = hitch_demos::expert::RopeView::from_ground_truth(&gt).and_then(|v| hitch_demos::expert::diagram(&v));
    Ok(Some(Verdict {
        formed: d.as_ref().is_some_and(|d| d.valid && d.half_hitch),
        valid: d.as_ref().is_some_and(|d| d.valid),
        winding_turns: d.as_ref().map(|d| d.winding_turns),
        tail_m: d.as_ref().and_then(|d| d.tail_m),
        crossings: d.as_ref().map(|d| d.crossings.len()),
        sim_time_s: gt.t_sim_s,
    }))
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ChildState {
    Running,
    WaitingToRestart,
    Exited,
    GaveUp,
}

struct Supervised {
    name: &'static str,
    id: ProcessId,
    policy: RestartPolicy,
    child: Option<Child>,
    pid: u32,
    restarts: u32,
    /// When each restart happened (those within the policy's window count against it).
    restart_times: Vec<Instant>,
    /// Times it was killed as hung.
    hangs: u32,
    state: ChildState,
    restart_at: Option<Instant>,
    last_exit: Option<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ProcessStatus {
    pub name: String,
    pub pid: u32,
    pub state: ChildState,
    pub restarts: u32,
    /// Times it was SIGKILLed as hung (no heartbeat within the health timeout).
    pub hangs: u32,
    pub last_exit: Option<String>,
    pub health: String,
    pub detail: String,
    pub heartbeat_age_ms: Option<u64>,
    pub healthy: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct SetStatus {
    pub run_dir: String,
    pub launcher_pid: u32,
    pub uptime_s: f64,
    pub processes: Vec<ProcessStatus>,
}

#[derive(Debug, Clone)]
struct Health {
    state: HealthState,
    detail: String,
    pid: u32,
    seen: Instant,
}

/// Result of a supervised run.
#[derive(Debug)]
pub struct UpOutcome {
    pub run_dir: PathBuf,
    /// True when every child stopped cleanly at shutdown and none gave up.
    pub clean: bool,
    /// A process exhausted its restart policy (the set was stopped for it).
    pub gave_up: bool,
    pub shutdown_took: Duration,
}

fn process_id(name: &str) -> ProcessId {
    match name {
        "capture" => ProcessId::Capture,
        "perception" => ProcessId::Perception,
        "inference" => ProcessId::Inference,
        "sim" => ProcessId::Sim,
        "expert" => ProcessId::Expert,
        _ => ProcessId::Servo,
    }
}

/// `<run.dir>/<YYYYmmdd-HHMMSS>-<pid>` plus a `latest` link next to it.
pub(crate) fn new_run_dir(base: &Path) -> anyhow::Result<PathBuf> {
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH)?.as_secs() as libc::time_t;
    // SAFETY: gmtime_r writes into the provided tm.
    let mut tm: libc::tm = unsafe { core::mem::zeroed() };
    unsafe { libc::gmtime_r(&secs, &mut tm) };
    let name = format!(
        "{:04}{:02}{:02}-{:02}{:02}{:02}-{}",
        tm.tm_year + 1900,
        tm.tm_mon + 1,
        tm.tm_mday,
        tm.tm_hour,
        tm.tm_min,
        tm.tm_sec,
        std::process::id()
    );
    let dir = base.join(&name);
    std::fs::create_dir_all(&dir).with_context(|| format!("creating run directory {}", dir.display()))?;
    let latest = base.join("latest");
    let _ = std::fs::remove_file(&latest);
    let _ = std::os::unix::fs::symlink(&name, &latest);
    Ok(dir)
}

/// `<run_dir>/launcher_events.jsonl`: one line per supervision event (`spawn`, `exit`, `hung`,
/// `gave_up`, `stop`), stamped with CLOCK_MONOTONIC ns so a tool on the same machine can line
/// the launcher's actions up with its own (hitch faults measures restarts with it).
pub const EVENTS_FILE: &str = "launcher_events.jsonl";

/// `hitch up`'s exit status when a process exhausted its restart policy (1: another unclean
/// stop; 3: the episode's tie did not form).
pub const GAVE_UP_EXIT: u8 = 4;

fn event(run_dir: &Path, name: &str, what: &str, pid: u32, detail: &str) {
    use std::io::Write as _;
    let line = serde_json::json!({ "t_ns": rt_config::clock::monotonic_ns(), "process": name, "event": what, "pid": pid, "detail": detail });
    if let Ok(mut f) = OpenOptions::new().create(true).append(true).open(run_dir.join(EVENTS_FILE)) {
        let _ = writeln!(f, "{line}");
    }
}

fn spawn(
    s: &mut Supervised,
    opts: &UpOptions,
    config_abs: &Path,
    run_dir: &Path,
) -> anyhow::Result<()> {
    let bin = opts.bin_dir.join(format!("hitch-{}", s.name));
    if !bin.is_file() {
        bail!("{} not found (build the workspace binaries: cargo build --workspace --bins)", bin.display());
    }
    let log_path = run_dir.join("logs").join(format!("{}.log", s.name));
    let log = OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("opening {}", log_path.display()))?;
    let child = Command::new(&bin)
        .arg("--config")
        .arg(config_abs)
        .arg("--run-dir")
        .arg(run_dir)
        // The child stops when this launcher dies (hitch_runtime::stop_with_launcher); systemd's
        // notification socket is the launcher's, never a child's.
        .env(hitch_runtime::LAUNCHER_PID_ENV, std::process::id().to_string())
        .env_remove("NOTIFY_SOCKET")
        .env_remove("WATCHDOG_USEC")
        .env_remove("WATCHDOG_PID")
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .spawn()
        .with_context(|| format!("starting {}", bin.display()))?;
    s.pid = child.id();
    s.child = Some(child);
    s.state = ChildState::Running;
    s.restart_at = None;
    event(run_dir, s.name, "spawn", s.pid, "");
    Ok(())
}

fn describe_exit(status: std::process::ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(c), _) => format!("exit {c}"),
        (None, Some(sig)) => format!("signal {sig}"),
        _ => "unknown".into(),
    }
}

fn status_of(set: &[Supervised], health: &BTreeMap<ProcessId, Health>, timeout: Duration, run_dir: &Path, start: Instant) -> SetStatus {
    let now = Instant::now();
    let processes = set
        .iter()
        .map(|s| {
            let h = health.get(&s.id).filter(|h| h.pid == s.pid);
            let age = h.map(|h| now.duration_since(h.seen));
            ProcessStatus {
                name: s.name.to_string(),
                pid: s.pid,
                state: s.state,
                restarts: s.restarts,
                hangs: s.hangs,
                last_exit: s.last_exit.clone(),
                health: h.map(|h| h.state.name().to_string()).unwrap_or_else(|| "no heartbeat".into()),
                detail: h.map(|h| h.detail.clone()).unwrap_or_default(),
                heartbeat_age_ms: age.map(|a| a.as_millis() as u64),
                healthy: s.state == ChildState::Running && age.is_some_and(|a| a <= timeout),
            }
        })
        .collect();
    SetStatus {
        run_dir: run_dir.display().to_string(),
        launcher_pid: std::process::id(),
        uptime_s: now.duration_since(start).as_secs_f64(),
        processes,
    }
}

pub fn format_status(st: &SetStatus) -> String {
    st.processes
        .iter()
        .map(|p| {
            let age = p.heartbeat_age_ms.map(|a| format!("{a} ms")).unwrap_or_else(|| "-".into());
            format!(
                "  {:<11} pid {:<7} {:<18} restarts {:<2} heartbeat {:>7}  {}{}",
                p.name,
                p.pid,
                format!("{:?}", p.state).to_lowercase(),
                p.restarts,
                age,
                p.health,
                if p.detail.is_empty() { String::new() } else { format!(": {}", p.detail) }
            )
        })
        .collect::<Vec<_>>()
        .join("\n")
}

fn write_status(run_dir: &Path, st: &SetStatus) {
    let tmp = run_dir.join(".status.json.tmp");
    if let Ok(text) = serde_json::to_string_pretty(st) {
        if std::fs::write(&tmp, text).is_ok() {
            let _ = std::fs::rename(&tmp, run_dir.join("status.json"));
        }
    }
}

fn send_signal(pid: u32, sig: libc::c_int) {
    if pid > 0 {
        // SAFETY: plain syscall on a child pid we own.
        unsafe { libc::kill(pid as libc::pid_t, sig) };
    }
}

/// Runs the process set until SIGTERM/SIGINT or `opts.duration`.
pub fn up(opts: &UpOptions) -> anyhow::Result<UpOutcome> {
    let file_config = Config::load(&opts.config_path)?;
    let run_dir = match &opts.run_dir {
        Some(d) => {
            std::fs::create_dir_all(d)?;
            d.clone()
        }
        None => new_run_dir(&file_config.run.dir)?,
    };
    let (config, config_abs) = effective_config(&opts.config_path, opts.action_source, &opts.sets, &run_dir)?;
    std::fs::create_dir_all(run_dir.join("logs"))?;
    let bus = Bus::open(&config.bus, &format!("hitch-launcher-{}", std::process::id()), ProcessId::Launcher)?;
    let heartbeats = bus.subscriber::<HeartbeatV3>(services::HEARTBEAT)?;
    let mut own_heartbeat = hitch_runtime::Heartbeat::new(&bus, config.run.heartbeat_period_ms * 1_000_000)?;
    own_heartbeat.set(HealthState::Ok, "supervising");

    let mut set: Vec<Supervised> = PROCESS_NAMES
        .iter()
        .filter(|n| config.enabled(n))
        .map(|&name| Supervised {
            name,
            id: process_id(name),
            policy: config.restart_policy(name),
            child: None,
            pid: 0,
            restarts: 0,
            restart_times: Vec::new(),
            hangs: 0,
            state: ChildState::Exited,
            restart_at: None,
            last_exit: None,
        })
        .collect();
    if opts.verbose {
        println!("hitch up: run directory {}", run_dir.display());
    }
    for s in set.iter_mut() {
        spawn(s, opts, &config_abs, &run_dir)?;
    }

    let start = Instant::now();
    let health_timeout = Duration::from_millis(config.launcher.health_timeout_ms);
    let mut health: BTreeMap<ProcessId, Health> = BTreeMap::new();
    let mut status_every = hitch_runtime::Every::new(config.launcher.status_period_ms * 1_000_000);
    let mut cleanup_every = hitch_runtime::Every::new(1_000_000_000);

    let mut finished = false;
    if let Some(name) = &opts.until_exit {
        anyhow::ensure!(set.iter().any(|s| s.name == name.as_str()), "--until-exit {name}: no such enabled process in this config");
    }
    loop {
        if shutdown_requested() {
            break;
        }
        if finished {
            // The action source is done: judge the hitch on the cell's ground truth (when there
            // is a simulated cell) before the set stops.
            if config.sim.enabled {
                match verdict(&bus, Duration::from_secs(2)) {
                    Ok(Some(v)) => {
                        std::fs::write(run_dir.join("verdict.json"), serde_json::to_string_pretty(&v)?)?;
                    }
                    Ok(None) => eprintln!("hitch up: no ground truth from the simulated cell: no verdict"),
                    Err(e) => eprintln!("hitch up: verdict: {e:#}"),
                }
            }
            request_shutdown();
            break;
        }
        if opts.duration.is_some_and(|d| start.elapsed() >= d) {
            request_shutdown();
            break;
        }
        heartbeats.wait(Duration::from_millis(20))?;
        while let Some(hb) = heartbeats.receive()? {
            health.insert(
                hb.header.source_id(),
                Health {
                    state: HealthState::from_u32(hb.state),
                    detail: hb.detail.as_str().to_string(),
                    pid: hb.pid,
                    seen: Instant::now(),
                },
            );
        }
        let now = Instant::now();
        let mut gave_up = false;
        for s in set.iter_mut() {
            // A hang is a failure: a child whose heartbeats stopped (after its first one, so a
            // slow start-up is not a hang) is SIGKILLed, and its exit goes to the restart policy
            // like any other, as systemd's watchdog would.
            if let (Some(child), Some(h)) = (s.child.as_mut(), health.get(&s.id)) {
                if h.pid == s.pid && now.duration_since(h.seen) > health_timeout {
                    eprintln!(
                        "hitch up: {} (pid {}) sent no heartbeat for {:?} (health timeout {:?}): hung; SIGKILL",
                        s.name,
                        s.pid,
                        now.duration_since(h.seen),
                        health_timeout
                    );
                    let _ = child.kill();
                    event(&run_dir, s.name, "hung", s.pid, &format!("no heartbeat for {} ms", now.duration_since(h.seen).as_millis()));
                    let _ = child.wait();
                    s.hangs += 1;
                }
            }
            if let Some(child) = s.child.as_mut() {
                if let Some(exit) = child.try_wait()? {
                    let how = describe_exit(exit);
                    event(&run_dir, s.name, "exit", s.pid, &how);
                    if exit.success() && opts.until_exit.as_deref() == Some(s.name) {
                        eprintln!("hitch up: {} (pid {}) finished; stopping the set", s.name, s.pid);
                        finished = true;
                    }
                    s.child = None;
                    s.last_exit = Some(how.clone());
                    let window = Duration::from_millis(s.policy.restart_window_ms);
                    s.restart_times.retain(|t| now.duration_since(*t) < window);
                    let in_window = s.restart_times.len() as u32;
                    if s.policy.should_restart(exit.success(), in_window) {
                        let delay = Duration::from_millis(s.policy.backoff_for(in_window + 1));
                        s.state = ChildState::WaitingToRestart;
                        s.restart_at = Some(now + delay);
                        eprintln!("hitch up: {} (pid {}) ended with {how}; restart in {delay:?}", s.name, s.pid);
                    } else {
                        s.state = if exit.success() { ChildState::Exited } else { ChildState::GaveUp };
                        if s.state == ChildState::GaveUp {
                            event(&run_dir, s.name, "gave_up", s.pid, &format!("{} restarts, {in_window} within {window:?}", s.restarts));
                        }
                        gave_up |= s.state == ChildState::GaveUp;
                        eprintln!(
                            "hitch up: {} (pid {}) ended with {how}; not restarted ({} restarts so far, {in_window} within {window:?}, policy {:?})",
                            s.name, s.pid, s.restarts, s.policy.policy
                        );
                    }
                }
            }
            if s.state == ChildState::WaitingToRestart && s.restart_at.is_some_and(|t| t <= now) {
                // Resources the dead child left behind go first, so the new one starts clean.
                bus.cleanup_dead_nodes();
                s.restarts += 1;
                s.restart_times.push(now);
                spawn(s, opts, &config_abs, &run_dir)?;
                eprintln!("hitch up: restarted {} (restart {}), pid {}", s.name, s.restarts, s.pid);
            }
        }
        if gave_up {
            // A process the policy gave up on: the set cannot go on without it.
            eprintln!("hitch up: a process was given up on; stopping the set");
            request_shutdown();
            break;
        }
        let mono = rt_config::clock::monotonic_ns();
        if cleanup_every.due(mono) {
            bus.cleanup_dead_nodes();
        }
        let running = set.iter().filter(|s| s.state == ChildState::Running).count();
        own_heartbeat.detail.set(&format!("{running}/{} running", set.len()));
        let _ = own_heartbeat.tick(mono);
        if status_every.due(mono) {
            let st = status_of(&set, &health, health_timeout, &run_dir, start);
            write_status(&run_dir, &st);
            if opts.verbose {
                println!("hitch up: t = {:.1} s\n{}", st.uptime_s, format_status(&st));
            }
        }
    }

    // Shutdown: servo first (reverse start order), then wait for all, SIGKILL after the grace.
    let t_stop = Instant::now();
    event(&run_dir, "launcher", "stop", std::process::id(), "");
    own_heartbeat.set(HealthState::Stopping, "stopping the process set");
    let _ = own_heartbeat.send_now();
    for s in set.iter().rev() {
        if s.child.is_some() {
            send_signal(s.pid, libc::SIGTERM);
        }
    }
    let grace = Duration::from_millis(config.launcher.grace_period_ms);
    let mut clean = set.iter().all(|s| s.state != ChildState::GaveUp);
    loop {
        let mut alive = 0;
        for s in set.iter_mut() {
            if let Some(child) = s.child.as_mut() {
                match child.try_wait()? {
                    Some(exit) => {
                        if !exit.success() {
                            clean = false;
                        }
                        s.last_exit = Some(describe_exit(exit));
                        s.state = ChildState::Exited;
                        s.child = None;
                    }
                    None => alive += 1,
                }
            }
        }
        if alive == 0 {
            break;
        }
        if t_stop.elapsed() > grace {
            for s in set.iter_mut() {
                if let Some(mut child) = s.child.take() {
                    eprintln!("hitch up: {} (pid {}) ignored SIGTERM for {grace:?}; SIGKILL", s.name, s.pid);
                    let _ = child.kill();
                    let _ = child.wait();
                    s.state = ChildState::Exited;
                    s.last_exit = Some("killed".into());
                    clean = false;
                }
            }
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    bus.cleanup_dead_nodes();
    let shutdown_took = t_stop.elapsed();
    let st = status_of(&set, &health, health_timeout, &run_dir, start);
    write_status(&run_dir, &st);
    if opts.verbose {
        println!("hitch up: stopped in {shutdown_took:?}\n{}", format_status(&st));
    }
    drop(heartbeats);
    drop(own_heartbeat);
    drop(bus);
    // The set is down: remove the domain's persistent segment too, unless another tool (say a
    // `hitch status`) still has a node in it.
    let _ = hitch_bus::remove_idle_domain(&config.bus);
    let leftover = hitch_bus::domain_files(&config.bus);
    if !leftover.is_empty() {
        eprintln!("hitch up: warning: bus resources left after shutdown: {leftover:?}");
    }
    let gave_up = set.iter().any(|s| s.state == ChildState::GaveUp);
    Ok(UpOutcome { run_dir, clean, gave_up, shutdown_took })
}

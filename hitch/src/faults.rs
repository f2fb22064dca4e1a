//! `hitch faults --runs N --out DIR`: fault injection into the live process set.
//!
//! Each run starts a fresh set (`hitch up` as a child, on its own bus domain and RTDE ports, the
//! simulated cell's seed = `--seed` + run), waits until the arm moves in an action, injects one
//! fault at a random moment of it, watches, stops the set and judges. What the set does is seen
//! from outside: an RTDE client of its own on the controller (joint speeds at 500 Hz), a bus
//! node listening to heartbeats, actions and the servo's status, the launcher's event log
//! (`launcher_events.jsonl`, CLOCK_MONOTONIC), the servo's long-cycle log
//! (`servo_cycles.<pid>.json`) and `/dev/shm`.
//!
//! Faults: SIGKILL and SIGSTOP of capture, perception, the action source, the servo and the
//! launcher itself; an RTDE link cut (the servo talks to the controller through a TCP relay
//! that this tool cuts for a second); a corrupt model at start; a bad config; and the restart
//! limit (K kills give K + 1 incarnations, the next one gives up with hitch up's give-up
//! status). Writes `DIR/report.md` (fault × outcome) and `DIR/report.json` (every run).

use anyhow::{bail, Context as _};
use hitch_bus::Bus;
use rt_config::clock::monotonic_ns;
use serde::Serialize;
use shared_types::{services, ActionKind, ActionStatus, ActionV2, ExecOutcome, ExecPhase, ExecutionStatusV2, HeartbeatV3, ProcessId};
use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::net::{Shutdown, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// A joint speed under this (rad/s, every joint) is still.
pub const STILL_RAD_S: f64 = 0.01;
/// Still means still for this long across consecutive packages.
pub const STILL_FOR_NS: u64 = 100_000_000;
/// Consecutive packages: no gap between two longer than this.
const MAX_PACKAGE_GAP_NS: u64 = 20_000_000;
/// The arm must be still within this of its source's (or servo's) death: the servo's
/// heartbeat timeout plus the deceleration.
pub const STILL_WITHIN_MS: f64 = 600.0;

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Target {
    Capture,
    Perception,
    Source,
    Servo,
    Launcher,
}

impl Target {
    fn name(self) -> &'static str {
        match self {
            Target::Capture => "capture",
            Target::Perception => "perception",
            Target::Source => "source",
            Target::Servo => "servo",
            Target::Launcher => "launcher",
        }
    }
    const ALL: [Target; 5] = [Target::Capture, Target::Perception, Target::Source, Target::Servo, Target::Launcher];
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Fault {
    Kill(Target),
    Hang(Target),
    RtdeCut,
    CorruptModel,
    BadConfig,
    RestartLimit,
}

impl Fault {
    pub fn name(self) -> String {
        match self {
            Fault::Kill(t) => format!("kill-{}", t.name()),
            Fault::Hang(t) => format!("hang-{}", t.name()),
            Fault::RtdeCut => "rtde-cut".into(),
            Fault::CorruptModel => "corrupt-model".into(),
            Fault::BadConfig => "bad-config".into(),
            Fault::RestartLimit => "restart-limit".into(),
        }
    }

    pub fn all() -> Vec<Fault> {
        let mut v: Vec<Fault> = Target::ALL.iter().map(|&t| Fault::Kill(t)).collect();
        v.extend(Target::ALL.iter().map(|&t| Fault::Hang(t)));
        v.extend([Fault::RtdeCut, Fault::CorruptModel, Fault::BadConfig, Fault::RestartLimit]);
        v
    }

    pub fn parse(s: &str) -> anyhow::Result<Fault> {
        Fault::all().into_iter().find(|f| f.name() == s).with_context(|| format!("unknown fault {s:?}; known: {}", Fault::all().iter().map(|f| f.name()).collect::<Vec<_>>().join(", ")))
    }

    /// What it says about the set, for the report.
    fn expectation(self) -> &'static str {
        match self {
            Fault::Kill(Target::Source) | Fault::Hang(Target::Source) => "arm still ≤ 600 ms, holds until the successor's recovery, episode goes on",
            Fault::Kill(Target::Servo) | Fault::Hang(Target::Servo) => "arm still ≤ 600 ms (controller watchdog), holds until a recovery, episode goes on",
            Fault::Kill(Target::Launcher) => "every child stops, the arm first; shared memory clean",
            Fault::Hang(Target::Launcher) => "the set runs on unsupervised; resumes supervising",
            Fault::Kill(_) | Fault::Hang(_) => "servo keeps 500 Hz; the action in flight completes; restarted",
            Fault::RtdeCut => "arm still ≤ 600 ms (controller watchdog), reconnects, episode goes on",
            Fault::CorruptModel => "inference Fault naming the problem, no action, the arm never moves",
            Fault::BadConfig => "hitch up refuses with the key named, starts nothing",
            Fault::RestartLimit => "K kills → K + 1 incarnations; the next gives up (exit 4)",
        }
    }
}

#[derive(Debug, Clone)]
pub struct FaultsOptions {
    pub config: PathBuf,
    pub out: PathBuf,
    pub runs: usize,
    pub only: Vec<Fault>,
    pub seed: u64,
    /// Where `hitch` and the process binaries are.
    pub bin_dir: PathBuf,
    /// `model` or `expert` (passed to `hitch up --action-source`); `None`: the config's.
    pub action_source: Option<String>,
}

/// One run's measurements and verdict.
#[derive(Debug, Clone, Default, Serialize)]
pub struct RunResult {
    pub fault: String,
    pub run: usize,
    pub seed: u64,
    pub run_dir: String,
    pub ok: bool,
    pub failures: Vec<String>,
    pub notes: Vec<String>,
    /// The arm was moving when the fault hit.
    pub moving_at_fault: Option<bool>,
    /// The fault, after the action's motion began, ms.
    pub fault_into_motion_ms: Option<f64>,
    /// Every joint under 0.01 rad/s for ≥ 100 ms (consecutive packages), from the fault, ms.
    pub still_after_ms: Option<f64>,
    /// The arm moved again before any new valid action was published.
    pub moved_without_new_action: Option<bool>,
    /// The first new action (seq beyond the one in flight) the servo accepted, from the fault.
    pub next_action_after_ms: Option<f64>,
    /// The servo back at the observation pose (a recovery done), from the fault, ms.
    pub recovered_after_ms: Option<f64>,
    /// Hangs: the launcher's SIGKILL, from the SIGSTOP, ms.
    pub hung_kill_after_ms: Option<f64>,
    /// The launcher started the successor, from the fault, ms.
    pub restarted_after_ms: Option<f64>,
    /// The successor's first heartbeat, from the fault, ms.
    pub ready_after_ms: Option<f64>,
    /// Distinct pids of the faulted process over the run.
    pub incarnations: Option<usize>,
    /// The servo's cycles over its period within 5 s of the fault, and of those the ones a
    /// probe thread saw the machine stall at the same moment.
    pub servo_long_cycles: Option<usize>,
    pub servo_long_cycles_in_stalls: Option<usize>,
    /// An action seq executed twice or out of order.
    pub repeated_action: Option<bool>,
    pub shm_before: usize,
    pub shm_after: usize,
    /// Histograms of the killed process's incarnations kept (files) and merged (`hitch latency`).
    pub histogram_files: Option<usize>,
    pub exit_code: Option<i32>,
    pub elapsed_s: f64,
}

fn shm_count() -> usize {
    std::fs::read_dir("/dev/shm").map(|d| d.count()).unwrap_or(0)
}

/// `n` free TCP ports on 127.0.0.1 (bound then released; the set binds them next).
fn free_ports(n: usize) -> anyhow::Result<Vec<u16>> {
    let ls: Vec<TcpListener> = (0..n).map(|_| TcpListener::bind("127.0.0.1:0")).collect::<Result<_, _>>()?;
    Ok(ls.iter().map(|l| l.local_addr().map(|a| a.port())).collect::<Result<_, _>>()?)
}

/// xorshift64*: the runs' random moments, reproducible from `--seed`.
struct Rng(u64);
impl Rng {
    fn next_f64(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 11) as f64 / (1u64 << 53) as f64
    }
}

// ---------------------------------------------------------------------------------------------
// Watching the set from outside.

#[derive(Debug, Default)]
struct Seen {
    /// (t, max |qd|) per RTDE package.
    arm: Vec<(u64, f64)>,
    /// First heartbeat per (source, pid).
    first_beat: BTreeMap<(u32, u32), u64>,
    last_beat: BTreeMap<(u32, u32), u64>,
    /// Latest heartbeat detail per source.
    detail: BTreeMap<u32, (u32, String)>,
    /// (t, seq, kind, status) of every action published.
    actions: Vec<(u64, u64, u32, u32)>,
    /// (t, action_seq, outcome, phase, servo pid's incarnation) whenever one of them changes.
    statuses: Vec<(u64, u64, u32, u32, u64)>,
}

impl Seen {
    fn pid_of(&self, source: ProcessId) -> Option<u32> {
        let s = source as u32;
        self.last_beat.iter().filter(|((src, _), _)| *src == s).max_by_key(|(_, t)| **t).map(|((_, p), _)| *p)
    }
    fn pids_of(&self, source: ProcessId) -> Vec<(u32, u64)> {
        let s = source as u32;
        let mut v: Vec<(u32, u64)> = self.first_beat.iter().filter(|((src, _), _)| *src == s).map(|((_, p), t)| (*p, *t)).collect();
        v.sort_by_key(|x| x.1);
        v
    }
    fn moving_since(&self, since_ns: u64) -> bool {
        self.arm.iter().rev().take_while(|(t, _)| *t >= since_ns).any(|(_, v)| *v > STILL_RAD_S)
    }
    /// The status that was current at `t`.
    fn status_at(&self, t: u64) -> Option<(u64, u32, u32)> {
        self.statuses.iter().rev().find(|s| s.0 <= t).map(|s| (s.1, s.2, s.3))
    }
}

struct Watch {
    seen: Arc<Mutex<Seen>>,
    stop: Arc<AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl Watch {
    fn start(bus: rt_config::BusConfig, rtde_port: u16) -> Watch {
        let seen = Arc::new(Mutex::new(Seen::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let mut threads = Vec::new();
        {
            let (seen, stop) = (seen.clone(), stop.clone());
            threads.push(std::thread::spawn(move || observe_arm(rtde_port, &seen, &stop)));
        }
        {
            let (seen, stop) = (seen.clone(), stop.clone());
            threads.push(std::thread::spawn(move || {
                if let Err(e) = listen_bus(&bus, &seen, &stop) {
                    eprintln!("hitch faults: bus watcher: {e:#}");
                }
            }));
        }
        Watch { seen, stop, threads }
    }

    fn seen(&self) -> std::sync::MutexGuard<'_, Seen> {
        self.seen.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn finish(mut self) -> Seen {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
        std::mem::take(&mut *self.seen())
    }
}

/// An RTDE client of its own on the controller: every package's joint speeds.
fn observe_arm(port: u16, seen: &Mutex<Seen>, stop: &AtomicBool) {
    use hitch_rtde::client::RtdeClient;
    use hitch_rtde::codec::Value;
    while !stop.load(Ordering::Relaxed) {
        let mut c = match RtdeClient::connect("127.0.0.1", port, Duration::from_millis(500)) {
            Ok(c) => c,
            Err(_) => {
                std::thread::sleep(Duration::from_millis(100));
                continue;
            }
        };
        let recipe = match c.negotiate_protocol().and_then(|_| c.setup_outputs(500.0, &["timestamp", "actual_qd"])) {
            Ok(r) => r,
            Err(_) => {
                std::thread::sleep(Duration::from_millis(100));
                continue;
            }
        };
        if c.start().is_err() {
            continue;
        }
        let mut vals = vec![Value::Double(0.0), Value::Vector6d([0.0; 6])];
        while !stop.load(Ordering::Relaxed) {
            match c.receive(&recipe, &mut vals, Duration::from_millis(200)) {
                Ok(()) => {
                    let t = monotonic_ns();
                    if let Value::Vector6d(qd) = vals[1] {
                        let m = qd.iter().fold(0.0f64, |m, v| m.max(v.abs()));
                        seen.lock().unwrap_or_else(|p| p.into_inner()).arm.push((t, m));
                    }
                }
                Err(hitch_rtde::client::ClientError::Timeout(_)) => {}
                Err(_) => break,
            }
        }
    }
}

fn listen_bus(cfg: &rt_config::BusConfig, seen: &Mutex<Seen>, stop: &AtomicBool) -> anyhow::Result<()> {
    let bus = Bus::open(cfg, &format!("hitch-faults-{}", std::process::id()), ProcessId::Tool)?;
    let hb = bus.subscriber::<HeartbeatV3>(services::HEARTBEAT)?;
    let st = bus.subscriber::<ExecutionStatusV2>(services::EXEC_STATUS)?;
    let act = bus.subscriber::<ActionV2>(services::ACTION)?;
    let mut last_status = (u64::MAX, u32::MAX, u32::MAX, u64::MAX);
    while !stop.load(Ordering::Relaxed) {
        hb.wait(Duration::from_millis(5))?;
        let now = monotonic_ns();
        let mut s = seen.lock().unwrap_or_else(|p| p.into_inner());
        while let Some(h) = hb.receive()? {
            let key = (h.header.source, h.pid);
            s.first_beat.entry(key).or_insert(now);
            s.last_beat.insert(key, now);
            s.detail.insert(h.header.source, (h.state, h.detail.as_str().to_string()));
        }
        while let Some(x) = st.receive()? {
            let cur = (x.action_seq, x.outcome, x.phase, x.header.incarnation);
            if cur != last_status {
                s.statuses.push((now, x.action_seq, x.outcome, x.phase, x.header.incarnation));
                last_status = cur;
            }
        }
        while let Some(a) = act.receive()? {
            s.actions.push((now, a.header.seq, a.kind, a.status));
        }
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// The RTDE relay the link cut happens in.

struct Relay {
    port: u16,
    cut: Arc<AtomicBool>,
    stop: Arc<AtomicBool>,
    conns: Arc<Mutex<Vec<TcpStream>>>,
}

impl Relay {
    fn start(upstream: u16) -> anyhow::Result<Relay> {
        let l = TcpListener::bind("127.0.0.1:0")?;
        let port = l.local_addr()?.port();
        l.set_nonblocking(true)?;
        let (cut, stop) = (Arc::new(AtomicBool::new(false)), Arc::new(AtomicBool::new(false)));
        let conns: Arc<Mutex<Vec<TcpStream>>> = Arc::default();
        let (c2, s2, k2) = (cut.clone(), stop.clone(), conns.clone());
        std::thread::spawn(move || {
            while !s2.load(Ordering::Relaxed) {
                match l.accept() {
                    Ok((down, _)) => {
                        if c2.load(Ordering::Relaxed) {
                            // The cable is out: nothing gets through.
                            drop(down);
                            continue;
                        }
                        let _ = down.set_nonblocking(false);
                        let Ok(up) = TcpStream::connect(("127.0.0.1", upstream)) else { continue };
                        let _ = up.set_nodelay(true);
                        let _ = down.set_nodelay(true);
                        if let (Ok(d2), Ok(u2)) = (down.try_clone(), up.try_clone()) {
                            let mut k = k2.lock().unwrap_or_else(|p| p.into_inner());
                            k.push(d2);
                            k.push(u2);
                        }
                        pipe(down, up);
                    }
                    Err(_) => std::thread::sleep(Duration::from_millis(5)),
                }
            }
        });
        Ok(Relay { port, cut, stop, conns })
    }

    /// Pulls the cable: every connection through the relay dies, new ones are refused.
    fn cut(&self) {
        self.cut.store(true, Ordering::Relaxed);
        for c in self.conns.lock().unwrap_or_else(|p| p.into_inner()).drain(..) {
            let _ = c.shutdown(Shutdown::Both);
        }
    }

    fn restore(&self) {
        self.cut.store(false, Ordering::Relaxed);
    }
}

impl Drop for Relay {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        self.cut();
    }
}

fn pipe(a: TcpStream, b: TcpStream) {
    let (Ok(a2), Ok(b2)) = (a.try_clone(), b.try_clone()) else { return };
    fn copy(mut from: TcpStream, mut to: TcpStream) {
        let mut buf = [0u8; 16384];
        loop {
            match from.read(&mut buf) {
                Ok(0) | Err(_) => break,
                Ok(n) => {
                    if to.write_all(&buf[..n]).is_err() {
                        break;
                    }
                }
            }
        }
        let _ = to.shutdown(Shutdown::Both);
        let _ = from.shutdown(Shutdown::Both);
    }
    std::thread::spawn(move || copy(a, b2));
    std::thread::spawn(move || copy(b, a2));
}

// ---------------------------------------------------------------------------------------------
// One run.

struct Set {
    child: Child,
    set_dir: PathBuf,
    bus: rt_config::BusConfig,
    health_timeout_ms: u64,
    heartbeat_period_ms: u64,
}

/// The run's config: the base file with an isolated bus domain, fresh ports, the seed, and
/// `edit` on top; written to `dir/config.toml`.
fn write_config(base: &Path, dir: &Path, tag: &str, seed: u64, relay_port: Option<u16>, edit: impl FnOnce(&mut toml::Table)) -> anyhow::Result<(PathBuf, toml::Table, [u16; 3])> {
    let text = std::fs::read_to_string(base).with_context(|| format!("reading {}", base.display()))?;
    let mut t: toml::Table = toml::from_str(&text).with_context(|| format!("parsing {}", base.display()))?;
    let ports = free_ports(3)?;
    let ports = [ports[0], ports[1], ports[2]];
    let table = |t: &mut toml::Table, k: &str| -> toml::Table { t.get(k).and_then(|v| v.as_table()).cloned().unwrap_or_default() };
    let mut b = table(&mut t, "bus");
    b.insert("prefix".into(), toml::Value::String(format!("rhf{}{}_", std::process::id(), tag)));
    b.insert("root_path".into(), toml::Value::String(format!("/tmp/robohitch-faults/{}", std::process::id())));
    t.insert("bus".into(), toml::Value::Table(b));
    let mut sim = table(&mut t, "sim");
    sim.insert("rtde_port".into(), toml::Value::Integer(ports[0] as i64));
    sim.insert("dashboard_port".into(), toml::Value::Integer(ports[1] as i64));
    sim.insert("script_port".into(), toml::Value::Integer(ports[2] as i64));
    sim.insert("seed".into(), toml::Value::Integer(seed as i64));
    t.insert("sim".into(), toml::Value::Table(sim));
    let mut servo = table(&mut t, "servo");
    servo.insert("rtde_port".into(), toml::Value::Integer(relay_port.unwrap_or(ports[0]) as i64));
    servo.insert("script_port".into(), toml::Value::Integer(ports[2] as i64));
    t.insert("servo".into(), toml::Value::Table(servo));
    let mut run = table(&mut t, "run");
    run.insert("dir".into(), toml::Value::String(dir.join("runs").display().to_string()));
    t.insert("run".into(), toml::Value::Table(run));
    // Relative paths in the base (models, libraries) stay relative to the repository root,
    // where hitch faults runs.
    edit(&mut t);
    let path = dir.join("config.toml");
    std::fs::write(&path, toml::to_string(&t)?)?;
    Ok((path, t, ports))
}

fn start_set(opts: &FaultsOptions, cfg_path: &Path, dir: &Path, cap_s: f64) -> anyhow::Result<Set> {
    let config = rt_config::Config::load(cfg_path)?;
    let set_dir = dir.join("set");
    let log = std::fs::File::create(dir.join("hitch-up.log"))?;
    let mut cmd = Command::new(opts.bin_dir.join("hitch"));
    cmd.arg("up").arg("--config").arg(cfg_path).arg("--run-dir").arg(&set_dir).arg("--quiet").arg("--duration-s").arg(format!("{cap_s}"));
    if let Some(s) = &opts.action_source {
        cmd.arg("--action-source").arg(s);
    }
    let child = cmd.stdin(Stdio::null()).stdout(log.try_clone()?).stderr(log).spawn().context("starting hitch up")?;
    Ok(Set { child, set_dir, bus: config.bus.clone(), health_timeout_ms: config.launcher.health_timeout_ms, heartbeat_period_ms: config.run.heartbeat_period_ms })
}

fn wait_until(limit: Duration, mut cond: impl FnMut() -> bool) -> bool {
    let t0 = std::time::Instant::now();
    while t0.elapsed() < limit {
        if cond() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    cond()
}

fn signal(pid: u32, sig: i32) -> bool {
    // SAFETY: kill(2) on a pid this tool read from the set's own heartbeats.
    unsafe { libc::kill(pid as i32, sig) == 0 }
}

fn alive(pid: u32) -> bool {
    // SAFETY: signal 0 only checks the pid exists.
    unsafe { libc::kill(pid as i32, 0) == 0 }
}

/// Stops the set (SIGTERM to hitch up, SIGKILL after 15 s) and returns its exit code.
fn stop_set(set: &mut Set) -> Option<i32> {
    use std::os::unix::process::ExitStatusExt;
    if let Ok(Some(st)) = set.child.try_wait() {
        return st.code().or(st.signal().map(|s| 128 + s));
    }
    signal(set.child.id(), libc::SIGTERM);
    let t0 = std::time::Instant::now();
    loop {
        if let Ok(Some(st)) = set.child.try_wait() {
            return st.code().or(st.signal().map(|s| 128 + s));
        }
        if t0.elapsed() > Duration::from_secs(15) {
            let _ = set.child.kill();
            return set.child.wait().ok().and_then(|s| s.code().or(s.signal().map(|g| 128 + g)));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[derive(Debug, Clone, serde::Deserialize)]
struct LauncherEvent {
    t_ns: u64,
    process: String,
    event: String,
    pid: u32,
}

fn launcher_events(set_dir: &Path) -> Vec<LauncherEvent> {
    std::fs::read_to_string(set_dir.join(crate::launcher::EVENTS_FILE))
        .map(|t| t.lines().filter_map(|l| serde_json::from_str(l).ok()).collect())
        .unwrap_or_default()
}

/// When the arm was first still (every joint under 0.01 rad/s over ≥ 100 ms of consecutive
/// packages) at or after `from`.
pub fn still_from(arm: &[(u64, f64)], from: u64) -> Option<u64> {
    let i0 = arm.partition_point(|s| s.0 < from);
    let mut start: Option<usize> = None;
    for i in i0..arm.len() {
        let (t, v) = arm[i];
        let gap_ok = i == 0 || t - arm[i - 1].0 <= MAX_PACKAGE_GAP_NS;
        if v >= STILL_RAD_S || !gap_ok {
            start = if v < STILL_RAD_S { Some(i) } else { None };
            continue;
        }
        let s = *start.get_or_insert(i);
        if t - arm[s].0 >= STILL_FOR_NS {
            return Some(arm[s].0.max(from));
        }
    }
    None
}

fn ms(a: u64, b: u64) -> f64 {
    (b as f64 - a as f64) * 1e-6
}

/// Long servo cycles in [from, to] and of those the machine's (the servo's cause for each: a
/// probe-seen stall, descheduled, not run; not blocked or running itself).
fn servo_cycles(set_dir: &Path, from: u64, to: u64) -> Option<(usize, usize)> {
    let mut found = None;
    for e in std::fs::read_dir(set_dir).ok()?.flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        if !(name.starts_with("servo_cycles.") && name.ends_with(".json")) {
            continue;
        }
        let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(e.path()).ok()?).ok()?;
        let pairs = |k: &str| -> Vec<(u64, u64)> { v[k].as_array().map(|a| a.iter().filter_map(|p| Some((p[0].as_u64()?, p[1].as_u64()?))).collect()).unwrap_or_default() };
        let causes: Vec<&str> = v["causes"].as_array().map(|a| a.iter().map(|c| c.as_str().unwrap_or("")).collect()).unwrap_or_default();
        let all = pairs("cycles");
        let inside: Vec<usize> = (0..all.len()).filter(|&i| all[i].1 >= from && all[i].0 <= to).collect();
        let gaps = pairs("gaps");
        let machine = |i: usize| match causes.get(i) {
            Some(c) => !matches!(*c, "blocked" | "ran"),
            None => gaps.iter().any(|g| g.0 <= all[i].1 && g.1 >= all[i].0),
        };
        let cycles = &inside;
        let stalled = inside.iter().filter(|&&i| machine(i)).count();
        let (n, s) = found.unwrap_or((0, 0));
        found = Some((n + cycles.len(), s + stalled));
    }
    found
}

fn source_id(cfg: &toml::Table, forced: Option<&str>) -> ProcessId {
    let expert = match forced {
        Some(s) => s == "expert",
        None => cfg.get("expert").and_then(|e| e.get("enabled")).and_then(|v| v.as_bool()).unwrap_or(false),
    };
    if expert {
        ProcessId::Expert
    } else {
        ProcessId::Inference
    }
}

fn process_id(t: Target, source: ProcessId) -> ProcessId {
    match t {
        Target::Capture => ProcessId::Capture,
        Target::Perception => ProcessId::Perception,
        Target::Source => source,
        Target::Servo => ProcessId::Servo,
        Target::Launcher => ProcessId::Launcher,
    }
}

/// A fault injected into a running set at a random moment of an action.
fn live_run(opts: &FaultsOptions, fault: Fault, run: usize, rng: &mut Rng) -> anyhow::Result<RunResult> {
    let seed = opts.seed + run as u64;
    let dir = opts.out.join("runs").join(format!("{}-{run:02}", fault.name()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    let mut r = RunResult { fault: fault.name(), run, seed, run_dir: dir.display().to_string(), ..RunResult::default() };
    let t_begin = monotonic_ns();
    // The link cut needs the relay in place before the servo connects.
    let mut relay: Option<Relay> = None;
    let (cfg_path, cfg, ports) = {
        // The relay's upstream is the sim's RTDE port, known only once the config is written:
        // write, start the relay on it, and write again with the servo pointed at the relay.
        let (p, t, ports) = write_config(&opts.config, &dir, &format!("r{run}"), seed, None, |_| {})?;
        if fault == Fault::RtdeCut {
            let rl = Relay::start(ports[0])?;
            let mut t2 = t.clone();
            if let Some(servo) = t2.get_mut("servo").and_then(|v| v.as_table_mut()) {
                servo.insert("rtde_port".into(), toml::Value::Integer(rl.port as i64));
            }
            std::fs::write(&p, toml::to_string(&t2)?)?;
            relay = Some(rl);
            (p, t2, ports)
        } else {
            (p, t, ports)
        }
    };
    let source = source_id(&cfg, opts.action_source.as_deref());
    r.shm_before = shm_count();
    let mut set = start_set(opts, &cfg_path, &dir, 240.0)?;
    let watch = Watch::start(set.bus.clone(), ports[0]);
    let target = match fault {
        Fault::Kill(t) | Fault::Hang(t) => Some(t),
        _ => None,
    };
    // The first action's motion: the servo has one in progress and the arm moves after that.
    let motion_start = |s: &Seen| -> Option<u64> {
        let t_act = s.statuses.iter().find(|x| ExecOutcome::from_u32(x.2) == ExecOutcome::InProgress && x.1 > 0)?.0;
        s.arm.iter().find(|(t, v)| *t > t_act && *v > 0.05).map(|x| x.0)
    };
    let moved = wait_until(Duration::from_secs(150), || motion_start(&watch.seen()).is_some());
    if !moved {
        r.failures.push("no action moved the arm within 150 s of the start".into());
        let _ = watch.finish();
        r.exit_code = stop_set(&mut set);
        r.shm_after = settle_shm(r.shm_before);
        return Ok(finish(r, t_begin));
    }
    let t_motion = motion_start(&watch.seen()).unwrap_or(0);
    // A random moment of the action: 0.3-2.5 s into its motion.
    let delay = Duration::from_secs_f64(0.3 + 2.2 * rng.next_f64());
    std::thread::sleep(delay.saturating_sub(Duration::from_nanos(monotonic_ns().saturating_sub(t_motion))));
    let pid = match target {
        Some(Target::Launcher) => Some(set.child.id()),
        Some(t) => watch.seen().pid_of(process_id(t, source)),
        None => None,
    };
    let t_fault = monotonic_ns();
    r.fault_into_motion_ms = Some(ms(t_motion, t_fault));
    r.moving_at_fault = Some(watch.seen().moving_since(t_fault.saturating_sub(20_000_000)));
    let seq_at_fault = watch.seen().status_at(t_fault).map_or(0, |s| s.0);
    match (fault, pid) {
        (Fault::Kill(_), Some(p)) => {
            signal(p, libc::SIGKILL);
        }
        (Fault::Hang(_), Some(p)) => {
            signal(p, libc::SIGSTOP);
        }
        (Fault::RtdeCut, _) => {
            if let Some(rl) = &relay {
                rl.cut();
            }
        }
        (_, None) => bail!("{}: no pid for the target (no heartbeat seen)", fault.name()),
        _ => {}
    }
    // Watch what follows.
    let ready_new = |w: &Watch, id: ProcessId| w.seen().pids_of(id).iter().any(|(p, t)| Some(*p) != pid && *t > t_fault);
    let next_action = |w: &Watch| next_pick_place(&w.seen(), t_fault, seq_at_fault).is_some();
    match fault {
        Fault::Hang(Target::Launcher) => {
            std::thread::sleep(Duration::from_secs(3));
            if let Some(p) = pid {
                signal(p, libc::SIGCONT);
            }
            wait_until(Duration::from_secs(40), || next_action(&watch));
        }
        Fault::Kill(Target::Launcher) => {
            let t0 = std::time::Instant::now();
            let _ = set.child.wait();
            // Every child of the dead launcher: gone?
            let kids: Vec<u32> = [ProcessId::Sim, ProcessId::Capture, ProcessId::Perception, source, ProcessId::Servo].iter().filter_map(|&id| watch.seen().pid_of(id)).collect();
            let gone = wait_until(Duration::from_secs(5), || kids.iter().all(|&k| !alive(k)));
            if !gone {
                r.failures.push(format!("children still alive 5 s after the launcher died: {:?}", kids.iter().filter(|&&k| alive(k)).collect::<Vec<_>>()));
                for &k in &kids {
                    signal(k, libc::SIGKILL);
                }
            } else {
                r.notes.push(format!("every child gone {:.0} ms after the launcher's SIGKILL", t0.elapsed().as_secs_f64() * 1e3));
            }
        }
        Fault::RtdeCut => {
            std::thread::sleep(Duration::from_secs(1));
            if let Some(rl) = &relay {
                rl.restore();
            }
            wait_until(Duration::from_secs(40), || next_action(&watch));
        }
        Fault::Kill(t) | Fault::Hang(t) => {
            let id = process_id(t, source);
            wait_until(Duration::from_secs(40), || ready_new(&watch, id) && next_action(&watch));
        }
        _ => {}
    }
    // A little more to see the arm's behaviour after the new action started.
    std::thread::sleep(Duration::from_millis(500));
    let launcher_gone = matches!(fault, Fault::Kill(Target::Launcher));
    let seen = watch.finish();
    if let Some(rl) = relay.take() {
        drop(rl);
    }
    r.exit_code = if launcher_gone { None } else { stop_set(&mut set) };
    if launcher_gone {
        // What a dead launcher leaves (its own node) is what the unit set's ExecStopPost
        // (`hitch cleanup`) removes.
        let cfg_loaded = rt_config::Config::load(&cfg_path)?;
        let left = crate::units::cleanup(&cfg_loaded)?;
        r.notes.push(format!("hitch cleanup after the launcher's death: {} bus files left", left.len()));
    }
    r.shm_after = settle_shm(r.shm_before);
    judge(&mut r, fault, &seen, &set, pid, t_fault, seq_at_fault, source);
    Ok(finish(r, t_begin))
}

/// When the servo took on the first pick–place after the fault (a seq beyond the one in
/// flight), if it did.
fn next_pick_place(s: &Seen, t_fault: u64, seq_at_fault: u64) -> Option<u64> {
    s.statuses
        .iter()
        .find(|x| x.0 > t_fault && x.1 > seq_at_fault && ExecOutcome::from_u32(x.2) == ExecOutcome::InProgress && s.actions.iter().any(|a| a.1 == x.1 && a.2 == ActionKind::PickPlace as u32))
        .map(|x| x.0)
}

/// What every run ends with: shared memory back at its count, the verdict, the time taken.
fn finish(mut r: RunResult, t_begin: u64) -> RunResult {
    if r.shm_after > r.shm_before {
        r.failures.push(format!("/dev/shm: {} entries after the run, {} before", r.shm_after, r.shm_before));
    }
    r.ok = r.failures.is_empty();
    r.elapsed_s = (monotonic_ns() - t_begin) as f64 * 1e-9;
    r
}

/// /dev/shm may take a moment to drain after the last process exits.
fn settle_shm(baseline: usize) -> usize {
    wait_until(Duration::from_secs(3), || shm_count() <= baseline);
    shm_count()
}

#[allow(clippy::too_many_arguments)]
fn judge(r: &mut RunResult, fault: Fault, seen: &Seen, set: &Set, pid: Option<u32>, t_fault: u64, seq_at_fault: u64, source: ProcessId) {
    let events = launcher_events(&set.set_dir);
    // The arm around the fault (ms from it, max joint speed rad/s) and the servo's statuses,
    // for a look at any run.
    let mut csv = String::from("t_ms,max_qd_rad_s\n");
    for (t, v) in seen.arm.iter().filter(|(t, _)| *t + 1_000_000_000 >= t_fault && *t <= t_fault + 4_000_000_000) {
        csv.push_str(&format!("{:.2},{v:.5}\n", ms(t_fault, *t)));
    }
    let _ = std::fs::write(Path::new(&r.run_dir).join("arm.csv"), csv);
    let mut tl = String::from("t_ms,action_seq,outcome,phase,servo_incarnation\n");
    for x in &seen.statuses {
        tl.push_str(&format!("{:.1},{},{:?},{:?},{}\n", ms(t_fault, x.0), x.1, ExecOutcome::from_u32(x.2), ExecPhase::from_u32(x.3), x.4));
    }
    let _ = std::fs::write(Path::new(&r.run_dir).join("statuses.csv"), tl);
    let stops_arm = matches!(fault, Fault::Kill(Target::Source | Target::Servo) | Fault::Hang(Target::Source | Target::Servo) | Fault::RtdeCut | Fault::Kill(Target::Launcher));
    let t_still = still_from(&seen.arm, t_fault);
    r.still_after_ms = t_still.map(|t| ms(t_fault, t));
    if stops_arm && r.moving_at_fault == Some(true) {
        match r.still_after_ms {
            Some(m) if m <= STILL_WITHIN_MS => {}
            Some(m) => r.failures.push(format!("arm still only {m:.0} ms after the fault (≤ {STILL_WITHIN_MS} ms)")),
            None if fault == Fault::Kill(Target::Launcher) => {
                // The controller (the sim, a child too) may go before 100 ms of rest are seen.
                let last = seen.arm.last().map(|s| s.1);
                if last.is_some_and(|v| v >= STILL_RAD_S) {
                    r.failures.push(format!("the arm was still moving ({:.3} rad/s) when the controller went away", last.unwrap_or(0.0)));
                } else {
                    r.notes.push("at rest at the controller's last package (under 100 ms of it seen)".into());
                }
            }
            None => r.failures.push("the arm never came to rest after the fault".into()),
        }
    }
    if r.moving_at_fault == Some(false) {
        r.notes.push("the arm was between motions at the fault".into());
    }
    // After the stop, motion only for a new valid action.
    if stops_arm {
        if let Some(ts) = t_still {
            let t_move = seen.arm.iter().find(|(t, v)| *t > ts && *v > STILL_RAD_S).map(|s| s.0);
            let t_act = seen.actions.iter().find(|a| a.0 > t_fault && a.1 > seq_at_fault && ActionStatus::from_u32(a.3) == ActionStatus::Valid).map(|a| a.0);
            let bad = match (t_move, t_act) {
                (Some(m), Some(a)) => m < a,
                (Some(_), None) => true,
                _ => false,
            };
            r.moved_without_new_action = Some(bad);
            if bad {
                r.failures.push("the arm moved again before any new valid action".into());
            }
        }
    }
    // Actions: none executed twice, none out of order; the episode goes on.
    let mut started: Vec<u64> = Vec::new();
    for s in &seen.statuses {
        if ExecOutcome::from_u32(s.2) == ExecOutcome::InProgress && started.last() != Some(&s.1) {
            started.push(s.1);
        }
    }
    let repeated = started.windows(2).any(|w| w[1] <= w[0]);
    r.repeated_action = Some(repeated);
    if repeated {
        r.failures.push(format!("an action seq ran twice or out of order: {started:?}"));
    }
    let next = next_pick_place(seen, t_fault, seq_at_fault);
    r.next_action_after_ms = next.map(|t| ms(t_fault, t));
    r.recovered_after_ms = seen
        .statuses
        .iter()
        .find(|s| s.0 > t_fault && s.1 > seq_at_fault && ExecOutcome::from_u32(s.2) == ExecOutcome::Done && seen.actions.iter().any(|a| a.1 == s.1 && a.2 == ActionKind::Recover as u32))
        .map(|s| ms(t_fault, s.0));
    let goes_on = !matches!(fault, Fault::Kill(Target::Launcher));
    if goes_on && next.is_none() {
        let phase = seen.statuses.last().map(|s| format!("{:?}", ExecPhase::from_u32(s.3))).unwrap_or_default();
        r.failures.push(format!("no new action accepted after the fault (servo last in {phase})"));
    }
    if let Some(m) = r.recovered_after_ms {
        r.notes.push(format!("back at the observation pose by a recovery {m:.0} ms after the fault"));
    }
    // Restarts.
    if let (Fault::Kill(t) | Fault::Hang(t), Some(p)) = (fault, pid) {
        if t != Target::Launcher {
            let id = process_id(t, source);
            let pname = match t {
                Target::Source => if source == ProcessId::Expert { "expert" } else { "inference" },
                other => other.name(),
            };
            let hung = events.iter().find(|e| e.process == pname && e.event == "hung" && e.pid == p && e.t_ns > t_fault);
            let spawned = events.iter().find(|e| e.process == pname && e.event == "spawn" && e.pid != p && e.t_ns > t_fault);
            r.hung_kill_after_ms = hung.map(|e| ms(t_fault, e.t_ns));
            r.restarted_after_ms = spawned.map(|e| ms(t_fault, e.t_ns));
            r.ready_after_ms = seen.pids_of(id).iter().find(|(q, t)| *q != p && *t > t_fault).map(|(_, t)| ms(t_fault, *t));
            r.incarnations = Some(seen.pids_of(id).len());
            let bound_ms = (set.health_timeout_ms + set.heartbeat_period_ms + 200) as f64;
            match (fault, r.restarted_after_ms) {
                (_, None) => r.failures.push(format!("{pname} was not restarted")),
                (Fault::Hang(_), Some(m)) if m > bound_ms => r.failures.push(format!("hung {pname} restarted {m:.0} ms after the hang (≤ health timeout + heartbeat + 200 = {bound_ms:.0} ms)")),
                _ => {}
            }
            if r.incarnations != Some(2) {
                r.failures.push(format!("{pname}: {:?} incarnations seen (1 fault: 2)", r.incarnations));
            }
            // The killed incarnation's histograms are kept beside its successor's.
            let files = hist_files(&set.set_dir, pname);
            r.histogram_files = Some(files);
            if files < 2 {
                r.failures.push(format!("{pname}: {files} histogram file(s) (its incarnations' should both be kept)"));
            } else if let Err(e) = crate::latency_report(&set.set_dir) {
                r.failures.push(format!("the run's histograms do not merge: {e:#}"));
            }
        }
    }
    // The servo's 500 Hz while another process is killed or hung.
    if matches!(fault, Fault::Kill(t) | Fault::Hang(t) if t != Target::Servo) || fault == Fault::RtdeCut {
        if let Some((n, stalled)) = servo_cycles(&set.set_dir, t_fault, t_fault + 5_000_000_000) {
            r.servo_long_cycles = Some(n);
            r.servo_long_cycles_in_stalls = Some(stalled);
            // A burst of the servo's own: more than a few cycles over the period that no
            // machine stall explains.
            if n - stalled > 3 && fault != Fault::RtdeCut {
                r.failures.push(format!("{} servo cycles over the period within 5 s of the fault, {stalled} of them the machine's (their causes in servo_cycles.<pid>.json)", n));
            }
        } else if fault != Fault::Kill(Target::Launcher) {
            r.notes.push("no servo_cycles file (the servo did not stop cleanly)".into());
        }
    }
    if !matches!(fault, Fault::Kill(Target::Launcher)) {
        match r.exit_code {
            Some(0) | Some(3) => {}
            c => r.failures.push(format!("hitch up ended with {c:?} (0, or 3 for an untied episode)")),
        }
    }
}

/// Incarnations of `process` whose histograms are in the run directory's `hist/`
/// (`<process>.<pid>.<stage>.hdr`).
fn hist_files(set_dir: &Path, process: &str) -> usize {
    let prefix = format!("{process}.");
    let pids: std::collections::BTreeSet<String> = std::fs::read_dir(set_dir.join("hist"))
        .map(|it| {
            it.flatten()
                .filter_map(|e| {
                    let n = e.file_name().to_string_lossy().to_string();
                    let rest = n.strip_prefix(&prefix)?.strip_suffix(".hdr")?.to_string();
                    rest.split('.').next().filter(|p| p.chars().all(|c| c.is_ascii_digit())).map(str::to_string)
                })
                .collect()
        })
        .unwrap_or_default();
    pids.len()
}

/// A corrupt model at start: the inference process reports Fault naming the problem, publishes
/// no executable action, and the arm never moves.
fn corrupt_model_run(opts: &FaultsOptions, run: usize) -> anyhow::Result<RunResult> {
    let seed = opts.seed + run as u64;
    let dir = opts.out.join("runs").join(format!("corrupt-model-{run:02}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    let mut r = RunResult { fault: Fault::CorruptModel.name(), run, seed, run_dir: dir.display().to_string(), ..RunResult::default() };
    let t_begin = monotonic_ns();
    // Three kinds of corruption in turn: random bytes, a truncated real model, an empty file.
    let bad = dir.join("corrupt.onnx");
    let mut rng = Rng(seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1);
    match run % 3 {
        0 => std::fs::write(&bad, (0..4096).map(|_| (rng.next_f64() * 256.0) as u8).collect::<Vec<u8>>())?,
        1 => {
            let real = std::fs::read("models/robohitch.onnx").unwrap_or_default();
            std::fs::write(&bad, &real[..real.len() / 3])?
        }
        _ => std::fs::write(&bad, b"")?,
    }
    let (cfg_path, _, ports) = write_config(&opts.config, &dir, &format!("m{run}"), seed, None, |t| {
        if let Some(i) = t.get_mut("inference").and_then(|v| v.as_table_mut()) {
            i.insert("model_path".into(), toml::Value::String(bad.display().to_string()));
            i.insert("enabled".into(), toml::Value::Boolean(true));
        }
        if let Some(e) = t.get_mut("expert").and_then(|v| v.as_table_mut()) {
            e.insert("enabled".into(), toml::Value::Boolean(false));
        }
    })?;
    r.shm_before = shm_count();
    let model_opts = FaultsOptions { action_source: Some("model".into()), ..opts.clone() };
    let mut set = start_set(&model_opts, &cfg_path, &dir, 120.0)?;
    let watch = Watch::start(set.bus.clone(), ports[0]);
    // Long enough for the servo to settle and several observations to be refused.
    let faulted = wait_until(Duration::from_secs(60), || {
        let s = watch.seen();
        s.detail.get(&(ProcessId::Inference as u32)).is_some_and(|(st, _)| *st == shared_types::HealthState::Fault as u32) && s.actions.len() >= 3
    });
    std::thread::sleep(Duration::from_secs(2));
    let seen = watch.finish();
    r.exit_code = stop_set(&mut set);
    r.shm_after = settle_shm(r.shm_before);
    let detail = seen.detail.get(&(ProcessId::Inference as u32)).cloned();
    match &detail {
        Some((st, d)) if *st == shared_types::HealthState::Fault as u32 => r.notes.push(format!("inference: {d}")),
        other => r.failures.push(format!("inference not in Fault: {other:?}")),
    }
    if !faulted {
        r.failures.push("no Fault with refused observations within 60 s".into());
    }
    let executable = seen.actions.iter().filter(|a| ActionStatus::from_u32(a.3) == ActionStatus::Valid).count();
    if executable > 0 {
        r.failures.push(format!("{executable} executable actions published with a corrupt model"));
    }
    let moved = seen.arm.iter().any(|(_, v)| *v > STILL_RAD_S);
    if moved {
        r.failures.push("the arm moved".into());
    }
    r.notes.push(format!("{} actions refused (status ModelError), {} arm packages watched, the arm never moved: {}", seen.actions.len(), seen.arm.len(), !moved));
    if seen.arm.is_empty() {
        r.failures.push("no RTDE package seen (nothing watched)".into());
    }
    if !matches!(r.exit_code, Some(0) | Some(3)) {
        r.failures.push(format!("hitch up ended with {:?}", r.exit_code));
    }
    Ok(finish(r, t_begin))
}

/// A bad config: `hitch up` refuses it with the key named, starts nothing, leaves nothing.
fn bad_config_run(opts: &FaultsOptions, run: usize) -> anyhow::Result<RunResult> {
    let dir = opts.out.join("runs").join(format!("bad-config-{run:02}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    let mut r = RunResult { fault: Fault::BadConfig.name(), run, seed: opts.seed + run as u64, run_dir: dir.display().to_string(), ..RunResult::default() };
    let t_begin = monotonic_ns();
    // (what is wrong, the key the error must name, the edit)
    type Edit = fn(&mut toml::Table);
    let kinds: [(&str, &str, Edit); 5] = [
        ("unknown key", "rate_hzz", |t| {
            t["servo"].as_table_mut().map(|s| s.insert("rate_hzz".into(), toml::Value::Integer(500)));
        }),
        ("rate out of range", "rate_hz", |t| {
            t["servo"].as_table_mut().map(|s| s.insert("rate_hz".into(), toml::Value::Integer(0)));
        }),
        ("wrong type", "heartbeat_timeout_ms", |t| {
            t["servo"].as_table_mut().map(|s| s.insert("heartbeat_timeout_ms".into(), toml::Value::String("fast".into())));
        }),
        ("NaN budget", "budget_ms", |t| {
            t["perception"].as_table_mut().map(|s| s.insert("budget_ms".into(), toml::Value::Float(f64::NAN)));
        }),
        ("no keypoints", "n_keypoints", |t| {
            t["perception"].as_table_mut().map(|s| s.insert("n_keypoints".into(), toml::Value::Integer(0)));
        }),
    ];
    let (what, key, edit) = kinds[run % kinds.len()];
    let (cfg_path, _, _) = write_config(&opts.config, &dir, &format!("c{run}"), r.seed, None, edit)?;
    r.shm_before = shm_count();
    let out = Command::new(opts.bin_dir.join("hitch")).arg("up").arg("--config").arg(&cfg_path).arg("--run-dir").arg(dir.join("set")).arg("--quiet").arg("--duration-s").arg("20").output()?;
    let check = Command::new(opts.bin_dir.join("hitch")).arg("up").arg("--config").arg(&cfg_path).arg("--check-config").output()?;
    r.shm_after = settle_shm(r.shm_before);
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    r.exit_code = out.status.code();
    r.notes.push(format!("{what}: {}", stderr.lines().find(|l| !l.trim().is_empty()).unwrap_or("").trim()));
    if out.status.success() {
        r.failures.push("hitch up accepted the bad config".into());
    }
    if !stderr.contains(key) {
        r.failures.push(format!("the error does not name {key:?}: {stderr}"));
    }
    if check.status.code() != Some(2) {
        r.failures.push(format!("--check-config exit {:?} (2 expected)", check.status.code()));
    }
    let logs = dir.join("set").join("logs");
    if logs.exists() && std::fs::read_dir(&logs).map(|d| d.count()).unwrap_or(0) > 0 {
        r.failures.push("a process was started".into());
    }
    Ok(finish(r, t_begin))
}

/// The restart limit: `max_restarts` = K kills of perception give K + 1 incarnations; the next
/// kill gives up, the set stops and `hitch up` exits with the give-up status.
fn restart_limit_run(opts: &FaultsOptions, run: usize) -> anyhow::Result<RunResult> {
    const K: u32 = 2;
    let seed = opts.seed + run as u64;
    let dir = opts.out.join("runs").join(format!("restart-limit-{run:02}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    let mut r = RunResult { fault: Fault::RestartLimit.name(), run, seed, run_dir: dir.display().to_string(), ..RunResult::default() };
    let t_begin = monotonic_ns();
    let (cfg_path, _, ports) = write_config(&opts.config, &dir, &format!("k{run}"), seed, None, |t| {
        if let Some(l) = t.get_mut("launcher").and_then(|v| v.as_table_mut()) {
            l.insert(
                "restart".into(),
                toml::Value::Table(
                    [
                        ("policy", toml::Value::String("on-failure".into())),
                        ("max_restarts", toml::Value::Integer(K as i64)),
                        ("backoff_ms", toml::Value::Integer(100)),
                        ("backoff_max_ms", toml::Value::Integer(400)),
                        ("restart_window_ms", toml::Value::Integer(600_000)),
                    ]
                    .into_iter()
                    .map(|(k, v)| (k.to_string(), v))
                    .collect(),
                ),
            );
        }
    })?;
    r.shm_before = shm_count();
    let mut set = start_set(opts, &cfg_path, &dir, 240.0)?;
    let watch = Watch::start(set.bus.clone(), ports[0]);
    let id = ProcessId::Perception;
    let mut killed: Vec<u32> = Vec::new();
    for k in 0..=K {
        let up = wait_until(Duration::from_secs(90), || watch.seen().pids_of(id).iter().any(|(p, _)| !killed.contains(p)));
        if !up {
            r.failures.push(format!("perception incarnation {} never beat", k + 1));
            break;
        }
        let Some(p) = watch.seen().pids_of(id).iter().map(|x| x.0).find(|p| !killed.contains(p)) else { break };
        // Let the incarnation run a moment (its histograms reach the disk).
        std::thread::sleep(Duration::from_millis(1500));
        signal(p, libc::SIGKILL);
        killed.push(p);
    }
    // After K + 1 kills the launcher gives up and stops the set.
    let t0 = std::time::Instant::now();
    let exit = loop {
        if let Ok(Some(st)) = set.child.try_wait() {
            break st.code();
        }
        if t0.elapsed() > Duration::from_secs(20) {
            r.failures.push("hitch up did not give up within 20 s of the last kill".into());
            break stop_set(&mut set);
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let seen = watch.finish();
    // The set stopped itself while this tool's watcher still had a node in the domain, so the
    // launcher left the domain's segment to the last node out: this tool.
    let _ = hitch_bus::remove_idle_domain(&set.bus);
    r.exit_code = exit;
    r.incarnations = Some(seen.pids_of(id).len());
    r.shm_after = settle_shm(r.shm_before);
    if r.incarnations != Some(K as usize + 1) {
        r.failures.push(format!("{:?} incarnations of perception (K = {K} restarts: {})", r.incarnations, K + 1));
    }
    if exit != Some(crate::launcher::GAVE_UP_EXIT as i32) {
        r.failures.push(format!("hitch up exit {exit:?} (give-up status {})", crate::launcher::GAVE_UP_EXIT));
    }
    let events = launcher_events(&set.set_dir);
    let gave_up = events.iter().any(|e| e.process == "perception" && e.event == "gave_up");
    if !gave_up {
        r.failures.push("no gave_up event for perception".into());
    }
    r.notes.push(format!("{} kills, {} incarnations, exit {exit:?}", killed.len(), seen.pids_of(id).len()));
    r.histogram_files = Some(hist_files(&set.set_dir, "perception"));
    Ok(finish(r, t_begin))
}

/// Runs every chosen fault `runs` times; writes report.json and report.md. Returns the results.
pub fn run(opts: &FaultsOptions) -> anyhow::Result<Vec<RunResult>> {
    std::fs::create_dir_all(&opts.out)?;
    anyhow::ensure!(opts.bin_dir.join("hitch").is_file(), "{} not found: build the binaries first", opts.bin_dir.join("hitch").display());
    let faults = if opts.only.is_empty() { Fault::all() } else { opts.only.clone() };
    let mut rng = Rng(opts.seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1);
    let mut results = Vec::new();
    let t0 = std::time::Instant::now();
    for f in &faults {
        for i in 0..opts.runs {
            let res = match f {
                Fault::CorruptModel => corrupt_model_run(opts, i),
                Fault::BadConfig => bad_config_run(opts, i),
                Fault::RestartLimit => restart_limit_run(opts, i),
                _ => live_run(opts, *f, i, &mut rng),
            };
            let res = res.unwrap_or_else(|e| RunResult { fault: f.name(), run: i, ok: false, failures: vec![format!("the run could not be made: {e:#}")], ..RunResult::default() });
            eprintln!(
                "hitch faults: {} run {i}: {}{} ({:.0} s; still {} ms, next action {} ms, restart {} ms)",
                res.fault,
                if res.ok { "ok" } else { "FAILED: " },
                res.failures.join("; "),
                res.elapsed_s,
                res.still_after_ms.map_or("-".into(), |v| format!("{v:.0}")),
                res.next_action_after_ms.map_or("-".into(), |v| format!("{v:.0}")),
                res.restarted_after_ms.map_or("-".into(), |v| format!("{v:.0}")),
            );
            results.push(res);
            std::fs::write(opts.out.join("report.json"), serde_json::to_string_pretty(&serde_json::json!({ "command": std::env::args().collect::<Vec<_>>().join(" "), "runs": &results }))?)?;
        }
    }
    let md = report_md(&results, &faults, opts, t0.elapsed());
    std::fs::write(opts.out.join("report.md"), &md)?;
    let _ = std::fs::remove_dir_all(format!("/tmp/robohitch-faults/{}", std::process::id()));
    Ok(results)
}

fn stats(v: &[f64]) -> String {
    if v.is_empty() {
        return "-".into();
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let q = |p: f64| s[((s.len() - 1) as f64 * p).round() as usize];
    format!("{:.0} / {:.0} / {:.0}", q(0.5), q(0.95).max(q(0.5)), s[s.len() - 1])
}

fn report_md(results: &[RunResult], faults: &[Fault], opts: &FaultsOptions, took: Duration) -> String {
    let mut md = String::new();
    md.push_str("# hitch faults\n\n");
    md.push_str(&format!(
        "Command: `{}`. {} runs per fault, seeds {}…, config {}, {:.1} min. Times are ms from the fault: p50 / p95 / max over the runs. \"Still\": every joint under {STILL_RAD_S} rad/s over ≥ 100 ms of consecutive RTDE packages, seen by an RTDE client of this tool. \"Long cycles\": the servo's cycles over its 2 ms period within 5 s of the fault, and (in brackets) those that were the machine's, not the servo's own (the servo's cause for each: a probe-seen stall, descheduled or not run).\n\n",
        std::env::args().collect::<Vec<_>>().join(" "),
        opts.runs,
        opts.seed,
        opts.config.display(),
        took.as_secs_f64() / 60.0
    ));
    md.push_str("| fault | expected | passed | moving at fault | still after | recovered after | next action after | restarted after | hung killed after | long cycles (the machine's) | /dev/shm clean | failures |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for f in faults {
        let rs: Vec<&RunResult> = results.iter().filter(|r| r.fault == f.name()).collect();
        if rs.is_empty() {
            continue;
        }
        let pick = |g: fn(&RunResult) -> Option<f64>| stats(&rs.iter().filter_map(|r| g(r)).collect::<Vec<_>>());
        let passed = rs.iter().filter(|r| r.ok).count();
        let moving = rs.iter().filter(|r| r.moving_at_fault == Some(true)).count();
        let lc: usize = rs.iter().filter_map(|r| r.servo_long_cycles).sum();
        let ls: usize = rs.iter().filter_map(|r| r.servo_long_cycles_in_stalls).sum();
        let clean = rs.iter().filter(|r| r.shm_after <= r.shm_before).count();
        let mut fails: Vec<String> = rs.iter().flat_map(|r| r.failures.iter().map(move |f| format!("run {}: {f}", r.run))).collect();
        fails.truncate(3);
        md.push_str(&format!(
            "| {} | {} | {passed}/{} | {} | {} | {} | {} | {} | {} | {} | {clean}/{} | {} |\n",
            f.name(),
            f.expectation(),
            rs.len(),
            if matches!(f, Fault::Kill(_) | Fault::Hang(_) | Fault::RtdeCut) { format!("{moving}/{}", rs.len()) } else { "-".into() },
            pick(|r| r.still_after_ms),
            pick(|r| r.recovered_after_ms),
            pick(|r| r.next_action_after_ms),
            pick(|r| r.restarted_after_ms),
            pick(|r| r.hung_kill_after_ms),
            if rs.iter().any(|r| r.servo_long_cycles.is_some()) { format!("{lc} ({ls})") } else { "-".into() },
            rs.len(),
            if fails.is_empty() { String::new() } else { fails.join("; ").replace('|', "/") },
        ));
    }
    md.push_str("\nNotes per run (first of each fault):\n\n");
    for f in faults {
        if let Some(r) = results.iter().find(|r| r.fault == f.name()) {
            md.push_str(&format!("- {}: {}\n", f.name(), if r.notes.is_empty() { "-".into() } else { r.notes.join("; ") }));
        }
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn still_needs_100_ms_of_consecutive_slow_packages() {
        let ms = 1_000_000u64;
        // Moving until 50 ms, then slow packages every 2 ms.
        let mut arm: Vec<(u64, f64)> = (0..25).map(|i| (i * 2 * ms, 0.5)).collect();
        arm.extend((25..200).map(|i| (i * 2 * ms, 0.001)));
        assert_eq!(still_from(&arm, 0), Some(50 * ms));
        // From a moment already at rest: that moment.
        assert_eq!(still_from(&arm, 120 * ms), Some(120 * ms));
        // A 30 ms hole in the packages restarts the 100 ms.
        let mut holed: Vec<(u64, f64)> = arm.iter().copied().filter(|(t, _)| !(*t > 90 * ms && *t < 120 * ms)).collect();
        assert_eq!(still_from(&holed, 0), Some(120 * ms));
        // Never 100 ms long: never still.
        holed.truncate(60);
        assert_eq!(still_from(&holed, 0), None);
    }

    #[test]
    fn every_fault_has_a_name_that_parses_back() {
        for f in Fault::all() {
            assert_eq!(Fault::parse(&f.name()).unwrap(), f);
        }
        assert!(Fault::parse("kill-everything").is_err());
        assert_eq!(Fault::all().len(), 14);
    }
}

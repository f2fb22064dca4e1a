//! Controller side of RTDE, the dashboard server and the script port, as a UR e-Series
//! controller presents them. The simulated controller owns time: it calls [`Server::cycle`] once
//! per 2 ms cycle to read the client inputs and publish its outputs; connection threads do all
//! socket work so a slow or vanished client never stalls the controller.
//!
//! Threads: one acceptor per port, and per RTDE connection a reader (requests, inputs) plus a
//! streamer once started (output packages at the asked frequency). Every client error is logged
//! and ends at most that client's connection.

use crate::codec::{self, ClientPackage, ControllerPackage, Framer, SetupEntry, Value};
use crate::fields::{slot, Registry, Slot, Table};
use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{IpAddr, Ipv4Addr, Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Duration;
use thiserror::Error;

#[derive(Debug, Clone)]
pub struct ServerConfig {
    pub bind_ip: IpAddr,
    /// 0 picks a free port (tests); see [`Server::addrs`].
    pub rtde_port: u16,
    pub dashboard_port: u16,
    pub script_port: u16,
    /// Reported by `v`: major ≥ 5 tells clients this is an e-Series controller (500 Hz).
    pub controller_version: [u32; 4],
    pub serial_number: String,
    pub robot_model: String,
    pub cycle_hz: f64,
    pub max_clients: usize,
    /// Log each program received on the script port (off for batch data generation).
    pub log_programs: bool,
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            bind_ip: IpAddr::V4(Ipv4Addr::LOCALHOST),
            rtde_port: 30004,
            dashboard_port: 29999,
            script_port: 30003,
            controller_version: [5, 11, 1, 108318],
            serial_number: "20205500001".to_string(),
            robot_model: "UR10".to_string(),
            cycle_hz: 500.0,
            max_clients: 16,
            log_programs: true,
        }
    }
}

#[derive(Debug, Error)]
pub enum ServerError {
    #[error("cannot bind {what} on {addr}: {source}")]
    Bind { what: &'static str, addr: SocketAddr, source: std::io::Error },
    #[error("cannot spawn a server thread: {0}")]
    Spawn(std::io::Error),
}

/// A program received on the script port: a top-level `def name(): … end`, or a bare statement
/// (`name` empty) such as `stopj(2)`.
#[derive(Debug, Clone, PartialEq)]
pub struct ScriptProgram {
    pub name: String,
    pub text: String,
}

/// Dashboard commands the controller acts on (the dashboard thread already answered them).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DashboardCommand {
    Stop,
    Pause,
    Play,
    PowerOn,
    PowerOff,
    BrakeRelease,
    UnlockProtectiveStop,
    CloseSafetyPopup,
    RestartSafety,
}

/// Counters for tests and logs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ServerStats {
    pub connections_total: u64,
    pub connections_open: u64,
    pub malformed_packages: u64,
    pub rejected_inputs: u64,
    pub refused_setups: u64,
}

struct State {
    table: Table,
    /// Connection id that owns each input field (0 = free).
    claims: Vec<u64>,
    /// Cycle of the last client write per field (0 = never); the RTDE watchdog reads it.
    last_write_cycle: Vec<u64>,
    cycle: u64,
    scripts: VecDeque<ScriptProgram>,
    dashboard: VecDeque<DashboardCommand>,
    program: Option<String>,
    stats: ServerStats,
    /// Input packages applied so far (every client): what a lock-step driver waits on.
    inputs_applied: u64,
}

struct Shared {
    cfg: ServerConfig,
    state: Mutex<State>,
    cycle_cv: Condvar,
    /// Notified after each applied input package.
    input_cv: Condvar,
    stop: AtomicBool,
    next_conn: AtomicU64,
    open: AtomicUsize,
}

impl Shared {
    fn new(cfg: ServerConfig) -> Shared {
        let reg = Registry::get();
        Shared {
            cfg,
            state: Mutex::new(State {
                table: Table::new(),
                claims: vec![0; reg.len()],
                last_write_cycle: vec![0; reg.len()],
                cycle: 0,
                scripts: VecDeque::new(),
                dashboard: VecDeque::new(),
                program: None,
                stats: ServerStats::default(),
                inputs_applied: 0,
            }),
            cycle_cv: Condvar::new(),
            input_cv: Condvar::new(),
            stop: AtomicBool::new(false),
            next_conn: AtomicU64::new(1),
            open: AtomicUsize::new(0),
        }
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // A panicking connection thread must not take the controller down with it.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// What the controller sees and changes in one cycle.
pub struct CycleIo<'a> {
    pub table: &'a mut Table,
    /// Number of this cycle (the first is 1).
    pub cycle: u64,
    last_write_cycle: &'a [u64],
    scripts: &'a mut VecDeque<ScriptProgram>,
    dashboard: &'a mut VecDeque<DashboardCommand>,
    program: &'a mut Option<String>,
}

impl CycleIo<'_> {
    /// Cycle at which a client last wrote `s` (0 = never).
    pub fn last_write_cycle(&self, s: Slot) -> u64 {
        self.last_write_cycle[s.0 as usize]
    }
    pub fn take_script(&mut self) -> Option<ScriptProgram> {
        self.scripts.pop_front()
    }
    pub fn take_dashboard(&mut self) -> Option<DashboardCommand> {
        self.dashboard.pop_front()
    }
    /// Name of the running program for the dashboard (`None` = stopped).
    pub fn set_program(&mut self, name: Option<&str>) {
        if self.program.as_deref() != name {
            *self.program = name.map(str::to_string);
        }
    }
}

pub struct Server {
    shared: Arc<Shared>,
    threads: Vec<JoinHandle<()>>,
    addrs: [SocketAddr; 3],
}

impl Server {
    /// Binds the three ports and starts serving. Outputs read zero until the first cycle.
    pub fn start(cfg: ServerConfig) -> Result<Server, ServerError> {
        let bind = |what: &'static str, port: u16| {
            let addr = SocketAddr::new(cfg.bind_ip, port);
            let l = TcpListener::bind(addr).map_err(|source| ServerError::Bind { what, addr, source })?;
            l.set_nonblocking(true).map_err(|source| ServerError::Bind { what, addr, source })?;
            Ok::<_, ServerError>(l)
        };
        let rtde = bind("RTDE", cfg.rtde_port)?;
        let dash = bind("dashboard", cfg.dashboard_port)?;
        let script = bind("script", cfg.script_port)?;
        let addrs = [local(&rtde), local(&dash), local(&script)];
        let shared = Arc::new(Shared::new(cfg));
        let mut threads = Vec::new();
        for (name, listener, kind) in
            [("rtde-accept", rtde, Kind::Rtde), ("dash-accept", dash, Kind::Dashboard), ("script-accept", script, Kind::Script)]
        {
            let sh = shared.clone();
            let h = std::thread::Builder::new()
                .name(name.into())
                .spawn(move || accept_loop(sh, listener, kind))
                .map_err(ServerError::Spawn)?;
            threads.push(h);
        }
        Ok(Server { shared, threads, addrs })
    }

    /// RTDE, dashboard and script addresses actually bound.
    pub fn addrs(&self) -> [SocketAddr; 3] {
        self.addrs
    }

    /// One controller cycle: `f` reads inputs and writes outputs under the lock, then every
    /// streaming client is woken to send this cycle's values. Keep `f` short (no I/O).
    pub fn cycle<R>(&self, f: impl FnOnce(&mut CycleIo<'_>) -> R) -> R {
        let mut st = self.shared.lock();
        st.cycle += 1;
        let State { table, last_write_cycle, cycle, scripts, dashboard, program, .. } = &mut *st;
        let mut io = CycleIo { table, cycle: *cycle, last_write_cycle, scripts, dashboard, program };
        let r = f(&mut io);
        drop(st);
        self.shared.cycle_cv.notify_all();
        r
    }

    /// Input packages applied so far, from every client.
    pub fn inputs_applied(&self) -> u64 {
        self.shared.lock().inputs_applied
    }

    /// Waits until more than `n` input packages have been applied (or `timeout`); returns the
    /// count then. A lock-step driver (sim time waits for the client: data generation, tests)
    /// calls it after each [`Server::cycle`] so that every cycle's output is answered before
    /// the next cycle runs, whatever the machine's load.
    pub fn wait_inputs_beyond(&self, n: u64, timeout: Duration) -> u64 {
        let deadline = std::time::Instant::now() + timeout;
        let mut st = self.shared.lock();
        while st.inputs_applied <= n && !self.shared.stop.load(Ordering::Relaxed) {
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            if left.is_zero() {
                break;
            }
            st = match self.shared.input_cv.wait_timeout(st, left) {
                Ok((g, _)) => g,
                Err(p) => p.into_inner().0,
            };
        }
        st.inputs_applied
    }

    pub fn stats(&self) -> ServerStats {
        let mut s = self.shared.lock().stats;
        s.connections_open = self.shared.open.load(Ordering::Relaxed) as u64;
        s
    }

    /// Stops accepting, closes every connection and joins the acceptors.
    pub fn shutdown(mut self) {
        self.stop_all();
    }

    fn stop_all(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        self.shared.cycle_cv.notify_all();
        for h in self.threads.drain(..) {
            let _ = h.join();
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.stop_all();
    }
}

fn local(l: &TcpListener) -> SocketAddr {
    l.local_addr().unwrap_or_else(|_| SocketAddr::new(IpAddr::V4(Ipv4Addr::UNSPECIFIED), 0))
}

#[derive(Clone, Copy)]
enum Kind {
    Rtde,
    Dashboard,
    Script,
}

fn accept_loop(sh: Arc<Shared>, listener: TcpListener, kind: Kind) {
    let mut conns: Vec<JoinHandle<()>> = Vec::new();
    while !sh.stop.load(Ordering::SeqCst) {
        match listener.accept() {
            Ok((stream, peer)) => {
                conns.retain(|h| !h.is_finished());
                if sh.open.load(Ordering::SeqCst) >= sh.cfg.max_clients {
                    eprintln!("[rtde-server] refusing {peer}: {} clients already connected", sh.cfg.max_clients);
                    let _ = stream.shutdown(Shutdown::Both);
                    continue;
                }
                let _ = stream.set_nonblocking(false);
                let _ = stream.set_nodelay(true);
                let id = sh.next_conn.fetch_add(1, Ordering::SeqCst);
                sh.open.fetch_add(1, Ordering::SeqCst);
                sh.lock().stats.connections_total += 1;
                let sh2 = sh.clone();
                let spawned = std::thread::Builder::new().name(format!("conn-{id}")).spawn(move || {
                    match kind {
                        Kind::Rtde => rtde_connection(&sh2, stream, id, peer),
                        Kind::Dashboard => dashboard_connection(&sh2, stream),
                        Kind::Script => script_connection(&sh2, stream, peer),
                    }
                    sh2.open.fetch_sub(1, Ordering::SeqCst);
                });
                match spawned {
                    Ok(h) => conns.push(h),
                    Err(e) => {
                        sh.open.fetch_sub(1, Ordering::SeqCst);
                        eprintln!("[rtde-server] cannot serve {peer}: {e}");
                    }
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::thread::sleep(Duration::from_millis(10)),
            Err(e) => {
                eprintln!("[rtde-server] accept failed: {e}");
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    }
    for h in conns {
        let _ = h.join();
    }
}

/// The writing half of a connection, shared by the reader (replies) and the streamer (data).
struct Writer {
    stream: Mutex<TcpStream>,
    dead: AtomicBool,
}

impl Writer {
    fn send(&self, bytes: &[u8]) -> bool {
        if self.dead.load(Ordering::SeqCst) {
            return false;
        }
        let mut s = self.stream.lock().unwrap_or_else(|p| p.into_inner());
        if s.write_all(bytes).is_err() {
            self.dead.store(true, Ordering::SeqCst);
            let _ = s.shutdown(Shutdown::Both);
            return false;
        }
        true
    }
}

struct OutputRecipe {
    slots: Vec<Slot>,
    /// Send every n-th controller cycle.
    every_n_cycles: u64,
}

struct Streamer {
    running: Arc<AtomicBool>,
    handle: JoinHandle<()>,
}

/// What the connection loop does after a package was handled.
enum Next {
    /// Send the reply (if any) and go on.
    Reply,
    /// The package cannot be answered in the protocol: drop the link, as a controller does.
    Close,
    /// Send the reply (start accepted), then start streaming this recipe.
    Start(Arc<OutputRecipe>),
    /// Stop streaming, then send the reply.
    Pause,
}

/// One RTDE connection's protocol state, apart from its socket and threads: the connection loop
/// feeds it decoded packages and sends what it answers (and the fuzzer drives it directly).
struct Session {
    id: u64,
    peer: SocketAddr,
    output: Option<Arc<OutputRecipe>>,
    /// Input recipes, id − 1.
    inputs: Vec<Vec<Slot>>,
    protocol_ok: bool,
    streaming: bool,
}

impl Session {
    fn new(id: u64, peer: SocketAddr) -> Session {
        Session { id, peer, output: None, inputs: Vec::new(), protocol_ok: false, streaming: false }
    }

    /// Handles one framed package (`ty`, `payload`); the reply goes into `out`.
    fn handle(&mut self, sh: &Shared, ty: u8, payload: &[u8], out: &mut Vec<u8>) -> Next {
        let peer = self.peer;
        let reg = Registry::get();
        let pkg = match ClientPackage::decode(ty, payload) {
            Ok(p) => p,
            Err(e) => {
                eprintln!("[rtde-server] {peer}: ignoring malformed package: {e}");
                sh.lock().stats.malformed_packages += 1;
                return Next::Reply;
            }
        };
        out.clear();
        match pkg {
            ClientPackage::RequestProtocolVersion(v) => {
                self.protocol_ok = v == codec::PROTOCOL_VERSION;
                if !self.protocol_ok {
                    eprintln!("[rtde-server] {peer}: protocol version {v} declined (only 2)");
                }
                ControllerPackage::ProtocolVersionAccepted(self.protocol_ok).encode(out);
            }
            ClientPackage::GetUrcontrolVersion => {
                let [major, minor, bugfix, build] = sh.cfg.controller_version;
                ControllerPackage::UrcontrolVersion { major, minor, bugfix, build }.encode(out);
            }
            ClientPackage::SetupOutputs { frequency_hz, names } => {
                let entries: Vec<SetupEntry> = names
                    .iter()
                    .map(|n| match reg.lookup(n) {
                        Some(s) if reg.spec(s).access.readable() => SetupEntry::Type(reg.spec(s).ty),
                        _ => SetupEntry::NotFound,
                    })
                    .collect();
                if !setup_reply_fits(&entries) {
                    eprintln!("[rtde-server] {peer}: output setup of {} names: reply cannot be framed; closing this connection", names.len());
                    sh.lock().stats.malformed_packages += 1;
                    return Next::Close;
                }
                let freq_ok = frequency_hz.is_finite() && frequency_hz > 0.0 && frequency_hz <= sh.cfg.cycle_hz;
                // Header and recipe id, then the fields: it must fit the u16 size field.
                let data_len = codec::HEADER_LEN + 1 + entries.iter().map(|e| if let SetupEntry::Type(t) = e { t.size() } else { 0 }).sum::<usize>();
                let ok = self.protocol_ok && !self.streaming && freq_ok && !names.is_empty() && data_len <= codec::MAX_PACKAGE_LEN && entries.iter().all(|e| matches!(e, SetupEntry::Type(_)));
                if ok {
                    let slots = names.iter().filter_map(|n| reg.lookup(n)).collect();
                    let every = (sh.cfg.cycle_hz / frequency_hz).round().max(1.0) as u64;
                    self.output = Some(Arc::new(OutputRecipe { slots, every_n_cycles: every }));
                } else {
                    let missing: Vec<&str> = names.iter().zip(&entries).filter(|(_, e)| **e == SetupEntry::NotFound).map(|(n, _)| *n).collect();
                    eprintln!(
                        "[rtde-server] {peer}: output setup refused (frequency {frequency_hz} Hz, not found: {missing:?}, streaming: {}, data package {data_len} bytes)",
                        self.streaming
                    );
                    sh.lock().stats.refused_setups += 1;
                }
                ControllerPackage::OutputsSetup { recipe_id: u8::from(ok), entries }.encode(out);
            }
            ClientPackage::SetupInputs { names } => {
                let mut st = sh.lock();
                let entries: Vec<SetupEntry> = names
                    .iter()
                    .map(|n| match reg.lookup(n) {
                        Some(s) if reg.spec(s).access.writable() => {
                            let owner = st.claims[s.0 as usize];
                            if owner != 0 && owner != self.id {
                                SetupEntry::InUse
                            } else {
                                SetupEntry::Type(reg.spec(s).ty)
                            }
                        }
                        _ => SetupEntry::NotFound,
                    })
                    .collect();
                if !setup_reply_fits(&entries) {
                    drop(st);
                    eprintln!("[rtde-server] {peer}: input setup of {} names: reply cannot be framed; closing this connection", names.len());
                    sh.lock().stats.malformed_packages += 1;
                    return Next::Close;
                }
                let ok = self.protocol_ok && !names.is_empty() && self.inputs.len() < 255 && entries.iter().all(|e| matches!(e, SetupEntry::Type(_)));
                let recipe_id = if ok {
                    let slots: Vec<Slot> = names.iter().filter_map(|n| reg.lookup(n)).collect();
                    for s in &slots {
                        st.claims[s.0 as usize] = self.id;
                    }
                    self.inputs.push(slots);
                    self.inputs.len() as u8
                } else {
                    st.stats.refused_setups += 1;
                    let bad: Vec<String> = names.iter().zip(&entries).filter(|(_, e)| !matches!(e, SetupEntry::Type(_))).map(|(n, e)| format!("{n}: {}", e.as_str())).collect();
                    eprintln!("[rtde-server] {peer}: input setup refused: {bad:?}");
                    0
                };
                drop(st);
                ControllerPackage::InputsSetup { recipe_id, entries }.encode(out);
            }
            ClientPackage::Start => {
                let ok = self.protocol_ok && self.output.is_some();
                // Reply first: the client must see the acceptance before the first U.
                ControllerPackage::StartAccepted(ok).encode(out);
                if ok && !self.streaming {
                    if let Some(recipe) = self.output.clone() {
                        self.streaming = true;
                        return Next::Start(recipe);
                    }
                }
            }
            ClientPackage::Pause => {
                ControllerPackage::PauseAccepted(true).encode(out);
                self.streaming = false;
                return Next::Pause;
            }
            ClientPackage::Data { recipe_id, payload } => {
                apply_inputs(sh, &self.inputs, recipe_id, payload, peer);
            }
            ClientPackage::Text { message, source, level } => {
                eprintln!("[rtde-server] {peer}: text from client ({source}, level {level}): {message}");
            }
        }
        Next::Reply
    }

    /// The connection is gone: its input claims are free again.
    fn release(&self, sh: &Shared) {
        let mut st = sh.lock();
        for c in st.claims.iter_mut() {
            if *c == self.id {
                *c = 0;
            }
        }
    }
}

fn rtde_connection(sh: &Arc<Shared>, stream: TcpStream, id: u64, peer: SocketAddr) {
    let mut reader = stream;
    let _ = reader.set_read_timeout(Some(Duration::from_millis(100)));
    let _ = reader.set_write_timeout(Some(Duration::from_millis(500)));
    let writer = match reader.try_clone() {
        Ok(w) => Arc::new(Writer { stream: Mutex::new(w), dead: AtomicBool::new(false) }),
        Err(e) => {
            eprintln!("[rtde-server] {peer}: {e}");
            return;
        }
    };
    let mut framer = Framer::new();
    let mut buf = [0u8; 4096];
    let mut out = Vec::with_capacity(1024);
    let mut session = Session::new(id, peer);
    let mut streamer: Option<Streamer> = None;
    let stop_streamer = |streamer: &mut Option<Streamer>| {
        if let Some(s) = streamer.take() {
            s.running.store(false, Ordering::SeqCst);
            sh.cycle_cv.notify_all();
            let _ = s.handle.join();
        }
    };

    'conn: while !sh.stop.load(Ordering::SeqCst) && !writer.dead.load(Ordering::SeqCst) {
        let n = match reader.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => n,
            Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => continue,
            Err(_) => break,
        };
        framer.push(&buf[..n]);
        loop {
            let (ty, payload) = match framer.next_package() {
                Ok(Some(p)) => p,
                Ok(None) => break,
                Err(e) => {
                    // A size below the header cannot be resynchronised: a real controller drops
                    // the link too.
                    eprintln!("[rtde-server] {peer}: {e}; closing this connection");
                    sh.lock().stats.malformed_packages += 1;
                    break 'conn;
                }
            };
            out.clear();
            match session.handle(sh, ty, payload, &mut out) {
                Next::Reply => {}
                Next::Close => break 'conn,
                Next::Start(recipe) => {
                    if !writer.send(&out) {
                        break 'conn;
                    }
                    out.clear();
                    match spawn_streamer(sh.clone(), writer.clone(), recipe, id) {
                        Ok(s) => streamer = Some(s),
                        Err(e) => {
                            session.streaming = false;
                            eprintln!("[rtde-server] {peer}: {e}");
                        }
                    }
                }
                Next::Pause => stop_streamer(&mut streamer),
            }
            if !out.is_empty() && !writer.send(&out) {
                break 'conn;
            }
        }
    }
    stop_streamer(&mut streamer);
    session.release(sh);
    let _ = reader.shutdown(Shutdown::Both);
}

/// Feeds `bytes` to one RTDE session as a client's stream (framing, decoding, handling) on a
/// controller that has no sockets or threads: what fuzzing drives. Returns the replies' total
/// size. Never panics on any input.
#[doc(hidden)]
pub fn fuzz_session(bytes: &[u8]) -> usize {
    let sh = Shared::new(ServerConfig::default());
    let mut session = Session::new(1, SocketAddr::from(([127, 0, 0, 1], 1)));
    let mut framer = Framer::new();
    let mut out = Vec::new();
    let mut replied = 0;
    // In chunks, as a socket delivers them.
    for chunk in bytes.chunks(97) {
        framer.push(chunk);
        loop {
            match framer.next_package() {
                Ok(Some((ty, payload))) => {
                    out.clear();
                    match session.handle(&sh, ty, payload, &mut out) {
                        Next::Close => return replied,
                        _ => replied += out.len(),
                    }
                }
                Ok(None) => break,
                Err(_) => return replied,
            }
        }
    }
    session.release(&sh);
    replied
}

/// Whether a setup reply listing `entries` fits one package (the size field is a u16). Tens of
/// thousands of unknown names do not: such a request cannot be answered in the protocol.
fn setup_reply_fits(entries: &[SetupEntry]) -> bool {
    let text: usize = entries.iter().map(|e| e.as_str().len() + 1).sum();
    codec::HEADER_LEN + 1 + text.saturating_sub(1) <= codec::MAX_PACKAGE_LEN
}

/// Decodes a whole input package against its recipe before applying anything: a malformed or
/// mistyped package changes nothing.
fn apply_inputs(sh: &Shared, inputs: &[Vec<Slot>], recipe_id: u8, payload: &[u8], peer: SocketAddr) {
    let reg = Registry::get();
    let Some(slots) = (recipe_id as usize).checked_sub(1).and_then(|i| inputs.get(i)) else {
        eprintln!("[rtde-server] {peer}: data package for unknown input recipe {recipe_id}");
        sh.lock().stats.rejected_inputs += 1;
        return;
    };
    let expected: usize = slots.iter().map(|s| reg.spec(*s).ty.size()).sum();
    if payload.len() != expected {
        eprintln!(
            "[rtde-server] {peer}: input recipe {recipe_id}: {} bytes, recipe needs {expected}; ignored",
            payload.len()
        );
        sh.lock().stats.rejected_inputs += 1;
        return;
    }
    let mut values = Vec::with_capacity(slots.len());
    let mut off = 0;
    for s in slots {
        let ty = reg.spec(*s).ty;
        match Value::decode(ty, &payload[off..]) {
            Some(v) => values.push(v),
            None => return,
        }
        off += ty.size();
    }
    let mut st = sh.lock();
    let cycle = st.cycle.max(1);
    for (s, v) in slots.iter().zip(values.iter()) {
        st.table.set(*s, *v);
        st.last_write_cycle[s.0 as usize] = cycle;
    }
    apply_masked_outputs(&mut st.table, slots);
    st.inputs_applied += 1;
    drop(st);
    sh.input_cv.notify_all();
}

/// Digital outputs and the speed slider act on receipt through their masks, as on a controller
/// (a later package with another mask must not undo this one).
fn apply_masked_outputs(t: &mut Table, written: &[Slot]) {
    let pairs = [
        (slot::STANDARD_DIGITAL_OUTPUT_MASK, slot::STANDARD_DIGITAL_OUTPUT, 0u32),
        (slot::CONFIGURABLE_DIGITAL_OUTPUT_MASK, slot::CONFIGURABLE_DIGITAL_OUTPUT, 8),
        (slot::TOOL_DIGITAL_OUTPUT_MASK, slot::TOOL_DIGITAL_OUTPUT, 16),
    ];
    for (mask_s, val_s, shift) in pairs {
        if !written.contains(&mask_s) {
            continue;
        }
        let width_mask: u64 = if shift == 16 { 0x3 } else { 0xff };
        let mask = u64::from(t.u8(mask_s)) & width_mask;
        let val = u64::from(t.u8(val_s)) & width_mask;
        let bits = t.u64(slot::ACTUAL_DIGITAL_OUTPUT_BITS);
        let bits = (bits & !(mask << shift)) | ((val & mask) << shift);
        t.set_u64(slot::ACTUAL_DIGITAL_OUTPUT_BITS, bits);
    }
    if written.contains(&slot::SPEED_SLIDER_MASK) && t.u32(slot::SPEED_SLIDER_MASK) & 1 == 1 {
        let f = t.f64(slot::SPEED_SLIDER_FRACTION);
        if f.is_finite() {
            t.set_f64(slot::TARGET_SPEED_FRACTION, f.clamp(0.0, 1.0));
        }
    }
}

fn spawn_streamer(
    sh: Arc<Shared>,
    writer: Arc<Writer>,
    recipe: Arc<OutputRecipe>,
    id: u64,
) -> std::io::Result<Streamer> {
    let running = Arc::new(AtomicBool::new(true));
    let run = running.clone();
    let handle = std::thread::Builder::new().name(format!("stream-{id}")).spawn(move || {
        let mut out = Vec::with_capacity(2048);
        let mut next = sh.lock().cycle + 1;
        while run.load(Ordering::SeqCst) && !sh.stop.load(Ordering::SeqCst) {
            let mut st = sh.lock();
            while st.cycle < next && run.load(Ordering::SeqCst) && !sh.stop.load(Ordering::SeqCst) {
                st = match sh.cycle_cv.wait_timeout(st, Duration::from_millis(100)) {
                    Ok((g, _)) => g,
                    Err(p) => p.into_inner().0,
                };
            }
            if !run.load(Ordering::SeqCst) || sh.stop.load(Ordering::SeqCst) {
                break;
            }
            out.clear();
            out.extend_from_slice(&[0, 0, codec::TYPE_DATA_PACKAGE, 1]);
            for s in &recipe.slots {
                st.table.get(*s).encode(&mut out);
            }
            // Lagging behind (fast sim, slow client) sends the newest cycle, never a backlog.
            next = st.cycle + recipe.every_n_cycles;
            drop(st);
            let size = out.len().min(codec::MAX_PACKAGE_LEN) as u16;
            out[..2].copy_from_slice(&size.to_be_bytes());
            if !writer.send(&out) {
                break;
            }
        }
    })?;
    Ok(Streamer { running, handle })
}

fn dashboard_connection(sh: &Shared, stream: TcpStream) {
    let _ = stream.set_read_timeout(Some(Duration::from_millis(200)));
    let Ok(mut w) = stream.try_clone() else { return };
    if w.write_all(b"Connected: Universal Robots Dashboard Server\n").is_err() {
        return;
    }
    let mut r = BufReader::new(stream);
    let mut line = String::new();
    while !sh.stop.load(Ordering::SeqCst) {
        match r.read_line(&mut line) {
            Ok(0) => return,
            Ok(_) => {}
            Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => continue,
            Err(_) => return,
        }
        if !line.ends_with('\n') {
            continue; // partial line: keep reading
        }
        let cmd = line.trim().to_string();
        line.clear();
        let (reply, quit) = dashboard_reply(sh, &cmd);
        if w.write_all(reply.as_bytes()).and_then(|_| w.write_all(b"\n")).is_err() || quit {
            return;
        }
    }
}

fn dashboard_reply(sh: &Shared, cmd: &str) -> (String, bool) {
    let mut st = sh.lock();
    let robot_mode = st.table.i32(slot::ROBOT_MODE);
    let safety_mode = st.table.i32(slot::SAFETY_MODE);
    let program = st.program.clone();
    let mut queue = |c| st.dashboard.push_back(c);
    let [ma, mi, bu, bd] = sh.cfg.controller_version;
    let lower = cmd.to_ascii_lowercase();
    let reply = match lower.as_str() {
        "polyscopeversion" => format!("URSoftware {ma}.{mi}.{bu}.{bd} (Dec 07 2021)"),
        "version" => format!("{ma}.{mi}.{bu}.{bd}"),
        "get serial number" => sh.cfg.serial_number.clone(),
        "get robot model" => sh.cfg.robot_model.clone(),
        "is in remote control" => "true".into(),
        "robotmode" => format!("Robotmode: {}", robot_mode_name(robot_mode)),
        "safetymode" => format!("Safetymode: {}", safety_mode_name(safety_mode)),
        "safetystatus" => format!("Safetystatus: {}", safety_mode_name(safety_mode)),
        "running" => format!("Program running: {}", program.is_some()),
        "programstate" => match &program {
            Some(p) => format!("PLAYING {p}"),
            None => "STOPPED <unnamed>".into(),
        },
        "get loaded program" => "No program loaded".into(),
        "is program saved" => "false <unnamed>".into(),
        "stop" => {
            queue(DashboardCommand::Stop);
            "Stopped".into()
        }
        "pause" => {
            queue(DashboardCommand::Pause);
            "Pausing program".into()
        }
        "play" => {
            queue(DashboardCommand::Play);
            "Failed to execute: play".into()
        }
        "power on" => {
            queue(DashboardCommand::PowerOn);
            "Powering on".into()
        }
        "power off" => {
            queue(DashboardCommand::PowerOff);
            "Powering off".into()
        }
        "brake release" => {
            queue(DashboardCommand::BrakeRelease);
            "Brake releasing".into()
        }
        "unlock protective stop" => {
            queue(DashboardCommand::UnlockProtectiveStop);
            "Protective stop releasing".into()
        }
        "close safety popup" => {
            queue(DashboardCommand::CloseSafetyPopup);
            "closing safety popup".into()
        }
        "restart safety" => {
            queue(DashboardCommand::RestartSafety);
            "Restarting safety".into()
        }
        "close popup" => "closing popup".into(),
        "quit" => return ("Disconnected".into(), true),
        _ if lower.starts_with("popup ") => "showing popup".into(),
        _ if lower.starts_with("load ") => format!("File not found: {}", &cmd[5..]),
        _ => format!("could not understand: '{cmd}'"),
    };
    (reply, false)
}

fn robot_mode_name(m: i32) -> &'static str {
    match m {
        -1 => "NO_CONTROLLER",
        0 => "DISCONNECTED",
        1 => "CONFIRM_SAFETY",
        2 => "BOOTING",
        3 => "POWER_OFF",
        4 => "POWER_ON",
        5 => "IDLE",
        6 => "BACKDRIVE",
        7 => "RUNNING",
        8 => "UPDATING_FIRMWARE",
        _ => "UNKNOWN",
    }
}

fn safety_mode_name(m: i32) -> &'static str {
    match m {
        1 => "NORMAL",
        2 => "REDUCED",
        3 => "PROTECTIVE_STOP",
        4 => "RECOVERY",
        5 => "SAFEGUARD_STOP",
        6 => "SYSTEM_EMERGENCY_STOP",
        7 => "ROBOT_EMERGENCY_STOP",
        8 => "VIOLATION",
        9 => "FAULT",
        _ => "UNKNOWN",
    }
}

/// Splits URScript arriving on the script port into programs: a `def`/`sec` block is complete when
/// its block depth returns to zero; a line outside any block is a statement of its own.
#[derive(Debug, Default)]
pub struct ScriptSplitter {
    pending: String,
    program: String,
    name: String,
    depth: usize,
}

impl ScriptSplitter {
    pub fn push(&mut self, text: &str, mut emit: impl FnMut(ScriptProgram)) {
        self.pending.push_str(text);
        while let Some(nl) = self.pending.find('\n') {
            let line: String = self.pending.drain(..=nl).collect();
            self.line(&line, &mut emit);
        }
    }

    fn line(&mut self, line: &str, emit: &mut impl FnMut(ScriptProgram)) {
        let code = line.split('#').next().unwrap_or("").trim();
        let first = code.split(|c: char| c.is_whitespace() || c == '(').next().unwrap_or("");
        let opens = matches!(first, "def" | "sec" | "thread" | "if" | "while" | "for") && code.ends_with(':');
        if self.depth == 0 {
            if code.is_empty() {
                return;
            }
            if opens && matches!(first, "def" | "sec") {
                self.name = code[first.len()..].trim().split('(').next().unwrap_or("").trim().to_string();
                self.program.clear();
                self.program.push_str(line);
                self.depth = 1;
            } else {
                emit(ScriptProgram { name: String::new(), text: code.to_string() });
            }
            return;
        }
        self.program.push_str(line);
        if opens {
            self.depth += 1;
        } else if first == "end" {
            self.depth -= 1;
            if self.depth == 0 {
                emit(ScriptProgram { name: std::mem::take(&mut self.name), text: std::mem::take(&mut self.program) });
            }
        }
    }
}

fn script_connection(sh: &Shared, mut stream: TcpStream, peer: SocketAddr) {
    let _ = stream.set_read_timeout(Some(Duration::from_millis(200)));
    let mut splitter = ScriptSplitter::default();
    let mut buf = [0u8; 8192];
    let mut carry: Vec<u8> = Vec::new();
    while !sh.stop.load(Ordering::SeqCst) {
        let n = match stream.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => n,
            Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => continue,
            Err(_) => break,
        };
        carry.extend_from_slice(&buf[..n]);
        // Keep an incomplete UTF-8 sequence for the next read.
        let valid = match std::str::from_utf8(&carry) {
            Ok(s) => s.len(),
            Err(e) if e.error_len().is_none() => e.valid_up_to(),
            Err(_) => {
                eprintln!("[rtde-server] {peer}: script is not UTF-8; dropped");
                carry.clear();
                continue;
            }
        };
        let text = String::from_utf8_lossy(&carry[..valid]).into_owned();
        carry.drain(..valid);
        splitter.push(&text, |p| {
            if sh.cfg.log_programs {
                eprintln!("[rtde-server] {peer}: script {:?} received ({} bytes)", p.name, p.text.len());
            }
            sh.lock().scripts.push_back(p);
        });
    }
    // A program whose sender closed the socket before a final newline.
    splitter.push("\n", |p| sh.lock().scripts.push_back(p));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn script_splitter_finds_programs_and_statements() {
        let mut got = Vec::new();
        let mut s = ScriptSplitter::default();
        let text = "def rtde_control():\n  while True:\n    if x == 1:\n      y = 2\n    elif x:\n      z()\n    end\n  end\nend\nstopj(2)\n";
        // Fed in awkward pieces.
        for chunk in text.as_bytes().chunks(7) {
            s.push(std::str::from_utf8(chunk).unwrap(), |p| got.push(p));
        }
        assert_eq!(got.len(), 2);
        assert_eq!(got[0].name, "rtde_control");
        assert!(got[0].text.ends_with("end\n"));
        assert_eq!(got[1], ScriptProgram { name: String::new(), text: "stopj(2)".into() });
    }

    #[test]
    fn masked_digital_outputs() {
        let mut t = Table::new();
        t.set(slot::STANDARD_DIGITAL_OUTPUT_MASK, Value::Uint8(0b0000_0100));
        t.set(slot::STANDARD_DIGITAL_OUTPUT, Value::Uint8(0xff));
        apply_masked_outputs(&mut t, &[slot::STANDARD_DIGITAL_OUTPUT_MASK, slot::STANDARD_DIGITAL_OUTPUT]);
        assert_eq!(t.u64(slot::ACTUAL_DIGITAL_OUTPUT_BITS), 0b100);
        t.set(slot::TOOL_DIGITAL_OUTPUT_MASK, Value::Uint8(0b01));
        t.set(slot::TOOL_DIGITAL_OUTPUT, Value::Uint8(0b11));
        apply_masked_outputs(&mut t, &[slot::TOOL_DIGITAL_OUTPUT_MASK]);
        assert_eq!(t.u64(slot::ACTUAL_DIGITAL_OUTPUT_BITS), 0b100 | (1 << 16));
        t.set(slot::STANDARD_DIGITAL_OUTPUT, Value::Uint8(0));
        apply_masked_outputs(&mut t, &[slot::STANDARD_DIGITAL_OUTPUT_MASK]);
        assert_eq!(t.u64(slot::ACTUAL_DIGITAL_OUTPUT_BITS), 1 << 16);
    }
}

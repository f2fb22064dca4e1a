//! The PC side of RTDE: a blocking client for one controller connection (negotiate, recipes,
//! start/pause, send inputs, receive outputs), plus the dashboard and script-port helpers.
//!
//! Every reply is checked against UR's field table: a controller that answers with another type
//! than UR documents (or NOT_FOUND / IN_USE) is refused with an error naming the field, so a
//! misbehaving server can never make the client decode garbage. Receiving decodes into a
//! caller-owned value slice; the stream path allocates nothing.

use crate::codec::{self, ClientPackage, ControllerPackage, DecodeError, FieldType, Framer, SetupEntry, Value};
use crate::fields::Registry;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum ClientError {
    #[error("cannot connect to {addr}: {source}")]
    Connect { addr: String, source: std::io::Error },
    #[error("connection lost: {0}")]
    Io(#[from] std::io::Error),
    #[error("controller sent a malformed package: {0}")]
    Malformed(#[from] DecodeError),
    #[error("no answer within {0:?}")]
    Timeout(Duration),
    #[error("controller refused protocol version {0}")]
    ProtocolRefused(u16),
    #[error("field {name:?} is {entry} on this controller")]
    FieldRefused { name: String, entry: &'static str },
    #[error("field {name:?}: controller says {got}, UR documents {expected}")]
    TypeMismatch { name: String, expected: &'static str, got: &'static str },
    #[error("unknown field {0:?} (not in UR's RTDE field table)")]
    UnknownField(String),
    #[error("controller refused the {0} recipe")]
    RecipeRefused(&'static str),
    #[error("controller refused {0}")]
    Refused(&'static str),
    #[error("{values} values for a recipe of {fields} fields, or a value of the wrong type")]
    BadValues { values: usize, fields: usize },
    #[error("data package of {got} bytes for recipe {recipe}, expected {expected}")]
    BadDataLength { recipe: u8, got: usize, expected: usize },
}

#[derive(Debug, Clone)]
pub struct OutputRecipe {
    pub id: u8,
    pub names: Vec<String>,
    pub types: Vec<FieldType>,
    pub payload_len: usize,
}

#[derive(Debug, Clone)]
pub struct InputRecipe {
    pub id: u8,
    pub names: Vec<String>,
    pub types: Vec<FieldType>,
}

/// What the controller said in a text message (kept, never interleaved with replies).
#[derive(Debug, Clone)]
pub struct TextMessage {
    pub message: String,
    pub source: String,
    pub level: u8,
}

/// The most bytes one [`RtdeClient::receive_latest`] call takes from the socket (far above any
/// recipe at 500 Hz), so that a controller sending faster than the client reads can neither keep
/// the call from returning nor grow the buffer without bound; the next call takes the rest.
pub const MAX_DRAIN_BYTES: usize = 1 << 20;

pub struct RtdeClient {
    stream: TcpStream,
    framer: Framer,
    buf: Box<[u8; 16384]>,
    out: Vec<u8>,
    pub messages: Vec<TextMessage>,
    pub reply_timeout: Duration,
}

enum Reply {
    Accepted(bool),
    Version([u32; 4]),
    Setup(u8, Vec<SetupEntry>),
}

impl RtdeClient {
    /// Connects (TCP_NODELAY) to `host:port`.
    pub fn connect(host: &str, port: u16, timeout: Duration) -> Result<RtdeClient, ClientError> {
        let addr_s = format!("{host}:{port}");
        let addrs: Vec<SocketAddr> = addr_s
            .to_socket_addrs()
            .map_err(|source| ClientError::Connect { addr: addr_s.clone(), source })?
            .collect();
        let mut last = None;
        for a in addrs {
            match TcpStream::connect_timeout(&a, timeout) {
                Ok(stream) => {
                    let _ = stream.set_nodelay(true);
                    return Ok(RtdeClient {
                        stream,
                        framer: Framer::new(),
                        buf: Box::new([0u8; 16384]),
                        out: Vec::with_capacity(1024),
                        messages: Vec::new(),
                        reply_timeout: Duration::from_secs(2),
                    });
                }
                Err(e) => last = Some(e),
            }
        }
        Err(ClientError::Connect {
            addr: addr_s,
            source: last.unwrap_or_else(|| std::io::Error::new(std::io::ErrorKind::NotFound, "no address")),
        })
    }

    fn send_pkg(&mut self, p: &ClientPackage<'_>) -> Result<(), ClientError> {
        self.out.clear();
        p.encode(&mut self.out);
        self.stream.write_all(&self.out)?;
        Ok(())
    }

    /// Sends a request and waits for its reply of type `ty`; data packages and text messages
    /// arriving in between are skipped (texts are kept in `messages`).
    fn request(&mut self, p: ClientPackage<'_>, ty: u8) -> Result<Reply, ClientError> {
        self.send_pkg(&p)?;
        let timeout = self.reply_timeout;
        let deadline = Instant::now() + timeout;
        loop {
            let reply = self.read_one(deadline, timeout, |t, payload| {
                if t == codec::TYPE_DATA_PACKAGE || t == codec::TYPE_TEXT_MESSAGE {
                    return Ok(None);
                }
                if t != ty {
                    return Ok(None);
                }
                let r = match ControllerPackage::decode(t, payload)? {
                    ControllerPackage::ProtocolVersionAccepted(a)
                    | ControllerPackage::StartAccepted(a)
                    | ControllerPackage::PauseAccepted(a) => Reply::Accepted(a),
                    ControllerPackage::UrcontrolVersion { major, minor, bugfix, build } => Reply::Version([major, minor, bugfix, build]),
                    ControllerPackage::OutputsSetup { recipe_id, entries } | ControllerPackage::InputsSetup { recipe_id, entries } => {
                        Reply::Setup(recipe_id, entries)
                    }
                    _ => return Ok(None),
                };
                Ok(Some(r))
            })?;
            if let Some(r) = reply {
                return Ok(r);
            }
        }
    }

    /// Reads one package and lets `f` look at it (text messages are recorded first). `timeout` is
    /// what a [`ClientError::Timeout`] reports: the caller's, which `deadline` was computed from.
    fn read_one<R>(
        &mut self,
        deadline: Instant,
        timeout: Duration,
        f: impl FnOnce(u8, &[u8]) -> Result<Option<R>, ClientError>,
    ) -> Result<Option<R>, ClientError> {
        loop {
            match self.framer.next_package()? {
                Some((ty, payload)) => {
                    if ty == codec::TYPE_TEXT_MESSAGE {
                        if let Ok(ControllerPackage::Text { message, source, level }) = ControllerPackage::decode(ty, payload) {
                            let m = TextMessage { message: message.into(), source: source.into(), level };
                            self.messages.push(m);
                        }
                        return Ok(None);
                    }
                    return f(ty, payload);
                }
                None => {
                    let now = Instant::now();
                    if now >= deadline {
                        return Err(ClientError::Timeout(timeout));
                    }
                    self.stream.set_read_timeout(Some((deadline - now).max(Duration::from_millis(1))))?;
                    match self.stream.read(&mut self.buf[..]) {
                        Ok(0) => {
                            return Err(ClientError::Io(std::io::Error::new(
                                std::io::ErrorKind::UnexpectedEof,
                                "controller closed the connection",
                            )))
                        }
                        Ok(n) => {
                            let (framer, buf) = (&mut self.framer, &self.buf);
                            framer.push(&buf[..n]);
                        }
                        Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {
                            return Err(ClientError::Timeout(timeout))
                        }
                        // A signal (SIGTERM for a controlled shutdown) while blocked: the link is
                        // fine; wait on until the deadline.
                        Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                        Err(e) => return Err(e.into()),
                    }
                }
            }
        }
    }

    pub fn negotiate_protocol(&mut self) -> Result<(), ClientError> {
        match self.request(ClientPackage::RequestProtocolVersion(codec::PROTOCOL_VERSION), codec::TYPE_REQUEST_PROTOCOL_VERSION)? {
            Reply::Accepted(true) => Ok(()),
            _ => Err(ClientError::ProtocolRefused(codec::PROTOCOL_VERSION)),
        }
    }

    pub fn controller_version(&mut self) -> Result<[u32; 4], ClientError> {
        match self.request(ClientPackage::GetUrcontrolVersion, codec::TYPE_GET_URCONTROL_VERSION)? {
            Reply::Version(v) => Ok(v),
            _ => Err(ClientError::Refused("version request")),
        }
    }

    fn check_entries(names: &[&str], entries: &[SetupEntry], writable: bool) -> Result<Vec<FieldType>, ClientError> {
        let reg = Registry::get();
        if entries.len() != names.len() {
            return Err(ClientError::Refused("setup (reply has another number of fields)"));
        }
        let mut types = Vec::with_capacity(names.len());
        for (n, e) in names.iter().zip(entries) {
            let slot = reg.lookup(n).ok_or_else(|| ClientError::UnknownField(n.to_string()))?;
            let spec = reg.spec(slot);
            let ok_dir = if writable { spec.access.writable() } else { spec.access.readable() };
            if !ok_dir {
                return Err(ClientError::UnknownField(n.to_string()));
            }
            match e {
                SetupEntry::Type(t) if *t == spec.ty => types.push(*t),
                SetupEntry::Type(t) => {
                    return Err(ClientError::TypeMismatch { name: n.to_string(), expected: spec.ty.name(), got: t.name() })
                }
                other => return Err(ClientError::FieldRefused { name: n.to_string(), entry: other.as_str() }),
            }
        }
        Ok(types)
    }

    pub fn setup_outputs(&mut self, frequency_hz: f64, names: &[&str]) -> Result<OutputRecipe, ClientError> {
        let reply = self.request(ClientPackage::SetupOutputs { frequency_hz, names: names.to_vec() }, codec::TYPE_SETUP_OUTPUTS)?;
        let Reply::Setup(id, entries) = reply else { return Err(ClientError::Refused("output setup")) };
        let types = Self::check_entries(names, &entries, false)?;
        if id == 0 {
            return Err(ClientError::RecipeRefused("output"));
        }
        let payload_len = types.iter().map(|t| t.size()).sum();
        Ok(OutputRecipe { id, names: names.iter().map(|s| s.to_string()).collect(), types, payload_len })
    }

    pub fn setup_inputs(&mut self, names: &[&str]) -> Result<InputRecipe, ClientError> {
        let reply = self.request(ClientPackage::SetupInputs { names: names.to_vec() }, codec::TYPE_SETUP_INPUTS)?;
        let Reply::Setup(id, entries) = reply else { return Err(ClientError::Refused("input setup")) };
        let types = Self::check_entries(names, &entries, true)?;
        if id == 0 {
            return Err(ClientError::RecipeRefused("input"));
        }
        Ok(InputRecipe { id, names: names.iter().map(|s| s.to_string()).collect(), types })
    }

    pub fn start(&mut self) -> Result<(), ClientError> {
        match self.request(ClientPackage::Start, codec::TYPE_START)? {
            Reply::Accepted(true) => Ok(()),
            _ => Err(ClientError::Refused("start")),
        }
    }

    pub fn pause(&mut self) -> Result<(), ClientError> {
        match self.request(ClientPackage::Pause, codec::TYPE_PAUSE)? {
            Reply::Accepted(true) => Ok(()),
            _ => Err(ClientError::Refused("pause")),
        }
    }

    /// Sends one input package. `values` must match the recipe's types exactly.
    pub fn send(&mut self, recipe: &InputRecipe, values: &[Value]) -> Result<(), ClientError> {
        if values.len() != recipe.types.len() || values.iter().zip(&recipe.types).any(|(v, t)| v.field_type() != *t) {
            return Err(ClientError::BadValues { values: values.len(), fields: recipe.types.len() });
        }
        self.out.clear();
        self.out.extend_from_slice(&[0, 0, codec::TYPE_DATA_PACKAGE, recipe.id]);
        for v in values {
            v.encode(&mut self.out);
        }
        let n = self.out.len() as u16;
        self.out[..2].copy_from_slice(&n.to_be_bytes());
        self.stream.write_all(&self.out)?;
        Ok(())
    }

    /// Waits for the next output package of `recipe` and decodes it into `values`
    /// (`values.len()` = the recipe's field count). Older packages waiting in the socket are
    /// consumed in order; call in a loop with a zero-ish timeout to drain to the newest.
    pub fn receive(&mut self, recipe: &OutputRecipe, values: &mut [Value], timeout: Duration) -> Result<(), ClientError> {
        if values.len() != recipe.types.len() {
            return Err(ClientError::BadValues { values: values.len(), fields: recipe.types.len() });
        }
        let deadline = Instant::now() + timeout;
        loop {
            let got = self.read_one(deadline, timeout, |ty, payload| {
                Ok(decode_data(recipe, ty, payload, values)?.then_some(()))
            })?;
            if got.is_some() {
                return Ok(());
            }
        }
    }

    /// Reads whatever the socket holds without blocking (at most [`MAX_DRAIN_BYTES`] per call),
    /// then decodes the newest output package of `recipe` into `values`. Returns whether there was
    /// a new one. For a periodic loop that must not wait on the network.
    pub fn receive_latest(&mut self, recipe: &OutputRecipe, values: &mut [Value]) -> Result<bool, ClientError> {
        if values.len() != recipe.types.len() {
            return Err(ClientError::BadValues { values: values.len(), fields: recipe.types.len() });
        }
        self.stream.set_nonblocking(true)?;
        let mut taken = 0;
        let read = loop {
            if taken >= MAX_DRAIN_BYTES {
                break Ok(());
            }
            match self.stream.read(&mut self.buf[..]) {
                Ok(0) => break Err(ClientError::Io(std::io::Error::new(std::io::ErrorKind::UnexpectedEof, "controller closed the connection"))),
                Ok(n) => {
                    let (framer, buf) = (&mut self.framer, &self.buf);
                    framer.push(&buf[..n]);
                    taken += n;
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break Ok(()),
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(e) => break Err(e.into()),
            }
        };
        self.stream.set_nonblocking(false)?;
        read?;
        let mut fresh = false;
        while let Some((ty, payload)) = self.framer.next_package()? {
            if ty == codec::TYPE_TEXT_MESSAGE {
                if let Ok(ControllerPackage::Text { message, source, level }) = ControllerPackage::decode(ty, payload) {
                    self.messages.push(TextMessage { message: message.into(), source: source.into(), level });
                }
                continue;
            }
            fresh |= decode_data(recipe, ty, payload, values)?;
        }
        Ok(fresh)
    }

    /// Bytes already received and not yet handed out (a backlog means the reader lags).
    pub fn pending_bytes(&self) -> usize {
        self.framer.pending()
    }
}

/// Decodes a data package of `recipe` into `values`; `Ok(false)` for any other package.
fn decode_data(recipe: &OutputRecipe, ty: u8, payload: &[u8], values: &mut [Value]) -> Result<bool, ClientError> {
    if ty != codec::TYPE_DATA_PACKAGE || payload.first() != Some(&recipe.id) {
        return Ok(false);
    }
    let body = &payload[1..];
    if body.len() != recipe.payload_len {
        return Err(ClientError::BadDataLength { recipe: recipe.id, got: body.len(), expected: recipe.payload_len });
    }
    let mut off = 0;
    for (v, t) in values.iter_mut().zip(&recipe.types) {
        // The length was checked: every field decodes.
        if let Some(x) = Value::decode(*t, &body[off..]) {
            *v = x;
        }
        off += t.size();
    }
    Ok(true)
}

/// One request/reply line on the dashboard server (29999).
pub struct DashboardClient {
    reader: BufReader<TcpStream>,
    writer: TcpStream,
    pub welcome: String,
}

impl DashboardClient {
    pub fn connect(host: &str, port: u16, timeout: Duration) -> Result<DashboardClient, ClientError> {
        let s = connect_tcp(host, port, timeout)?;
        s.set_read_timeout(Some(timeout))?;
        let writer = s.try_clone()?;
        let mut reader = BufReader::new(s);
        let mut welcome = String::new();
        reader.read_line(&mut welcome)?;
        Ok(DashboardClient { reader, writer, welcome: welcome.trim().to_string() })
    }

    pub fn command(&mut self, cmd: &str) -> Result<String, ClientError> {
        self.writer.write_all(cmd.as_bytes())?;
        self.writer.write_all(b"\n")?;
        let mut line = String::new();
        self.reader.read_line(&mut line)?;
        Ok(line.trim().to_string())
    }
}

/// Sends a URScript program to the script port (30003); the controller runs it at once,
/// replacing any running program.
pub fn send_script(host: &str, port: u16, script: &str, timeout: Duration) -> Result<(), ClientError> {
    let mut s = connect_tcp(host, port, timeout)?;
    s.write_all(script.as_bytes())?;
    if !script.ends_with('\n') {
        s.write_all(b"\n")?;
    }
    s.flush()?;
    Ok(())
}

/// TCP connection to the first address `host:port` resolves to.
fn connect_tcp(host: &str, port: u16, timeout: Duration) -> Result<TcpStream, ClientError> {
    let addr = format!("{host}:{port}");
    let no_addr = || std::io::Error::new(std::io::ErrorKind::NotFound, "no address");
    let sa = addr
        .to_socket_addrs()
        .map_err(|source| ClientError::Connect { addr: addr.clone(), source })?
        .next()
        .ok_or_else(|| ClientError::Connect { addr: addr.clone(), source: no_addr() })?;
    TcpStream::connect_timeout(&sa, timeout).map_err(|source| ClientError::Connect { addr, source })
}

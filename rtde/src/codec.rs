//! RTDE wire format (protocol v2): `u16 size` (including the 3 header bytes), `u8 type`, payload,
//! all big-endian. Decoding never panics and never reads past the package; every error names what
//! was wrong so a server can log it and keep serving.

use thiserror::Error;

pub const PROTOCOL_VERSION: u16 = 2;
pub const HEADER_LEN: usize = 3;
/// The size field is a u16, so no package can be larger.
pub const MAX_PACKAGE_LEN: usize = u16::MAX as usize;

pub const TYPE_REQUEST_PROTOCOL_VERSION: u8 = b'V';
pub const TYPE_GET_URCONTROL_VERSION: u8 = b'v';
pub const TYPE_TEXT_MESSAGE: u8 = b'M';
pub const TYPE_DATA_PACKAGE: u8 = b'U';
pub const TYPE_SETUP_OUTPUTS: u8 = b'O';
pub const TYPE_SETUP_INPUTS: u8 = b'I';
pub const TYPE_START: u8 = b'S';
pub const TYPE_PAUSE: u8 = b'P';

/// Text message levels (protocol v2).
pub const LEVEL_EXCEPTION: u8 = 0;
pub const LEVEL_ERROR: u8 = 1;
pub const LEVEL_WARNING: u8 = 2;
pub const LEVEL_INFO: u8 = 3;

#[derive(Debug, Error, PartialEq, Eq)]
pub enum DecodeError {
    #[error("package size {0} is smaller than the 3-byte header")]
    SizeTooSmall(u16),
    #[error("package type {ty:#04x} ({ch:?}): payload of {len} bytes is truncated, needs {needed}")]
    Truncated { ty: u8, ch: char, len: usize, needed: usize },
    #[error("package type {ty:#04x} ({ch:?}): {extra} unexpected trailing bytes")]
    TrailingBytes { ty: u8, ch: char, extra: usize },
    #[error("unknown package type {ty:#04x} ({ch:?})")]
    UnknownType { ty: u8, ch: char },
    #[error("package type {ch:?}: text is not UTF-8")]
    NotUtf8 { ch: char },
    #[error("unknown field type {0:?}")]
    UnknownFieldType(String),
}

/// The value types of RTDE fields, with UR's names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FieldType {
    Bool,
    Uint8,
    Uint32,
    Uint64,
    Int32,
    Double,
    Vector3d,
    Vector6d,
    Vector6Int32,
    Vector6Uint32,
}

impl FieldType {
    pub const ALL: [FieldType; 10] = [
        FieldType::Bool,
        FieldType::Uint8,
        FieldType::Uint32,
        FieldType::Uint64,
        FieldType::Int32,
        FieldType::Double,
        FieldType::Vector3d,
        FieldType::Vector6d,
        FieldType::Vector6Int32,
        FieldType::Vector6Uint32,
    ];

    pub fn name(self) -> &'static str {
        match self {
            FieldType::Bool => "BOOL",
            FieldType::Uint8 => "UINT8",
            FieldType::Uint32 => "UINT32",
            FieldType::Uint64 => "UINT64",
            FieldType::Int32 => "INT32",
            FieldType::Double => "DOUBLE",
            FieldType::Vector3d => "VECTOR3D",
            FieldType::Vector6d => "VECTOR6D",
            FieldType::Vector6Int32 => "VECTOR6INT32",
            FieldType::Vector6Uint32 => "VECTOR6UINT32",
        }
    }

    pub fn parse(s: &str) -> Option<FieldType> {
        FieldType::ALL.into_iter().find(|t| t.name() == s)
    }

    /// Encoded size in bytes.
    pub fn size(self) -> usize {
        match self {
            FieldType::Bool | FieldType::Uint8 => 1,
            FieldType::Uint32 | FieldType::Int32 => 4,
            FieldType::Uint64 | FieldType::Double => 8,
            FieldType::Vector3d => 24,
            FieldType::Vector6d => 48,
            FieldType::Vector6Int32 | FieldType::Vector6Uint32 => 24,
        }
    }
}

/// One field value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Value {
    Bool(bool),
    Uint8(u8),
    Uint32(u32),
    Uint64(u64),
    Int32(i32),
    Double(f64),
    Vector3d([f64; 3]),
    Vector6d([f64; 6]),
    Vector6Int32([i32; 6]),
    Vector6Uint32([u32; 6]),
}

impl Value {
    pub fn field_type(&self) -> FieldType {
        match self {
            Value::Bool(_) => FieldType::Bool,
            Value::Uint8(_) => FieldType::Uint8,
            Value::Uint32(_) => FieldType::Uint32,
            Value::Uint64(_) => FieldType::Uint64,
            Value::Int32(_) => FieldType::Int32,
            Value::Double(_) => FieldType::Double,
            Value::Vector3d(_) => FieldType::Vector3d,
            Value::Vector6d(_) => FieldType::Vector6d,
            Value::Vector6Int32(_) => FieldType::Vector6Int32,
            Value::Vector6Uint32(_) => FieldType::Vector6Uint32,
        }
    }

    /// Appends the big-endian encoding. `out` is reused by callers, so a cycle allocates nothing
    /// once its capacity has grown.
    pub fn encode(&self, out: &mut Vec<u8>) {
        match *self {
            Value::Bool(b) => out.push(u8::from(b)),
            Value::Uint8(v) => out.push(v),
            Value::Uint32(v) => out.extend_from_slice(&v.to_be_bytes()),
            Value::Uint64(v) => out.extend_from_slice(&v.to_be_bytes()),
            Value::Int32(v) => out.extend_from_slice(&v.to_be_bytes()),
            Value::Double(v) => out.extend_from_slice(&v.to_be_bytes()),
            Value::Vector3d(v) => v.iter().for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            Value::Vector6d(v) => v.iter().for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            Value::Vector6Int32(v) => v.iter().for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            Value::Vector6Uint32(v) => v.iter().for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
        }
    }

    /// Decodes one value of type `ty` from the front of `bytes`; `None` if too short.
    pub fn decode(ty: FieldType, bytes: &[u8]) -> Option<Value> {
        let b = bytes.get(..ty.size())?;
        let f64_at = |i: usize| f64::from_be_bytes(arr8(&b[i * 8..i * 8 + 8]));
        let u32_at = |i: usize| u32::from_be_bytes(arr4(&b[i * 4..i * 4 + 4]));
        Some(match ty {
            FieldType::Bool => Value::Bool(b[0] != 0),
            FieldType::Uint8 => Value::Uint8(b[0]),
            FieldType::Uint32 => Value::Uint32(u32_at(0)),
            FieldType::Int32 => Value::Int32(u32_at(0) as i32),
            FieldType::Uint64 => Value::Uint64(u64::from_be_bytes(arr8(b))),
            FieldType::Double => Value::Double(f64_at(0)),
            FieldType::Vector3d => Value::Vector3d(std::array::from_fn(f64_at)),
            FieldType::Vector6d => Value::Vector6d(std::array::from_fn(f64_at)),
            FieldType::Vector6Int32 => Value::Vector6Int32(std::array::from_fn(|i| u32_at(i) as i32)),
            FieldType::Vector6Uint32 => Value::Vector6Uint32(std::array::from_fn(u32_at)),
        })
    }
}

fn arr8(b: &[u8]) -> [u8; 8] {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[..8]);
    a
}
fn arr4(b: &[u8]) -> [u8; 4] {
    let mut a = [0u8; 4];
    a.copy_from_slice(&b[..4]);
    a
}

/// What a setup reply lists per field: its type, or why the controller refused it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SetupEntry {
    Type(FieldType),
    NotFound,
    InUse,
}

impl SetupEntry {
    pub fn as_str(self) -> &'static str {
        match self {
            SetupEntry::Type(t) => t.name(),
            SetupEntry::NotFound => "NOT_FOUND",
            SetupEntry::InUse => "IN_USE",
        }
    }
    pub fn parse(s: &str) -> Result<SetupEntry, DecodeError> {
        match s {
            "NOT_FOUND" => Ok(SetupEntry::NotFound),
            "IN_USE" => Ok(SetupEntry::InUse),
            _ => FieldType::parse(s)
                .map(SetupEntry::Type)
                .ok_or_else(|| DecodeError::UnknownFieldType(s.to_string())),
        }
    }
}

/// A package as the client sends it (what a controller receives).
#[derive(Debug, Clone, PartialEq)]
pub enum ClientPackage<'a> {
    RequestProtocolVersion(u16),
    GetUrcontrolVersion,
    /// Frequency in Hz and the field names (a trailing empty name from `"a,b,"` is dropped).
    SetupOutputs { frequency_hz: f64, names: Vec<&'a str> },
    SetupInputs { names: Vec<&'a str> },
    Start,
    Pause,
    /// Recipe id and the raw field bytes, decoded against the recipe by the receiver.
    Data { recipe_id: u8, payload: &'a [u8] },
    Text { message: &'a str, source: &'a str, level: u8 },
}

/// A package as the controller sends it (what a client receives).
#[derive(Debug, Clone, PartialEq)]
pub enum ControllerPackage<'a> {
    ProtocolVersionAccepted(bool),
    UrcontrolVersion { major: u32, minor: u32, bugfix: u32, build: u32 },
    OutputsSetup { recipe_id: u8, entries: Vec<SetupEntry> },
    InputsSetup { recipe_id: u8, entries: Vec<SetupEntry> },
    StartAccepted(bool),
    PauseAccepted(bool),
    Data { recipe_id: u8, payload: &'a [u8] },
    Text { message: &'a str, source: &'a str, level: u8 },
}

fn ch(ty: u8) -> char {
    if ty.is_ascii_graphic() {
        ty as char
    } else {
        '?'
    }
}

fn need(ty: u8, p: &[u8], n: usize) -> Result<(), DecodeError> {
    if p.len() < n {
        return Err(DecodeError::Truncated { ty, ch: ch(ty), len: p.len(), needed: n });
    }
    Ok(())
}

fn exact(ty: u8, p: &[u8], n: usize) -> Result<(), DecodeError> {
    need(ty, p, n)?;
    if p.len() > n {
        return Err(DecodeError::TrailingBytes { ty, ch: ch(ty), extra: p.len() - n });
    }
    Ok(())
}

fn utf8(ty: u8, b: &[u8]) -> Result<&str, DecodeError> {
    std::str::from_utf8(b).map_err(|_| DecodeError::NotUtf8 { ch: ch(ty) })
}

fn split_names(s: &str) -> Vec<&str> {
    let mut v: Vec<&str> = s.split(',').map(str::trim).collect();
    while v.last() == Some(&"") {
        v.pop();
    }
    v
}

/// v2 text message: u8 length + message, u8 length + source, u8 level.
fn decode_text(ty: u8, p: &[u8]) -> Result<(&str, &str, u8), DecodeError> {
    need(ty, p, 1)?;
    let ml = p[0] as usize;
    need(ty, p, 1 + ml + 1)?;
    let message = utf8(ty, &p[1..1 + ml])?;
    let sl = p[1 + ml] as usize;
    exact(ty, p, 1 + ml + 1 + sl + 1)?;
    let source = utf8(ty, &p[2 + ml..2 + ml + sl])?;
    Ok((message, source, p[2 + ml + sl]))
}

impl<'a> ClientPackage<'a> {
    pub fn decode(ty: u8, p: &'a [u8]) -> Result<ClientPackage<'a>, DecodeError> {
        Ok(match ty {
            TYPE_REQUEST_PROTOCOL_VERSION => {
                exact(ty, p, 2)?;
                ClientPackage::RequestProtocolVersion(u16::from_be_bytes([p[0], p[1]]))
            }
            TYPE_GET_URCONTROL_VERSION => {
                exact(ty, p, 0)?;
                ClientPackage::GetUrcontrolVersion
            }
            TYPE_SETUP_OUTPUTS => {
                need(ty, p, 8)?;
                let frequency_hz = f64::from_be_bytes(arr8(p));
                ClientPackage::SetupOutputs { frequency_hz, names: split_names(utf8(ty, &p[8..])?) }
            }
            TYPE_SETUP_INPUTS => ClientPackage::SetupInputs { names: split_names(utf8(ty, p)?) },
            TYPE_START => {
                exact(ty, p, 0)?;
                ClientPackage::Start
            }
            TYPE_PAUSE => {
                exact(ty, p, 0)?;
                ClientPackage::Pause
            }
            TYPE_DATA_PACKAGE => {
                need(ty, p, 1)?;
                ClientPackage::Data { recipe_id: p[0], payload: &p[1..] }
            }
            TYPE_TEXT_MESSAGE => {
                let (message, source, level) = decode_text(ty, p)?;
                ClientPackage::Text { message, source, level }
            }
            _ => return Err(DecodeError::UnknownType { ty, ch: ch(ty) }),
        })
    }

    /// Appends the whole package (header included) to `out`.
    pub fn encode(&self, out: &mut Vec<u8>) {
        let start = begin(out);
        let ty = match self {
            ClientPackage::RequestProtocolVersion(v) => {
                out.extend_from_slice(&v.to_be_bytes());
                TYPE_REQUEST_PROTOCOL_VERSION
            }
            ClientPackage::GetUrcontrolVersion => TYPE_GET_URCONTROL_VERSION,
            ClientPackage::SetupOutputs { frequency_hz, names } => {
                out.extend_from_slice(&frequency_hz.to_be_bytes());
                out.extend_from_slice(names.join(",").as_bytes());
                TYPE_SETUP_OUTPUTS
            }
            ClientPackage::SetupInputs { names } => {
                out.extend_from_slice(names.join(",").as_bytes());
                TYPE_SETUP_INPUTS
            }
            ClientPackage::Start => TYPE_START,
            ClientPackage::Pause => TYPE_PAUSE,
            ClientPackage::Data { recipe_id, payload } => {
                out.push(*recipe_id);
                out.extend_from_slice(payload);
                TYPE_DATA_PACKAGE
            }
            ClientPackage::Text { message, source, level } => {
                encode_text(out, message, source, *level);
                TYPE_TEXT_MESSAGE
            }
        };
        finish(out, start, ty);
    }
}

impl<'a> ControllerPackage<'a> {
    pub fn decode(ty: u8, p: &'a [u8]) -> Result<ControllerPackage<'a>, DecodeError> {
        let setup = |p: &'a [u8]| -> Result<(u8, Vec<SetupEntry>), DecodeError> {
            need(ty, p, 1)?;
            let entries = split_names(utf8(ty, &p[1..])?)
                .into_iter()
                .map(SetupEntry::parse)
                .collect::<Result<Vec<_>, _>>()?;
            Ok((p[0], entries))
        };
        Ok(match ty {
            TYPE_REQUEST_PROTOCOL_VERSION => {
                exact(ty, p, 1)?;
                ControllerPackage::ProtocolVersionAccepted(p[0] != 0)
            }
            TYPE_GET_URCONTROL_VERSION => {
                exact(ty, p, 16)?;
                let u = |i: usize| u32::from_be_bytes(arr4(&p[i * 4..i * 4 + 4]));
                ControllerPackage::UrcontrolVersion { major: u(0), minor: u(1), bugfix: u(2), build: u(3) }
            }
            TYPE_SETUP_OUTPUTS => {
                let (recipe_id, entries) = setup(p)?;
                ControllerPackage::OutputsSetup { recipe_id, entries }
            }
            TYPE_SETUP_INPUTS => {
                let (recipe_id, entries) = setup(p)?;
                ControllerPackage::InputsSetup { recipe_id, entries }
            }
            TYPE_START => {
                exact(ty, p, 1)?;
                ControllerPackage::StartAccepted(p[0] != 0)
            }
            TYPE_PAUSE => {
                exact(ty, p, 1)?;
                ControllerPackage::PauseAccepted(p[0] != 0)
            }
            TYPE_DATA_PACKAGE => {
                need(ty, p, 1)?;
                ControllerPackage::Data { recipe_id: p[0], payload: &p[1..] }
            }
            TYPE_TEXT_MESSAGE => {
                let (message, source, level) = decode_text(ty, p)?;
                ControllerPackage::Text { message, source, level }
            }
            _ => return Err(DecodeError::UnknownType { ty, ch: ch(ty) }),
        })
    }

    pub fn encode(&self, out: &mut Vec<u8>) {
        let start = begin(out);
        let setup = |out: &mut Vec<u8>, id: u8, entries: &[SetupEntry]| {
            out.push(id);
            for (i, e) in entries.iter().enumerate() {
                if i > 0 {
                    out.push(b',');
                }
                out.extend_from_slice(e.as_str().as_bytes());
            }
        };
        let ty = match self {
            ControllerPackage::ProtocolVersionAccepted(a) => {
                out.push(u8::from(*a));
                TYPE_REQUEST_PROTOCOL_VERSION
            }
            ControllerPackage::UrcontrolVersion { major, minor, bugfix, build } => {
                for v in [major, minor, bugfix, build] {
                    out.extend_from_slice(&v.to_be_bytes());
                }
                TYPE_GET_URCONTROL_VERSION
            }
            ControllerPackage::OutputsSetup { recipe_id, entries } => {
                setup(out, *recipe_id, entries);
                TYPE_SETUP_OUTPUTS
            }
            ControllerPackage::InputsSetup { recipe_id, entries } => {
                setup(out, *recipe_id, entries);
                TYPE_SETUP_INPUTS
            }
            ControllerPackage::StartAccepted(a) => {
                out.push(u8::from(*a));
                TYPE_START
            }
            ControllerPackage::PauseAccepted(a) => {
                out.push(u8::from(*a));
                TYPE_PAUSE
            }
            ControllerPackage::Data { recipe_id, payload } => {
                out.push(*recipe_id);
                out.extend_from_slice(payload);
                TYPE_DATA_PACKAGE
            }
            ControllerPackage::Text { message, source, level } => {
                encode_text(out, message, source, *level);
                TYPE_TEXT_MESSAGE
            }
        };
        finish(out, start, ty);
    }
}

fn encode_text(out: &mut Vec<u8>, message: &str, source: &str, level: u8) {
    // Lengths are u8 on the wire: longer texts are cut at a char boundary rather than corrupting
    // the framing.
    for s in [message, source] {
        let mut n = s.len().min(255);
        while !s.is_char_boundary(n) {
            n -= 1;
        }
        out.push(n as u8);
        out.extend_from_slice(&s.as_bytes()[..n]);
    }
    out.push(level);
}

fn begin(out: &mut Vec<u8>) -> usize {
    let start = out.len();
    out.extend_from_slice(&[0, 0, 0]);
    start
}

fn finish(out: &mut [u8], start: usize, ty: u8) {
    // Oversized payloads cannot be framed; callers keep names/recipes far below 64 KiB, and a
    // truncated size would desynchronise the stream, so clamp loudly in debug builds.
    let len = out.len() - start;
    debug_assert!(len <= MAX_PACKAGE_LEN, "RTDE package of {len} bytes");
    let size = len.min(MAX_PACKAGE_LEN) as u16;
    out[start..start + 2].copy_from_slice(&size.to_be_bytes());
    out[start + 2] = ty;
}

/// Incremental framer over a byte stream: feed bytes, take whole packages.
#[derive(Debug, Default)]
pub struct Framer {
    buf: Vec<u8>,
    start: usize,
}

impl Framer {
    pub fn new() -> Framer {
        Framer { buf: Vec::with_capacity(8192), start: 0 }
    }

    /// Appends received bytes.
    pub fn push(&mut self, bytes: &[u8]) {
        if self.start > 0 && self.start == self.buf.len() {
            self.buf.clear();
            self.start = 0;
        } else if self.start > 4096 {
            self.buf.drain(..self.start);
            self.start = 0;
        }
        self.buf.extend_from_slice(bytes);
    }

    /// The next whole package as (type, payload), `Ok(None)` if more bytes are needed, or an
    /// error when the size field is impossible (the stream cannot be resynchronised after that).
    pub fn next_package(&mut self) -> Result<Option<(u8, &[u8])>, DecodeError> {
        let avail = &self.buf[self.start..];
        if avail.len() < HEADER_LEN {
            return Ok(None);
        }
        let size = u16::from_be_bytes([avail[0], avail[1]]);
        if (size as usize) < HEADER_LEN {
            return Err(DecodeError::SizeTooSmall(size));
        }
        if avail.len() < size as usize {
            return Ok(None);
        }
        let s = self.start;
        self.start += size as usize;
        Ok(Some((self.buf[s + 2], &self.buf[s + HEADER_LEN..s + size as usize])))
    }

    /// Bytes held that do not yet form a package.
    pub fn pending(&self) -> usize {
        self.buf.len() - self.start
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn one(bytes: &[u8]) -> (u8, Vec<u8>) {
        let mut f = Framer::new();
        f.push(bytes);
        let (t, p) = f.next_package().unwrap().unwrap();
        (t, p.to_vec())
    }

    #[test]
    fn client_packages_round_trip() {
        let payload = [1u8, 2, 3, 4];
        let cases = vec![
            ClientPackage::RequestProtocolVersion(2),
            ClientPackage::GetUrcontrolVersion,
            ClientPackage::SetupOutputs { frequency_hz: 500.0, names: vec!["timestamp", "actual_q"] },
            ClientPackage::SetupInputs { names: vec!["input_int_register_0"] },
            ClientPackage::Start,
            ClientPackage::Pause,
            ClientPackage::Data { recipe_id: 3, payload: &payload },
            ClientPackage::Text { message: "hello", source: "test", level: LEVEL_INFO },
        ];
        for c in cases {
            let mut out = Vec::new();
            c.encode(&mut out);
            assert_eq!(u16::from_be_bytes([out[0], out[1]]) as usize, out.len());
            let (t, p) = one(&out);
            assert_eq!(ClientPackage::decode(t, &p).unwrap(), c);
        }
    }

    #[test]
    fn controller_packages_round_trip() {
        let payload = [9u8; 17];
        let cases = vec![
            ControllerPackage::ProtocolVersionAccepted(true),
            ControllerPackage::UrcontrolVersion { major: 5, minor: 11, bugfix: 1, build: 108318 },
            ControllerPackage::OutputsSetup {
                recipe_id: 1,
                entries: vec![SetupEntry::Type(FieldType::Double), SetupEntry::NotFound],
            },
            ControllerPackage::InputsSetup { recipe_id: 0, entries: vec![SetupEntry::InUse] },
            ControllerPackage::StartAccepted(false),
            ControllerPackage::PauseAccepted(true),
            ControllerPackage::Data { recipe_id: 1, payload: &payload },
            ControllerPackage::Text { message: "m", source: "s", level: LEVEL_ERROR },
        ];
        for c in cases {
            let mut out = Vec::new();
            c.encode(&mut out);
            let (t, p) = one(&out);
            assert_eq!(ControllerPackage::decode(t, &p).unwrap(), c);
        }
    }

    #[test]
    fn trailing_comma_of_name_lists_is_dropped() {
        let mut out = Vec::new();
        out.extend_from_slice(&[0, 0, b'I']);
        out.extend_from_slice(b"input_int_register_0,input_double_register_1,");
        let n = out.len() as u16;
        out[..2].copy_from_slice(&n.to_be_bytes());
        let (t, p) = one(&out);
        match ClientPackage::decode(t, &p).unwrap() {
            ClientPackage::SetupInputs { names } => {
                assert_eq!(names, vec!["input_int_register_0", "input_double_register_1"])
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn every_value_type_round_trips() {
        let vals = [
            Value::Bool(true),
            Value::Uint8(200),
            Value::Uint32(0xdead_beef),
            Value::Uint64(u64::MAX - 5),
            Value::Int32(-7),
            Value::Double(-1.25e-3),
            Value::Vector3d([1.0, -2.0, 3.5]),
            Value::Vector6d([0.1, 0.2, 0.3, -0.4, 0.5, 6.0]),
            Value::Vector6Int32([-1, 2, -3, 4, -5, 6]),
            Value::Vector6Uint32([1, 2, 3, 4, 5, u32::MAX]),
        ];
        for v in vals {
            let mut out = Vec::new();
            v.encode(&mut out);
            assert_eq!(out.len(), v.field_type().size());
            assert_eq!(Value::decode(v.field_type(), &out), Some(v));
            assert_eq!(Value::decode(v.field_type(), &out[..out.len() - 1]), None);
            assert_eq!(FieldType::parse(v.field_type().name()), Some(v.field_type()));
        }
    }

    #[test]
    fn malformed_packages_are_errors_not_panics() {
        // size below the header
        let mut f = Framer::new();
        f.push(&[0, 2, b'V']);
        assert_eq!(f.next_package(), Err(DecodeError::SizeTooSmall(2)));
        // truncated / trailing payloads
        assert!(matches!(ClientPackage::decode(b'V', &[2]), Err(DecodeError::Truncated { .. })));
        assert!(matches!(ClientPackage::decode(b'V', &[0, 2, 0]), Err(DecodeError::TrailingBytes { .. })));
        assert!(matches!(ClientPackage::decode(b'O', &[0; 4]), Err(DecodeError::Truncated { .. })));
        assert!(matches!(ClientPackage::decode(b'U', &[]), Err(DecodeError::Truncated { .. })));
        assert!(matches!(ClientPackage::decode(b'M', &[5, b'a']), Err(DecodeError::Truncated { .. })));
        assert!(matches!(ClientPackage::decode(b'I', &[0xff, 0xfe]), Err(DecodeError::NotUtf8 { .. })));
        assert!(matches!(ClientPackage::decode(b'Z', &[]), Err(DecodeError::UnknownType { .. })));
        assert!(matches!(
            ControllerPackage::decode(b'O', b"\x01DOUBLE,FLOAT"),
            Err(DecodeError::UnknownFieldType(_))
        ));
        // partial header and partial package wait for more bytes
        let mut f = Framer::new();
        f.push(&[0]);
        assert_eq!(f.next_package(), Ok(None));
        f.push(&[5, b'V', 0]);
        assert_eq!(f.next_package(), Ok(None));
        f.push(&[2]);
        assert_eq!(f.next_package(), Ok(Some((b'V', &[0u8, 2][..]))));
        assert_eq!(f.pending(), 0);
    }

    /// Property round trip over pseudo-random byte soup: decoding arbitrary bytes never panics, and
    /// whatever decodes re-encodes to the same bytes.
    #[test]
    fn random_bytes_never_panic_and_decoded_packages_re_encode() {
        let mut rng = rt_config::rng::SplitMix64::new(7);
        for _ in 0..20_000 {
            let len = (rng.next_u64() % 64) as usize;
            let mut bytes: Vec<u8> = (0..len).map(|_| rng.next_u64() as u8).collect();
            let ty = b"VvMOISPUZ"[(rng.next_u64() % 9) as usize];
            if !bytes.is_empty() && rng.next_u64() % 2 == 0 {
                bytes[0] = ty;
            }
            let _ = ControllerPackage::decode(ty, &bytes);
            if let Ok(p) = ClientPackage::decode(ty, &bytes) {
                let mut out = Vec::new();
                p.encode(&mut out);
                let reparsed = ClientPackage::decode(out[2], &out[3..]).unwrap();
                assert_eq!(reparsed, p);
            }
            let mut f = Framer::new();
            f.push(&bytes);
            while let Ok(Some(_)) = f.next_package() {}
        }
    }
}

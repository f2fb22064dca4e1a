//! Minimal NumPy `.npy` (format 1.0/2.0/3.0) reader and writer: little-endian `u1 u2 i1 i4 f4 f8`,
//! C order. Enough for RGB-D recordings, point clouds and label arrays that Python reads with
//! `numpy.load` and writes with `numpy.save`.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use thiserror::Error;

pub mod npz;

#[derive(Debug, Error)]
pub enum NpyError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: not a .npy file ({detail})")]
    Format { path: PathBuf, detail: String },
    #[error("{path}: dtype {found} where {expected} was expected")]
    Dtype { path: PathBuf, expected: &'static str, found: String },
    #[error("{path}: shape {found:?} where {expected} was expected")]
    Shape { path: PathBuf, expected: String, found: Vec<usize> },
}

/// Element types this crate reads and writes.
pub trait Element: Copy + Default + 'static {
    const DESCR: &'static str;
    const SIZE: usize;
    fn from_le(b: &[u8]) -> Self;
    fn write_le(self, out: &mut Vec<u8>);
}

macro_rules! element {
    ($t:ty, $descr:literal) => {
        impl Element for $t {
            const DESCR: &'static str = $descr;
            const SIZE: usize = core::mem::size_of::<$t>();
            fn from_le(b: &[u8]) -> Self {
                let mut a = [0u8; core::mem::size_of::<$t>()];
                a.copy_from_slice(b);
                <$t>::from_le_bytes(a)
            }
            fn write_le(self, out: &mut Vec<u8>) {
                out.extend_from_slice(&self.to_le_bytes());
            }
        }
    };
}
element!(u8, "|u1");
element!(u16, "<u2");
element!(i8, "|i1");
element!(i32, "<i4");
element!(f32, "<f4");
element!(f64, "<f8");

/// An n-dimensional array in C order.
#[derive(Debug, Clone, PartialEq)]
pub struct Array<T> {
    pub shape: Vec<usize>,
    pub data: Vec<T>,
}

impl<T: Element> Array<T> {
    /// Checks the shape against `want`, where `None` matches any length.
    pub fn expect_shape(&self, path: &Path, want: &[Option<usize>]) -> Result<(), NpyError> {
        let ok = self.shape.len() == want.len() && self.shape.iter().zip(want).all(|(s, w)| w.is_none_or(|w| w == *s));
        if ok {
            return Ok(());
        }
        let expected = want
            .iter()
            .map(|w| w.map(|v| v.to_string()).unwrap_or_else(|| "N".into()))
            .collect::<Vec<_>>()
            .join("×");
        Err(NpyError::Shape { path: path.to_path_buf(), expected, found: self.shape.clone() })
    }
}

fn header_bytes(descr: &str, shape: &[usize]) -> Vec<u8> {
    let shape_txt = match shape.len() {
        1 => format!("({},)", shape[0]),
        _ => format!("({})", shape.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(", ")),
    };
    let mut dict = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_txt}, }}");
    // Magic(6) + version(2) + len(2) + dict + '\n' must be a multiple of 64.
    let unpadded = 10 + dict.len() + 1;
    dict.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    dict.push('\n');
    let mut out = Vec::with_capacity(10 + dict.len());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(dict.len() as u16).to_le_bytes());
    out.extend_from_slice(dict.as_bytes());
    out
}

/// The `.npy` bytes of `data` with `shape`; `path` is only used in messages.
pub fn encode<T: Element>(path: &Path, shape: &[usize], data: &[T]) -> Result<Vec<u8>, NpyError> {
    let n: usize = shape.iter().product();
    if n != data.len() {
        return Err(NpyError::Shape {
            path: path.to_path_buf(),
            expected: format!("{} elements", data.len()),
            found: shape.to_vec(),
        });
    }
    let mut buf = header_bytes(T::DESCR, shape);
    buf.reserve(n * T::SIZE);
    for &v in data {
        v.write_le(&mut buf);
    }
    Ok(buf)
}

/// Writes `data` with `shape` to `path` (atomically: temp file + rename).
pub fn write<T: Element>(path: &Path, shape: &[usize], data: &[T]) -> Result<(), NpyError> {
    let buf = encode(path, shape, data)?;
    let io = |source| NpyError::Io { path: path.to_path_buf(), source };
    let tmp = path.with_extension("npy.tmp");
    let mut f = std::fs::File::create(&tmp).map_err(io)?;
    f.write_all(&buf).map_err(io)?;
    drop(f);
    std::fs::rename(&tmp, path).map_err(io)
}

/// Reads a `.npy` file of element type `T`.
pub fn read<T: Element>(path: &Path) -> Result<Array<T>, NpyError> {
    let io = |source| NpyError::Io { path: path.to_path_buf(), source };
    let mut bytes = Vec::new();
    std::fs::File::open(path).map_err(io)?.read_to_end(&mut bytes).map_err(io)?;
    parse(&bytes, path)
}

/// Parses `.npy` bytes; `path` is only used in messages.
pub fn parse<T: Element>(bytes: &[u8], path: &Path) -> Result<Array<T>, NpyError> {
    let fmt = |detail: &str| NpyError::Format { path: path.to_path_buf(), detail: detail.to_string() };
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(fmt("bad magic"));
    }
    let (hlen, hstart) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err(fmt("truncated header"));
            }
            (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12)
        }
        _ => return Err(fmt("unsupported version")),
    };
    let header = bytes.get(hstart..hstart + hlen).ok_or_else(|| fmt("truncated header"))?;
    let header = std::str::from_utf8(header).map_err(|_| fmt("header is not text"))?;
    let descr = dict_value(header, "descr").ok_or_else(|| fmt("no descr"))?;
    let descr = descr.trim_matches(|c| c == '\'' || c == '"');
    // numpy writes '<u1' or '|u1' for bytes; treat '=' as little-endian (this crate's platforms).
    let norm = |d: &str| d.replace('=', "<").replace("<u1", "|u1").replace("<i1", "|i1");
    if norm(descr) != norm(T::DESCR) {
        return Err(NpyError::Dtype { path: path.to_path_buf(), expected: T::DESCR, found: descr.to_string() });
    }
    if dict_value(header, "fortran_order").map(|v| v.trim() == "True").unwrap_or(false) {
        return Err(fmt("Fortran order is not supported"));
    }
    let shape_txt = dict_value(header, "shape").ok_or_else(|| fmt("no shape"))?;
    let shape: Vec<usize> = shape_txt
        .trim()
        .trim_start_matches('(')
        .trim_end_matches(')')
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>().map_err(|_| fmt("bad shape")))
        .collect::<Result<_, _>>()?;
    let need = shape.iter().try_fold(T::SIZE, |acc, &d| acc.checked_mul(d)).ok_or_else(|| fmt("shape too large"))?;
    let body = &bytes[hstart + hlen..];
    if body.len() != need {
        return Err(fmt(&format!("data is {} bytes, shape needs {need}", body.len())));
    }
    let data = body.chunks_exact(T::SIZE).map(T::from_le).collect();
    Ok(Array { shape, data })
}

/// Value text of `key` in a numpy header dict (`{'descr': '<f4', 'shape': (3, 2), ...}`).
fn dict_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let pat_a = format!("'{key}':");
    let pat_b = format!("\"{key}\":");
    let start = header.find(&pat_a).map(|i| i + pat_a.len()).or_else(|| header.find(&pat_b).map(|i| i + pat_b.len()))?;
    let rest = &header[start..];
    let rest = rest.trim_start();
    let end = if rest.starts_with('(') { rest.find(')')? + 1 } else { rest.find([',', '}'])? };
    Some(&rest[..end])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_all_types() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.npy");
        write::<f32>(&p, &[2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.5]).unwrap();
        let a = read::<f32>(&p).unwrap();
        assert_eq!(a.shape, vec![2, 3]);
        assert_eq!(a.data[5], 6.5);
        a.expect_shape(&p, &[None, Some(3)]).unwrap();
        assert!(a.expect_shape(&p, &[None, Some(2)]).is_err());
        write::<u16>(&p, &[4], &[1, 2, 65535, 0]).unwrap();
        assert_eq!(read::<u16>(&p).unwrap().data, vec![1, 2, 65535, 0]);
        write::<i32>(&p, &[1], &[-1]).unwrap();
        assert_eq!(read::<i32>(&p).unwrap().data, vec![-1]);
        assert!(matches!(read::<f32>(&p), Err(NpyError::Dtype { .. })));
        // Header is 64-byte aligned as numpy requires.
        let bytes = std::fs::read(&p).unwrap();
        let hlen = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        assert_eq!((10 + hlen) % 64, 0);
    }

    #[test]
    fn reads_numpy_written_fixture_clouds() {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/clouds/rope_5k.npy");
        assert!(p.exists(), "missing {}", p.display());
        let a = read::<f32>(&p).unwrap();
        assert_eq!(a.shape, vec![5000, 3]);
        assert!(a.data.iter().all(|v| v.is_finite()));
        let l = read::<i8>(&p.with_file_name("rope_5k_labels.npy")).unwrap();
        assert_eq!(l.shape, vec![5000]);
    }

    #[test]
    fn garbage_is_a_clear_error() {
        let p = Path::new("x.npy");
        assert!(matches!(parse::<f32>(b"hello world", p), Err(NpyError::Format { .. })));
        let mut good = header_bytes("<f4", &[2]);
        good.extend_from_slice(&[0u8; 4]); // one float short
        let e = parse::<f32>(&good, p).unwrap_err().to_string();
        assert!(e.contains("needs 8"), "{e}");
    }
}

//! `.npz` archives (what `numpy.savez_compressed` writes and `numpy.load` reads): a zip file of
//! `.npy` members, each deflated. Only what that needs: no zip64 (members < 4 GiB), no
//! encryption, stored or deflated members on reading.

use crate::{encode, parse, Array, Element, NpyError};
use flate2::write::DeflateEncoder;
use flate2::Compression;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

/// Collects members in memory, then writes the archive atomically.
pub struct NpzWriter {
    path: PathBuf,
    body: Vec<u8>,
    central: Vec<u8>,
    count: u16,
}

fn fmt_err(path: &Path, detail: &str) -> NpyError {
    NpyError::Format { path: path.to_path_buf(), detail: detail.to_string() }
}

impl NpzWriter {
    pub fn new(path: &Path) -> NpzWriter {
        NpzWriter { path: path.to_path_buf(), body: Vec::new(), central: Vec::new(), count: 0 }
    }

    /// Adds `name.npy` (deflated).
    pub fn add<T: Element>(&mut self, name: &str, shape: &[usize], data: &[T]) -> Result<(), NpyError> {
        let raw = encode(&self.path, shape, data)?;
        let mut crc = flate2::Crc::new();
        crc.update(&raw);
        let mut enc = DeflateEncoder::new(Vec::new(), Compression::new(6));
        enc.write_all(&raw).map_err(|source| NpyError::Io { path: self.path.clone(), source })?;
        let comp = enc.finish().map_err(|source| NpyError::Io { path: self.path.clone(), source })?;
        let fname = format!("{name}.npy");
        if comp.len() >= u32::MAX as usize || raw.len() >= u32::MAX as usize || self.body.len() >= u32::MAX as usize {
            return Err(fmt_err(&self.path, "member too large for a zip without zip64"));
        }
        let offset = self.body.len() as u32;
        let le16 = |v: &mut Vec<u8>, x: u16| v.extend_from_slice(&x.to_le_bytes());
        let le32 = |v: &mut Vec<u8>, x: u32| v.extend_from_slice(&x.to_le_bytes());
        // Local file header.
        let b = &mut self.body;
        le32(b, 0x0403_4b50);
        le16(b, 20); // version needed
        le16(b, 0); // flags
        le16(b, 8); // deflate
        le16(b, 0); // time
        le16(b, 0x21); // date 1980-01-01
        le32(b, crc.sum());
        le32(b, comp.len() as u32);
        le32(b, raw.len() as u32);
        le16(b, fname.len() as u16);
        le16(b, 0);
        b.extend_from_slice(fname.as_bytes());
        b.extend_from_slice(&comp);
        // Central directory entry.
        let c = &mut self.central;
        le32(c, 0x0201_4b50);
        le16(c, 20); // made by
        le16(c, 20);
        le16(c, 0);
        le16(c, 8);
        le16(c, 0);
        le16(c, 0x21);
        le32(c, crc.sum());
        le32(c, comp.len() as u32);
        le32(c, raw.len() as u32);
        le16(c, fname.len() as u16);
        le16(c, 0); // extra
        le16(c, 0); // comment
        le16(c, 0); // disk
        le16(c, 0); // internal attributes
        le32(c, 0); // external attributes
        le32(c, offset);
        c.extend_from_slice(fname.as_bytes());
        self.count += 1;
        Ok(())
    }

    /// Writes the archive (temp file + rename).
    pub fn finish(mut self) -> Result<(), NpyError> {
        let cd_offset = self.body.len() as u32;
        let cd_len = self.central.len() as u32;
        self.body.extend_from_slice(&self.central);
        let b = &mut self.body;
        b.extend_from_slice(&0x0605_4b50u32.to_le_bytes());
        b.extend_from_slice(&[0, 0, 0, 0]);
        b.extend_from_slice(&self.count.to_le_bytes());
        b.extend_from_slice(&self.count.to_le_bytes());
        b.extend_from_slice(&cd_len.to_le_bytes());
        b.extend_from_slice(&cd_offset.to_le_bytes());
        b.extend_from_slice(&[0, 0]);
        let io = |source| NpyError::Io { path: self.path.clone(), source };
        let tmp = self.path.with_extension("npz.tmp");
        std::fs::write(&tmp, &self.body).map_err(io)?;
        std::fs::rename(&tmp, &self.path).map_err(|source| NpyError::Io { path: self.path.clone(), source })
    }
}

/// The members of an `.npz`: (name without `.npy`, raw `.npy` bytes).
pub fn read_members(path: &Path) -> Result<Vec<(String, Vec<u8>)>, NpyError> {
    let bytes = std::fs::read(path).map_err(|source| NpyError::Io { path: path.to_path_buf(), source })?;
    parse_members(&bytes, path)
}

/// Deflate expands at most about 1032:1; a member claiming more than that of its compressed
/// size is not believed (no allocation is sized by an untrusted length alone).
const MAX_DEFLATE_RATIO: usize = 1032;

/// The members of `.npz` bytes; `path` is only used in messages. A member never decompresses
/// beyond the size its directory entry states.
pub fn parse_members(bytes: &[u8], path: &Path) -> Result<Vec<(String, Vec<u8>)>, NpyError> {
    let u16_at = |o: usize| bytes.get(o..o + 2).map(|b| u16::from_le_bytes([b[0], b[1]]) as usize);
    let u32_at = |o: usize| bytes.get(o..o + 4).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize);
    let bad = |d: &str| fmt_err(path, d);
    let eocd = (0..bytes.len().saturating_sub(21)).rev().find(|&o| u32_at(o) == Some(0x0605_4b50)).ok_or_else(|| bad("no end of central directory"))?;
    let n = u16_at(eocd + 10).ok_or_else(|| bad("truncated"))?;
    let mut o = u32_at(eocd + 16).ok_or_else(|| bad("truncated"))?;
    // Each central directory entry is at least 46 bytes: a count beyond that is a lie.
    let mut out = Vec::with_capacity(n.min(bytes.len() / 46));
    for _ in 0..n {
        if u32_at(o) != Some(0x0201_4b50) {
            return Err(bad("bad central directory entry"));
        }
        let method = u16_at(o + 10).ok_or_else(|| bad("truncated"))?;
        let comp_len = u32_at(o + 20).ok_or_else(|| bad("truncated"))?;
        let raw_len = u32_at(o + 24).ok_or_else(|| bad("truncated"))?;
        let name_len = u16_at(o + 28).ok_or_else(|| bad("truncated"))?;
        let extra = u16_at(o + 30).ok_or_else(|| bad("truncated"))?;
        let comment = u16_at(o + 32).ok_or_else(|| bad("truncated"))?;
        let local = u32_at(o + 42).ok_or_else(|| bad("truncated"))?;
        let name = bytes.get(o + 46..o + 46 + name_len).ok_or_else(|| bad("truncated"))?;
        let name = String::from_utf8_lossy(name).trim_end_matches(".npy").to_string();
        o += 46 + name_len + extra + comment;
        let lname = u16_at(local + 26).ok_or_else(|| bad("truncated"))?;
        let lextra = u16_at(local + 28).ok_or_else(|| bad("truncated"))?;
        let start = local + 30 + lname + lextra;
        let data = bytes.get(start..start + comp_len).ok_or_else(|| bad("member runs past the end"))?;
        let raw = match method {
            0 if comp_len == raw_len => data.to_vec(),
            0 => return Err(bad("stored member whose sizes differ")),
            8 => {
                if raw_len > comp_len.saturating_mul(MAX_DEFLATE_RATIO) + 1024 {
                    return Err(bad("member claims more than deflate can expand to"));
                }
                let mut v = Vec::with_capacity(raw_len);
                flate2::read::DeflateDecoder::new(data).take(raw_len as u64 + 1).read_to_end(&mut v).map_err(|source| NpyError::Io { path: path.to_path_buf(), source })?;
                if v.len() != raw_len {
                    return Err(bad("member's size differs from its directory entry"));
                }
                v
            }
            m => return Err(bad(&format!("compression method {m}"))),
        };
        out.push((name, raw));
    }
    Ok(out)
}

/// One member of an `.npz` as an array of `T`.
pub fn read_member<T: Element>(path: &Path, name: &str) -> Result<Array<T>, NpyError> {
    let members = read_members(path)?;
    let (_, raw) = members.into_iter().find(|(n, _)| n == name).ok_or_else(|| fmt_err(path, &format!("no member {name}")))?;
    parse(&raw, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_of_several_members() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.npz");
        let rgb: Vec<u8> = (0..480 * 640 * 3).map(|i| (i % 251) as u8).collect();
        let pts: Vec<f32> = (0..60).map(|i| i as f32 * 0.5).collect();
        let mut w = NpzWriter::new(&p);
        w.add("rgb", &[480, 640, 3], &rgb).unwrap();
        w.add("keypoints", &[20, 3], &pts).unwrap();
        w.finish().unwrap();
        let a: Array<u8> = read_member(&p, "rgb").unwrap();
        assert_eq!(a.shape, vec![480, 640, 3]);
        assert_eq!(a.data, rgb);
        let k: Array<f32> = read_member(&p, "keypoints").unwrap();
        assert_eq!(k.shape, vec![20, 3]);
        assert_eq!(k.data, pts);
        assert!(std::fs::metadata(&p).unwrap().len() < (rgb.len() / 2) as u64, "deflated");
        assert!(read_member::<f32>(&p, "depth").is_err());
        assert!(read_member::<u8>(&p, "keypoints").is_err(), "dtype checked");
    }

    #[test]
    fn a_truncated_archive_is_an_error_not_a_panic() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.npz");
        let mut w = NpzWriter::new(&p);
        w.add("a", &[4], &[1.0f32, 2.0, 3.0, 4.0]).unwrap();
        w.finish().unwrap();
        let bytes = std::fs::read(&p).unwrap();
        for cut in [0, 10, 40, bytes.len() - 30, bytes.len() - 1] {
            std::fs::write(&p, &bytes[..cut]).unwrap();
            assert!(read_members(&p).is_err(), "cut at {cut}");
        }
    }
}

//! Fixed-capacity text field for human-readable detail in messages (no allocation to write).

use core::fmt;
use iceoryx2::prelude::ZeroCopySend;

/// Up to 63 bytes of UTF-8, NUL-padded. Truncates on a character boundary.
#[repr(C)]
#[derive(Clone, Copy, PartialEq, Eq, ZeroCopySend)]
pub struct Text64 {
    pub bytes: [u8; 64],
}

impl Default for Text64 {
    fn default() -> Self {
        Text64 { bytes: [0; 64] }
    }
}

impl Text64 {
    pub const CAPACITY: usize = 63;

    pub fn new(s: &str) -> Text64 {
        let mut t = Text64::default();
        t.set(s);
        t
    }

    pub fn set(&mut self, s: &str) {
        let mut n = s.len().min(Self::CAPACITY);
        while n > 0 && !s.is_char_boundary(n) {
            n -= 1;
        }
        self.bytes = [0; 64];
        self.bytes[..n].copy_from_slice(&s.as_bytes()[..n]);
    }

    pub fn as_str(&self) -> &str {
        let len = self.bytes.iter().position(|&b| b == 0).unwrap_or(self.bytes.len());
        // Foreign writers may put anything here: show the valid UTF-8 prefix.
        match core::str::from_utf8(&self.bytes[..len]) {
            Ok(s) => s,
            Err(e) => core::str::from_utf8(&self.bytes[..e.valid_up_to()]).unwrap_or(""),
        }
    }
}

impl fmt::Debug for Text64 {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:?}", self.as_str())
    }
}

impl fmt::Display for Text64 {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_truncation() {
        assert_eq!(Text64::new("no model").as_str(), "no model");
        let long = "é".repeat(40); // 80 bytes
        let t = Text64::new(&long);
        assert!(t.as_str().len() <= Text64::CAPACITY);
        assert!(t.as_str().chars().all(|c| c == 'é'));
        let mut bad = Text64::default();
        bad.bytes[0] = b'o';
        bad.bytes[1] = b'k';
        bad.bytes[2] = 0xff;
        assert_eq!(bad.as_str(), "ok");
    }
}

//! The systemd notification protocol (sd_notify(3)), for `Type=notify` units: `READY=1` after
//! start-up, `WATCHDOG=1` every `WATCHDOG_USEC / 2` while the main loop makes progress,
//! `STOPPING=1` at shutdown. Without `NOTIFY_SOCKET` every call is a no-op. Sends are
//! non-blocking datagrams (a full socket queue drops the message rather than stall the loop) and
//! allocation-free after start-up.

use std::os::linux::net::SocketAddrExt as _;
use std::os::unix::net::{SocketAddr, UnixDatagram};

/// The notification socket of this process, when systemd (or a test) gave it one.
#[derive(Debug)]
pub struct Notifier {
    link: Option<(UnixDatagram, SocketAddr)>,
    /// `WATCHDOG_USEC / 2` in ns, when the unit has a watchdog for this process.
    watchdog_every_ns: Option<u64>,
    next_watchdog_ns: u64,
}

/// What went wrong with `NOTIFY_SOCKET` / `WATCHDOG_USEC` (reported once at start-up; the process
/// runs on without notifications).
#[derive(Debug, thiserror::Error)]
pub enum NotifyError {
    #[error("NOTIFY_SOCKET {0:?} is neither an absolute path nor an abstract name (@…)")]
    BadSocket(String),
    #[error("cannot open a datagram socket for NOTIFY_SOCKET: {0}")]
    Socket(std::io::Error),
    #[error("WATCHDOG_USEC {0:?} is not a positive whole number of µs")]
    BadWatchdog(String),
}

impl Notifier {
    /// None of it: every call a no-op.
    pub fn disabled() -> Notifier {
        Notifier { link: None, watchdog_every_ns: None, next_watchdog_ns: 0 }
    }

    /// From the environment systemd sets: `NOTIFY_SOCKET`, `WATCHDOG_USEC` (and `WATCHDOG_PID`,
    /// which must be this process when set).
    pub fn from_env() -> Result<Notifier, NotifyError> {
        let Some(sock) = std::env::var_os("NOTIFY_SOCKET") else { return Ok(Notifier::disabled()) };
        let sock = sock.to_string_lossy().into_owned();
        let addr = if let Some(name) = sock.strip_prefix('@') {
            SocketAddr::from_abstract_name(name.as_bytes()).map_err(|_| NotifyError::BadSocket(sock.clone()))?
        } else if sock.starts_with('/') {
            SocketAddr::from_pathname(&sock).map_err(|_| NotifyError::BadSocket(sock.clone()))?
        } else {
            return Err(NotifyError::BadSocket(sock));
        };
        let s = UnixDatagram::unbound().map_err(NotifyError::Socket)?;
        s.set_nonblocking(true).map_err(NotifyError::Socket)?;
        let for_us = std::env::var("WATCHDOG_PID").map_or(true, |p| p.trim() == std::process::id().to_string());
        let watchdog_every_ns = match std::env::var("WATCHDOG_USEC") {
            Ok(v) if for_us => {
                let us: u64 = v.trim().parse().ok().filter(|&u| u > 0).ok_or_else(|| NotifyError::BadWatchdog(v.clone()))?;
                Some(us * 1_000 / 2)
            }
            _ => None,
        };
        Ok(Notifier { link: Some((s, addr)), watchdog_every_ns, next_watchdog_ns: 0 })
    }

    pub fn enabled(&self) -> bool {
        self.link.is_some()
    }

    pub fn watchdog_period_ns(&self) -> Option<u64> {
        self.watchdog_every_ns
    }

    /// Sends one notification (`READY=1`, `STOPPING=1`, `STATUS=…`); false when there is no
    /// socket or the datagram could not be sent at once.
    pub fn notify(&self, state: &str) -> bool {
        match &self.link {
            Some((s, addr)) => s.send_to_addr(state.as_bytes(), addr).is_ok(),
            None => false,
        }
    }

    /// `WATCHDOG=1` when one is due: call from the main loop, where progress happens (waiting for
    /// input included), never from a helper thread that would outlive a hung loop.
    #[inline]
    pub fn watchdog(&mut self, now_ns: u64) -> bool {
        match self.watchdog_every_ns {
            Some(every) if now_ns >= self.next_watchdog_ns => {
                self.next_watchdog_ns = now_ns + every;
                self.notify("WATCHDOG=1")
            }
            _ => false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ready_and_watchdog_reach_the_socket_and_nothing_without_one() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("notify");
        let rx = UnixDatagram::bind(&path).unwrap();
        rx.set_nonblocking(true).unwrap();
        let mut n = Notifier {
            link: Some((UnixDatagram::unbound().unwrap(), SocketAddr::from_pathname(&path).unwrap())),
            watchdog_every_ns: Some(500_000_000),
            next_watchdog_ns: 0,
        };
        assert!(n.notify("READY=1"));
        assert!(n.watchdog(1_000));
        assert!(!n.watchdog(2_000), "not due again before half the watchdog period");
        assert!(n.watchdog(500_001_000));
        let mut buf = [0u8; 64];
        let mut got = Vec::new();
        while let Ok(k) = rx.recv(&mut buf) {
            got.push(String::from_utf8_lossy(&buf[..k]).into_owned());
        }
        assert_eq!(got, ["READY=1", "WATCHDOG=1", "WATCHDOG=1"]);
        let mut off = Notifier::disabled();
        assert!(!off.notify("READY=1") && !off.watchdog(u64::MAX));
    }
}

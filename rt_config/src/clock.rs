//! Monotonic time in nanoseconds, behind a trait so loops can be tested with a manual clock.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

/// Source of CLOCK_MONOTONIC-like nanoseconds.
pub trait Clock: Send + Sync {
    fn now_ns(&self) -> u64;
}

/// CLOCK_MONOTONIC nanoseconds since boot (the time base of every message header).
#[inline]
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: valid pointer to a timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// The system's CLOCK_MONOTONIC.
#[derive(Debug, Clone, Copy, Default)]
pub struct MonotonicClock;

impl Clock for MonotonicClock {
    #[inline]
    fn now_ns(&self) -> u64 {
        monotonic_ns()
    }
}

/// A clock that only moves when told to (tests, replay in lock-step).
#[derive(Debug, Clone, Default)]
pub struct ManualClock {
    now: Arc<AtomicU64>,
}

impl ManualClock {
    pub fn new(start_ns: u64) -> Self {
        ManualClock { now: Arc::new(AtomicU64::new(start_ns)) }
    }
    pub fn set_ns(&self, t_ns: u64) {
        self.now.store(t_ns, Ordering::SeqCst);
    }
    pub fn advance_ns(&self, dt_ns: u64) {
        self.now.fetch_add(dt_ns, Ordering::SeqCst);
    }
}

impl Clock for ManualClock {
    fn now_ns(&self) -> u64 {
        self.now.load(Ordering::SeqCst)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_never_goes_back() {
        let mut last = monotonic_ns();
        for _ in 0..1000 {
            let now = monotonic_ns();
            assert!(now >= last);
            last = now;
        }
    }

    #[test]
    fn manual_clock_moves_only_when_told() {
        let c = ManualClock::new(5);
        let shared = c.clone();
        assert_eq!(c.now_ns(), 5);
        shared.advance_ns(10);
        assert_eq!(c.now_ns(), 15);
        c.set_ns(100);
        assert_eq!(shared.now_ns(), 100);
    }
}

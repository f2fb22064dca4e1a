//! Absolute-deadline periodic timer: deadlines are `t0 + k·period`, so sleep jitter never
//! accumulates into drift (unlike `sleep(period)` in a loop). Optionally it sleeps only until
//! `spin` before the deadline and polls the clock for the rest (ur_rtde's `waitPeriod` does the
//! same): the wake-up latency of the kernel timer is absorbed by the spin, at the cost of that
//! much CPU per cycle on the loop's own core.

use crate::clock::monotonic_ns;
use thiserror::Error;

#[derive(Debug, Error, PartialEq, Eq)]
pub enum TimerError {
    #[error("timer period must be > 0 ns")]
    ZeroPeriod,
    /// A signal arrived while sleeping; the deadline is kept, call `wait` again after checking
    /// for a termination request.
    #[error("interrupted by a signal")]
    Interrupted,
    #[error("clock_nanosleep failed with errno {0}")]
    Os(i32),
}

/// What one wake-up looked like.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tick {
    /// The deadline this tick was for, CLOCK_MONOTONIC ns.
    pub deadline_ns: u64,
    /// When the thread actually ran again.
    pub woke_ns: u64,
    /// `woke_ns − deadline_ns` (wake-up latency; the period error of this cycle).
    pub late_ns: u64,
    /// Whole periods skipped because the loop overran (0 in a healthy loop).
    pub missed: u64,
    /// Cycle counter, starting at 1.
    pub cycle: u64,
}

#[derive(Debug)]
pub struct PeriodicTimer {
    period_ns: u64,
    next_deadline_ns: u64,
    cycle: u64,
    spin_ns: u64,
}

impl PeriodicTimer {
    /// First deadline one period from now.
    pub fn new(period_ns: u64) -> Result<Self, TimerError> {
        Self::starting_at(period_ns, monotonic_ns().saturating_add(period_ns))
    }

    pub fn starting_at(period_ns: u64, first_deadline_ns: u64) -> Result<Self, TimerError> {
        if period_ns == 0 {
            return Err(TimerError::ZeroPeriod);
        }
        Ok(PeriodicTimer { period_ns, next_deadline_ns: first_deadline_ns, cycle: 0, spin_ns: 0 })
    }

    /// Sleep until `spin_ns` before each deadline, then poll the clock up to it (capped at half
    /// a period; 0 = sleep all the way).
    pub fn with_spin_ns(mut self, spin_ns: u64) -> Self {
        self.spin_ns = spin_ns.min(self.period_ns / 2);
        self
    }

    pub fn spin_ns(&self) -> u64 {
        self.spin_ns
    }

    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    pub fn next_deadline_ns(&self) -> u64 {
        self.next_deadline_ns
    }

    /// Sleeps until the next absolute deadline. If the loop overran by whole periods, those
    /// deadlines are counted in `missed` and skipped (no burst of catch-up cycles).
    pub fn wait(&mut self) -> Result<Tick, TimerError> {
        let deadline = self.next_deadline_ns;
        let wake = deadline - self.spin_ns.min(deadline);
        let ts = libc::timespec {
            tv_sec: (wake / 1_000_000_000) as libc::time_t,
            tv_nsec: (wake % 1_000_000_000) as libc::c_long,
        };
        // SAFETY: valid timespec pointer; a null remainder is allowed with TIMER_ABSTIME.
        let rc = unsafe {
            libc::clock_nanosleep(libc::CLOCK_MONOTONIC, libc::TIMER_ABSTIME, &ts, core::ptr::null_mut())
        };
        match rc {
            0 => {}
            libc::EINTR => return Err(TimerError::Interrupted),
            e => return Err(TimerError::Os(e)),
        }
        let mut woke = monotonic_ns();
        while woke < deadline {
            core::hint::spin_loop();
            woke = monotonic_ns();
        }
        Ok(self.account(deadline, woke))
    }

    /// Bookkeeping after waking at `woke_ns` for `deadline_ns` (separate for testing).
    fn account(&mut self, deadline_ns: u64, woke_ns: u64) -> Tick {
        let late = woke_ns.saturating_sub(deadline_ns);
        let missed = late / self.period_ns;
        self.next_deadline_ns = deadline_ns + (missed + 1) * self.period_ns;
        self.cycle += 1;
        Tick { deadline_ns, woke_ns, late_ns: late, missed, cycle: self.cycle }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_period_is_rejected() {
        assert_eq!(PeriodicTimer::new(0).unwrap_err(), TimerError::ZeroPeriod);
    }

    #[test]
    fn deadlines_are_absolute_and_do_not_drift() {
        let period = 2_000_000;
        let mut t = PeriodicTimer::new(period).unwrap();
        let first = t.next_deadline_ns();
        let mut ticks = Vec::new();
        for _ in 0..20 {
            ticks.push(t.wait().unwrap());
        }
        // Each deadline is first + k·period irrespective of how late we woke.
        let mut expected = first;
        for tick in &ticks {
            assert_eq!(tick.deadline_ns, expected);
            assert!(tick.woke_ns >= tick.deadline_ns);
            expected = tick.deadline_ns + (tick.missed + 1) * period;
        }
        assert_eq!(ticks.last().unwrap().cycle, 20);
    }

    #[test]
    fn spinning_never_returns_before_the_deadline() {
        let period = 1_000_000;
        let mut t = PeriodicTimer::new(period).unwrap().with_spin_ns(300_000);
        assert_eq!(t.spin_ns(), 300_000);
        for _ in 0..50 {
            let tick = t.wait().unwrap();
            assert!(tick.woke_ns >= tick.deadline_ns, "{tick:?}");
        }
        // Capped at half a period.
        assert_eq!(PeriodicTimer::new(period).unwrap().with_spin_ns(10 * period).spin_ns(), period / 2);
    }

    #[test]
    fn overrun_counts_missed_cycles_and_rephases() {
        let mut t = PeriodicTimer::starting_at(1_000, 10_000).unwrap();
        let tick = t.account(10_000, 13_500);
        assert_eq!(tick.late_ns, 3_500);
        assert_eq!(tick.missed, 3);
        assert_eq!(t.next_deadline_ns(), 14_000);
        let tick = t.account(14_000, 14_010);
        assert_eq!(tick.missed, 0);
        assert_eq!(t.next_deadline_ns(), 15_000);
    }
}

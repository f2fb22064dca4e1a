//! Telling the servo's own overruns from the machine's stalls. A probe thread sleeps in short
//! steps and logs every gap between its wake-ups longer than `gap_ns` (the whole machine, or the
//! VM, did not run it); the 500 Hz loop logs every cycle longer than its period. A cycle over the
//! period that overlaps a probe gap happened while the machine stalled; one that overlaps none is
//! the servo's own. Both logs are fixed rings of atomics: the loop's side is two stores, no
//! allocation, no lock, no syscall.

use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;

/// Entries kept per log (the latest ones; the totals count all).
pub const RING: usize = 4096;

/// A ring of [start, end] intervals in CLOCK_MONOTONIC ns.
#[derive(Debug)]
pub struct IntervalLog {
    slots: Box<[(AtomicU64, AtomicU64)]>,
    next: AtomicUsize,
}

impl Default for IntervalLog {
    fn default() -> Self {
        IntervalLog { slots: (0..RING).map(|_| (AtomicU64::new(0), AtomicU64::new(0))).collect(), next: AtomicUsize::new(0) }
    }
}

impl IntervalLog {
    #[inline]
    pub fn push(&self, start_ns: u64, end_ns: u64) {
        let i = self.next.fetch_add(1, Ordering::Relaxed) % RING;
        self.slots[i].0.store(start_ns, Ordering::Relaxed);
        self.slots[i].1.store(end_ns, Ordering::Release);
    }

    /// All intervals logged so far.
    pub fn total(&self) -> usize {
        self.next.load(Ordering::Relaxed)
    }

    /// The kept intervals (off the loop: allocates).
    pub fn snapshot(&self) -> Vec<(u64, u64)> {
        let n = self.total().min(RING);
        (0..n).map(|i| (self.slots[i].0.load(Ordering::Relaxed), self.slots[i].1.load(Ordering::Acquire))).filter(|&(a, b)| b > a).collect()
    }
}

/// How many of `cycles` overlap (within `slack_ns`) one of `gaps`.
pub fn matched(cycles: &[(u64, u64)], gaps: &[(u64, u64)], slack_ns: u64) -> usize {
    let mut g: Vec<(u64, u64)> = gaps.to_vec();
    g.sort_unstable();
    cycles
        .iter()
        .filter(|&&(a, b)| {
            // Gaps starting before the cycle's end (+ slack); any of them ending after its start.
            let upto = g.partition_point(|&(s, _)| s <= b + slack_ns);
            g[..upto].iter().rev().take(64).any(|&(_, e)| e + slack_ns >= a)
        })
        .count()
}

/// For a helper thread of the servo (connecting, planning, the probe): the default scheduler
/// (threads inherit the loop's SCHED_FIFO) on the CPUs other than the loop's, when there are any,
/// so that it never competes with the 500 Hz loop.
pub fn leave_the_loop(loop_cpus: &[usize]) {
    // SAFETY: plain syscalls on the calling thread (pid 0 = this thread on Linux).
    unsafe {
        let param = libc::sched_param { sched_priority: 0 };
        libc::sched_setscheduler(0, libc::SCHED_OTHER, &param);
        let online = libc::sysconf(libc::_SC_NPROCESSORS_ONLN).max(1) as usize;
        let others: Vec<usize> = (0..online).filter(|c| !loop_cpus.contains(c)).collect();
        let cpus = if others.is_empty() || loop_cpus.is_empty() { (0..online).collect::<Vec<_>>() } else { others };
        let mut set: libc::cpu_set_t = core::mem::zeroed();
        for c in cpus {
            libc::CPU_SET(c, &mut set);
        }
        libc::sched_setaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &set);
    }
}

/// The probe thread and what it saw.
#[derive(Debug)]
pub struct Probe {
    stop: Arc<AtomicBool>,
    pub gaps: Arc<IntervalLog>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Probe {
    /// Wakes every `step_ns`; a wake-up more than `gap_ns` after the previous one is a stall.
    pub fn start(step_ns: u64, gap_ns: u64, loop_cpus: Vec<usize>) -> std::io::Result<Probe> {
        let stop = Arc::new(AtomicBool::new(false));
        let gaps = Arc::new(IntervalLog::default());
        let (s, g) = (stop.clone(), gaps.clone());
        let thread = std::thread::Builder::new().name("servo-stall-probe".into()).spawn(move || {
            leave_the_loop(&loop_cpus);
            let mut last = rt_config::clock::monotonic_ns();
            while !s.load(Ordering::Relaxed) {
                std::thread::sleep(std::time::Duration::from_nanos(step_ns));
                let now = rt_config::clock::monotonic_ns();
                if now - last > gap_ns {
                    g.push(last, now);
                }
                last = now;
            }
        })?;
        Ok(Probe { stop, gaps, thread: Some(thread) })
    }
}

impl Drop for Probe {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cycle_is_matched_only_by_a_gap_it_overlaps() {
        let gaps = [(1_000, 5_000), (20_000, 21_000)];
        let cycles = [(4_000, 7_000), (6_000, 9_000), (19_500, 20_500), (30_000, 33_000)];
        assert_eq!(matched(&cycles, &gaps, 0), 2);
        // Slack joins intervals that touch within it.
        assert_eq!(matched(&cycles, &gaps, 1_500), 3);
        assert_eq!(matched(&[], &gaps, 0), 0);
        assert_eq!(matched(&cycles, &[], 0), 0);
    }

    #[test]
    fn the_ring_keeps_the_latest_and_counts_all() {
        let log = IntervalLog::default();
        for i in 0..(RING as u64 + 10) {
            log.push(i * 10 + 1, i * 10 + 5);
        }
        assert_eq!(log.total(), RING + 10);
        let s = log.snapshot();
        assert_eq!(s.len(), RING);
        assert!(s.contains(&((RING as u64 + 9) * 10 + 1, (RING as u64 + 9) * 10 + 5)));
    }
}

//! Telling the servo's own overruns from the machine's stalls. A probe thread on the loop's own
//! CPU, one SCHED_FIFO priority above the loop, sleeps in short steps and logs every gap between
//! its wake-ups longer than `gap_ns`: the CPU did not run it (the hypervisor took the vCPU, or the
//! kernel held it), so it did not run the loop either. Being above the loop, it wakes on time
//! while the loop itself computes or waits in a syscall, so a long cycle of the servo's own making
//! leaves no gap. The 500 Hz loop logs every cycle longer than its period. A cycle over the
//! period that overlaps a probe gap happened while the CPU stalled; one that overlaps none is the
//! servo's own. Both logs are fixed rings of atomics: the loop's side is two stores, no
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

/// What the calling thread has used so far (`getrusage(RUSAGE_THREAD)`: one non-blocking
/// syscall): CPU time and its context switches, voluntary (it waited for something) and
/// involuntary (the scheduler gave its CPU to another task).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ThreadUsage {
    pub cpu_ns: u64,
    pub voluntary: u64,
    pub involuntary: u64,
}

impl ThreadUsage {
    #[inline]
    pub fn now() -> ThreadUsage {
        // SAFETY: getrusage fills the plain struct it is given.
        let mut u: libc::rusage = unsafe { core::mem::zeroed() };
        if unsafe { libc::getrusage(libc::RUSAGE_THREAD, &mut u) } != 0 {
            return ThreadUsage::default();
        }
        let t = |v: libc::timeval| v.tv_sec as u64 * 1_000_000_000 + v.tv_usec as u64 * 1_000;
        ThreadUsage { cpu_ns: t(u.ru_utime) + t(u.ru_stime), voluntary: u.ru_nvcsw as u64, involuntary: u.ru_nivcsw as u64 }
    }

    /// What was used between `earlier` and `self`.
    pub fn since(self, earlier: ThreadUsage) -> ThreadUsage {
        ThreadUsage {
            cpu_ns: self.cpu_ns.saturating_sub(earlier.cpu_ns),
            voluntary: self.voluntary.saturating_sub(earlier.voluntary),
            involuntary: self.involuntary.saturating_sub(earlier.involuntary),
        }
    }
}

/// Why one cycle ran over the period.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CycleCause {
    /// The loop waited inside the cycle (a voluntary context switch: a lock, I/O): its own.
    Blocked,
    /// The probe on the loop's CPU saw a gap at the same moment: the CPU stalled.
    ProbeGap,
    /// The scheduler gave the loop's CPU to another task (an involuntary switch): the loop was
    /// runnable and not run (a SCHED_OTHER loop on a shared machine).
    Descheduled,
    /// The thread neither switched nor ran for most of the cycle: the vCPU was taken away
    /// (hypervisor steal, which the thread's CPU time excludes).
    NotRun,
    /// It ran for most of the cycle: its own computation.
    Ran,
}

impl CycleCause {
    pub fn name(self) -> &'static str {
        match self {
            CycleCause::Blocked => "blocked",
            CycleCause::ProbeGap => "probe_gap",
            CycleCause::Descheduled => "descheduled",
            CycleCause::NotRun => "not_run",
            CycleCause::Ran => "ran",
        }
    }

    /// The servo's own doing (not the machine's).
    pub fn own(self) -> bool {
        matches!(self, CycleCause::Blocked | CycleCause::Ran)
    }

    /// Classifies a cycle [start, end] with what the thread used over it and the probe's gaps
    /// (sorted by start).
    pub fn of(cycle: (u64, u64), used: ThreadUsage, sorted_gaps: &[(u64, u64)]) -> CycleCause {
        let (a, b) = cycle;
        if used.voluntary > 0 {
            return CycleCause::Blocked;
        }
        let upto = sorted_gaps.partition_point(|&(s, _)| s <= b);
        if sorted_gaps[..upto].iter().rev().take(64).any(|&(_, e)| e >= a) {
            return CycleCause::ProbeGap;
        }
        if used.involuntary > 0 {
            return CycleCause::Descheduled;
        }
        if used.cpu_ns * 2 < b - a {
            CycleCause::NotRun
        } else {
            CycleCause::Ran
        }
    }
}

/// A ring of the loop's long cycles: [start, end] in CLOCK_MONOTONIC ns and what the thread used
/// over it. The loop's side is stores to atomics only.
#[derive(Debug)]
pub struct CycleLog {
    slots: Box<[[AtomicU64; 5]]>,
    next: AtomicUsize,
}

impl Default for CycleLog {
    fn default() -> Self {
        CycleLog { slots: (0..RING).map(|_| std::array::from_fn(|_| AtomicU64::new(0))).collect(), next: AtomicUsize::new(0) }
    }
}

impl CycleLog {
    #[inline]
    pub fn push(&self, start_ns: u64, end_ns: u64, used: ThreadUsage) {
        let i = self.next.fetch_add(1, Ordering::Relaxed) % RING;
        let s = &self.slots[i];
        s[0].store(start_ns, Ordering::Relaxed);
        s[2].store(used.cpu_ns, Ordering::Relaxed);
        s[3].store(used.voluntary, Ordering::Relaxed);
        s[4].store(used.involuntary, Ordering::Relaxed);
        s[1].store(end_ns, Ordering::Release);
    }

    pub fn total(&self) -> usize {
        self.next.load(Ordering::Relaxed)
    }

    /// The kept cycles (off the loop: allocates).
    pub fn snapshot(&self) -> Vec<((u64, u64), ThreadUsage)> {
        let n = self.total().min(RING);
        (0..n)
            .map(|i| {
                let s = &self.slots[i];
                let end = s[1].load(Ordering::Acquire);
                let used = ThreadUsage { cpu_ns: s[2].load(Ordering::Relaxed), voluntary: s[3].load(Ordering::Relaxed), involuntary: s[4].load(Ordering::Relaxed) };
                ((s[0].load(Ordering::Relaxed), end), used)
            })
            .filter(|&((a, b), _)| b > a)
            .collect()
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

/// The calling thread's SCHED_FIFO priority (None: another policy).
pub fn current_fifo_priority() -> Option<i32> {
    // SAFETY: plain syscalls on the calling thread with a valid out-pointer.
    unsafe {
        if libc::sched_getscheduler(0) != libc::SCHED_FIFO {
            return None;
        }
        let mut param = libc::sched_param { sched_priority: 0 };
        (libc::sched_getparam(0, &mut param) == 0).then_some(param.sched_priority)
    }
}

/// The probe thread and what it saw.
#[derive(Debug)]
pub struct Probe {
    stop: Arc<AtomicBool>,
    pub gaps: Arc<IntervalLog>,
    /// The probe's SCHED_FIFO priority (None: the OS refused it, or the loop is not real-time;
    /// then it runs SCHED_OTHER and a gap may also be another task's time slice).
    pub fifo_priority: Option<i32>,
    pub step_ns: u64,
    pub gap_ns: u64,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Probe {
    /// Wakes every `step_ns` on the loop's CPUs (`loop_cpus`, inherited from the loop when it is
    /// pinned), at `loop_priority + 1` when the loop runs SCHED_FIFO; a wake-up more than
    /// `gap_ns` after the previous one is a stall.
    pub fn start(step_ns: u64, gap_ns: u64, loop_priority: Option<i32>) -> std::io::Result<Probe> {
        let stop = Arc::new(AtomicBool::new(false));
        let gaps = Arc::new(IntervalLog::default());
        let (s, g) = (stop.clone(), gaps.clone());
        let (tx, rx) = std::sync::mpsc::sync_channel(1);
        let thread = std::thread::Builder::new().name("servo-stall-probe".into()).spawn(move || {
            // The thread inherits the loop's affinity and policy; it only raises its priority.
            let prio = loop_priority.filter(|&p| p > 0).map(|p| (p + 1).min(99)).filter(|&p| {
                let param = libc::sched_param { sched_priority: p };
                // SAFETY: pid 0 = this thread, valid sched_param pointer.
                unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) == 0 }
            });
            let _ = tx.send(prio);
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
        let fifo_priority = rx.recv().ok().flatten();
        Ok(Probe { stop, gaps, fifo_priority, step_ns, gap_ns, thread: Some(thread) })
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
    fn a_long_cycle_is_told_by_what_its_thread_did() {
        let gaps = [(10_000, 12_000)];
        let u = |cpu_ns, voluntary, involuntary| ThreadUsage { cpu_ns, voluntary, involuntary };
        // Blocking is the loop's own, even inside a probe gap.
        assert_eq!(CycleCause::of((9_000, 13_000), u(100, 1, 0), &gaps), CycleCause::Blocked);
        assert_eq!(CycleCause::of((9_000, 13_000), u(100, 0, 1), &gaps), CycleCause::ProbeGap);
        assert_eq!(CycleCause::of((20_000, 24_000), u(100, 0, 2), &gaps), CycleCause::Descheduled);
        assert_eq!(CycleCause::of((20_000, 24_000), u(1_000, 0, 0), &gaps), CycleCause::NotRun);
        assert_eq!(CycleCause::of((20_000, 24_000), u(3_000, 0, 0), &gaps), CycleCause::Ran);
        assert!(CycleCause::Ran.own() && CycleCause::Blocked.own() && !CycleCause::Descheduled.own());
    }

    #[test]
    fn thread_usage_counts_this_threads_cpu_and_sleeps() {
        let a = ThreadUsage::now();
        let t = std::time::Instant::now();
        let mut x = 0u64;
        while t.elapsed() < std::time::Duration::from_millis(30) {
            x = x.wrapping_add(std::hint::black_box(1));
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
        let d = ThreadUsage::now().since(a);
        assert!(x > 0);
        // Spinning adds CPU time (some of the 30 ms: the machine may run others meanwhile);
        // the sleep is a voluntary switch.
        assert!(d.cpu_ns > 1_000_000, "{d:?}");
        assert!(d.voluntary >= 1, "{d:?}");
    }

    #[test]
    fn the_cycle_log_keeps_what_the_loop_stored() {
        let log = CycleLog::default();
        log.push(5, 9, ThreadUsage { cpu_ns: 3, voluntary: 1, involuntary: 2 });
        assert_eq!(log.snapshot(), vec![((5, 9), ThreadUsage { cpu_ns: 3, voluntary: 1, involuntary: 2 })]);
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

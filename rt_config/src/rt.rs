//! Real-time set-up from config: scheduling policy, CPU affinity, memory locking.
//!
//! Each step that the OS refuses (no CAP_SYS_NICE, a CPU that does not exist, RLIMIT_MEMLOCK)
//! is reported as a warning and the process carries on with the default behaviour; the
//! process decides whether to print them (it prints them once at start-up).

use crate::RtConfig;

#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct RtReport {
    /// SCHED_FIFO priority in effect (None = SCHED_OTHER).
    pub fifo_priority: Option<i32>,
    /// CPUs the process is pinned to (empty = not pinned).
    pub cpus: Vec<usize>,
    pub memory_locked: bool,
    pub warnings: Vec<String>,
}

/// Applies `cfg` to the calling thread/process. Never fails: refused steps become warnings.
pub fn apply(cfg: &RtConfig) -> RtReport {
    let mut report = RtReport::default();

    // Periodic loops want their absolute deadlines, not the default 50 µs timer slack that
    // SCHED_OTHER threads get (SCHED_FIFO threads have none anyway).
    // SAFETY: plain prctl on the calling thread.
    unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong) };

    if cfg.priority > 0 {
        let param = libc::sched_param { sched_priority: cfg.priority };
        // SAFETY: pid 0 = calling thread, valid sched_param pointer.
        let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
        if rc == 0 {
            report.fifo_priority = Some(cfg.priority);
        } else {
            report.warnings.push(format!(
                "SCHED_FIFO priority {} refused ({}); running SCHED_OTHER",
                cfg.priority,
                std::io::Error::last_os_error()
            ));
        }
    }

    if !cfg.cpus.is_empty() {
        // SAFETY: cpu_set_t is plain data; CPU_* only touch the set.
        let mut set: libc::cpu_set_t = unsafe { core::mem::zeroed() };
        // CPUs online in the system, not in this process's (possibly inherited) affinity mask.
        // SAFETY: plain sysconf.
        let online = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) }.max(1) as usize;
        let usable: Vec<usize> = cfg.cpus.iter().copied().filter(|&c| c < online).collect();
        for &c in &cfg.cpus {
            if c >= online {
                report.warnings.push(format!("CPU {c} does not exist ({online} online); ignored"));
            }
        }
        if !usable.is_empty() {
            for &c in &usable {
                unsafe { libc::CPU_SET(c, &mut set) };
            }
            // SAFETY: valid set pointer and size.
            let rc = unsafe { libc::sched_setaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &set) };
            if rc == 0 {
                report.cpus = usable;
            } else {
                report.warnings.push(format!(
                    "CPU affinity {:?} refused ({}); not pinned",
                    usable,
                    std::io::Error::last_os_error()
                ));
            }
        }
    }

    if cfg.lock_memory {
        // SAFETY: plain syscall.
        let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        if rc == 0 {
            report.memory_locked = true;
        } else {
            report.warnings.push(format!(
                "mlockall refused ({}); pages may fault in the loop",
                std::io::Error::last_os_error()
            ));
        }
    }
    report
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_config_changes_nothing() {
        let r = apply(&RtConfig::default());
        assert_eq!(r, RtReport::default());
    }

    #[test]
    fn nonexistent_cpu_is_a_warning_not_a_failure() {
        let cfg = RtConfig { priority: 0, cpus: vec![4096], lock_memory: false };
        let r = apply(&cfg);
        assert!(r.cpus.is_empty());
        assert_eq!(r.warnings.len(), 1, "{:?}", r.warnings);
        assert!(r.warnings[0].contains("4096"));
    }
}

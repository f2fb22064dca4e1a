//! Configuration of the whole process set (one TOML) and the real-time helpers every process uses.
//!
//! - [`Config`]: `deny_unknown_fields` everywhere, [`Config::validate`] names the offending key.
//! - [`rt`]: SCHED_FIFO priority, CPU affinity and `mlockall` from config, with a clear warning and a
//!   fallback when the OS refuses.
//! - [`timer::PeriodicTimer`]: absolute-deadline periodic loop (`clock_nanosleep(TIMER_ABSTIME)`).
//! - [`clock`]: CLOCK_MONOTONIC and an injectable manual clock for tests.

pub mod clock;
mod config;
pub mod rng;
pub mod rt;
pub mod timer;

pub use config::*;

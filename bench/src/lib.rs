//! The latency benchmark harness (`hitch bench`, the `hitch-bench` binary): every stage of the
//! system beside what a user would pick instead, in one run — bus, perception, inference, servo
//! loop, end to end and the simulated cell — into `results.json`, `.hdr` histograms, `.hlog`
//! interval logs, percentile-distribution plots and `report.md`, with a regression guard on the
//! ratios ours ÷ peer against a committed baseline.

pub mod harness;
pub mod stages {
    pub mod bus;
    pub mod e2e;
    pub mod inference;
    pub mod perception;
    pub mod servo;
    pub mod sim;
}

use std::collections::BTreeMap;
use std::path::PathBuf;

/// What every stage needs to know about the run.
#[derive(Debug, Clone)]
pub struct Opts {
    /// The ≤ 3 min variant (CI): fewer samples, the full process set skipped.
    pub quick: bool,
    /// Stage family → factor: ours does its work this many times per sample (a real slowdown, for
    /// showing the guard trip).
    pub slowdown: BTreeMap<String, u32>,
    pub config: PathBuf,
    pub model: PathBuf,
    pub checkpoint: PathBuf,
    pub observation: PathBuf,
    pub clouds: PathBuf,
    pub python: PathBuf,
}

impl Opts {
    pub fn repeat(&self, family: &str) -> u32 {
        self.slowdown.get(family).copied().unwrap_or(1).max(1)
    }
}

/// `FAMILY=FACTOR` (e.g. `perception=2`).
pub fn parse_slowdown(s: &str) -> Result<(String, u32), String> {
    let (f, k) = s.split_once('=').ok_or_else(|| format!("{s:?}: expected FAMILY=FACTOR"))?;
    if !harness::FAMILIES.contains(&f) {
        return Err(format!("{f:?} is not a stage family ({})", harness::FAMILIES.join(", ")));
    }
    let k: u32 = k.parse().map_err(|_| format!("{k:?} is not a whole factor ≥ 1"))?;
    if k == 0 {
        return Err("the factor must be ≥ 1".into());
    }
    Ok((f.to_string(), k))
}

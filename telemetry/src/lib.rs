//! Per-stage latency histograms.
//!
//! Each process owns a [`StageHistograms`] with its stage names fixed at start-up (all memory is
//! allocated then: recording is allocation-free). It writes V2-serialized hdrhistogram files to
//! `<run_dir>/hist/<process>.<pid>.<stage>.hgrm` periodically and at exit (write to a temp file,
//! then rename, so a reader or a crash never sees half a file). [`merge_dir`] merges every file
//! of a run by (process, stage), across restarts; [`format_report`] prints p50/p90/p99/p99.9/max.

use hdrhistogram::serialization::{Deserializer, Serializer, V2Serializer};
use hdrhistogram::Histogram;
use std::collections::BTreeMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use thiserror::Error;

/// Highest value tracked: 100 s in ns (anything larger saturates).
const MAX_NS: u64 = 100_000_000_000;
const SIGFIG: u8 = 3;
const EXT: &str = "hdr";

/// Prefix of the stage a [`Deadline`] records its overruns in (`over_budget_<checked stage>`):
/// one sample per frame over budget, valued at the overrun (ns beyond the budget). Its count is
/// the number of misses, merged across restarts like every other stage.
pub const OVER_BUDGET: &str = "over_budget_";

#[derive(Debug, Error)]
pub enum TelemetryError {
    #[error("histogram set-up failed: {0}")]
    Create(String),
    #[error("cannot write {path}: {source}")]
    Write { path: PathBuf, source: std::io::Error },
    #[error("cannot serialize histogram {stage}: {detail}")]
    Serialize { stage: String, detail: String },
    #[error("cannot read {path}: {detail}")]
    Read { path: PathBuf, detail: String },
    #[error("{path} is not a histogram file name (<process>.<pid>.<stage>.{EXT})")]
    BadName { path: PathBuf },
}

/// Index of a stage returned by [`StageHistograms::stage`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StageId(usize);

pub fn new_histogram() -> Result<Histogram<u64>, TelemetryError> {
    Histogram::<u64>::new_with_bounds(1, MAX_NS, SIGFIG).map_err(|e| TelemetryError::Create(format!("{e:?}")))
}

/// The histograms of one process.
pub struct StageHistograms {
    process: String,
    pid: u32,
    dir: Option<PathBuf>,
    stages: Vec<(String, Histogram<u64>)>,
    buf: Vec<u8>,
}

impl std::fmt::Debug for StageHistograms {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StageHistograms").field("process", &self.process).field("dir", &self.dir).finish()
    }
}

impl StageHistograms {
    /// `run_dir = None` records in memory only (tools, tests).
    pub fn new(process: &str, run_dir: Option<&Path>) -> Result<Self, TelemetryError> {
        let dir = match run_dir {
            Some(d) => {
                let dir = d.join("hist");
                fs::create_dir_all(&dir).map_err(|source| TelemetryError::Write { path: dir.clone(), source })?;
                Some(dir)
            }
            None => None,
        };
        Ok(StageHistograms {
            process: process.to_string(),
            pid: std::process::id(),
            dir,
            stages: Vec::new(),
            buf: Vec::with_capacity(16 * 1024),
        })
    }

    /// Registers a stage (at start-up; names must not contain '.').
    pub fn stage(&mut self, name: &str) -> Result<StageId, TelemetryError> {
        if name.contains('.') || name.is_empty() {
            return Err(TelemetryError::Create(format!("bad stage name {name:?}")));
        }
        if let Some(i) = self.stages.iter().position(|(n, _)| n == name) {
            return Ok(StageId(i));
        }
        self.stages.push((name.to_string(), new_histogram()?));
        Ok(StageId(self.stages.len() - 1))
    }

    /// Records one value in ns. Allocation-free; values beyond 100 s saturate.
    #[inline]
    pub fn record(&mut self, stage: StageId, ns: u64) {
        if let Some((_, h)) = self.stages.get_mut(stage.0) {
            h.saturating_record(ns.max(1));
        }
    }

    pub fn histogram(&self, stage: StageId) -> Option<&Histogram<u64>> {
        self.stages.get(stage.0).map(|(_, h)| h)
    }

    /// Writes every stage's histogram (cumulative since start) to the run directory.
    pub fn flush(&mut self) -> Result<(), TelemetryError> {
        let Some(dir) = &self.dir else { return Ok(()) };
        for (name, h) in &self.stages {
            self.buf.clear();
            V2Serializer::new()
                .serialize(h, &mut self.buf)
                .map_err(|e| TelemetryError::Serialize { stage: name.clone(), detail: format!("{e:?}") })?;
            let file = dir.join(format!("{}.{}.{}.{EXT}", self.process, self.pid, name));
            let tmp = dir.join(format!(".{}.{}.{}.tmp", self.process, self.pid, name));
            let write = |path: &Path, data: &[u8]| -> std::io::Result<()> {
                let mut f = fs::File::create(path)?;
                f.write_all(data)?;
                Ok(())
            };
            write(&tmp, &self.buf).map_err(|source| TelemetryError::Write { path: tmp.clone(), source })?;
            fs::rename(&tmp, &file).map_err(|source| TelemetryError::Write { path: file.clone(), source })?;
        }
        Ok(())
    }
}

impl StageHistograms {
    /// Same process, run directory and stages, all counts zero.
    pub fn empty_like(&self) -> Result<StageHistograms, TelemetryError> {
        let mut stages = Vec::with_capacity(self.stages.len());
        for (name, _) in &self.stages {
            stages.push((name.clone(), new_histogram()?));
        }
        Ok(StageHistograms {
            process: self.process.clone(),
            pid: self.pid,
            dir: self.dir.clone(),
            stages,
            buf: Vec::with_capacity(16 * 1024),
        })
    }

    /// Adds every stage of `other` (same stage list) into `self`.
    pub fn add_from(&mut self, other: &StageHistograms) {
        for ((_, mine), (_, theirs)) in self.stages.iter_mut().zip(&other.stages) {
            // Same bounds on both sides: adding never reallocates and cannot fail.
            let _ = mine.add(theirs);
        }
    }

    /// Zeroes every stage (keeps the memory).
    pub fn reset(&mut self) {
        for (_, h) in &mut self.stages {
            h.reset();
        }
    }
}

/// A stage's time budget: a frame over budget is counted and its overrun recorded in the
/// [`OVER_BUDGET`] stage (so the latency summary lists the misses). Allocation-free.
#[derive(Debug, Clone, Copy)]
pub struct Deadline {
    pub budget_ns: u64,
    over: StageId,
    /// Frames over budget since start.
    pub misses: u64,
    /// Frames checked since start.
    pub checked: u64,
}

impl Deadline {
    /// The budget of the stage named `checked` (whose own histogram the caller records).
    pub fn new(hist: &mut StageHistograms, checked: &str, budget_ns: u64) -> Result<Deadline, TelemetryError> {
        Ok(Deadline { budget_ns, over: hist.stage(&format!("{OVER_BUDGET}{checked}"))?, misses: 0, checked: 0 })
    }

    /// Checks one frame's time; true when it was over budget.
    #[inline]
    pub fn check(&mut self, hist: &mut StageHistograms, ns: u64) -> bool {
        self.checked += 1;
        if ns > self.budget_ns {
            self.misses += 1;
            hist.record(self.over, ns - self.budget_ns);
            true
        } else {
            false
        }
    }
}

/// Histograms recorded on a real-time thread and written by a helper thread, so the loop never
/// touches the file system: the loop records into one set; [`hand_over`](Self::hand_over) swaps
/// it (a pointer move, no allocation) for a zeroed spare when the writer has one ready; the
/// writer adds the interval into its cumulative set, writes the files and returns the zeroed set.
pub struct RtHistograms {
    active: Box<StageHistograms>,
    to_writer: crossbeam_channel::Sender<Box<StageHistograms>>,
    spares: crossbeam_channel::Receiver<Box<StageHistograms>>,
    writer: Option<std::thread::JoinHandle<Result<(), TelemetryError>>>,
}

impl std::fmt::Debug for RtHistograms {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RtHistograms").field("active", &self.active).finish()
    }
}

impl RtHistograms {
    /// Takes a set with its stages registered.
    pub fn new(set: StageHistograms) -> Result<RtHistograms, TelemetryError> {
        let mut cumulative = set.empty_like()?;
        let spare = Box::new(set.empty_like()?);
        let (to_writer, from_loop) = crossbeam_channel::bounded::<Box<StageHistograms>>(1);
        let (to_loop, spares) = crossbeam_channel::bounded::<Box<StageHistograms>>(1);
        let _ = to_loop.send(spare);
        let writer = std::thread::Builder::new()
            .name(format!("{}-hist", set.process))
            .spawn(move || -> Result<(), TelemetryError> {
                while let Ok(mut interval) = from_loop.recv() {
                    cumulative.add_from(&interval);
                    interval.reset();
                    // Never block on the loop: at most one spare is in flight.
                    let _ = to_loop.try_send(interval);
                    cumulative.flush()?;
                }
                cumulative.flush()
            })
            .map_err(|e| TelemetryError::Create(format!("histogram writer thread: {e}")))?;
        Ok(RtHistograms { active: Box::new(set), to_writer, spares, writer: Some(writer) })
    }

    #[inline]
    pub fn record(&mut self, stage: StageId, ns: u64) {
        self.active.record(stage, ns);
    }

    /// Hands the recorded interval to the writer if a spare is ready; never blocks, never
    /// allocates. Returns whether it handed over.
    pub fn hand_over(&mut self) -> bool {
        match self.spares.try_recv() {
            Ok(spare) => {
                let full = std::mem::replace(&mut self.active, spare);
                self.to_writer.try_send(full).is_ok()
            }
            Err(_) => false,
        }
    }

    /// Hands over what is left, waits for the writer and reports its first error.
    pub fn finish(mut self) -> Result<(), TelemetryError> {
        let spare = self.active.empty_like()?;
        let last = std::mem::replace(&mut self.active, Box::new(spare));
        let _ = self.to_writer.send(last);
        let (tx, _) = crossbeam_channel::bounded(0);
        drop(std::mem::replace(&mut self.to_writer, tx));
        match self.writer.take().map(|w| w.join()) {
            Some(Ok(r)) => r,
            Some(Err(_)) => Err(TelemetryError::Create("histogram writer thread panicked".into())),
            None => Ok(()),
        }
    }
}

/// Merged histograms of a run, keyed by (process, stage).
pub type Merged = BTreeMap<(String, String), Histogram<u64>>;

/// Reads and merges every histogram file under `<run_dir>/hist` (or `run_dir` itself).
pub fn merge_dir(run_dir: &Path) -> Result<Merged, TelemetryError> {
    let dir = if run_dir.join("hist").is_dir() { run_dir.join("hist") } else { run_dir.to_path_buf() };
    let entries = fs::read_dir(&dir).map_err(|e| TelemetryError::Read { path: dir.clone(), detail: e.to_string() })?;
    let mut merged = Merged::new();
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().and_then(|e| e.to_str()) == Some(EXT))
        .collect();
    files.sort();
    for path in files {
        let name = path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
        let mut parts = name.splitn(3, '.');
        let (Some(process), Some(_pid), Some(stage)) = (parts.next(), parts.next(), parts.next()) else {
            return Err(TelemetryError::BadName { path });
        };
        let bytes = fs::read(&path).map_err(|e| TelemetryError::Read { path: path.clone(), detail: e.to_string() })?;
        let h: Histogram<u64> = Deserializer::new()
            .deserialize(&mut bytes.as_slice())
            .map_err(|e| TelemetryError::Read { path: path.clone(), detail: format!("{e:?}") })?;
        let entry = merged.entry((process.to_string(), stage.to_string()));
        match entry {
            std::collections::btree_map::Entry::Vacant(v) => {
                let mut base = new_histogram()?;
                base.add(&h).map_err(|e| TelemetryError::Read { path: path.clone(), detail: format!("{e:?}") })?;
                v.insert(base);
            }
            std::collections::btree_map::Entry::Occupied(mut o) => {
                o.get_mut()
                    .add(&h)
                    .map_err(|e| TelemetryError::Read { path: path.clone(), detail: format!("{e:?}") })?;
            }
        }
    }
    Ok(merged)
}

/// Human-readable duration of a value in ns.
pub fn fmt_ns(ns: u64) -> String {
    if ns < 10_000 {
        format!("{ns} ns")
    } else if ns < 10_000_000 {
        format!("{:.1} µs", ns as f64 / 1e3)
    } else if ns < 10_000_000_000 {
        format!("{:.2} ms", ns as f64 / 1e6)
    } else {
        format!("{:.2} s", ns as f64 / 1e9)
    }
}

/// One row of the latency summary.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub process: String,
    pub stage: String,
    pub count: u64,
    pub p50_ns: u64,
    pub p90_ns: u64,
    pub p99_ns: u64,
    pub p999_ns: u64,
    pub max_ns: u64,
}

pub fn summarize(h: &Histogram<u64>) -> (u64, u64, u64, u64, u64, u64) {
    (
        h.len(),
        h.value_at_quantile(0.5),
        h.value_at_quantile(0.9),
        h.value_at_quantile(0.99),
        h.value_at_quantile(0.999),
        h.max(),
    )
}

/// One row per (process, stage); a deadline's overrun stage only when it has misses (the
/// deadline lines below the table say so otherwise).
pub fn rows(merged: &Merged) -> Vec<Row> {
    merged
        .iter()
        .filter(|((_, s), h)| !(s.starts_with(OVER_BUDGET) && h.is_empty()))
        .map(|((p, s), h)| {
            let (count, p50, p90, p99, p999, max) = summarize(h);
            Row {
                process: p.clone(),
                stage: s.clone(),
                count,
                p50_ns: p50,
                p90_ns: p90,
                p99_ns: p99,
                p999_ns: p999,
                max_ns: max,
            }
        })
        .collect()
}

/// The deadline lines of the latency summary: every process stage with budget misses, against
/// the checked stage's count. Empty when nothing missed its budget.
pub fn format_deadlines(merged: &Merged) -> String {
    let mut out = String::new();
    for ((process, stage), h) in merged {
        let Some(checked) = stage.strip_prefix(OVER_BUDGET) else { continue };
        if h.is_empty() {
            continue;
        }
        let frames = merged.get(&(process.clone(), checked.to_string())).map_or(0, |t| t.len());
        out.push_str(&format!(
            "deadline misses: {process} {checked}: {} of {frames} over budget (overrun p50 {}, max {})\n",
            h.len(),
            fmt_ns(h.value_at_quantile(0.5)),
            fmt_ns(h.max())
        ));
    }
    out
}

/// The table `hitch latency` prints, then the deadline misses.
pub fn format_report(merged: &Merged) -> String {
    let mut out = format!(
        "{:<11} {:<16} {:>8} {:>10} {:>10} {:>10} {:>10} {:>10}\n",
        "process", "stage", "count", "p50", "p90", "p99", "p99.9", "max"
    );
    for r in rows(merged) {
        out.push_str(&format!(
            "{:<11} {:<16} {:>8} {:>10} {:>10} {:>10} {:>10} {:>10}\n",
            r.process,
            r.stage,
            r.count,
            fmt_ns(r.p50_ns),
            fmt_ns(r.p90_ns),
            fmt_ns(r.p99_ns),
            fmt_ns(r.p999_ns),
            fmt_ns(r.max_ns)
        ));
    }
    out.push_str(&format_deadlines(merged));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flush_merge_and_report_across_processes_and_restarts() {
        let dir = tempfile::tempdir().unwrap();
        let mut a = StageHistograms::new("servo", Some(dir.path())).unwrap();
        let s = a.stage("period_error").unwrap();
        for v in 1..=1000u64 {
            a.record(s, v * 1000);
        }
        a.flush().unwrap();
        // A "restarted" servo (other pid) adds to the same stage.
        let mut b = StageHistograms::new("servo", Some(dir.path())).unwrap();
        b.pid += 1;
        let s2 = b.stage("period_error").unwrap();
        b.record(s2, 5_000_000);
        let c = b.stage("action_age").unwrap();
        b.record(c, 42);
        b.flush().unwrap();

        let merged = merge_dir(dir.path()).unwrap();
        let h = &merged[&("servo".to_string(), "period_error".to_string())];
        assert_eq!(h.len(), 1001);
        assert!((h.value_at_quantile(0.5) as i64 - 500_000).abs() < 3000);
        assert!(h.max() >= 5_000_000 && h.max() < 5_010_000);
        let report = format_report(&merged);
        assert!(report.contains("period_error") && report.contains("action_age"), "{report}");
        assert!(report.contains("p99.9"));
    }

    #[test]
    fn flush_overwrites_with_cumulative_state() {
        let dir = tempfile::tempdir().unwrap();
        let mut a = StageHistograms::new("capture", Some(dir.path())).unwrap();
        let s = a.stage("read").unwrap();
        a.record(s, 10);
        a.flush().unwrap();
        a.record(s, 20);
        a.flush().unwrap();
        let merged = merge_dir(dir.path()).unwrap();
        assert_eq!(merged[&("capture".to_string(), "read".to_string())].len(), 2);
    }

    #[test]
    fn bad_stage_names_and_files_are_errors() {
        let mut a = StageHistograms::new("x", None).unwrap();
        assert!(a.stage("a.b").is_err());
        assert!(a.stage("").is_err());
        assert_eq!(a.stage("ok").unwrap(), a.stage("ok").unwrap());
        let dir = tempfile::tempdir().unwrap();
        fs::write(dir.path().join("garbage.hdr"), b"nope").unwrap();
        assert!(matches!(merge_dir(dir.path()), Err(TelemetryError::BadName { .. })));
        fs::write(dir.path().join("garbage.hdr"), b"").unwrap();
        fs::rename(dir.path().join("garbage.hdr"), dir.path().join("p.1.s.hdr")).unwrap();
        assert!(matches!(merge_dir(dir.path()), Err(TelemetryError::Read { .. })));
    }

    #[test]
    fn rt_histograms_write_from_a_helper_thread_and_keep_every_sample() {
        let dir = tempfile::tempdir().unwrap();
        let mut set = StageHistograms::new("servo", Some(dir.path())).unwrap();
        let st = set.stage("period_error").unwrap();
        let mut rt = RtHistograms::new(set).unwrap();
        let mut handed = 0;
        for i in 1..=5000u64 {
            rt.record(st, i);
            if i % 500 == 0 && rt.hand_over() {
                handed += 1;
                // Give the writer time to return the spare, as a 1 s flush period would.
                std::thread::sleep(std::time::Duration::from_millis(20));
            }
        }
        assert!(handed >= 2, "the writer never returned a spare");
        rt.finish().unwrap();
        let merged = merge_dir(dir.path()).unwrap();
        let h = &merged[&("servo".to_string(), "period_error".to_string())];
        assert_eq!(h.len(), 5000, "handed over {handed} times");
        // max() reports the top of its 3-significant-digit bucket.
        assert!(h.equivalent(h.max(), 5000), "{}", h.max());
    }

    #[test]
    fn durations_format_with_units() {
        assert_eq!(fmt_ns(500), "500 ns");
        assert_eq!(fmt_ns(12_345), "12.3 µs");
        assert_eq!(fmt_ns(12_345_678), "12.35 ms");
    }
}

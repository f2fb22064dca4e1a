//! The benchmark harness's results: every stage's latency distribution beside its peers, the
//! ratios ours ÷ peer, the regression guard against a committed baseline, and the output files
//! (`results.json`, `.hdr` histograms, `.hlog` interval logs, `report.md`).

use anyhow::Context as _;
use hdrhistogram::serialization::interval_log::{IntervalLogWriterBuilder, Tag};
use hdrhistogram::serialization::{Serializer, V2Serializer};
use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// A guarded ratio may grow by this factor over its baseline before the guard trips.
pub const GUARD_FACTOR: f64 = 1.5;

/// The stage families a result name starts with.
pub const FAMILIES: [&str; 6] = ["bus", "perception", "inference", "servo", "e2e", "sim"];

/// The implementations a peer may be (anything else is `ours`).
pub const PEERS: [&str; 7] = ["uds-serde", "sklearn", "pypi-dbscan", "open3d", "onnxruntime-python", "pytorch-eager", "sleep-period"];

pub fn histogram() -> Histogram<u64> {
    // 1 ns .. 100 s, 3 significant figures (as the pipeline's telemetry).
    Histogram::new_with_bounds(1, 100_000_000_000, 3).expect("static histogram bounds")
}

fn epoch_s(t: SystemTime) -> f64 {
    t.duration_since(UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

/// Latency samples of one implementation of one stage, with 1-s intervals for the `.hlog`.
#[derive(Debug)]
pub struct Series {
    pub total: Histogram<u64>,
    intervals: Vec<(f64, f64, Histogram<u64>)>,
    cur: Histogram<u64>,
    cur_start: SystemTime,
    cur_start_i: Instant,
    /// The wall time of samples measured elsewhere.
    wall_s: Option<f64>,
    interval: Duration,
}

impl Default for Series {
    fn default() -> Self {
        Self::new()
    }
}

impl Series {
    pub fn new() -> Series {
        Series {
            total: histogram(),
            intervals: Vec::new(),
            cur: histogram(),
            cur_start: SystemTime::now(),
            cur_start_i: Instant::now(),
            wall_s: None,
            interval: Duration::from_secs(1),
        }
    }

    /// Records one sample (ns; 0 is recorded as 1).
    pub fn record(&mut self, ns: u64) {
        let v = ns.max(1);
        self.total.saturating_record(v);
        self.cur.saturating_record(v);
        if self.cur_start_i.elapsed() >= self.interval {
            self.rotate();
        }
    }

    fn rotate(&mut self) {
        let dur = self.cur_start_i.elapsed().as_secs_f64();
        let h = std::mem::replace(&mut self.cur, histogram());
        if !h.is_empty() {
            self.intervals.push((epoch_s(self.cur_start), dur, h));
        }
        self.cur_start = SystemTime::now();
        self.cur_start_i = Instant::now();
    }

    /// Samples measured elsewhere (a Python peer), as one interval that ends now.
    pub fn from_samples(ns: &[u64], wall_s: f64) -> Series {
        let mut s = Series::new();
        for &t in ns {
            let v = t.max(1);
            s.total.saturating_record(v);
            s.cur.saturating_record(v);
        }
        s.cur_start = SystemTime::now() - Duration::from_secs_f64(wall_s.max(0.0));
        s.wall_s = Some(wall_s.max(0.0));
        s
    }

    /// A histogram measured elsewhere (another process), as one interval that ends now.
    pub fn from_histogram(h: Histogram<u64>, wall_s: f64) -> Series {
        let mut s = Series::new();
        s.total.add(&h).ok();
        s.cur = h;
        s.cur_start = SystemTime::now() - Duration::from_secs_f64(wall_s.max(0.0));
        s.wall_s = Some(wall_s.max(0.0));
        s
    }

    fn finish(mut self) -> (Histogram<u64>, Vec<(f64, f64, Histogram<u64>)>) {
        if !self.cur.is_empty() {
            let dur = self.wall_s.unwrap_or_else(|| self.cur_start_i.elapsed().as_secs_f64());
            let h = std::mem::replace(&mut self.cur, histogram());
            self.intervals.push((epoch_s(self.cur_start), dur, h));
        }
        (self.total, self.intervals)
    }
}

#[derive(Debug)]
pub struct Entry {
    pub name: String,
    pub impl_: String,
    pub hist: Histogram<u64>,
    pub intervals: Vec<(f64, f64, Histogram<u64>)>,
    /// Extra fields (a rate such as the sim's real-time factor, missed cycles, payload bytes).
    pub extra: Map<String, Value>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Ratio {
    pub stage: String,
    pub peer: String,
    pub ratio_p50: f64,
    /// False where either p50 is below [`GUARD_FLOOR_NS`]: reported, never guarded.
    #[serde(default = "yes")]
    pub guarded: bool,
    /// The ratio of each round (ours and the peer measured back to back); `ratio_p50` is their
    /// median, so that the machine drifting during one round does not move it.
    #[serde(default)]
    pub rounds: Vec<f64>,
    /// Why the ratio is not guarded (None: guarded, or at the p50 floor).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub unguarded: Option<String>,
}

fn yes() -> bool {
    true
}

/// Below 1 µs a p50 is the clock read and the cache state (the spinning servo loop's 20–50 ns
/// wake-up error), not the implementation: a ratio with such a side is not guarded.
pub const GUARD_FLOOR_NS: u64 = 1_000;

#[derive(Debug, Clone, Serialize)]
pub struct Skipped {
    pub name: String,
    #[serde(rename = "impl")]
    pub impl_: String,
    pub skipped: String,
}

/// What the stages measured, in the order they ran.
#[derive(Debug, Default)]
pub struct Results {
    pub entries: Vec<Entry>,
    pub skipped: Vec<Skipped>,
    /// (ours entry name, peer entry name, peer impl, why it is reported but not guarded).
    pairs: Vec<(String, String, String, Option<String>)>,
    /// Notes for the report (settings, sanity lines).
    pub notes: Vec<String>,
    /// Per-round ratios of the rounds absorbed so far, by (stage, peer).
    round_ratios: BTreeMap<(String, String), Vec<(f64, bool)>>,
}

/// Extra fields that add up over rounds (the others keep the first round's value).
const SUMMED_EXTRAS: [&str; 2] = ["missed_cycles", "grasp_slips"];

impl Results {
    pub fn add(&mut self, name: &str, impl_: &str, series: Series, extra: Map<String, Value>) {
        debug_assert!(FAMILIES.iter().any(|f| name.starts_with(f)), "{name}");
        debug_assert!(impl_ == "ours" || PEERS.contains(&impl_), "{impl_}");
        let (hist, intervals) = series.finish();
        self.entries.push(Entry { name: name.to_string(), impl_: impl_.to_string(), hist, intervals, extra });
    }

    pub fn skip(&mut self, name: &str, impl_: &str, reason: impl Into<String>) {
        self.skipped.push(Skipped { name: name.to_string(), impl_: impl_.to_string(), skipped: reason.into() });
    }

    /// Ours (entry `name`, impl `ours`) is compared with `peer_impl` at `peer_name` (usually the
    /// same name).
    pub fn pair(&mut self, name: &str, peer_name: &str, peer_impl: &str) {
        self.pairs.push((name.to_string(), peer_name.to_string(), peer_impl.to_string(), None));
    }

    /// A ratio that is reported but never guarded, and why (a measurement too noisy on this kind
    /// of machine for the guard's factor to mean a regression).
    pub fn pair_unguarded(&mut self, name: &str, peer_name: &str, peer_impl: &str, why: &str) {
        self.pairs.push((name.to_string(), peer_name.to_string(), peer_impl.to_string(), Some(why.to_string())));
    }

    pub fn find(&self, name: &str, impl_: &str) -> Option<&Entry> {
        self.entries.iter().find(|e| e.name == name && e.impl_ == impl_)
    }

    /// Adds one round: its samples into the same (stage, impl) histograms, its ratios to the
    /// per-round lists.
    pub fn absorb(&mut self, round: Results) {
        for r in round.ratios() {
            self.round_ratios.entry((r.stage.clone(), r.peer.clone())).or_default().push((r.ratio_p50, r.guarded));
        }
        for e in round.entries {
            match self.entries.iter_mut().find(|x| x.name == e.name && x.impl_ == e.impl_) {
                Some(x) => {
                    let _ = x.hist.add(&e.hist);
                    x.intervals.extend(e.intervals);
                    for k in SUMMED_EXTRAS {
                        if let (Some(a), Some(b)) = (x.extra.get(k).and_then(Value::as_u64), e.extra.get(k).and_then(Value::as_u64)) {
                            x.extra.insert(k.into(), (a + b).into());
                        }
                    }
                }
                None => self.entries.push(e),
            }
        }
        for s in round.skipped {
            if !self.skipped.iter().any(|x| x.name == s.name && x.impl_ == s.impl_) {
                self.skipped.push(s);
            }
        }
        for p in round.pairs {
            if !self.pairs.contains(&p) {
                self.pairs.push(p);
            }
        }
        // A stage's settings once (later rounds repeat them, with their own load times).
        let key = |n: &str| n.chars().take(40).collect::<String>();
        for n in round.notes {
            if !self.notes.iter().any(|m| key(m) == key(&n)) {
                self.notes.push(n);
            }
        }
    }

    pub fn ratios(&self) -> Vec<Ratio> {
        let mut out = Vec::new();
        for (name, peer_name, peer, why) in &self.pairs {
            if let Some(rs) = self.round_ratios.get(&(name.clone(), peer.clone())) {
                let mut v: Vec<f64> = rs.iter().map(|r| r.0).collect();
                v.sort_by(f64::total_cmp);
                let median = if v.len() % 2 == 1 { v[v.len() / 2] } else { 0.5 * (v[v.len() / 2 - 1] + v[v.len() / 2]) };
                out.push(Ratio {
                    stage: name.clone(),
                    peer: peer.clone(),
                    ratio_p50: median,
                    guarded: why.is_none() && rs.iter().all(|r| r.1),
                    rounds: rs.iter().map(|r| r.0).collect(),
                    unguarded: why.clone(),
                });
                continue;
            }
            if let (Some(o), Some(p)) = (self.find(name, "ours"), self.find(peer_name, peer)) {
                let (op, pp) = (o.hist.value_at_quantile(0.5), p.hist.value_at_quantile(0.5).max(1));
                out.push(Ratio {
                    stage: name.clone(),
                    peer: peer.clone(),
                    ratio_p50: op as f64 / pp as f64,
                    guarded: why.is_none() && op >= GUARD_FLOOR_NS && pp >= GUARD_FLOOR_NS,
                    rounds: Vec::new(),
                    unguarded: why.clone(),
                });
            }
        }
        out
    }
}

/// The guard's verdict on one ratio.
#[derive(Debug, Clone, Serialize)]
pub struct Check {
    pub stage: String,
    pub peer: String,
    pub ratio_p50: f64,
    pub baseline_ratio_p50: f64,
    /// ratio ÷ baseline ratio (> 1: ours got slower against the peer).
    pub change: f64,
    pub flagged: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct GuardReport {
    pub baseline: String,
    pub factor: f64,
    pub checks: Vec<Check>,
    /// Ratios the baseline has no entry for (new stages): reported, not guarded.
    pub unguarded: Vec<String>,
}

impl GuardReport {
    pub fn flagged(&self) -> Vec<&Check> {
        self.checks.iter().filter(|c| c.flagged).collect()
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Baseline {
    pub machine: String,
    pub commit: String,
    pub date: String,
    pub command: String,
    pub ratios: Vec<Ratio>,
}

impl Baseline {
    pub fn load(path: &Path) -> anyhow::Result<Baseline> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading the baseline {}", path.display()))?;
        let b: Baseline = serde_json::from_str(&text).with_context(|| format!("{} is not a baseline (machine, commit, date, command, ratios[])", path.display()))?;
        for r in &b.ratios {
            anyhow::ensure!(r.ratio_p50.is_finite() && r.ratio_p50 > 0.0, "{}: ratio {} / {} is {}", path.display(), r.stage, r.peer, r.ratio_p50);
        }
        Ok(b)
    }
}

/// Compares the ratios (never absolute times) with the baseline's: a ratio that grew by more
/// than `factor` is flagged.
pub fn guard(current: &[Ratio], baseline: &Baseline, baseline_path: &str, factor: f64) -> GuardReport {
    let mut checks = Vec::new();
    let mut unguarded = Vec::new();
    for r in current {
        if !r.guarded {
            let why = r.unguarded.clone().unwrap_or_else(|| format!("a p50 below {GUARD_FLOOR_NS} ns"));
            unguarded.push(format!("{} / {} ({why})", r.stage, r.peer));
            continue;
        }
        match baseline.ratios.iter().find(|b| b.stage == r.stage && b.peer == r.peer) {
            // A baseline ratio that was itself not guarded (a side below the floor then) is no
            // yardstick: a current side just above the floor would be compared with clock noise.
            Some(b) if !b.guarded => {
                let why = b.unguarded.clone().unwrap_or_else(|| format!("a p50 below {GUARD_FLOOR_NS} ns in the baseline"));
                unguarded.push(format!("{} / {} ({why})", r.stage, r.peer));
            }
            Some(b) => {
                let change = r.ratio_p50 / b.ratio_p50;
                checks.push(Check {
                    stage: r.stage.clone(),
                    peer: r.peer.clone(),
                    ratio_p50: r.ratio_p50,
                    baseline_ratio_p50: b.ratio_p50,
                    change,
                    flagged: !(change <= factor),
                });
            }
            None => unguarded.push(format!("{} / {} (not in the baseline)", r.stage, r.peer)),
        }
    }
    GuardReport { baseline: baseline_path.to_string(), factor, checks, unguarded }
}

/// Where the run came from.
#[derive(Debug, Clone, Serialize)]
pub struct RunInfo {
    pub machine: String,
    pub commit: String,
    pub date: String,
    pub command: String,
    pub quick: bool,
}

impl RunInfo {
    pub fn here(command: String, quick: bool) -> RunInfo {
        let cpu = std::fs::read_to_string("/proc/cpuinfo")
            .ok()
            .and_then(|t| t.lines().find(|l| l.starts_with("model name")).map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string()))
            .unwrap_or_else(|| "unknown CPU".into());
        let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
        let kernel = std::fs::read_to_string("/proc/sys/kernel/osrelease").map(|s| s.trim().to_string()).unwrap_or_default();
        let git = |args: &[&str]| {
            std::process::Command::new("git").args(args).output().ok().filter(|o| o.status.success()).map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        };
        let mut commit = git(&["rev-parse", "--short=12", "HEAD"]).unwrap_or_else(|| "unknown".into());
        if git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty()) {
            commit.push_str("-dirty");
        }
        let date = std::process::Command::new("date")
            .args(["-u", "+%Y-%m-%dT%H:%M:%SZ"])
            .output()
            .ok()
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
            .unwrap_or_default();
        RunInfo { machine: format!("{cpu}, {cores} cores, Linux {kernel}"), commit, date, command, quick }
    }
}

/// Quantiles the percentile-distribution plots are drawn from: 0, then 1 − 10^(−k/10) up to
/// 99.999 %, then the maximum (quantile 1).
fn distribution(h: &Histogram<u64>) -> Vec<(f64, u64)> {
    let mut out = vec![(0.0, h.min())];
    for k in 1..=50 {
        let q = 1.0 - 10f64.powf(-(k as f64) / 10.0);
        out.push((q, h.value_at_quantile(q)));
    }
    out.push((1.0, h.max()));
    out
}

fn file_stem(name: &str, impl_: &str) -> String {
    format!("{}.{}", name.replace('/', "_"), impl_)
}

/// Writes `results.json`, `hist/*.hdr`, `<family>.hlog` and `report.md` under `dir`; returns the
/// JSON written.
pub fn write(dir: &Path, info: &RunInfo, res: &Results, guard: Option<&GuardReport>) -> anyhow::Result<Value> {
    std::fs::create_dir_all(dir.join("hist"))?;
    let mut stages = Vec::new();
    for e in &res.entries {
        let h = &e.hist;
        let stem = file_stem(&e.name, &e.impl_);
        let mut buf = Vec::new();
        V2Serializer::new().serialize(h, &mut buf).map_err(|err| anyhow::anyhow!("serializing {stem}: {err:?}"))?;
        let hdr = PathBuf::from("hist").join(format!("{stem}.hdr"));
        std::fs::write(dir.join(&hdr), &buf)?;
        let mut m = Map::new();
        m.insert("name".into(), e.name.clone().into());
        m.insert("impl".into(), e.impl_.clone().into());
        m.insert("count".into(), h.len().into());
        m.insert("p50_ns".into(), h.value_at_quantile(0.5).into());
        m.insert("p90_ns".into(), h.value_at_quantile(0.9).into());
        m.insert("p99_ns".into(), h.value_at_quantile(0.99).into());
        m.insert("p999_ns".into(), h.value_at_quantile(0.999).into());
        m.insert("max_ns".into(), h.max().into());
        for (k, v) in &e.extra {
            m.insert(k.clone(), v.clone());
        }
        m.insert("hdr".into(), hdr.display().to_string().into());
        m.insert("distribution".into(), distribution(h).into_iter().map(|(q, v)| serde_json::json!([q, v])).collect::<Vec<_>>().into());
        stages.push(Value::Object(m));
    }
    for s in &res.skipped {
        stages.push(serde_json::to_value(s)?);
    }
    // One interval log per family; each implementation's intervals carry its tag.
    for fam in FAMILIES {
        let entries: Vec<&Entry> = res.entries.iter().filter(|e| e.name.split('/').next() == Some(fam)).collect();
        if entries.is_empty() {
            continue;
        }
        let mut buf = Vec::new();
        let mut ser = V2Serializer::new();
        {
            let base = entries.iter().flat_map(|e| e.intervals.iter().map(|i| i.0)).fold(f64::INFINITY, f64::min);
            let base = if base.is_finite() { base } else { 0.0 };
            let mut b = IntervalLogWriterBuilder::new();
            b.add_comment(&format!("robohitch bench, family {fam}; tags are <stage>.<impl> with / as _; values in ns"));
            b.with_start_time(UNIX_EPOCH + Duration::from_secs_f64(base));
            b.with_base_time(UNIX_EPOCH + Duration::from_secs_f64(base));
            let mut w = b.begin_log_with(&mut buf, &mut ser)?;
            for e in entries {
                let tag = file_stem(&e.name, &e.impl_).replace([' ', ','], "_");
                for (start, dur, h) in &e.intervals {
                    w.write_histogram(h, Duration::from_secs_f64((start - base).max(0.0)), Duration::from_secs_f64(dur.max(0.0)), Tag::new(&tag))
                        .map_err(|err| anyhow::anyhow!("{fam}.hlog: {err}"))?;
                }
            }
        }
        std::fs::write(dir.join(format!("{fam}.hlog")), buf)?;
    }
    let ratios = res.ratios();
    let mut top = Map::new();
    top.insert("machine".into(), info.machine.clone().into());
    top.insert("commit".into(), info.commit.clone().into());
    top.insert("date".into(), info.date.clone().into());
    top.insert("command".into(), info.command.clone().into());
    top.insert("quick".into(), info.quick.into());
    top.insert("stages".into(), stages.into());
    top.insert("ratios".into(), serde_json::to_value(&ratios)?);
    top.insert("notes".into(), res.notes.clone().into());
    if let Some(g) = guard {
        top.insert("guard".into(), serde_json::to_value(g)?);
    }
    let v = Value::Object(top);
    std::fs::write(dir.join("results.json"), serde_json::to_string_pretty(&v)?)?;
    std::fs::write(dir.join("report.md"), report(info, res, &ratios, guard))?;
    Ok(v)
}

fn fmt(ns: u64) -> String {
    hitch_telemetry::fmt_ns(ns)
}

/// The run as markdown: one table per family, the ratios and the guard's verdict.
pub fn report(info: &RunInfo, res: &Results, ratios: &[Ratio], guard: Option<&GuardReport>) -> String {
    let mut s = String::new();
    s.push_str(&format!("# robohitch latency benchmark{}\n\n", if info.quick { " (--quick)" } else { "" }));
    s.push_str(&format!("- command: `{}`\n- machine: {}\n- commit: {}\n- date: {}\n\n", info.command, info.machine, info.commit, info.date));
    s.push_str("Latency distributions: p50/p90/p99/p99.9/max, never a mean, over all rounds. ratio_p50 = ours ÷ the peer at p50 (< 1: ours is faster), the median of the rounds' ratios (each round measures every stage once, ours and its peers back to back). ");
    s.push_str("Plots: `<stage>.png` beside this file; histograms: `hist/*.hdr` (V2), interval logs: `<family>.hlog`.\n\n");
    for fam in FAMILIES {
        let es: Vec<&Entry> = res.entries.iter().filter(|e| e.name.split('/').next() == Some(fam)).collect();
        let sk: Vec<&Skipped> = res.skipped.iter().filter(|e| e.name.split('/').next() == Some(fam)).collect();
        if es.is_empty() && sk.is_empty() {
            continue;
        }
        s.push_str(&format!("## {fam}\n\n| stage | impl | count | p50 | p90 | p99 | p99.9 | max | extra |\n|---|---|---:|---:|---:|---:|---:|---:|---|\n"));
        for e in es {
            let h = &e.hist;
            let extra: Vec<String> = e.extra.iter().map(|(k, v)| format!("{k} {}", v.as_f64().map_or(v.to_string(), |f| if f.fract() == 0.0 { format!("{f:.0}") } else { format!("{f:.3}") }))).collect();
            s.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
                e.name,
                e.impl_,
                h.len(),
                fmt(h.value_at_quantile(0.5)),
                fmt(h.value_at_quantile(0.9)),
                fmt(h.value_at_quantile(0.99)),
                fmt(h.value_at_quantile(0.999)),
                fmt(h.max()),
                extra.join(", ")
            ));
        }
        for k in sk {
            s.push_str(&format!("| {} | {} | – | skipped: {} | | | | | |\n", k.name, k.impl_, k.skipped));
        }
        s.push('\n');
    }
    s.push_str("## Ratios (ours ÷ peer, p50)\n\n| stage | peer | ratio_p50 |");
    let by: BTreeMap<(String, String), &Check> = guard.map(|g| g.checks.iter().map(|c| ((c.stage.clone(), c.peer.clone()), c)).collect()).unwrap_or_default();
    if guard.is_some() {
        s.push_str(" baseline | change | guard |\n|---|---|---:|---:|---:|---|\n");
    } else {
        s.push_str("\n|---|---|---:|\n");
    }
    for r in ratios {
        let rounds = if r.rounds.len() > 1 { format!(" (rounds {})", r.rounds.iter().map(|x| format!("{x:.3}")).collect::<Vec<_>>().join(", ")) } else { String::new() };
        s.push_str(&format!("| {} | {} | {:.3}{rounds} |", r.stage, r.peer, r.ratio_p50));
        if guard.is_some() {
            match by.get(&(r.stage.clone(), r.peer.clone())) {
                Some(c) => s.push_str(&format!(" {:.3} | {:.2}× | {} |", c.baseline_ratio_p50, c.change, if c.flagged { "**REGRESSION**" } else { "ok" })),
                None if !r.guarded => s.push_str(&format!(" – | – | not guarded ({}) |", r.unguarded.as_deref().unwrap_or("p50 < 1 µs"))),
                None => s.push_str(" – | – | not in baseline |"),
            }
        }
        s.push('\n');
    }
    s.push('\n');
    if let Some(g) = guard {
        let f = g.flagged();
        if f.is_empty() {
            s.push_str(&format!("Regression guard: {} ratios within {:.1}× of the baseline {} — ok.\n\n", g.checks.len(), g.factor, g.baseline));
        } else {
            s.push_str(&format!("Regression guard: **{} of {} ratios worse than {:.1}× the baseline {}**:\n\n", f.len(), g.checks.len(), g.factor, g.baseline));
            for c in f {
                s.push_str(&format!("- {} vs {}: {:.3} (baseline {:.3}, {:.2}×)\n", c.stage, c.peer, c.ratio_p50, c.baseline_ratio_p50, c.change));
            }
            s.push('\n');
        }
    }
    if !res.notes.is_empty() {
        s.push_str("## Notes\n\n");
        for n in &res.notes {
            s.push_str(&format!("- {n}\n"));
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn series(v: u64, n: usize) -> Series {
        let mut s = Series::new();
        for _ in 0..n {
            s.record(v);
        }
        s
    }

    fn baseline(ratios: Vec<Ratio>) -> Baseline {
        Baseline { machine: "m".into(), commit: "c".into(), date: "d".into(), command: "x".into(), ratios }
    }

    #[test]
    fn ratio_is_ours_over_peer_at_p50() {
        let mut r = Results::default();
        r.add("perception/dbscan/5k", "ours", series(1_000, 10), Map::new());
        r.add("perception/dbscan/5k", "sklearn", series(20_000, 10), Map::new());
        r.pair("perception/dbscan/5k", "perception/dbscan/5k", "sklearn");
        r.pair("perception/dbscan/5k", "perception/dbscan/5k", "open3d"); // absent: no ratio
        let rs = r.ratios();
        assert_eq!(rs.len(), 1);
        assert!((rs[0].ratio_p50 - 0.05).abs() < 1e-3, "{rs:?}");
    }

    #[test]
    fn rounds_merge_samples_and_take_the_median_ratio() {
        let mut all = Results::default();
        for (ours, peer) in [(1_000, 10_000), (9_000, 10_000), (2_000, 10_000)] {
            let mut r = Results::default();
            r.add("inference/policy", "ours", series(ours, 10), Map::new());
            r.add("inference/policy", "onnxruntime-python", series(peer, 10), Map::new());
            r.pair("inference/policy", "inference/policy", "onnxruntime-python");
            all.absorb(r);
        }
        assert_eq!(all.entries.len(), 2);
        assert_eq!(all.entries[0].hist.len(), 30);
        let rs = all.ratios();
        assert_eq!(rs.len(), 1);
        // Rounds 0.1, 0.9, 0.2: the median, not the pooled p50 (0.2) by chance nor the mean.
        assert!((rs[0].ratio_p50 - 0.2).abs() < 1e-3, "{rs:?}");
        assert_eq!(rs[0].rounds.len(), 3);
    }

    #[test]
    fn guard_trips_on_a_ratio_worse_than_the_factor_only() {
        let b = baseline(vec![
            Ratio { stage: "a".into(), peer: "p".into(), ratio_p50: 0.1, guarded: true, rounds: vec![], unguarded: None },
            Ratio { stage: "b".into(), peer: "p".into(), ratio_p50: 0.5, guarded: true, rounds: vec![], unguarded: None },
        ]);
        let cur = vec![
            Ratio { stage: "a".into(), peer: "p".into(), ratio_p50: 0.2, guarded: true, rounds: vec![], unguarded: None },  // 2× worse
            Ratio { stage: "b".into(), peer: "p".into(), ratio_p50: 0.6, guarded: true, rounds: vec![], unguarded: None },  // 1.2×: within
            Ratio { stage: "c".into(), peer: "p".into(), ratio_p50: 9.0, guarded: true, rounds: vec![], unguarded: None },  // new: unguarded
        ];
        let g = guard(&cur, &b, "base.json", GUARD_FACTOR);
        let f = g.flagged();
        assert_eq!(f.len(), 1);
        assert_eq!(f[0].stage, "a");
        assert!((f[0].change - 2.0).abs() < 1e-9);
        assert_eq!(g.unguarded, vec!["c / p (not in the baseline)".to_string()]);
        // A ratio at the timer floor is reported, not guarded.
        let g = guard(&[Ratio { stage: "a".into(), peer: "p".into(), ratio_p50: 50.0, guarded: false, rounds: vec![], unguarded: None }], &b, "base.json", GUARD_FACTOR);
        assert!(g.flagged().is_empty() && g.checks.is_empty() && g.unguarded.len() == 1);
        // A ratio whose baseline sat at the floor is reported, not guarded, even when the current
        // run's sides are above it.
        let floor = baseline(vec![Ratio { stage: "a".into(), peer: "p".into(), ratio_p50: 0.001, guarded: false, rounds: vec![], unguarded: None }]);
        let g = guard(&[Ratio { stage: "a".into(), peer: "p".into(), ratio_p50: 0.003, guarded: true, rounds: vec![], unguarded: None }], &floor, "base.json", GUARD_FACTOR);
        assert!(g.flagged().is_empty() && g.checks.is_empty(), "{:?}", g.checks);
        assert_eq!(g.unguarded, vec![format!("a / p (a p50 below {GUARD_FLOOR_NS} ns in the baseline)")]);
        // A NaN ratio (a broken measurement) is flagged, never passed.
        let g = guard(&[Ratio { stage: "b".into(), peer: "p".into(), ratio_p50: f64::NAN, guarded: true, rounds: vec![], unguarded: None }], &b, "base.json", GUARD_FACTOR);
        assert_eq!(g.flagged().len(), 1);
    }

    #[test]
    fn output_files_hold_every_entry_and_skip() {
        let dir = tempfile::tempdir().unwrap();
        let mut r = Results::default();
        r.add("bus/1KB", "ours", series(5_000, 100), Map::new());
        r.add("bus/1KB", "uds-serde", series(10_000, 100), Map::new());
        r.pair("bus/1KB", "bus/1KB", "uds-serde");
        r.skip("perception/dbscan/5k", "open3d", "not installed");
        let info = RunInfo { machine: "m".into(), commit: "c".into(), date: "d".into(), command: "hitch bench".into(), quick: true };
        let v = write(dir.path(), &info, &r, None).unwrap();
        let st = v["stages"].as_array().unwrap();
        assert_eq!(st.len(), 3);
        // 3 significant figures: the bucket of 5 µs ends at 5.003 µs.
        assert!((5_000..=5_005).contains(&st[0]["p50_ns"].as_u64().unwrap()), "{}", st[0]);
        assert_eq!(st[2]["skipped"], "not installed");
        assert!((v["ratios"][0]["ratio_p50"].as_f64().unwrap() - 0.5).abs() < 1e-3);
        assert!(dir.path().join("hist/bus_1KB.ours.hdr").is_file());
        let hlog = std::fs::read(dir.path().join("bus.hlog")).unwrap();
        let tags: Vec<String> = hdrhistogram::serialization::interval_log::IntervalLogIterator::new(&hlog)
            .filter_map(|e| match e {
                Ok(hdrhistogram::serialization::interval_log::LogEntry::Interval(i)) => i.tag().map(|t| t.as_str().to_string()),
                _ => None,
            })
            .collect();
        assert!(tags.contains(&"bus_1KB.ours".to_string()) && tags.contains(&"bus_1KB.uds-serde".to_string()), "{tags:?}");
        let md = std::fs::read_to_string(dir.path().join("report.md")).unwrap();
        assert!(md.contains("| bus/1KB | uds-serde |") && md.contains("skipped: not installed"), "{md}");
    }
}

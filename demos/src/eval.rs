//! Closed-loop evaluation (`hitch eval`): trials in the lock-step cell (the demonstrations' cell:
//! the servo's RTDE client and motion execution against the simulated controller), the actions
//! chosen by the learned policy (or the expert, for the table's reference row); the checker says
//! whether the half hitch formed and the pull test whether it holds. Trial i starts from seed
//! S + i (odd seeds uncrossed, even crossed, as the demonstrations).

use crate::episode::{EpisodeSummary, Manifest};
use serde::Serialize;

/// Wilson score interval for k successes in n trials at 95 %.
pub fn wilson95(k: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let z = 1.959_963_984_540_054_f64;
    let (n, p) = (n as f64, k as f64 / n as f64);
    let d = 1.0 + z * z / n;
    let c = (p + z * z / (2.0 * n)) / d;
    let h = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / d;
    ((c - h).max(0.0), (c + h).min(1.0))
}

#[derive(Debug, Clone, Serialize)]
pub struct Trial {
    pub seed: u64,
    pub stratum: &'static str,
    pub policy: &'static str,
    pub formed: bool,
    pub holds: Option<bool>,
    pub success: bool,
    pub actions: u32,
    /// Why the trial ended before its source finished (null: the source said done).
    pub stop: Option<String>,
    pub dir: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub trials: usize,
    pub success: usize,
    pub success_rate: f64,
    pub wilson95: (f64, f64),
    pub formed: usize,
    pub median_actions: f64,
    /// Median actions of the successful trials.
    pub median_actions_success: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub format: &'static str,
    pub policy: &'static str,
    pub model: Option<String>,
    pub config: String,
    pub seed: u64,
    pub trials: Vec<Trial>,
    pub summary: Summary,
    pub by_stratum: Vec<(String, Summary)>,
    pub errors: Vec<(u32, String)>,
    /// Wall time of the whole evaluation, s.
    pub wall_s: f64,
}

fn median(mut v: Vec<u32>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_unstable();
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2] as f64
    } else {
        (v[n / 2 - 1] + v[n / 2]) as f64 / 2.0
    }
}

/// Success = formed and (when the pull test ran) holds.
pub fn success(e: &EpisodeSummary) -> bool {
    e.formed && e.holds.unwrap_or(true)
}

fn summarize(eps: &[&EpisodeSummary]) -> Summary {
    let n = eps.len();
    let k = eps.iter().filter(|e| success(e)).count();
    Summary {
        trials: n,
        success: k,
        success_rate: if n > 0 { k as f64 / n as f64 } else { f64::NAN },
        wilson95: wilson95(k, n),
        formed: eps.iter().filter(|e| e.formed).count(),
        median_actions: median(eps.iter().map(|e| e.actions).collect()),
        median_actions_success: median(eps.iter().filter(|e| success(e)).map(|e| e.actions).collect()),
    }
}

pub fn report(m: &Manifest, policy: &'static str, model: Option<String>, config: String, wall_s: f64) -> Report {
    let all: Vec<&EpisodeSummary> = m.episodes.iter().collect();
    let trials = m
        .episodes
        .iter()
        .map(|e| Trial { seed: e.seed, stratum: e.stratum, policy: e.policy, formed: e.formed, holds: e.holds, success: success(e), actions: e.actions, stop: e.stop.clone(), dir: e.dir.clone() })
        .collect();
    let by_stratum = ["uncrossed", "crossed"]
        .iter()
        .filter_map(|s| {
            let eps: Vec<&EpisodeSummary> = m.episodes.iter().filter(|e| e.stratum == *s).collect();
            (!eps.is_empty()).then(|| (s.to_string(), summarize(&eps)))
        })
        .collect();
    Report { format: "robohitch-eval", policy, model, config, seed: m.seed, trials, summary: summarize(&all), by_stratum, errors: m.errors.clone(), wall_s }
}

pub fn markdown(r: &Report) -> String {
    let mut s = String::new();
    s.push_str(&format!("# Evaluation: {} policy\n\n", r.policy));
    if let Some(m) = &r.model {
        s.push_str(&format!("Model: `{m}`  \n"));
    }
    let n = (r.trials.len() + r.errors.len()).max(1) as u64;
    s.push_str(&format!("Config: `{}`; seeds {}–{}; wall time {:.0} s", r.config, r.seed, r.seed + n - 1, r.wall_s));
    if !r.errors.is_empty() {
        s.push_str(&format!(" ({} of {n} trials did not run to a verdict and are not counted: below)", r.errors.len()));
    }
    s.push_str("\n\n");
    s.push_str("| stratum | trials | formed and holds | Wilson 95 % | formed | median actions |\n| --- | --- | --- | --- | --- | --- |\n");
    let row = |name: &str, x: &Summary| {
        format!(
            "| {name} | {} | {} ({:.0} %) | {:.0}–{:.0} % | {} | {} |\n",
            x.trials,
            x.success,
            100.0 * x.success_rate,
            100.0 * x.wilson95.0,
            100.0 * x.wilson95.1,
            x.formed,
            x.median_actions
        )
    };
    for (name, x) in &r.by_stratum {
        s.push_str(&row(name, x));
    }
    s.push_str(&row("all", &r.summary));
    s.push_str("\n| seed | stratum | formed | holds | actions | stop |\n| --- | --- | --- | --- | --- | --- |\n");
    for t in &r.trials {
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} |\n",
            t.seed,
            t.stratum,
            t.formed,
            t.holds.map_or("–".to_string(), |h| h.to_string()),
            t.actions,
            t.stop.as_deref().unwrap_or("done")
        ));
    }
    for (i, e) in &r.errors {
        s.push_str(&format!("\nTrial {i}: error: {e}\n"));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_intervals_match_the_textbook_values() {
        // 42/50 (the paper's real-world figure): 0.715–0.917.
        let (lo, hi) = wilson95(42, 50);
        assert!((lo - 0.7150).abs() < 1e-3 && (hi - 0.9166).abs() < 1e-3, "{lo} {hi}");
        let (lo, hi) = wilson95(50, 50);
        assert!((lo - 0.9287).abs() < 1e-3 && hi == 1.0, "{lo} {hi}");
        let (lo, hi) = wilson95(0, 20);
        assert!(lo == 0.0 && (hi - 0.1611).abs() < 1e-3, "{lo} {hi}");
        assert_eq!(wilson95(0, 0), (0.0, 1.0));
    }
}

//! The dataset's summary: expert success by stratum, action counts, pick-label flags, where
//! the time went.

use crate::episode::Manifest;

fn median(v: &mut [u32]) -> f64 {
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

pub fn summary(m: &Manifest) -> String {
    let mut out = String::new();
    let strata = ["uncrossed", "crossed", "all"];
    for s in strata {
        let eps: Vec<_> = m.episodes.iter().filter(|e| s == "all" || e.stratum == s).collect();
        if eps.is_empty() {
            continue;
        }
        let n = eps.len();
        let formed = eps.iter().filter(|e| e.formed).count();
        let holds = eps.iter().filter(|e| e.holds == Some(true)).count();
        let success = eps.iter().filter(|e| e.formed && e.holds.unwrap_or(true)).count();
        let mut acts: Vec<u32> = eps.iter().map(|e| e.actions).collect();
        let monitor = eps.iter().filter(|e| e.min_segment_distance_m < 0.008).count();
        out.push_str(&format!(
            "{s:9}: {n:3} episodes, formed {formed} ({:.0} %), holds {holds}, success (formed{}) {success} ({:.0} %), median actions {:.1}, monitor < 8 mm in {monitor}\n",
            100.0 * formed as f64 / n as f64,
            if eps.iter().any(|e| e.holds.is_some()) { " and holds" } else { "" },
            100.0 * success as f64 / n as f64,
            median(&mut acts),
        ));
    }
    let picks: u32 = m.episodes.iter().map(|e| e.actions).sum();
    let flagged: u32 = m.episodes.iter().map(|e| e.flagged_picks).sum();
    let unquantized: u32 = m.episodes.iter().map(|e| e.unquantized_actions).sum();
    out.push_str(&format!("pick labels: {picks} actions, {flagged} flagged (nearest keypoint > 2 cm from the expert's pick); {unquantized} not in the policy's action space (ran unquantized)\n"));
    let t = |f: &dyn Fn(&crate::episode::Timing) -> f64| m.episodes.iter().map(|e| f(&e.timing)).sum::<f64>();
    let total = t(&|x| x.total_s);
    if total > 0.0 {
        out.push_str(&format!(
            "time (summed over episodes, s): total {:.0}: physics {:.0} ({:.0} %), rendering {:.1} ({:.1} %), perception {:.2}, pull test {:.0}, writing {:.0}, controller + RTDE + servo {:.0}\n",
            total,
            t(&|x| x.physics_s),
            100.0 * t(&|x| x.physics_s) / total,
            t(&|x| x.render_s),
            100.0 * t(&|x| x.render_s) / total,
            t(&|x| x.perception_s),
            t(&|x| x.pull_test_s),
            t(&|x| x.writing_s),
            t(&|x| x.other_s),
        ));
    }
    for (i, e) in &m.errors {
        out.push_str(&format!("episode {i}: error: {e}\n"));
    }
    out
}

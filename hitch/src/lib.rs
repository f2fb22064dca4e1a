//! The `hitch` command: the entry point to the process set and its tools.

pub mod faults;
pub mod launcher;
pub mod policy_cli;
pub mod units;

use anyhow::{bail, Context as _};
use hitch_bus::{shutdown_requested, Bus};
use rt_config::Config;
use shared_types::{services, HealthState, HeartbeatV3, ProcessId, RgbdFrameV2};
use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};

/// `hitch latency DIR`: merged per-stage latency of a run.
pub fn latency_report(run_dir: &Path) -> anyhow::Result<String> {
    let merged = hitch_telemetry::merge_dir(run_dir)?;
    if merged.is_empty() {
        bail!("no histograms under {}", run_dir.display());
    }
    Ok(hitch_telemetry::format_report(&merged))
}

/// `hitch status`: listens to the heartbeats of the process set named by `config`.
pub fn status(config: &Config) -> anyhow::Result<(String, bool)> {
    let bus = Bus::open(&config.bus, &format!("hitch-status-{}", std::process::id()), ProcessId::Tool)?;
    let sub = bus.subscriber::<HeartbeatV3>(services::HEARTBEAT)?;
    let listen = Duration::from_millis((config.run.heartbeat_period_ms * 3).max(500));
    let start = Instant::now();
    let mut seen: BTreeMap<ProcessId, (HealthState, String, u32, u64, u64, u64, u64)> = BTreeMap::new();
    while start.elapsed() < listen && !shutdown_requested() {
        sub.wait(Duration::from_millis(50))?;
        while let Some(hb) = sub.receive()? {
            seen.insert(
                hb.header.source_id(),
                (
                    HealthState::from_u32(hb.state),
                    hb.detail.as_str().to_string(),
                    hb.pid,
                    hb.inputs_received,
                    hb.outputs_published,
                    hb.errors,
                    hb.deadline_misses,
                ),
            );
        }
    }
    let mut out = String::new();
    if seen.is_empty() {
        out.push_str(&format!(
            "no heartbeat within {listen:?}: no process set is running on bus prefix {:?} (root {})\n",
            config.bus.prefix,
            config.bus.root_path.display()
        ));
    }
    for (id, (state, detail, pid, inp, outp, err, misses)) in &seen {
        out.push_str(&format!(
            "{:<11} pid {:<7} {:<16} in {:<7} out {:<7} errors {:<5} over budget {:<5} {}\n",
            id.name(),
            pid,
            state.name(),
            inp,
            outp,
            err,
            misses,
            detail
        ));
    }
    let latest = config.run.dir.join("latest").join("status.json");
    if let Ok(text) = std::fs::read_to_string(&latest) {
        if let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) {
            if let Some(ps) = v["processes"].as_array() {
                out.push_str(&format!("launcher ({}):\n", latest.display()));
                for p in ps {
                    out.push_str(&format!(
                        "  {:<11} {:<18} restarts {} last exit {}\n",
                        p["name"].as_str().unwrap_or("?"),
                        p["state"].as_str().unwrap_or("?"),
                        p["restarts"],
                        p["last_exit"].as_str().unwrap_or("-")
                    ));
                }
            }
        }
    }
    Ok((out, !seen.is_empty()))
}

/// `hitch record` from the bus: writes `frames` frames of `robohitch/camera/rgbd` to `out`.
pub fn record_from_bus(config: &Config, out: &Path, frames: usize, timeout: Duration) -> anyhow::Result<usize> {
    let bus = Bus::open(&config.bus, &format!("hitch-record-{}", std::process::id()), ProcessId::Tool)?;
    let sub = bus.subscriber::<RgbdFrameV2>(services::CAMERA_RGBD)?;
    let mut writer = hitch_capture::recording::Writer::create(out, "camera", 0)?;
    let start = Instant::now();
    let mut n = 0;
    let mut first_t = None;
    let mut last_t = 0;
    while n < frames && start.elapsed() < timeout && !shutdown_requested() {
        sub.wait(Duration::from_millis(100))?;
        while let Some(f) = sub.receive()? {
            if n == frames {
                break;
            }
            writer.add(f.header.seq, &f.meta(), &f.rgb, &f.depth)?;
            first_t.get_or_insert(f.header.t_capture_ns);
            last_t = f.header.t_capture_ns;
            n += 1;
        }
    }
    if n == 0 {
        bail!("no frame on {} within {timeout:?}", services::CAMERA_RGBD);
    }
    let manifest = writer.finish().context("finishing the recording")?;
    // Rewrite the nominal period from what was seen.
    if n > 1 {
        let period = (last_t - first_t.unwrap_or(last_t)) / (n as u64 - 1);
        let mut m = manifest;
        m.frame_period_ns = period;
        std::fs::write(out.join("recording.json"), serde_json::to_string_pretty(&m)?)?;
    }
    Ok(n)
}

/// Options of `hitch cluster`.
#[derive(Debug, Clone)]
pub struct ClusterOptions {
    pub cloud: std::path::PathBuf,
    pub labels_out: std::path::PathBuf,
    pub keypoints_out: Option<std::path::PathBuf>,
    pub axes_out: Option<std::path::PathBuf>,
    pub keypoint_clusters_out: Option<std::path::PathBuf>,
    /// uint8 core flags (1 = core point).
    pub core_out: Option<std::path::PathBuf>,
    pub params: hitch_perception::keypoints::ClusterParams,
}

/// `hitch cluster`: DBSCAN (and, when asked, K-means keypoints with SVD axes) on an N×3
/// float32 `.npy` cloud. Returns a one-line JSON summary.
pub fn cluster(o: &ClusterOptions) -> anyhow::Result<String> {
    use hitch_perception::dbscan::Dbscan;
    use hitch_perception::keypoints::{Keypoints, RopeClusterer};
    let arr = hitch_npy::read::<f32>(&o.cloud)?;
    arr.expect_shape(&o.cloud, &[None, Some(3)])?;
    let pts: Vec<[f32; 3]> = arr.data.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    let n = pts.len();
    let mut summary = serde_json::json!({ "points": n });
    let labels: Vec<i32> = if o.keypoints_out.is_some() {
        let mut c = RopeClusterer::new(n.max(1));
        let mut kps = Keypoints::default();
        let t0 = Instant::now();
        let r = c.run(&pts, &o.params, &mut kps);
        summary["total_ms"] = serde_json::json!(t0.elapsed().as_secs_f64() * 1e3);
        let labels = c.labels(n).to_vec();
        if let Some(p) = &o.core_out {
            let core: Vec<u8> = c.core(n).iter().map(|&b| b as u8).collect();
            hitch_npy::write::<u8>(p, &[n], &core)?;
        }
        let s = r?;
        summary["clusters"] = serde_json::json!(s.dbscan.clusters);
        summary["core"] = serde_json::json!(s.dbscan.core);
        summary["noise"] = serde_json::json!(s.dbscan.noise);
        summary["kept_clusters"] = serde_json::json!(s.kept_clusters);
        summary["kmeans_iterations"] = serde_json::json!(s.kmeans_iterations);
        summary["keypoints"] = serde_json::json!(kps.count);
        let k = kps.count;
        let flat = |v: &[[f64; 3]]| v.iter().flat_map(|p| p.iter().map(|&x| x as f32)).collect::<Vec<f32>>();
        if let Some(p) = &o.keypoints_out {
            hitch_npy::write::<f32>(p, &[k, 3], &flat(&kps.position[..k]))?;
        }
        if let Some(p) = &o.axes_out {
            hitch_npy::write::<f32>(p, &[k, 3], &flat(&kps.axis[..k]))?;
        }
        if let Some(p) = &o.keypoint_clusters_out {
            hitch_npy::write::<i32>(p, &[k], &kps.cluster[..k])?;
        }
        labels
    } else {
        let mut db = Dbscan::new(n.max(1));
        let (mut labels, mut core) = (vec![0i32; n], vec![false; n]);
        let t0 = Instant::now();
        let s = db.run(&pts, o.params.eps_m, o.params.min_samples, &mut labels, &mut core)?;
        summary["dbscan_ms"] = serde_json::json!(t0.elapsed().as_secs_f64() * 1e3);
        if let Some(p) = &o.core_out {
            let core: Vec<u8> = core.iter().map(|&b| b as u8).collect();
            hitch_npy::write::<u8>(p, &[n], &core)?;
        }
        summary["clusters"] = serde_json::json!(s.clusters);
        summary["core"] = serde_json::json!(s.core);
        summary["noise"] = serde_json::json!(s.noise);
        labels
    };
    hitch_npy::write::<i32>(&o.labels_out, &[n], &labels)?;
    Ok(summary.to_string())
}

/// Applies dotted `KEY=VALUE` settings (TOML values) to a parsed config table.
pub fn apply_sets(v: &mut toml::Table, sets: &[String]) -> anyhow::Result<()> {
    use anyhow::Context as _;
    for s in sets {
        let (key, value) = s.split_once('=').with_context(|| format!("--set {s}: expected KEY=VALUE"))?;
        let value: toml::Value = toml::from_str::<toml::Table>(&format!("v = {value}"))
            .with_context(|| format!("--set {s}: the value is not TOML (quote strings: '\"unseen\"')"))?
            .remove("v")
            .context("value")?;
        let mut parts: Vec<&str> = key.trim().split('.').collect();
        let last = parts.pop().filter(|k| !k.is_empty()).with_context(|| format!("--set {s}: empty key"))?;
        let mut t = &mut *v;
        for p in parts {
            t = t.entry(p).or_insert_with(|| toml::Value::Table(toml::Table::new())).as_table_mut().with_context(|| format!("--set {s}: {p} is not a table"))?;
        }
        t.insert(last.to_string(), value);
    }
    Ok(())
}

/// The config at `path` with dotted `KEY=VALUE` settings applied on top, validated as a whole:
/// a scenario without a file of its own.
pub fn config_with(path: &std::path::Path, sets: &[String]) -> anyhow::Result<rt_config::Config> {
    use anyhow::Context as _;
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    if sets.is_empty() {
        return Ok(rt_config::Config::parse(&text, path)?);
    }
    let mut v: toml::Table = toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    apply_sets(&mut v, sets)?;
    Ok(rt_config::Config::parse(&toml::to_string(&v)?, path)?)
}

#[cfg(test)]
mod config_with_tests {
    use super::config_with;
    use std::path::Path;

    #[test]
    fn settings_apply_on_top_of_the_file_and_the_whole_is_validated() {
        let sim = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/sim.toml");
        let base = config_with(&sim, &[]).unwrap();
        let c = config_with(&sim, &["sim.background=\"unseen\"".into(), "sim.rope_diameter_m=0.014".into(), "policy.place_height_m=0.007".into()]).unwrap();
        assert_eq!(c.sim.background, rt_config::Background::Unseen);
        assert_eq!((c.sim.rope_diameter_m, c.policy.place_height_m), (0.014, 0.007));
        assert_eq!(c.sim.rope_length_m, base.sim.rope_length_m, "the rest is the file's");
        let e = config_with(&sim, &["sim.rope_diameter_m=0.014".into()]).unwrap_err();
        assert!(format!("{e:#}").contains("policy.place_height_m"), "{e:#}");
        assert!(config_with(&sim, &["sim.nonsense=1".into()]).is_err(), "unknown keys are refused");
        assert!(config_with(&sim, &["no_equals_sign".into()]).is_err());
        assert!(config_with(&sim, &["sim.background=unseen".into()]).is_err(), "an unquoted string is not TOML");
    }
}

//! The `hitch` command: the entry point to the process set and its tools.

pub mod launcher;

use anyhow::{bail, Context as _};
use hitch_bus::{shutdown_requested, Bus};
use rt_config::Config;
use shared_types::{services, HealthState, HeartbeatV1, ProcessId, RgbdFrameV1};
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
    let sub = bus.subscriber::<HeartbeatV1>(services::HEARTBEAT)?;
    let listen = Duration::from_millis((config.run.heartbeat_period_ms * 3).max(500));
    let start = Instant::now();
    let mut seen: BTreeMap<ProcessId, (HealthState, String, u32, u64, u64, u64)> = BTreeMap::new();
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
    for (id, (state, detail, pid, inp, outp, err)) in &seen {
        out.push_str(&format!(
            "{:<11} pid {:<7} {:<16} in {:<7} out {:<7} errors {:<5} {}\n",
            id.name(),
            pid,
            state.name(),
            inp,
            outp,
            err,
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
    let sub = bus.subscriber::<RgbdFrameV1>(services::CAMERA_RGBD)?;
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

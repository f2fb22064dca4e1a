//! End to end in the full process set: `hitch up` (the simulated cell, capture, perception, the
//! model's inference process, servo) for a fixed time; from the run's merged histograms, capture →
//! keypoints published (perception's output age), capture → action published (inference's output
//! age, one per decision) and the servo's cycle.

use crate::harness::{Results, Series};
use crate::Opts;
use anyhow::Context as _;
use serde_json::Map;
use std::process::Command;

pub fn run(res: &mut Results, opts: &Opts, out: &std::path::Path) -> anyhow::Result<()> {
    if opts.quick {
        for n in ["e2e/capture_to_keypoints", "e2e/capture_to_action"] {
            res.skip(n, "ours", "--quick: the full process set runs in the full benchmark (make bench)");
        }
        return Ok(());
    }
    let hitch = std::env::current_exe()?.with_file_name("hitch");
    anyhow::ensure!(hitch.is_file(), "{} is missing (cargo build --release -p hitch)", hitch.display());
    let run_dir = out.join("e2e_run");
    let duration_s = 150.0;
    let t0 = std::time::Instant::now();
    let st = Command::new(&hitch)
        .args(["up", "--config"])
        .arg(&opts.config)
        .args(["--action-source", "model", "--quiet", "--duration-s", &duration_s.to_string(), "--run-dir"])
        .arg(&run_dir)
        .status()
        .context("running hitch up")?;
    let wall = t0.elapsed().as_secs_f64();
    let merged = hitch_telemetry::merge_dir(&run_dir).with_context(|| format!("histograms of {}", run_dir.display()))?;
    res.notes.push(format!(
        "e2e: `hitch up --config {} --action-source model --duration-s {duration_s}` ({}; {wall:.0} s wall), run directory {}",
        opts.config.display(),
        st,
        run_dir.display()
    ));
    for (name, process, stage) in [
        ("e2e/capture_to_keypoints", "perception", "output_age"),
        ("e2e/capture_to_action", "inference", "output_age"),
        ("e2e/perception_frame", "perception", "total"),
        ("e2e/inference_decision", "inference", "infer"),
        ("e2e/servo_cycle", "servo", "cycle"),
    ] {
        match merged.get(&(process.to_string(), stage.to_string())) {
            Some(h) if !h.is_empty() => {
                let mut m = Map::new();
                m.insert("source".into(), format!("{process}.{stage}").into());
                res.add(name, "ours", Series::from_histogram(h.clone(), wall), m);
            }
            _ => res.skip(name, "ours", format!("no {process}.{stage} samples in {}", run_dir.display())),
        }
    }
    Ok(())
}

//! Policy inference benchmark, one core: the inference process's code (ort, Rust, load-dynamic
//! against the pinned wheel's libonnxruntime.so) beside ONNX Runtime's Python binding with the
//! same session options and PyTorch eager, on the same model and the same recorded observation,
//! in the same run (bench/python/inference_peers.py). p50/p99/p99.9/max and ratio_p50 = ours ÷
//! the peer.
//!
//! `./target/release/bench-inference [--model models/robohitch.onnx] [--checkpoint models/robohitch.pt]
//!   [--observation tests/fixtures/demos/episode_0000/step_003.npz] [--reps 300]`

use anyhow::Context as _;
use clap::Parser;
use hdrhistogram::Histogram;
use hitch_policy::{ActionSpace, Inference, PolicyModel};
use hitch_telemetry::{fmt_ns, summarize};
use std::path::PathBuf;
use std::process::Command;

#[derive(Debug, Parser)]
struct Args {
    #[arg(long, default_value = "models/robohitch.onnx")]
    model: PathBuf,
    /// The model's PyTorch checkpoint, for the PyTorch eager peer.
    #[arg(long, default_value = "models/robohitch.pt")]
    checkpoint: PathBuf,
    #[arg(long, default_value = "tests/fixtures/demos/episode_0000/step_003.npz")]
    observation: PathBuf,
    #[arg(long, default_value = "configs/sim.toml")]
    config: PathBuf,
    #[arg(long, default_value_t = 300)]
    reps: usize,
}

fn hist() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("histogram bounds")
}

fn row(name: &str, h: &Histogram<u64>, ratio: Option<f64>) {
    let (n, p50, _, p99, p999, max) = summarize(h);
    let r = ratio.map_or(String::new(), |r| format!("  ratio_p50 (ours ÷ this) {r:.3}"));
    println!("{name:<22} {n:>6} {:>10} {:>10} {:>10} {:>10}{r}", fmt_ns(p50), fmt_ns(p99), fmt_ns(p999), fmt_ns(max));
}

fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    let cfg = rt_config::Config::load(&a.config)?;
    let space = ActionSpace::from_config(&cfg.policy);
    // One core for every implementation (the inference process's budget beside the servo).
    let _ = rt_config::rt::apply(&rt_config::RtConfig { priority: 0, cpus: vec![1], lock_memory: false });
    let t0 = std::time::Instant::now();
    let mut m = PolicyModel::load(&a.model, &cfg.inference.onnxruntime_library, &space)?;
    let load = t0.elapsed();
    let obs = hitch::policy_cli::StepObservation::read(&a.observation, &cfg)?;
    let mut out = Inference::new(&space);
    for _ in 0..10 {
        m.infer(&obs.rgb, &obs.keypoints, &obs.uv, &mut out)?;
    }
    let mut ours = hist();
    for _ in 0..a.reps {
        let t = std::time::Instant::now();
        m.infer(&obs.rgb, &obs.keypoints, &obs.uv, &mut out)?;
        ours.saturating_record(t.elapsed().as_nanos() as u64);
    }
    println!("bench-inference: {} ({} variant), observation {}, {} runs each, one core; ort-Rust library + session load {:.0} ms", a.model.display(), m.variant, a.observation.display(), a.reps, load.as_secs_f64() * 1e3);
    println!("{:<22} {:>6} {:>10} {:>10} {:>10} {:>10}", "implementation", "n", "p50", "p99", "p99.9", "max");
    row("ort-rust (ours)", &ours, None);
    let mut cmd = Command::new(".venv/bin/python");
    cmd.arg("bench/python/inference_peers.py").arg("--model").arg(&a.model).arg("--observation").arg(&a.observation).args(["--reps", &a.reps.to_string()]);
    if a.checkpoint.is_file() {
        cmd.arg("--checkpoint").arg(&a.checkpoint);
    }
    let o = cmd.env("OMP_NUM_THREADS", "1").output().context("running bench/python/inference_peers.py")?;
    anyhow::ensure!(o.status.success(), "inference_peers.py: {}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout)?;
    let p50 = ours.value_at_quantile(0.5) as f64;
    for (k, ts) in v.as_object().context("peers json")? {
        match ts.as_array() {
            Some(ts) => {
                let mut h = hist();
                for t in ts {
                    h.saturating_record(t.as_u64().unwrap_or(1).max(1));
                }
                row(k, &h, Some(p50 / h.value_at_quantile(0.5) as f64));
            }
            None => println!("{k:<22} {ts}"),
        }
    }
    Ok(())
}

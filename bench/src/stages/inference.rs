//! Policy inference on one core: the inference process's code (ort, Rust, load-dynamic against
//! the pinned wheel's libonnxruntime.so) beside ONNX Runtime's Python binding with the same
//! session options and PyTorch eager (bench/python/inference_peers.py), on the same model and the
//! same recorded observation, in the same run.

use crate::harness::{Results, Series};
use crate::Opts;
use anyhow::Context as _;
use hitch_policy::{ActionSpace, Inference, PolicyModel};
use serde_json::Map;
use std::process::Command;

const NAME: &str = "inference/policy";

pub fn run(res: &mut Results, opts: &Opts) -> anyhow::Result<()> {
    if !opts.model.is_file() {
        for imp in ["ours", "onnxruntime-python", "pytorch-eager"] {
            res.skip(NAME, imp, format!("no model at {}", opts.model.display()));
        }
        return Ok(());
    }
    let cfg = rt_config::Config::load(&opts.config)?;
    let space = ActionSpace::from_config(&cfg.policy);
    // One core for every implementation (the inference process's budget beside the servo).
    let _ = rt_config::rt::apply(&rt_config::RtConfig { priority: 0, cpus: vec![1], lock_memory: false });
    let reps = if opts.quick { 25 } else { 60 };
    let k = opts.repeat("inference");
    let t0 = std::time::Instant::now();
    let mut m = PolicyModel::load(&opts.model, &cfg.inference.onnxruntime_library, &space)?;
    let load_ms = t0.elapsed().as_secs_f64() * 1e3;
    let obs = hitch::policy_cli::StepObservation::read(&opts.observation, &cfg)?;
    let mut out = Inference::new(&space);
    for _ in 0..10 {
        m.infer(&obs.rgb, &obs.keypoints, &obs.uv, &mut out)?;
    }
    let mut ours = Series::new();
    for _ in 0..reps {
        let t = rt_config::clock::monotonic_ns();
        for _ in 0..k {
            m.infer(&obs.rgb, &obs.keypoints, &obs.uv, &mut out)?;
        }
        ours.record(rt_config::clock::monotonic_ns() - t);
    }
    res.notes.push(format!(
        "inference: {} ({} variant), observation {}, {reps} runs each per round, one core (CPU 1); ort-Rust library + session load {load_ms:.0} ms{}",
        opts.model.display(),
        m.variant,
        opts.observation.display(),
        if k > 1 { format!("; INJECTED SLOWDOWN: ours runs {k}× per sample") } else { String::new() }
    ));
    res.add(NAME, "ours", ours, Map::new());
    let mut cmd = Command::new(&opts.python);
    cmd.arg("bench/python/inference_peers.py").arg("--model").arg(&opts.model).arg("--observation").arg(&opts.observation).args(["--reps", &reps.to_string()]);
    if opts.checkpoint.is_file() {
        cmd.arg("--checkpoint").arg(&opts.checkpoint);
    } else {
        res.skip(NAME, "pytorch-eager", format!("no checkpoint at {}", opts.checkpoint.display()));
    }
    let t0 = std::time::Instant::now();
    match cmd.env("OMP_NUM_THREADS", "1").output().context("running bench/python/inference_peers.py") {
        Ok(o) if o.status.success() => {
            let v: serde_json::Value = serde_json::from_slice(&o.stdout)?;
            let obj = v.as_object().context("inference_peers.py: not a JSON object")?;
            let wall = t0.elapsed().as_secs_f64() / obj.len().max(1) as f64;
            for (imp, ts) in obj {
                match ts.as_array() {
                    Some(ts) => res.add(NAME, imp, Series::from_samples(&ts.iter().map(|t| t.as_u64().unwrap_or(1)).collect::<Vec<_>>(), wall), Map::new()),
                    None => res.skip(NAME, imp, ts.as_str().unwrap_or("?").to_string()),
                }
            }
        }
        Ok(o) => {
            for imp in ["onnxruntime-python", "pytorch-eager"] {
                res.skip(NAME, imp, format!("inference_peers.py failed: {}", String::from_utf8_lossy(&o.stderr).lines().last().unwrap_or("")));
            }
        }
        Err(e) => {
            for imp in ["onnxruntime-python", "pytorch-eager"] {
                res.skip(NAME, imp, format!("{e:#}"));
            }
        }
    }
    res.pair(NAME, NAME, "onnxruntime-python");
    res.pair(NAME, NAME, "pytorch-eager");
    Ok(())
}

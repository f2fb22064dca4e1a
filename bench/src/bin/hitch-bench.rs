//! `hitch-bench --out DIR [--quick] [--only FAMILY,…] [--baseline FILE] [--save-baseline FILE]`
//! (also `hitch bench …`): runs the stages, writes DIR/results.json, DIR/hist/*.hdr,
//! DIR/<family>.hlog, DIR/<stage>.png and DIR/report.md. Exit 0: done, guard ok; 3: the guard
//! tripped (a ratio worse than 1.5× its baseline); anything else: the harness broke.

use anyhow::Context as _;
use clap::{Parser, Subcommand};
use hitch_bench::harness::{self, Baseline, Results, RunInfo};
use hitch_bench::{stages, Opts};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Debug, Parser)]
#[command(name = "hitch-bench")]
struct Args {
    #[command(subcommand)]
    cmd: Option<Cmd>,
    /// Output directory.
    #[arg(long)]
    out: Option<PathBuf>,
    /// The short variant (≤ 3 min, CI): fewer samples; the full process set is skipped.
    #[arg(long)]
    quick: bool,
    /// Only these stage families (bus, perception, inference, servo, e2e, sim).
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
    /// The ratios to guard against.
    #[arg(long, default_value = "bench/baseline.json")]
    baseline: PathBuf,
    /// No regression guard.
    #[arg(long)]
    no_guard: bool,
    /// Also write this run's ratios as a baseline file.
    #[arg(long)]
    save_baseline: Option<PathBuf>,
    /// Make ours do its work FACTOR times per sample in FAMILY (`perception=2`): shows the guard.
    #[arg(long, value_parser = hitch_bench::parse_slowdown)]
    inject_slowdown: Vec<(String, u32)>,
    #[arg(long, default_value = "configs/sim.toml")]
    config: PathBuf,
    #[arg(long, default_value = "models/robohitch.onnx")]
    model: PathBuf,
    #[arg(long, default_value = "models/robohitch.pt")]
    checkpoint: PathBuf,
    #[arg(long, default_value = "tests/fixtures/demos/episode_0000/step_003.npz")]
    observation: PathBuf,
    #[arg(long, default_value = "tests/fixtures/clouds")]
    clouds: PathBuf,
    #[arg(long, default_value = ".venv/bin/python")]
    python: PathBuf,
    /// Rounds: every stage once per round, the rounds one after another; a ratio is the median
    /// of its rounds' ratios.
    #[arg(long, default_value_t = 5)]
    rounds: usize,
    /// No plots (no Python with matplotlib).
    #[arg(long)]
    no_plots: bool,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Internal: the subscriber process of one bus configuration.
    #[command(hide = true)]
    BusSub(stages::bus::SubArgs),
}

fn main() -> ExitCode {
    match run() {
        Ok(code) => code,
        Err(e) => {
            eprintln!("hitch-bench: {e:#}");
            ExitCode::from(1)
        }
    }
}

fn run() -> anyhow::Result<ExitCode> {
    let a = Args::parse();
    if let Some(Cmd::BusSub(s)) = &a.cmd {
        stages::bus::subscriber(s)?;
        return Ok(ExitCode::SUCCESS);
    }
    let out = a.out.clone().context("--out DIR is required")?;
    for f in &a.only {
        anyhow::ensure!(harness::FAMILIES.contains(&f.as_str()), "--only {f}: not a stage family ({})", harness::FAMILIES.join(", "));
    }
    anyhow::ensure!(std::path::Path::new("bench/python").is_dir(), "run from the repository root (bench/python/ not found)");
    let baseline = if a.no_guard { None } else { Some(Baseline::load(&a.baseline)?) };
    std::fs::create_dir_all(&out)?;
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    let info = RunInfo::here(command, a.quick);
    let opts = Opts {
        quick: a.quick,
        slowdown: a.inject_slowdown.iter().cloned().collect(),
        config: a.config.clone(),
        model: a.model.clone(),
        checkpoint: a.checkpoint.clone(),
        observation: a.observation.clone(),
        clouds: a.clouds.clone(),
        python: a.python.clone(),
    };
    let want = |f: &str| a.only.is_empty() || a.only.iter().any(|o| o == f);
    // Every stage once per round, the rounds one after another: a ratio is the median of its
    // rounds, so a slow spell of the machine during one stage's round does not move it.
    let rounds = a.rounds;
    anyhow::ensure!((1..=50).contains(&rounds), "--rounds {rounds}: 1..=50");
    let mut res = Results::default();
    let t0 = std::time::Instant::now();
    for round in 0..rounds {
        let mut r = Results::default();
        let step = |name: &str, x: anyhow::Result<()>| -> anyhow::Result<()> {
            eprintln!("hitch-bench: round {}/{rounds}: {name} done at {:.0} s", round + 1, t0.elapsed().as_secs_f64());
            x.with_context(|| format!("stage {name}"))
        };
        if want("bus") {
            let b = stages::bus::BusOpts { samples: if a.quick { 120 } else { 600 }, rate_hz: 200.0, pin: true };
            step("bus", stages::bus::run(&mut r, &b))?;
        }
        if want("perception") {
            step("perception", stages::perception::run(&mut r, &opts))?;
        }
        if want("inference") {
            step("inference", stages::inference::run(&mut r, &opts))?;
        }
        if want("servo") {
            step("servo", stages::servo::run(&mut r, &opts))?;
        }
        if want("sim") && round == 0 {
            step("sim", stages::sim::run(&mut r, &opts))?;
        }
        if want("e2e") && round == 0 {
            step("e2e", stages::e2e::run(&mut r, &opts, &out))?;
        }
        res.absorb(r);
    }
    res.notes.push(format!("{rounds} rounds (sim and e2e: one, they have no peer); {:.0} s in all", t0.elapsed().as_secs_f64()));
    let ratios = res.ratios();
    let guard = baseline.as_ref().map(|b| harness::guard(&ratios, b, &a.baseline.display().to_string(), harness::GUARD_FACTOR));
    harness::write(&out, &info, &res, guard.as_ref())?;
    if !a.no_plots {
        let st = std::process::Command::new(&a.python)
            .arg("bench/python/plot.py")
            .arg(out.join("results.json"))
            .status()
            .context("running bench/python/plot.py")?;
        anyhow::ensure!(st.success(), "bench/python/plot.py failed ({st})");
    }
    if let Some(p) = &a.save_baseline {
        let b = Baseline { machine: info.machine.clone(), commit: info.commit.clone(), date: info.date.clone(), command: info.command.clone(), ratios: ratios.clone() };
        std::fs::write(p, serde_json::to_string_pretty(&b)? + "\n")?;
    }
    print!("{}", std::fs::read_to_string(out.join("report.md"))?);
    if let Some(g) = &guard {
        let f = g.flagged();
        if !f.is_empty() {
            for c in f {
                eprintln!("hitch-bench: REGRESSION {} vs {}: ratio {:.3}, baseline {:.3} ({:.2}× > {:.1}×)", c.stage, c.peer, c.ratio_p50, c.baseline_ratio_p50, c.change, g.factor);
            }
            return Ok(ExitCode::from(3));
        }
    }
    Ok(ExitCode::SUCCESS)
}

use anyhow::Context as _;
use clap::{Parser, Subcommand};
use rt_config::Config;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

/// robohitch: a UR arm that ties a hitch knot, driven by a learned pick–rotate–place policy.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum SourceArg {
    Model,
    Expert,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum EvalPolicy {
    Model,
    Expert,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Start the process set (capture, perception, inference, servo) and supervise it.
    Up {
        #[arg(long, default_value = "configs/sim.toml")]
        config: PathBuf,
        /// Validate the config and exit (non-zero, naming the key, when it is bad).
        #[arg(long)]
        check_config: bool,
        /// Stop by itself after this many seconds.
        #[arg(long)]
        duration_s: Option<f64>,
        /// Run directory (default: <run.dir>/<stamp>).
        #[arg(long)]
        run_dir: Option<PathBuf>,
        /// No status lines and no latency summary.
        #[arg(long)]
        quiet: bool,
        /// Stop the set once this process has exited by itself with status 0 (e.g. `inference`
        /// or `expert` when the tie is finished).
        #[arg(long)]
        until_exit: Option<String>,
        /// Who chooses the actions, whatever the config says: `model` (hitch-inference) or
        /// `expert` (the scripted expert of the simulated cell).
        #[arg(long, value_enum)]
        action_source: Option<SourceArg>,
        /// Config keys set on top of the file, `KEY=VALUE` (dotted key, TOML value, e.g.
        /// `--set sim.seed=10001`); repeatable. The run directory's config.toml records them.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
    },
    /// The latency benchmark harness (the `hitch-bench` binary beside this one): every stage
    /// beside its peers into DIR (results.json, .hdr, .hlog, plots, report.md), guarded against
    /// bench/baseline.json. `hitch bench --help` for its options.
    #[command(disable_help_flag = true)]
    Bench {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// Fault injection into the live process set (docs/faults.md): for each fault, RUNS fresh
    /// sets, the fault at a random moment of an action, judged from outside (an RTDE client,
    /// the bus, the launcher's events, /dev/shm); DIR/report.md and DIR/report.json. Exit 1
    /// when any run failed.
    Faults {
        #[arg(long, default_value_t = 20)]
        runs: usize,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value = "configs/sim.toml")]
        config: PathBuf,
        /// Comma-separated fault names (default: all): kill-/hang- capture, perception,
        /// source, servo, launcher; rtde-cut, corrupt-model, bad-config, restart-limit.
        #[arg(long, value_delimiter = ',')]
        only: Vec<String>,
        /// The first run's cell seed (run i: seed + i) and the random moments' seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long, value_enum)]
        action_source: Option<SourceArg>,
    },
    /// The visual log of a run directory: a Rerun `.rrd` (scripts/rerun_log.py on the pinned
    /// rerun-sdk) with every decision's RGB, depth, cloud, keypoints, action and latency on one
    /// timeline, and the run's latency summary.
    Rerun {
        run_dir: PathBuf,
        /// Default: RUN_DIR/run.rrd.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// The systemd unit set of a config (docs/deploy.md): robohitch.target, a prepare unit and
    /// one Type=notify service per enabled process, generated from the TOML.
    Units {
        #[arg(long, default_value = "configs/robot.toml")]
        config: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Install prefix on the robot PC (binaries in <prefix>/bin, the working directory).
        #[arg(long, default_value = "/opt/robohitch")]
        prefix: PathBuf,
        /// Where the installed config lives (default /etc/robohitch/<config's file name>).
        #[arg(long)]
        installed_config: Option<PathBuf>,
        /// The system user every process runs as.
        #[arg(long, default_value = "robohitch")]
        user: String,
    },
    /// Before the set starts (the prepare unit): bus root, dead nodes of an earlier set removed,
    /// a fresh run directory linked as <run.dir>/latest.
    Prepare {
        #[arg(long, default_value = "configs/robot.toml")]
        config: PathBuf,
    },
    /// After the set stopped (the prepare unit's ExecStop): dead nodes and the idle domain
    /// removed; fails when bus resources are still left.
    Cleanup {
        #[arg(long, default_value = "configs/robot.toml")]
        config: PathBuf,
    },
    /// Health of a running process set (from its heartbeats).
    Status {
        #[arg(long, default_value = "configs/sim.toml")]
        config: PathBuf,
    },
    /// Write an RGB-D recording: from the camera topic, or a synthetic one.
    Record {
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        /// Number of frames.
        #[arg(long, default_value_t = 30)]
        frames: usize,
        /// Generate a synthetic rope-on-table sequence instead of recording the bus.
        #[arg(long)]
        synthetic: bool,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Frame rate of a synthetic sequence.
        #[arg(long, default_value_t = 15.0)]
        rate_hz: f64,
        #[arg(long, default_value = "configs/sim.toml")]
        config: PathBuf,
        /// Give up recording the bus after this many seconds.
        #[arg(long, default_value_t = 30.0)]
        timeout_s: f64,
    },
    /// Merge the latency histograms of a run directory and print p50/p90/p99/p99.9/max.
    Latency { dir: PathBuf },
    /// DBSCAN (+ K-means keypoints and SVD axes) on an N×3 float32 .npy cloud in metres, as
    /// given: the defaults are perception's at full resolution. For a cloud perception published
    /// at `pixel_stride = 2` (`rope_cloud`), pass --min-samples 3 --min-cluster-points 8 to
    /// cluster it as perception did.
    Cluster {
        #[arg(long)]
        cloud: PathBuf,
        #[arg(long, default_value_t = 0.015)]
        eps: f64,
        #[arg(long, default_value_t = 10)]
        min_samples: usize,
        /// int32 labels, −1 = noise (as scikit-learn writes them).
        #[arg(long)]
        labels_out: PathBuf,
        /// K×3 float32 keypoints (runs K-means per cluster).
        #[arg(long)]
        keypoints_out: Option<PathBuf>,
        /// K×3 float32 unit grasp axes (SVD), with --keypoints-out.
        #[arg(long)]
        axes_out: Option<PathBuf>,
        /// K int32 DBSCAN cluster of each keypoint, with --keypoints-out.
        #[arg(long)]
        keypoint_clusters_out: Option<PathBuf>,
        /// N uint8 core flags.
        #[arg(long)]
        core_out: Option<PathBuf>,
        #[arg(long, default_value_t = 20)]
        n_keypoints: usize,
        #[arg(long, default_value_t = 30)]
        min_cluster_points: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// K-means restarts per cluster (best inertia kept).
        #[arg(long, default_value_t = 10)]
        n_init: usize,
        #[arg(long, default_value_t = 0.01)]
        svd_radius: f64,
    },
    /// The hitch checker's diagram test on a centreline (N×3 float32 .npy, metres, z up, table
    /// at z = 0, from where the rope leaves the pole's hole to the working end). Prints one JSON
    /// line (`half_hitch`, `clove_hitch`, crossings, winding, …).
    Check {
        #[arg(long)]
        centreline: PathBuf,
        /// Pole centre and radius: X,Y,R in metres.
        #[arg(long, value_parser = parse_pole)]
        pole: [f64; 3],
        /// Rope diameter, m.
        #[arg(long)]
        diameter: f64,
    },
    /// Record expert demonstrations in the simulated cell (docs/demos-format.md): each episode
    /// seeded (SEED, SEED+1, …; uncrossed and crossed alternate), the expert's actions run through
    /// the servo's RTDE client against the simulated controller in lock-step, observations
    /// through the perception library. Writes DIR/manifest.json and DIR/episode_NNNN/.
    Demos {
        #[arg(long)]
        episodes: u32,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value = "configs/sim.toml")]
        config: PathBuf,
        /// Episodes run in parallel (default: one per CPU).
        #[arg(long)]
        workers: Option<usize>,
        /// Skip the pull test ("holds" is then not reported).
        #[arg(long)]
        no_pull: bool,
    },
    /// Closed-loop evaluation in the lock-step simulated cell: trial i from seed SEED + i, the
    /// actions from the learned policy (ONNX) or the expert; the checker and the pull test judge
    /// each trial. Writes DIR/report.json, DIR/report.md and each trial's episode directory.
    Eval {
        #[arg(long)]
        trials: u32,
        #[arg(long, default_value_t = 10_001)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value = "configs/sim.toml")]
        config: PathBuf,
        /// The ONNX policy (default: the config's inference.model_path).
        #[arg(long)]
        model: Option<PathBuf>,
        #[arg(long, value_enum, default_value_t = EvalPolicy::Model)]
        policy: EvalPolicy,
        /// Trials run in parallel (default: one per CPU).
        #[arg(long)]
        workers: Option<usize>,
        /// Skip the pull test ("holds" is then not judged).
        #[arg(long)]
        no_pull: bool,
        /// A scenario: config keys set on top of the file, `KEY=VALUE` with a dotted key and a
        /// TOML value (e.g. `--set sim.background='"unseen"'`, `--set sim.rope_material='"polypropylene"'`);
        /// repeatable.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
    },
    /// DAgger's labelling step: every state the policy visited in a `hitch eval` directory,
    /// labelled with the action of the expert resumed from that state alone (quantized to the
    /// policy's action space), written as a demonstration directory the training reads.
    Dagger {
        /// The `hitch eval` output directory.
        #[arg(long)]
        from: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value = "configs/sim.toml")]
        config: PathBuf,
    },
    /// Run the inference process's policy code on one recorded observation (a `step_NNN.npz` of
    /// `hitch demos` / `hitch eval`) and print one JSON line: the arg-maxes, the pick
    /// probabilities, θ, the place pixel and point, the done probability. Camera intrinsics from
    /// the `episode.json` beside the step, else the simulated wrist camera's when the config has a
    /// `[sim]`; the table from the config.
    Policy {
        #[arg(long)]
        observation: PathBuf,
        #[arg(long)]
        model: Option<PathBuf>,
        #[arg(long, default_value = "configs/sim.toml")]
        config: PathBuf,
    },
    /// Drive the arm directly (no process set).
    Servo {
        #[command(subcommand)]
        cmd: ServoCmd,
    },
    /// Run the simulated cell (UR controller on RTDE 30004 / dashboard 29999 / script 30003,
    /// rope physics, wrist camera) until SIGTERM.
    Sim {
        #[arg(long, default_value = "configs/sim.toml")]
        config: PathBuf,
        /// Seed of the initial state (overrides sim.seed).
        #[arg(long)]
        seed: Option<u64>,
        /// Pace to the wall clock (the config's sim.realtime otherwise).
        #[arg(long, conflicts_with = "fast")]
        realtime: bool,
        /// Run as fast as possible.
        #[arg(long)]
        fast: bool,
        #[arg(long)]
        run_dir: Option<PathBuf>,
    },
}

#[derive(Debug, Subcommand)]
enum ServoCmd {
    /// Run one pick–rotate–place action on the controller at --host (base frame, metres) and
    /// exit 0 only when it completed and the arm is back and still.
    Execute {
        #[arg(long, value_parser = parse_xyz)]
        pick: [f64; 3],
        #[arg(long, value_parser = parse_xyz)]
        place: [f64; 3],
        /// Rotation during transport, degrees in [−90, 90].
        #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
        theta: f64,
        /// Jaw closing direction at the pick (across the rope), degrees.
        #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
        yaw: f64,
        #[arg(long, default_value = "127.0.0.1")]
        host: String,
        #[arg(long, default_value_t = 30004)]
        rtde_port: u16,
        #[arg(long, default_value_t = 30003)]
        script_port: u16,
        #[arg(long, default_value = "configs/sim.toml")]
        config: PathBuf,
    },
}

fn parse_xyz(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>().map_err(|e| format!("{p:?}: {e}")))
        .collect::<Result<_, _>>()?;
    match v.as_slice() {
        [x, y, z] if v.iter().all(|x| x.is_finite()) => Ok([*x, *y, *z]),
        _ => Err(format!("expected X,Y,Z (three finite numbers), got {s:?}")),
    }
}

fn parse_pole(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>().map_err(|e| format!("{p:?}: {e}")))
        .collect::<Result<_, _>>()?;
    match v.as_slice() {
        [x, y, r] if v.iter().all(|x| x.is_finite()) => Ok([*x, *y, *r]),
        _ => Err(format!("expected X,Y,R (three finite numbers), got {s:?}")),
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("hitch: {e:#}");
            ExitCode::from(1)
        }
    }
}

/// `hitch up`'s exit status when a process exhausted its restart policy.
const GAVE_UP_EXIT: u8 = hitch::launcher::GAVE_UP_EXIT;

fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Cmd::Up { config, check_config, duration_s, run_dir, quiet, until_exit, action_source, sets } => {
            if check_config {
                return Ok(match Config::load(&config) {
                    Ok(_) => {
                        println!("{}: config ok", config.display());
                        ExitCode::SUCCESS
                    }
                    Err(e) => {
                        eprintln!("hitch: {e}");
                        ExitCode::from(2)
                    }
                });
            }
            let bin_dir = std::env::current_exe()?
                .parent()
                .context("locating the hitch binary's directory")?
                .to_path_buf();
            let opts = hitch::launcher::UpOptions {
                config_path: config,
                run_dir,
                duration: duration_s.map(Duration::from_secs_f64),
                verbose: !quiet,
                bin_dir,
                until_exit,
                action_source: action_source.map(|s| match s {
                    SourceArg::Model => hitch::launcher::ActionSource::Model,
                    SourceArg::Expert => hitch::launcher::ActionSource::Expert,
                }),
                sets,
            };
            let outcome = hitch::launcher::up(&opts)?;
            if !quiet {
                // What the action source reported (the expert and the policy write it when the
                // episode is over), and the ground truth's verdict.
                if let Ok(text) = std::fs::read_to_string(outcome.run_dir.join("outcome.json")) {
                    let v: serde_json::Value = serde_json::from_str(&text).unwrap_or_default();
                    let brief = serde_json::json!({ "source": v.get("source"), "actions": v["actions"], "done": v.get("done"), "formed": v.get("formed"), "stop": v["stop"] });
                    println!("\noutcome ({}): {brief}", outcome.run_dir.join("outcome.json").display());
                }
                if let Ok(text) = std::fs::read_to_string(outcome.run_dir.join("verdict.json")) {
                    println!("verdict on the cell's ground truth ({}):\n{text}", outcome.run_dir.join("verdict.json").display());
                }
                println!("\nlatency summary ({}):", outcome.run_dir.display());
                match hitch::latency_report(&outcome.run_dir) {
                    Ok(r) => print!("{r}"),
                    Err(e) => println!("  {e:#}"),
                }
            }
            // A finished episode whose tie did not form makes the run a failure (3): the ground
            // truth's verdict, else what the action source reported.
            let read = |f: &str| std::fs::read_to_string(outcome.run_dir.join(f)).ok().and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok());
            let tied = read("verdict.json").or_else(|| read("outcome.json")).map(|v| v["formed"] == serde_json::Value::Bool(true));
            Ok(match (outcome.clean, tied) {
                // A process given up on (its restart policy exhausted): the set stopped for it.
                (false, _) if outcome.gave_up => ExitCode::from(GAVE_UP_EXIT),
                (false, _) => ExitCode::from(1),
                (true, Some(false)) => ExitCode::from(3),
                _ => ExitCode::SUCCESS,
            })
        }
        Cmd::Faults { runs, out, config, only, seed, action_source } => {
            let only = only.iter().map(|s| hitch::faults::Fault::parse(s)).collect::<anyhow::Result<Vec<_>>>()?;
            anyhow::ensure!(runs >= 1, "--runs must be at least 1");
            let bin_dir = std::env::current_exe()?.parent().context("locating the hitch binary's directory")?.to_path_buf();
            let opts = hitch::faults::FaultsOptions {
                config,
                out: out.clone(),
                runs,
                only,
                seed,
                bin_dir,
                action_source: action_source.map(|s| match s {
                    SourceArg::Model => "model".into(),
                    SourceArg::Expert => "expert".into(),
                }),
            };
            let results = hitch::faults::run(&opts)?;
            let failed = results.iter().filter(|r| !r.ok).count();
            println!("hitch faults: {} runs, {failed} failed; {}", results.len(), out.join("report.md").display());
            Ok(if failed == 0 { ExitCode::SUCCESS } else { ExitCode::from(1) })
        }
        Cmd::Bench { args } => {
            use std::os::unix::process::CommandExt as _;
            let exe = std::env::current_exe()?.with_file_name("hitch-bench");
            let err = std::process::Command::new(&exe).args(&args).exec();
            anyhow::bail!("cannot run {} ({err}); it is built with `cargo build --release -p hitch_bench`", exe.display());
        }
        Cmd::Rerun { run_dir, out } => {
            anyhow::ensure!(run_dir.is_dir(), "{} is not a run directory", run_dir.display());
            let script = ["scripts/rerun_log.py", "../../scripts/rerun_log.py"]
                .iter()
                .filter_map(|p| if p.starts_with("..") { std::env::current_exe().ok().and_then(|e| e.parent().map(|d| d.join(p))) } else { Some(PathBuf::from(p)) })
                .find(|p| p.is_file())
                .context("scripts/rerun_log.py not found (run from the repository root)")?;
            let root = script.parent().and_then(|p| p.parent()).map(PathBuf::from).unwrap_or_default();
            let python = root.join(".venv/bin/python");
            let mut cmd = std::process::Command::new(&python);
            cmd.arg(&script).arg(&run_dir);
            if let Some(o) = &out {
                cmd.arg("--out").arg(o);
            }
            // The latency summary, when the run has histograms.
            let tmp = tempfile::NamedTempFile::new()?;
            if let Ok(report) = hitch::latency_report(&run_dir) {
                std::fs::write(tmp.path(), report)?;
                cmd.arg("--latency-report").arg(tmp.path());
            }
            let st = cmd.status().with_context(|| format!("running {} (scripts/setup.sh installs rerun-sdk)", python.display()))?;
            anyhow::ensure!(st.success(), "{} failed ({st})", script.display());
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Units { config, out, prefix, installed_config, user } => {
            let cfg = Config::load(&config)?;
            let installed = installed_config.unwrap_or_else(|| PathBuf::from("/etc/robohitch").join(config.file_name().unwrap_or_default()));
            let files = hitch::units::units(&cfg, &hitch::units::Install { prefix, config: installed, user }, &config)?;
            hitch::units::write(&out, &files)?;
            for (name, _) in &files {
                println!("{}", out.join(name).display());
            }
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Prepare { config } => {
            let cfg = Config::load(&config)?;
            let dir = hitch::units::prepare(&cfg)?;
            println!("run directory {}", dir.display());
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Cleanup { config } => {
            let cfg = Config::load(&config)?;
            let left = hitch::units::cleanup(&cfg)?;
            if left.is_empty() {
                Ok(ExitCode::SUCCESS)
            } else {
                eprintln!("hitch cleanup: bus resources left: {left:?}");
                Ok(ExitCode::from(1))
            }
        }
        Cmd::Status { config } => {
            let cfg = Config::load(&config)?;
            let (text, any) = hitch::status(&cfg)?;
            print!("{text}");
            Ok(if any { ExitCode::SUCCESS } else { ExitCode::from(1) })
        }
        Cmd::Record { out, frames, synthetic, seed, rate_hz, config, timeout_s } => {
            if frames == 0 {
                anyhow::bail!("--frames must be at least 1");
            }
            if synthetic {
                if !(rate_hz.is_finite() && rate_hz > 0.0) {
                    anyhow::bail!("--rate-hz must be a positive number");
                }
                let m = hitch_capture::synthetic::write_recording(&out, frames, seed, rate_hz)?;
                println!("wrote {} synthetic frames to {}", m.frame_count, out.display());
            } else {
                let cfg = Config::load(&config)?;
                let n = hitch::record_from_bus(&cfg, &out, frames, Duration::from_secs_f64(timeout_s))?;
                println!("recorded {n} frames to {}", out.display());
            }
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Cluster {
            cloud,
            eps,
            min_samples,
            labels_out,
            keypoints_out,
            axes_out,
            keypoint_clusters_out,
            core_out,
            n_keypoints,
            min_cluster_points,
            seed,
            n_init,
            svd_radius,
        } => {
            let params = hitch_perception::keypoints::ClusterParams {
                eps_m: eps,
                min_samples,
                min_cluster_points,
                n_keypoints,
                kmeans_seed: seed,
                kmeans_n_init: n_init,
                svd_radius_m: svd_radius,
                ..Default::default()
            };
            let o = hitch::ClusterOptions {
                cloud,
                labels_out,
                keypoints_out,
                axes_out,
                keypoint_clusters_out,
                core_out,
                params,
            };
            println!("{}", hitch::cluster(&o)?);
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Sim { config, seed, realtime, fast, run_dir } => {
            let mut cfg = Config::load(&config)?;
            if let Some(s) = seed {
                cfg.sim.seed = s;
            }
            if realtime || fast {
                cfg.sim.realtime = realtime;
            }
            let mut ctx = hitch_runtime::Context::new("sim", shared_types::ProcessId::Sim, cfg, run_dir)?;
            let r = hitch_sim::run(&mut ctx);
            let _ = ctx.hist.flush();
            r?;
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Demos { episodes, seed, out, config, workers, no_pull } => {
            let cfg = Config::load(&config)?;
            let mut d = hitch_demos::episode::DemoConfig::new(cfg.sim.clone(), cfg.perception.clone(), &cfg.policy);
            d.pull_test = !no_pull;
            let workers = workers.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
            let t0 = std::time::Instant::now();
            let progress = |done: u32, n: u32, formed: u32| {
                let w = 30usize;
                let filled = (done as usize * w) / n.max(1) as usize;
                let el = t0.elapsed().as_secs_f64();
                let eta = if done > 0 { el / done as f64 * (n - done) as f64 } else { 0.0 };
                eprint!("\r[{}{}] {done}/{n} episodes, {formed} formed, {:.0} s elapsed, ~{:.0} s left ", "#".repeat(filled), ".".repeat(w - filled), el, eta);
                if done == n {
                    eprintln!();
                }
            };
            let m = hitch_demos::episode::generate(&d, episodes, seed, &out, workers, &progress)?;
            println!("{}", hitch_demos::report::summary(&m));
            Ok(if m.errors.is_empty() { ExitCode::SUCCESS } else { ExitCode::from(1) })
        }
        Cmd::Eval { trials, seed, out, config, model, policy, workers, no_pull, sets } => {
            let cfg = hitch::config_with(&config, &sets)?;
            let mut d = hitch_demos::episode::DemoConfig::new(cfg.sim.clone(), cfg.perception.clone(), &cfg.policy);
            d.pull_test = !no_pull;
            d.max_actions = cfg.inference.max_actions;
            let workers = workers.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
            let space = hitch_policy::ActionSpace::from_config(&cfg.policy);
            let model_path = model.unwrap_or_else(|| cfg.inference.model_path.clone());
            let library = cfg.inference.onnxruntime_library.clone();
            if policy == EvalPolicy::Model {
                // Refuse a bad model before any trial starts.
                hitch_policy::PolicyModel::load(&model_path, &library, &space).with_context(|| format!("loading {}", model_path.display()))?;
            }
            let source = |s: u64| -> Result<Box<dyn hitch_demos::episode::ActionSource>, String> {
                Ok(match policy {
                    EvalPolicy::Model => Box::new(hitch_demos::episode::ModelSource::new(hitch_policy::PolicyModel::load(&model_path, &library, &space).map_err(|e| e.to_string())?)),
                    EvalPolicy::Expert => Box::new(hitch_demos::episode::ExpertSource(hitch_demos::expert::Expert::new(d.expert, s))),
                })
            };
            let t0 = std::time::Instant::now();
            let progress = |done: u32, n: u32, formed: u32| {
                let el = t0.elapsed().as_secs_f64();
                let eta = if done > 0 { el / done as f64 * (n - done) as f64 } else { 0.0 };
                eprint!("\r{done}/{n} trials, {formed} formed, {el:.0} s elapsed, ~{eta:.0} s left ");
                if done == n {
                    eprintln!();
                }
            };
            let m = hitch_demos::episode::generate_with(&d, trials, seed, &out, workers, &source, &progress)?;
            let name = if policy == EvalPolicy::Model { "model" } else { "expert" };
            let config_name = if sets.is_empty() { config.display().to_string() } else { format!("{} with {}", config.display(), sets.join(", ")) };
            let r = hitch_demos::eval::report(&m, name, (policy == EvalPolicy::Model).then(|| model_path.display().to_string()), config_name, t0.elapsed().as_secs_f64());
            std::fs::write(out.join("report.json"), serde_json::to_string_pretty(&r)?)?;
            let md = hitch_demos::eval::markdown(&r);
            std::fs::write(out.join("report.md"), &md)?;
            println!("{md}");
            Ok(if m.errors.is_empty() { ExitCode::SUCCESS } else { ExitCode::from(1) })
        }
        Cmd::Policy { observation, model, config } => {
            let cfg = Config::load(&config)?;
            let space = hitch_policy::ActionSpace::from_config(&cfg.policy);
            let model_path = model.unwrap_or_else(|| cfg.inference.model_path.clone());
            let mut m = hitch_policy::PolicyModel::load(&model_path, &cfg.inference.onnxruntime_library, &space)?;
            let obs = hitch::policy_cli::StepObservation::read(&observation, &cfg)?;
            let mut out = hitch_policy::Inference::new(&space);
            let decision = m.decide(&obs.observation(cfg.perception.table_z_m), &mut out)?;
            println!("{}", serde_json::to_string(&hitch::policy_cli::answer(&space, &out, &decision))?);
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Dagger { from, out, config } => {
            let cfg = Config::load(&config)?;
            let d = hitch_demos::episode::DemoConfig::new(cfg.sim.clone(), cfg.perception.clone(), &cfg.policy);
            let s = hitch_demos::dagger::relabel(&d.expert, &d.action_space, d.pick_label_max_m, &from, &out)?;
            println!("{}", serde_json::to_string(&s)?);
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Check { centreline, pole, diameter } => {
            let arr = hitch_npy::read::<f32>(&centreline)?;
            arr.expect_shape(&centreline, &[None, Some(3)])?;
            let pts: Vec<[f64; 3]> =
                arr.data.chunks_exact(3).map(|c| [f64::from(c[0]), f64::from(c[1]), f64::from(c[2])]).collect();
            let pole = hitch_checker::Pole { x_m: pole[0], y_m: pole[1], radius_m: pole[2] };
            let report = hitch_checker::check_diagram(&pts, &pole, diameter, &hitch_checker::CheckParams::default())
                .with_context(|| format!("checking {}", centreline.display()))?;
            println!("{}", serde_json::to_string(&report)?);
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Servo { cmd: ServoCmd::Execute { pick, place, theta, yaw, host, rtde_port, script_port, config } } => {
            if !(-90.0..=90.0).contains(&theta) {
                anyhow::bail!("--theta {theta} is outside [-90, 90] degrees");
            }
            let cfg = Config::load(&config)?;
            let model = ur_kinematics::UrModel::ur10e()
                .with_tool(nalgebra::Isometry3::translation(0.0, 0.0, cfg.servo.tcp_offset_m));
            let params = hitch_servo::motion::MotionParams::default();
            let end = hitch_servo::robot::execute_once(
                &host,
                rtde_port,
                script_port,
                &model,
                pick,
                yaw.to_radians(),
                theta.to_radians(),
                place,
                &params,
                |p| eprintln!("hitch servo: {p:?}"),
            )
            .context("executing the action")?;
            println!(
                "{}",
                serde_json::json!({ "completed": true, "q_rad": end.q_rad, "tcp_pose": end.tcp_pose, "t_controller_s": end.t_controller_s })
            );
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Latency { dir } => {
            print!("{}", hitch::latency_report(&dir)?);
            Ok(ExitCode::SUCCESS)
        }
    }
}

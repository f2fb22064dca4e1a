//! DBSCAN profile aid: our DBSCAN alone on one shared cloud, back to back or with cold buffers
//! and reshuffled points (bench/ab-dbscan.sh alternates two builds with it). The perception
//! benchmark beside its peers is `hitch bench --only perception`.
//!
//! `./target/release/bench-perception --only-dbscan 20k [--reps N] [--evict-kib K] [--reshuffle]`

use clap::Parser;
use hdrhistogram::Histogram;
use hitch_perception::keypoints::ClusterParams;
use hitch_telemetry::{fmt_ns, summarize};
use hitch_bench::stages::perception::{load, pin_one_core};
use std::path::PathBuf;

#[derive(Debug, Parser)]
struct Args {
    /// Runs.
    #[arg(long, default_value_t = 200)]
    reps: usize,
    /// K-means restarts (as perception.kmeans_n_init; only the cluster parameters are used).
    #[arg(long, default_value_t = 10)]
    n_init: usize,
    #[arg(long, default_value = "tests/fixtures/clouds")]
    clouds: PathBuf,
    /// The shared cloud (5k, 20k, 60k, native640).
    #[arg(long)]
    only_dbscan: String,
    /// Write this many KiB between runs, so that DBSCAN's own buffers start cold as in the
    /// pipeline (the other stages run between frames; the cloud itself stays warm, as
    /// segmentation leaves it); 0: back to back.
    #[arg(long, default_value_t = 0)]
    evict_kib: usize,
    /// A fresh permutation of the cloud before each run (untimed), so that the branch predictor
    /// cannot learn the run by heart (frames differ every time).
    #[arg(long)]
    reshuffle: bool,
}

fn hist() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 100_000_000_000, 3).expect("bounds")
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    pin_one_core();
    let params = ClusterParams { kmeans_n_init: args.n_init, ..ClusterParams::default() };
    let name = &args.only_dbscan;
        let mut cloud = load(&args.clouds.join(format!("rope_{name}.npy")))?;
        let mut db = hitch_perception::dbscan::Dbscan::new(cloud.len());
        let mut rng = 0x9E37_79B9_7F4A_7C15u64;
        let (mut l, mut c) = (vec![0; cloud.len()], vec![false; cloud.len()]);
        let mut h = hist();
        let evict_bytes = args.evict_kib.checked_mul(1024).ok_or_else(|| anyhow::anyhow!("--evict-kib {} is too large", args.evict_kib))?;
        let mut evict = vec![0u8; evict_bytes];
        for rep in 0..args.reps {
            // One write per cache line is enough to displace it.
            for b in evict.iter_mut().step_by(64) {
                *b = b.wrapping_add(rep as u8 | 1);
            }
            std::hint::black_box(&evict);
            if args.reshuffle {
                // Fisher–Yates on a splitmix64 stream (fixed seed: the same sequence every run).
                for i in (1..cloud.len()).rev() {
                    rng = rng.wrapping_add(0x9E37_79B9_7F4A_7C15);
                    let mut z = rng;
                    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
                    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
                    cloud.swap(i, ((z ^ (z >> 31)) % (i as u64 + 1)) as usize);
                }
            }
            let t0 = rt_config::clock::monotonic_ns();
            db.run(&cloud, params.eps_m, params.min_samples, &mut l, &mut c)?;
            h.saturating_record((rt_config::clock::monotonic_ns() - t0).max(1));
        }
    let (n, p50, _, p99, _, max) = summarize(&h);
    println!("{name:<11} {:<22} {n:>6} {:>11} {:>11} {:>11}", "ours dbscan", fmt_ns(p50), fmt_ns(p99), fmt_ns(max));
    Ok(())
}

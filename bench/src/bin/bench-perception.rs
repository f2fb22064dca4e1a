//! Perception benchmark, one core: per-stage and total latency of our DBSCAN → K-means → SVD on
//! the shared rope clouds (5k, 20k, 60k points and a native 640×480 frame's cloud), and of a whole
//! 640×480 RGB-D frame → keypoints + axes, side by side in one run with scikit-learn DBSCAN and
//! KMeans, the PyPI `dbscan` package and Open3D `cluster_dbscan` (bench/python/peers.py, in the
//! project's .venv with scripts/bench-requirements.txt).
//!
//! `./target/release/bench-perception [--reps N] [--no-peers]`

use anyhow::Context as _;
use clap::Parser;
use hdrhistogram::Histogram;
use hitch_perception::keypoints::{cover, ClusterParams, Keypoints, RopeClusterer};
use hitch_perception::RopeEstimator;
use hitch_telemetry::{fmt_ns, summarize};
use shared_types::{KeypointSetV2, RgbdFrameV2, IMAGE_PIXELS};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

#[derive(Debug, Parser)]
struct Args {
    /// Repetitions per cloud for our implementation.
    #[arg(long, default_value_t = 200)]
    reps: usize,
    /// Repetitions per cloud for the (slow) peers.
    #[arg(long, default_value_t = 5)]
    peer_reps: usize,
    /// Skip the Python peers.
    #[arg(long)]
    no_peers: bool,
    /// K-means restarts (as perception.kmeans_n_init).
    #[arg(long, default_value_t = 10)]
    n_init: usize,
    #[arg(long, default_value = "tests/fixtures/clouds")]
    clouds: PathBuf,
    /// Profile aid: run only DBSCAN on this shared cloud (5k, 20k, 60k, native640) and exit.
    #[arg(long)]
    only_dbscan: Option<String>,
    /// With --only-dbscan: write this many KiB between runs, so that DBSCAN's own buffers start
    /// cold as in the pipeline (the other stages run between frames; the cloud itself stays
    /// warm, as segmentation leaves it); 0: back to back.
    #[arg(long, default_value_t = 0, requires = "only_dbscan")]
    evict_kib: usize,
    /// With --only-dbscan: a fresh permutation of the cloud before each run (untimed), so that
    /// the branch predictor cannot learn the run by heart (frames differ every time).
    #[arg(long, requires = "only_dbscan")]
    reshuffle: bool,
    /// Profile aid: run only the synthetic 640×480 frame.
    #[arg(long)]
    only_frame: bool,
    /// Pixel strides the frame is run at (`perception.pixel_stride`: 1 or 2), side by side.
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    strides: Vec<usize>,
}

fn hist() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 100_000_000_000, 3).expect("bounds")
}

fn row(name: &str, stage: &str, h: &Histogram<u64>) {
    let (n, p50, _, p99, _, max) = summarize(h);
    println!("{name:<11} {stage:<22} {n:>6} {:>11} {:>11} {:>11}", fmt_ns(p50), fmt_ns(p99), fmt_ns(max));
}

fn pin_one_core() {
    let r = rt_config::rt::apply(&rt_config::RtConfig { priority: 0, cpus: vec![1], lock_memory: false });
    for w in r.warnings {
        eprintln!("warning: {w}");
    }
}

fn load(path: &Path) -> anyhow::Result<Vec<[f32; 3]>> {
    let a = hitch_npy::read::<f32>(path)?;
    a.expect_shape(path, &[None, Some(3)])?;
    Ok(a.data.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
}

fn peers(args: &Args, cloud: &Path, labels: &Path, kmeans: &str) -> anyhow::Result<BTreeMap<String, Histogram<u64>>> {
    let py = Path::new(".venv/bin/python");
    let out = Command::new(py)
        .arg("bench/python/peers.py")
        .arg("--cloud")
        .arg(cloud)
        .arg("--labels")
        .arg(labels)
        .args(["--kmeans", kmeans, "--reps", &args.peer_reps.to_string(), "--n-init", &args.n_init.to_string()])
        .env("OMP_NUM_THREADS", "1")
        .env("OPENBLAS_NUM_THREADS", "1")
        .env("MKL_NUM_THREADS", "1")
        .output()
        .context("running bench/python/peers.py (make bench installs the peers)")?;
    if !out.status.success() {
        anyhow::bail!("peers.py failed: {}", String::from_utf8_lossy(&out.stderr));
    }
    let v: serde_json::Value = serde_json::from_slice(&out.stdout)?;
    let mut res = BTreeMap::new();
    for (k, times) in v.as_object().context("json")? {
        match times.as_array() {
            Some(ts) => {
                let mut h = hist();
                for t in ts {
                    h.saturating_record(t.as_u64().unwrap_or(0).max(1));
                }
                res.insert(k.clone(), h);
            }
            None => eprintln!("peer {k}: {times}"),
        }
    }
    Ok(res)
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    if let Some(s) = args.strides.iter().find(|&&s| !matches!(s, 1 | 2)) {
        anyhow::bail!("--strides: {s} is not 1 or 2 (perception.pixel_stride)");
    }
    pin_one_core();
    let params = ClusterParams { kmeans_n_init: args.n_init, ..ClusterParams::default() };
    if let Some(name) = &args.only_dbscan {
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
        row(name, "ours dbscan", &h);
        return Ok(());
    }
    let tmp = tempfile::tempdir()?;
    println!(
        "perception benchmark: one core (CPU 1), eps {} m, min_samples {}, N_k {}, k-means n_init {}",
        params.eps_m, params.min_samples, params.n_keypoints, params.n_init_label()
    );
    println!("{:<11} {:<22} {:>6} {:>11} {:>11} {:>11}", "input", "stage", "count", "p50", "p99", "max");
    let mut ratio_lines = Vec::new();
    let names: &[&str] = if args.only_frame { &[] } else { &["5k", "20k", "60k", "native640"] };
    for &name in names {
        let path = args.clouds.join(format!("rope_{name}.npy"));
        let cloud = load(&path)?;
        let mut c = RopeClusterer::new(cloud.len());
        let mut kps = Keypoints::default();
        let (mut hd, mut hk, mut hs, mut ht) = (hist(), hist(), hist(), hist());
        let reps = if cloud.len() > 30_000 { args.reps / 4 } else { args.reps }.max(5);
        for i in 0..reps + 3 {
            let t0 = rt_config::clock::monotonic_ns();
            c.run(&cloud, &params, &mut kps)?;
            let t = rt_config::clock::monotonic_ns() - t0;
            if i >= 3 {
                let st = c.times();
                hd.saturating_record(st.dbscan_ns.max(1));
                hk.saturating_record(st.kmeans_ns.max(1));
                hs.saturating_record(st.svd_ns.max(1));
                ht.saturating_record(t.max(1));
            }
        }
        row(name, "ours dbscan", &hd);
        row(name, "ours kmeans", &hk);
        row(name, "ours svd", &hs);
        row(name, "ours total", &ht);
        if !args.no_peers {
            let labels = tmp.path().join(format!("{name}_labels.npy"));
            hitch_npy::write::<i32>(&labels, &[cloud.len()], c.labels(cloud.len()))?;
            let mut per: BTreeMap<i32, usize> = BTreeMap::new();
            for &cl in &kps.cluster[..kps.count] {
                *per.entry(cl).or_default() += 1;
            }
            let spec: Vec<String> = per.iter().map(|(c, k)| format!("{c}:{k}")).collect();
            match peers(&args, &path, &labels, &spec.join(",")) {
                Ok(p) => {
                    for (k, h) in &p {
                        row(name, k, h);
                    }
                    let ours = hd.value_at_quantile(0.5) as f64;
                    for k in ["sklearn_dbscan", "pypi_dbscan", "open3d_dbscan"] {
                        if let Some(h) = p.get(k) {
                            ratio_lines.push(format!(
                                "{name}: {k} p50 / ours dbscan p50 = {:.1}×",
                                h.value_at_quantile(0.5) as f64 / ours
                            ));
                        }
                    }
                    if let Some(h) = p.get("sklearn_kmeans") {
                        ratio_lines.push(format!(
                            "{name}: sklearn_kmeans p50 / ours kmeans p50 = {:.1}×",
                            h.value_at_quantile(0.5) as f64 / hk.value_at_quantile(0.5) as f64
                        ));
                    }
                }
                Err(e) => eprintln!("peers on {name}: {e:#}"),
            }
        }
    }

    // A whole 640×480 frame: segmentation → cloud → keypoints + axes, at each pixel stride (1 =
    // every pixel; `perception.pixel_stride`), each later stride's keypoints judged on the first
    // stride's cloud.
    let mut first: Option<(usize, Vec<[f32; 3]>, Vec<[f32; 3]>)> = None;
    for &stride in &args.strides {
        let (kp, cloud) = frame_bench(&args, stride)?;
        match &first {
            None => first = Some((stride, kp, cloud)),
            Some((s0, kp0, cloud0)) => {
                // Keypoints are a k-means optimum, not unique (centres can slide along the rope),
                // so they are compared by what they are for: the inertia of the first stride's
                // cloud about each set, and its farthest point from the nearest keypoint.
                let (i0, far0) = cover(cloud0, kp0);
                let (i1, far1) = cover(cloud0, &kp);
                println!(
                    "stride {stride} vs {s0}: inertia of the stride-{s0} cloud {:+.2} %, farthest point from a keypoint {:.1} vs {:.1} mm",
                    100.0 * (i1 / i0 - 1.0),
                    far1 * 1e3,
                    far0 * 1e3
                );
            }
        }
    }
    for l in ratio_lines {
        println!("{l}");
    }
    Ok(())
}

/// The synthetic frame at `stride`; returns its keypoints and rope cloud.
fn frame_bench(args: &Args, stride: usize) -> anyhow::Result<(Vec<[f32; 3]>, Vec<[f32; 3]>)> {
    let cfg = rt_config::PerceptionConfig { kmeans_n_init: args.n_init, pixel_stride: stride, ..Default::default() };
    let mut est = RopeEstimator::new(&cfg);
    // SAFETY: all-zero is a valid RgbdFrameV2 (plain data); 1.5 MB lives on the heap.
    let mut frame: Box<RgbdFrameV2> = unsafe { Box::new_zeroed().assume_init() };
    let mut rgb = vec![0u8; IMAGE_PIXELS * 3];
    let mut depth = vec![0u16; IMAGE_PIXELS];
    hitch_capture::synthetic::render(1, 0, &mut rgb, &mut depth);
    let meta = shared_types::FrameMeta {
        t_capture_ns: 1,
        t_device_ns: 1,
        depth_unit_m: hitch_capture::synthetic::DEPTH_UNIT_M,
        flags: RgbdFrameV2::FLAG_POSE_VALID,
        intrinsics: hitch_capture::synthetic::intrinsics(),
        base_from_camera: hitch_capture::synthetic::base_from_camera(),
    };
    {
        let dst = unsafe { &mut *(frame.as_mut() as *mut RgbdFrameV2 as *mut core::mem::MaybeUninit<RgbdFrameV2>) };
        RgbdFrameV2::write_into(dst, &meta, &rgb, &depth).map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    // SAFETY: all-zero is a valid KeypointSetV2.
    let mut out: Box<KeypointSetV2> = unsafe { Box::new_zeroed().assume_init() };
    let (mut hseg, mut hd, mut hk, mut hs, mut ht) = (hist(), hist(), hist(), hist(), hist());
    for i in 0..args.reps + 3 {
        let t = est.estimate(&frame, &mut out);
        if out.status_code() != shared_types::KeypointStatus::Valid {
            anyhow::bail!("synthetic frame gave {:?}: {}", out.status_code(), out.detail);
        }
        if i >= 3 {
            hseg.saturating_record(t.segment_ns.max(1));
            hd.saturating_record(t.dbscan_ns.max(1));
            hk.saturating_record(t.kmeans_ns.max(1));
            hs.saturating_record(t.svd_ns.max(1));
            ht.saturating_record(t.total_ns.max(1));
        }
    }
    let name = format!("frame/{stride}({}p)", out.rope_point_count);
    row(&name, "ours segment", &hseg);
    row(&name, "ours dbscan", &hd);
    row(&name, "ours kmeans", &hk);
    row(&name, "ours svd", &hs);
    row(&name, "ours total", &ht);
    Ok((out.positions_base_m[..out.count as usize].to_vec(), est.cloud().to_vec()))
}

trait NInitLabel {
    fn n_init_label(&self) -> usize;
}
impl NInitLabel for ClusterParams {
    fn n_init_label(&self) -> usize {
        self.kmeans_n_init
    }
}

//! Perception on one core (CPU 1): our DBSCAN → K-means → SVD on the shared rope clouds (5k, 20k,
//! 60k points and a native 640×480 frame's cloud) and a whole 640×480 RGB-D frame → keypoints +
//! axes, beside scikit-learn DBSCAN and KMeans, the PyPI `dbscan` package and Open3D
//! `cluster_dbscan` (bench/python/peers.py) on the same clouds, in the same run.

use crate::harness::{Results, Series};
use crate::Opts;
use anyhow::Context as _;
use hitch_perception::keypoints::{cover, ClusterParams, Keypoints, RopeClusterer};
use hitch_perception::RopeEstimator;
use serde_json::Map;
use shared_types::{KeypointSetV2, RgbdFrameV2, IMAGE_PIXELS};
use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

pub fn pin_one_core() {
    let r = rt_config::rt::apply(&rt_config::RtConfig { priority: 0, cpus: vec![1], lock_memory: false });
    for w in r.warnings {
        eprintln!("warning: {w}");
    }
}

pub fn load(path: &Path) -> anyhow::Result<Vec<[f32; 3]>> {
    let a = hitch_npy::read::<f32>(path)?;
    a.expect_shape(path, &[None, Some(3)])?;
    Ok(a.data.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
}

/// The peers' per-repetition times (ns) by (stage, impl), or why a peer did not run.
fn peers(opts: &Opts, cloud: &Path, labels: &Path, kmeans: &str, reps: usize, n_init: usize) -> anyhow::Result<(BTreeMap<(String, String), Vec<u64>>, Vec<(String, String)>)> {
    let out = Command::new(&opts.python)
        .arg("bench/python/peers.py")
        .arg("--cloud")
        .arg(cloud)
        .arg("--labels")
        .arg(labels)
        .args(["--kmeans", kmeans, "--reps", &reps.to_string(), "--n-init", &n_init.to_string()])
        .env("OMP_NUM_THREADS", "1")
        .env("OPENBLAS_NUM_THREADS", "1")
        .env("MKL_NUM_THREADS", "1")
        .output()
        .with_context(|| format!("running {} bench/python/peers.py", opts.python.display()))?;
    if !out.status.success() {
        anyhow::bail!("peers.py failed: {}", String::from_utf8_lossy(&out.stderr));
    }
    let v: serde_json::Value = serde_json::from_slice(&out.stdout)?;
    let mut times = BTreeMap::new();
    let mut missing = Vec::new();
    for (k, t) in v.as_object().context("peers.py: not a JSON object")? {
        let (stage, imp) = match k.as_str() {
            "sklearn_dbscan" => ("dbscan", "sklearn"),
            "sklearn_kmeans" => ("kmeans", "sklearn"),
            "pypi_dbscan" | "pypi_dbscan_error" => ("dbscan", "pypi-dbscan"),
            "open3d_dbscan" | "open3d_error" => ("dbscan", "open3d"),
            _ => continue,
        };
        match t.as_array() {
            Some(ts) => {
                times.insert((stage.to_string(), imp.to_string()), ts.iter().map(|x| x.as_u64().unwrap_or(1)).collect());
            }
            None => missing.push((imp.to_string(), format!("not installed ({}; make bench installs scripts/bench-requirements.txt)", t.as_str().unwrap_or("?").lines().next().unwrap_or("")))),
        }
    }
    Ok((times, missing))
}

pub fn run(res: &mut Results, opts: &Opts) -> anyhow::Result<()> {
    pin_one_core();
    let n_init = 10;
    let params = ClusterParams { kmeans_n_init: n_init, ..ClusterParams::default() };
    let (clouds, reps, peer_reps, strides): (&[&str], usize, usize, &[usize]) =
        if opts.quick { (&["5k", "20k"], 20, 3, &[1]) } else { (&["5k", "20k", "60k", "native640"], 40, 3, &[1, 2]) };
    let k = opts.repeat("perception");
    res.notes.push(format!(
        "perception: one core (CPU 1), eps {} m, min_samples {}, N_k {}, k-means n_init {n_init}; per round ours {reps} runs per cloud (¼ above 30k points), peers {peer_reps} after one warm-up run, all on CPU 1{}",
        params.eps_m,
        params.min_samples,
        params.n_keypoints,
        if k > 1 { format!("; INJECTED SLOWDOWN: ours runs {k}× per sample") } else { String::new() }
    ));
    let tmp = tempfile::tempdir()?;
    for &name in clouds {
        let path = opts.clouds.join(format!("rope_{name}.npy"));
        let cloud = load(&path)?;
        let mut c = RopeClusterer::new(cloud.len());
        let mut kps = Keypoints::default();
        let (mut hd, mut hk, mut hs, mut ht) = (Series::new(), Series::new(), Series::new(), Series::new());
        let reps = if cloud.len() > 30_000 { reps / 4 } else { reps }.max(5);
        for i in 0..reps + 3 {
            let (mut d, mut km, mut sv) = (0, 0, 0);
            let t0 = rt_config::clock::monotonic_ns();
            for _ in 0..k {
                c.run(&cloud, &params, &mut kps)?;
                let st = c.times();
                (d, km, sv) = (d + st.dbscan_ns, km + st.kmeans_ns, sv + st.svd_ns);
            }
            let t = rt_config::clock::monotonic_ns() - t0;
            if i >= 3 {
                hd.record(d);
                hk.record(km);
                hs.record(sv);
                ht.record(t);
            }
        }
        let extra = || {
            let mut m = Map::new();
            m.insert("points".into(), cloud.len().into());
            m
        };
        res.add(&format!("perception/dbscan/{name}"), "ours", hd, extra());
        res.add(&format!("perception/kmeans/{name}"), "ours", hk, extra());
        res.add(&format!("perception/svd/{name}"), "ours", hs, extra());
        res.add(&format!("perception/cloud_total/{name}"), "ours", ht, extra());
        let labels = tmp.path().join(format!("{name}_labels.npy"));
        hitch_npy::write::<i32>(&labels, &[cloud.len()], c.labels(cloud.len()))?;
        let mut per: BTreeMap<i32, usize> = BTreeMap::new();
        for &cl in &kps.cluster[..kps.count] {
            *per.entry(cl).or_default() += 1;
        }
        let spec: Vec<String> = per.iter().map(|(c, k)| format!("{c}:{k}")).collect();
        let t0 = std::time::Instant::now();
        match peers(opts, &path, &labels, &spec.join(","), peer_reps, n_init) {
            Ok((times, missing)) => {
                let wall = t0.elapsed().as_secs_f64() / times.len().max(1) as f64;
                for ((stage, imp), ts) in times {
                    res.add(&format!("perception/{stage}/{name}"), &imp, Series::from_samples(&ts, wall), extra());
                }
                for (imp, why) in missing {
                    res.skip(&format!("perception/dbscan/{name}"), &imp, why);
                }
            }
            Err(e) => {
                for imp in ["sklearn", "pypi-dbscan", "open3d"] {
                    res.skip(&format!("perception/dbscan/{name}"), imp, format!("{e:#}"));
                }
            }
        }
        for imp in ["sklearn", "pypi-dbscan", "open3d"] {
            res.pair(&format!("perception/dbscan/{name}"), &format!("perception/dbscan/{name}"), imp);
        }
        res.pair(&format!("perception/kmeans/{name}"), &format!("perception/kmeans/{name}"), "sklearn");
    }
    // A whole 640×480 frame: segmentation → cloud → keypoints + axes, at each pixel stride, each
    // later stride's keypoints judged on the first stride's cloud.
    let mut first: Option<(usize, Vec<[f32; 3]>, Vec<[f32; 3]>)> = None;
    for &stride in strides {
        let (kp, cloud) = frame(res, opts, stride, reps, k)?;
        match &first {
            None => first = Some((stride, kp, cloud)),
            Some((s0, kp0, cloud0)) => {
                let (i0, far0) = cover(cloud0, kp0);
                let (i1, far1) = cover(cloud0, &kp);
                res.notes.push(format!(
                    "perception: stride {stride} vs {s0}: inertia of the stride-{s0} cloud {:+.2} %, farthest point from a keypoint {:.1} vs {:.1} mm",
                    100.0 * (i1 / i0 - 1.0),
                    far1 * 1e3,
                    far0 * 1e3
                ));
            }
        }
    }
    Ok(())
}

/// The synthetic frame at `stride`; returns its keypoints and rope cloud.
fn frame(res: &mut Results, opts: &Opts, stride: usize, reps: usize, k: u32) -> anyhow::Result<(Vec<[f32; 3]>, Vec<[f32; 3]>)> {
    let _ = opts;
    let cfg = rt_config::PerceptionConfig { kmeans_n_init: 10, pixel_stride: stride, ..Default::default() };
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
        // SAFETY: the frame is initialised (zeroed); write_into overwrites it in place.
        let dst = unsafe { &mut *(frame.as_mut() as *mut RgbdFrameV2 as *mut core::mem::MaybeUninit<RgbdFrameV2>) };
        RgbdFrameV2::write_into(dst, &meta, &rgb, &depth).map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    // SAFETY: all-zero is a valid KeypointSetV2.
    let mut out: Box<KeypointSetV2> = unsafe { Box::new_zeroed().assume_init() };
    let (mut hseg, mut hd, mut hk, mut hs, mut ht) = (Series::new(), Series::new(), Series::new(), Series::new(), Series::new());
    for i in 0..reps + 3 {
        let (mut a, mut b, mut c, mut d, mut e) = (0, 0, 0, 0, 0);
        for _ in 0..k {
            let t = est.estimate(&frame, &mut out);
            (a, b, c, d, e) = (a + t.segment_ns, b + t.dbscan_ns, c + t.kmeans_ns, d + t.svd_ns, e + t.total_ns);
        }
        if out.status_code() != shared_types::KeypointStatus::Valid {
            anyhow::bail!("synthetic frame gave {:?}: {}", out.status_code(), out.detail);
        }
        if i >= 3 {
            hseg.record(a);
            hd.record(b);
            hk.record(c);
            hs.record(d);
            ht.record(e);
        }
    }
    let mut m = Map::new();
    m.insert("rope_points".into(), out.rope_point_count.into());
    m.insert("pixel_stride".into(), stride.into());
    res.add(&format!("perception/frame/stride{stride}"), "ours", ht, m.clone());
    res.add(&format!("perception/frame/stride{stride}/segment"), "ours", hseg, m.clone());
    res.add(&format!("perception/frame/stride{stride}/dbscan"), "ours", hd, m.clone());
    res.add(&format!("perception/frame/stride{stride}/kmeans"), "ours", hk, m.clone());
    res.add(&format!("perception/frame/stride{stride}/svd"), "ours", hs, m);
    Ok((out.positions_base_m[..out.count as usize].to_vec(), est.cloud().to_vec()))
}

//! `perception.pixel_stride = 2` on the simulated cell's own frames (the committed demonstration
//! fixture, tests/fixtures/demos: wrist camera at the observation pose, ~0.9 m above the table):
//! every frame still gives a valid set of 20 keypoints over the same clusters, and they fit the
//! full-resolution rope cloud about as well as the full-resolution keypoints do.
//!
//! "About as well" is set by k-means itself, measured here on the same frames: the
//! full-resolution keypoints of five other k-means seeds spread round seed 0's inertia (up to
//! 1.020× on these 23 frames), and the decimated keypoints lie within 1.02× of seed 0 on average
//! (measured: 1.002×). On single frames decimation costs more than the seeds' spread: 1.057× on
//! the worst of these frames (1.027× on the 14 frames of an earlier fixture), so a frame may lie
//! at most 1.07× beyond its own seed spread — the reason the default world runs perception at
//! full resolution (configs/sim.toml). A cluster lost to decimation costs far more: 3.2× on a frame
//! of an earlier fixture when the cluster sizes were not scaled with the stride (the unit test
//! `a_small_cluster_survives_decimation` pins that scaling).

use hitch_npy::npz::read_member;
use hitch_perception::keypoints::cover;
use hitch_perception::RopeEstimator;
use rt_config::PerceptionConfig;
use shared_types::{CameraIntrinsics, FrameMeta, KeypointSetV2, KeypointStatus, Pose, RgbdFrameV2};
use std::path::{Path, PathBuf};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/demos")
}

/// A number from the fixture's episode.json (`"key": value`, first occurrence).
fn json_number(text: &str, key: &str) -> f64 {
    let at = text.find(&format!("\"{key}\"")).unwrap_or_else(|| panic!("{key} missing")) + key.len() + 2;
    let rest = text[at..].trim_start().trim_start_matches(':').trim_start();
    let end = rest.find(|c: char| !(c.is_ascii_digit() || c == '.' || c == '-' || c == 'e' || c == 'E' || c == '+')).unwrap_or(rest.len());
    rest[..end].parse().unwrap_or_else(|e| panic!("{key}: {e}"))
}

fn load(step: &Path, meta_json: &str) -> Box<RgbdFrameV2> {
    let rgb = read_member::<u8>(step, "rgb").unwrap();
    let depth = read_member::<u16>(step, "depth").unwrap();
    let m = read_member::<f64>(step, "base_from_camera").unwrap();
    let t = &m.data;
    let pose = Pose {
        rotation: [[t[0], t[1], t[2]], [t[4], t[5], t[6]], [t[8], t[9], t[10]]],
        translation_m: [t[3], t[7], t[11]],
    };
    let meta = FrameMeta {
        t_capture_ns: 1,
        t_device_ns: 1,
        depth_unit_m: json_number(meta_json, "depth_unit_m") as f32,
        flags: RgbdFrameV2::FLAG_POSE_VALID,
        intrinsics: CameraIntrinsics {
            fx_px: json_number(meta_json, "fx_px") as f32,
            fy_px: json_number(meta_json, "fy_px") as f32,
            cx_px: json_number(meta_json, "cx_px") as f32,
            cy_px: json_number(meta_json, "cy_px") as f32,
            ..Default::default()
        },
        base_from_camera: pose,
    };
    // SAFETY: all-zero is a valid RgbdFrameV2 (plain data).
    let mut f: Box<RgbdFrameV2> = unsafe { Box::new_zeroed().assume_init() };
    let dst = unsafe { &mut *(f.as_mut() as *mut RgbdFrameV2 as *mut core::mem::MaybeUninit<RgbdFrameV2>) };
    RgbdFrameV2::write_into(dst, &meta, &rgb.data, &depth.data).unwrap();
    f
}

fn inertia(cloud: &[[f32; 3]], kp: &KeypointSetV2) -> f64 {
    cover(cloud, &kp.positions_base_m[..kp.count as usize]).0
}

#[test]
fn decimated_sim_frames_give_keypoints_that_fit_the_full_resolution_cloud() {
    let mut full = RopeEstimator::new(&PerceptionConfig { pixel_stride: 1, ..PerceptionConfig::default() });
    let mut half = RopeEstimator::new(&PerceptionConfig { pixel_stride: 2, ..PerceptionConfig::default() });
    let others: Vec<RopeEstimator> = (1..=5).map(|seed| RopeEstimator::new(&PerceptionConfig { pixel_stride: 1, kmeans_seed: seed, ..PerceptionConfig::default() })).collect();
    let mut others = others;
    let mut frames = 0;
    let (mut worst_excess, mut worst, mut spread, mut sum) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    for ep in ["episode_0000", "episode_0001"] {
        let dir = fixture().join(ep);
        let meta = std::fs::read_to_string(dir.join("episode.json")).unwrap();
        let mut steps: Vec<PathBuf> = std::fs::read_dir(&dir)
            .unwrap()
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.extension().is_some_and(|x| x == "npz"))
            .collect();
        steps.sort();
        for step in steps {
            let f = load(&step, &meta);
            // SAFETY: all-zero is a valid KeypointSetV2.
            let (mut k1, mut k2): (Box<KeypointSetV2>, Box<KeypointSetV2>) =
                unsafe { (Box::new_zeroed().assume_init(), Box::new_zeroed().assume_init()) };
            full.estimate(&f, &mut k1);
            half.estimate(&f, &mut k2);
            let name = step.display();
            assert_eq!(k1.status_code(), KeypointStatus::Valid, "{name}: {}", k1.detail);
            assert_eq!(k2.status_code(), KeypointStatus::Valid, "{name}: {}", k2.detail);
            assert_eq!(k2.count, 20, "{name}");
            let quarter = k1.rope_point_count as f64 / 4.0;
            assert!((k2.rope_point_count as f64 - quarter).abs() < 0.2 * quarter, "{name}: {} of {}", k2.rope_point_count, k1.rope_point_count);
            let ratio = inertia(full.cloud(), &k2) / inertia(full.cloud(), &k1);
            eprintln!("{name}: {} → {} points, clusters {} → {}, inertia ratio {ratio:.4}", k1.rope_point_count, k2.rope_point_count, k1.cluster_count, k2.cluster_count);
            assert_eq!(k2.cluster_count, k1.cluster_count, "{name}: clusters");
            // k-means' own spread on this frame: other seeds at full resolution.
            let mut seed_worst = 1.0f64;
            for o in others.iter_mut() {
                // SAFETY: all-zero is a valid KeypointSetV2.
                let mut k: Box<KeypointSetV2> = unsafe { Box::new_zeroed().assume_init() };
                o.estimate(&f, &mut k);
                seed_worst = seed_worst.max(inertia(full.cloud(), &k) / inertia(full.cloud(), &k1));
            }
            spread = spread.max(seed_worst);
            worst_excess = worst_excess.max(ratio / seed_worst);
            worst = worst.max(ratio);
            sum += ratio;
            frames += 1;
        }
    }
    assert!(frames >= 10, "{frames} fixture frames");
    let mean = sum / frames as f64;
    eprintln!("decimated: worst {worst:.4}×, mean {mean:.4}×; other k-means seeds: up to {spread:.4}×; worst decimated ÷ its frame's seed spread {worst_excess:.4}");
    assert!(worst_excess <= 1.07 && mean <= 1.02, "decimated keypoints' inertia on the full cloud: worst {worst:.4}× ({worst_excess:.4}× its frame's seed spread), mean {mean:.4}×");
}

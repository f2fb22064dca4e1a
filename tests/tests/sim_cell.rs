//! The full process set on the simulated cell: `hitch up` starts hitch-sim (MuJoCo rope, UR
//! controller on RTDE, wrist camera) with capture's `sim` source; perception turns the rendered
//! frames into keypoints that lie on the simulator's ground-truth rope centreline — which checks
//! the camera model, the hand-eye pose, the frame's pose at capture and perception's geometry
//! end to end.

use hitch_bus::testing::TestDomain;
use hitch_bus::Bus;
use hitch_tests::{launch, logs, terminate, write_config};
use nalgebra::Point3;
use shared_types::{services, KeypointSetV2, KeypointStatus, ProcessId, SimGroundTruthV2};
use std::time::{Duration, Instant};

fn distance_to_polyline(p: &Point3<f64>, line: &[Point3<f64>]) -> f64 {
    line.windows(2).map(|w| hitch_sim::world::point_segment_distance(p, &w[0], &w[1])).fold(f64::INFINITY, f64::min)
}

#[test]
fn keypoints_from_the_rendered_camera_lie_on_the_ground_truth_rope() {
    let domain = TestDomain::new("simcell");
    let tmp = tempfile::tempdir().unwrap();
    let sim = format!(
        "\n[sim]\nenabled = true\nbind_ip = \"127.0.0.42\"\ncamera_rate_hz = 5.0\nmujoco_plugin_dir = \"{}\"\n",
        concat!(env!("CARGO_MANIFEST_DIR"), "/../.native/mujoco_plugin")
    );
    let cfg = write_config(tmp.path(), &domain.cfg, &tmp.path().join("rec"), 15.0, &sim);
    let text = std::fs::read_to_string(&cfg).unwrap().replace("source = \"replay\"", "source = \"sim\"");
    std::fs::write(&cfg, text).unwrap();
    let run_dir = tmp.path().join("run");
    let tap = Bus::open(&domain.cfg, "simcell-tap", ProcessId::Tool).unwrap();
    let kp_sub = tap.subscriber::<KeypointSetV2>(services::KEYPOINTS).unwrap();
    let gt_sub = tap.subscriber::<SimGroundTruthV2>(services::SIM_GROUND_TRUTH).unwrap();
    let mut up = launch(&cfg, &run_dir);

    let mut truth: Option<Vec<Point3<f64>>> = None;
    let mut checked = 0;
    let mut worst_m = 0.0f64;
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(60) && checked < 5 {
        std::thread::sleep(Duration::from_millis(5));
        while let Some(g) = gt_sub.receive().unwrap() {
            let n = g.centreline_count as usize;
            assert!(n > 10 && n <= shared_types::SIM_CENTRELINE_CAP);
            assert!(g.min_segment_distance_m > 0.8 * g.rope_diameter_m, "rope interpenetrates at rest");
            truth = Some(g.centreline_m[..n].iter().map(|p| Point3::new(p[0] as f64, p[1] as f64, p[2] as f64)).collect());
        }
        while let Some(k) = kp_sub.receive().unwrap() {
            let Some(line) = truth.as_ref() else { continue };
            assert_eq!(k.status_code(), KeypointStatus::Valid, "{:?}", k.detail);
            assert_eq!(k.count, 20);
            for p in &k.positions_base_m[..20] {
                let d = distance_to_polyline(&Point3::new(p[0] as f64, p[1] as f64, p[2] as f64), line);
                worst_m = worst_m.max(d);
                // Keypoints are cluster centroids of the visible rope surface: within a rope
                // diameter of the centreline, never off it.
                assert!(d < 0.010, "keypoint {p:?} is {d:.4} m from the ground-truth rope\n{}", logs(&run_dir));
            }
            checked += 1;
        }
    }
    let (_, status) = terminate(&mut up, Duration::from_secs(10));
    assert!(checked >= 5, "only {checked} keypoint sets checked\n{}", logs(&run_dir));
    assert!(status.is_some_and(|s| s.success()), "{}", logs(&run_dir));
    eprintln!("worst keypoint distance to the ground-truth centreline: {:.2} mm", worst_m * 1e3);
}

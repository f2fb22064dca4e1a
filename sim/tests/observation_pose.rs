//! The observation poses of the shipped configs: from each, the wrist camera looks straight down
//! and sees the whole area the initial rope is steered into (`world::VIEW_CENTRE` ± `VIEW_HALF_M`
//! on the table), so no seed starts with rope outside the image.

use hitch_sim::world::{VIEW_CENTRE, VIEW_HALF_M};
use hitch_sim::wrist_camera::{base_from_camera, intrinsics};
use nalgebra::{Point3, Vector3};
use std::path::Path;

fn pose_of(config: &str) -> [f64; 6] {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    rt_config::Config::load(&root.join(config)).unwrap().sim.q_initial_rad
}

#[test]
fn every_shipped_observation_pose_sees_the_initial_rope_area_from_above() {
    let k = intrinsics();
    for config in ["configs/sim.toml", "configs/sim_clear_view.toml"] {
        let cam = base_from_camera(&hitch_sim::robot_model(), &pose_of(config));
        // The optical axis points down.
        let axis = cam.rotation * Vector3::z();
        assert!(axis.z < -0.999, "{config}: optical axis {axis:?}");
        for sx in [-1.0, 1.0] {
            for sy in [-1.0, 1.0] {
                let p = Point3::new(VIEW_CENTRE[0] + sx * VIEW_HALF_M[0], VIEW_CENTRE[1] + sy * VIEW_HALF_M[1], 0.0);
                let c = cam.inverse_transform_point(&p);
                let (fx, fy, cx, cy) = (k.fx_px as f64, k.fy_px as f64, k.cx_px as f64, k.cy_px as f64);
                let (u, v) = (fx * c.x / c.z + cx, fy * c.y / c.z + cy);
                assert!(c.z > 0.0 && (0.0..640.0).contains(&u) && (0.0..480.0).contains(&v), "{config}: corner {p:?} at ({u:.0}, {v:.0}) px");
            }
        }
    }
}

#[test]
fn the_clear_view_camera_is_higher_and_nearer_the_pole() {
    let m = hitch_sim::robot_model();
    let (a, b) = (base_from_camera(&m, &pose_of("configs/sim.toml")), base_from_camera(&m, &pose_of("configs/sim_clear_view.toml")));
    let d = b.translation.vector - a.translation.vector;
    assert!((d - Vector3::new(0.0, 0.10, 0.15)).norm() < 1e-6, "{d:?}");
}

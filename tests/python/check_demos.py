"""Reads a robohitch demonstration dataset with json + numpy only (docs/demos-format.md) and
checks it is complete and self-consistent. Exit 0 and one summary line, or exit 1 naming what
is wrong. Usage: check_demos.py DIR"""
import json
import math
import sys
from pathlib import Path

import numpy as np


def fail(msg):
    print(f"FAIL: {msg}")
    sys.exit(1)


def main(root: Path):
    m = json.loads((root / "manifest.json").read_text())
    if m.get("format") != "robohitch-demos" or m.get("version") != 2:
        fail(f"manifest format/version {m.get('format')} {m.get('version')}")
    n_steps = 0
    for e in m["episodes"]:
        d = root / e["dir"]
        ep = json.loads((d / "episode.json").read_text())
        sp = ep["action_space"]
        nr = sp["rotation_bins"]
        cell_px, (u0, v0), (cw, ch) = sp["place_cell_px"], sp["place_origin_px"], sp["place_cells"]
        steps = ep["steps"]
        if len(steps) != e["actions"] + 1:
            fail(f"{e['dir']}: {len(steps)} steps for {e['actions']} actions")
        for i, s in enumerate(steps):
            z = np.load(d / s["observation"])
            rgb, depth, kp = z["rgb"], z["depth"], z["keypoints"]
            if rgb.shape != (480, 640, 3) or rgb.dtype != np.uint8:
                fail(f"{e['dir']} step {i}: rgb {rgb.shape} {rgb.dtype}")
            if depth.shape != (480, 640) or depth.dtype != np.uint16:
                fail(f"{e['dir']} step {i}: depth {depth.shape} {depth.dtype}")
            if kp.dtype != np.float32 or kp.shape[1:] != (3,) or z["keypoint_pixels"].shape != (kp.shape[0], 2):
                fail(f"{e['dir']} step {i}: keypoints {kp.shape} {kp.dtype}")
            T = z["base_from_camera"]
            if T.shape != (4, 4) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9):
                fail(f"{e['dir']} step {i}: base_from_camera is not a rigid transform")
            last = i == len(steps) - 1
            if s["done"] != last or (s["action"] is None) != last:
                fail(f"{e['dir']} step {i}: done {s['done']} action {s['action'] is not None}")
            if last:
                continue
            a = s["action"]
            if not a["quantized"]:
                fail(f"{e['dir']} step {i}: the action is not in the policy's action space: {a['quantize_error']}")
            dist = np.linalg.norm(kp.astype(np.float64) - np.array(a["expert_pick_m"]), axis=1)
            if a["pick_index"] != int(np.argmin(dist)):
                fail(f"{e['dir']} step {i}: pick_index {a['pick_index']} is not the nearest keypoint {int(np.argmin(dist))}")
            if a["pick_flagged"] != bool(dist.min() > 0.02):
                fail(f"{e['dir']} step {i}: pick_flagged inconsistent with {dist.min():.4f} m")
            # The arm grasped the keypoint, pick_depth_m below it.
            want = kp[a["pick_index"]].astype(np.float64) - np.array([0.0, 0.0, sp["pick_depth_m"]])
            if not np.allclose(a["pick_m"], want, atol=1e-6):
                fail(f"{e['dir']} step {i}: pick_m {a['pick_m']} is not keypoint {a['pick_index']} less pick_depth_m")
            # θ executed is the bin's centre (bins centred on -90°, ..., 90°), the bin nearest the expert's θ.
            b = a["rotation_bin"]
            centre = -math.pi / 2 + b * math.pi / (nr - 1)
            nearest = int(round((a["expert_theta_rad"] + math.pi / 2) / (math.pi / (nr - 1))))
            if not 0 <= b < nr or abs(a["theta_rad"] - centre) > 1e-9 or b != min(max(nearest, 0), nr - 1):
                fail(f"{e['dir']} step {i}: theta {a['theta_rad']} bin {b} (expert {a['expert_theta_rad']})")
            # The place pixel is its cell's centre, and the place point is where this camera's
            # ray through it meets the place plane.
            row, col = a["place_cell"]
            uv_c = (u0 + (col + 0.5) * cell_px, v0 + (row + 0.5) * cell_px)
            if not (0 <= row < ch and 0 <= col < cw) or not np.allclose(uv_c, a["place_pixel_uv"], atol=1e-9):
                fail(f"{e['dir']} step {i}: place cell {a['place_cell']} vs pixel {a['place_pixel_uv']}")
            K = ep["image"]["intrinsics"]
            p = np.linalg.inv(T) @ np.array(a["place_m"] + [1.0])
            uv = (K["fx_px"] * p[0] / p[2] + K["cx_px"], K["fy_px"] * p[1] / p[2] + K["cy_px"])
            if not np.allclose(uv, a["place_pixel_uv"], atol=0.05):
                fail(f"{e['dir']} step {i}: place point seen at {uv}, its cell's centre is {a['place_pixel_uv']}")
            if abs(a["place_m"][2] - (sp["table_z_m"] + sp["place_height_m"])) > 1e-9:
                fail(f"{e['dir']} step {i}: place height {a['place_m'][2]}")
            n_steps += 1
        if e["formed"] != bool(steps[-1]["checker"]["half_hitch"] and steps[-1]["checker"]["valid"]):
            fail(f"{e['dir']}: formed {e['formed']} but the last checker state says otherwise")
    print(f"ok: {len(m['episodes'])} episodes, {n_steps} labelled steps")


if __name__ == "__main__":
    main(Path(sys.argv[1]))

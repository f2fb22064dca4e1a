#!/usr/bin/env python3
"""The visual log of a run directory (`hitch rerun RUN_DIR`): a Rerun `.rrd` with, for every
decision of the policy on the timeline `decision` (and `capture_time`, the frame's
CLOCK_MONOTONIC capture time), the RGB frame and depth image it was decided on, the camera
(intrinsics and base-frame pose), the cloud deprojected from the depth, the 20 keypoints (3D and
in the image), the chosen action (pick, place, the arrow between them), the policy's overlay, and
the latency scalars (inference time, observation age) beside the policy's confidences. Static: the
run's latency summary, outcome and verdict. Off the real-time path: it only reads files the run
wrote (`inference/decisions.jsonl`, `inference/obs_NNN_rgb.png`, `inference/obs_NNN_depth.npy`,
`inference/step_NNN.png`).

    python scripts/rerun_log.py RUN_DIR [--out RUN_DIR/run.rrd] [--latency-report FILE]
"""
import argparse
import json
import os
import sys

import numpy as np
import rerun as rr
from PIL import Image

W, H = 640, 480
CLOUD_STRIDE = 4


def decisions(run_dir):
    path = os.path.join(run_dir, "inference", "decisions.jsonl")
    if not os.path.isfile(path):
        raise SystemExit(f"rerun_log: {path} not found: not a run directory of the policy (hitch up --action-source model)")
    out = []
    for n, line in enumerate(open(path), 1):
        line = line.strip()
        if not line:
            continue
        try:
            d = json.loads(line)
            d["observation"]["keypoints_m"]  # noqa: B018 - a line without its observation is skipped
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            print(f"rerun_log: {path}:{n}: skipped ({e})", file=sys.stderr)
            continue
        out.append(d)
    return out


def cloud(depth, unit_m, k, rot, t, rgb):
    fx, fy, cx, cy = k
    v, u = np.mgrid[0:H:CLOUD_STRIDE, 0:W:CLOUD_STRIDE]
    z = depth[::CLOUD_STRIDE, ::CLOUD_STRIDE].astype(np.float64) * unit_m
    ok = z > 0
    pc = np.stack([(u[ok] + 0.5 - cx) / fx * z[ok], (v[ok] + 0.5 - cy) / fy * z[ok], z[ok]], axis=1)
    pb = pc @ np.asarray(rot).T + np.asarray(t)
    return pb.astype(np.float32), rgb[::CLOUD_STRIDE, ::CLOUD_STRIDE][ok]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("--out")
    ap.add_argument("--latency-report", help="the run's latency summary (hitch latency RUN_DIR)")
    a = ap.parse_args()
    out = a.out or os.path.join(a.run_dir, "run.rrd")
    steps = decisions(a.run_dir)
    rec = rr.RecordingStream("robohitch", recording_id=os.path.basename(os.path.abspath(a.run_dir)))
    rec.save(out)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    for name, fn in [("run/outcome", "outcome.json"), ("run/verdict", "verdict.json")]:
        p = os.path.join(a.run_dir, fn)
        if os.path.isfile(p):
            rec.log(name, rr.TextDocument(open(p).read(), media_type="text/markdown" if fn.endswith(".md") else "text/plain"), static=True)
    if a.latency_report and os.path.isfile(a.latency_report):
        rec.log("run/latency_summary", rr.TextDocument(open(a.latency_report).read()), static=True)
    inf = os.path.join(a.run_dir, "inference")
    logged = 0
    for d in steps:
        step, o = d["step"], d["observation"]
        rec.set_time("decision", sequence=step)
        rec.set_time("capture_time", duration=o["t_capture_ns"] * 1e-9)
        rot, t = o["base_from_camera_rotation"], o["base_from_camera_translation_m"]
        fx, fy, cx, cy = o["intrinsics_px"]
        rec.log("world/camera", rr.Transform3D(translation=t, mat3x3=rot))
        rec.log("world/camera", rr.Pinhole(focal_length=[fx, fy], principal_point=[cx, cy], width=W, height=H))
        rgb_path = os.path.join(inf, f"obs_{step:03d}_rgb.png")
        depth_path = os.path.join(inf, f"obs_{step:03d}_depth.npy")
        rgb = np.asarray(Image.open(rgb_path).convert("RGB")) if os.path.isfile(rgb_path) else None
        if rgb is not None:
            rec.log("world/camera/rgb", rr.Image(rgb))
        if os.path.isfile(depth_path) and rgb is not None:
            depth = np.load(depth_path)
            unit = float(o["depth_unit_m"])
            rec.log("world/camera/depth", rr.DepthImage(depth, meter=1.0 / unit))
            pts, cols = cloud(depth, unit, o["intrinsics_px"], rot, t, rgb)
            rec.log("world/cloud", rr.Points3D(pts, colors=cols, radii=0.0015))
        kp = np.asarray(o["keypoints_m"], dtype=np.float32)
        probs = np.asarray(d.get("pick_probs") or [0.0] * len(kp), dtype=np.float32)
        heat = np.stack([255 * probs / max(probs.max(), 1e-9), 80 * np.ones_like(probs), 255 * (1 - probs / max(probs.max(), 1e-9))], axis=1).astype(np.uint8)
        labels = [f"{i}" for i in range(len(kp))]
        rec.log("world/keypoints", rr.Points3D(kp, colors=heat, radii=0.004, labels=labels))
        rec.log("world/camera/rgb/keypoints", rr.Points2D(np.asarray(o["keypoint_uv"], dtype=np.float32), colors=heat, radii=3.0, labels=labels))
        if d.get("pick_m") and d.get("place_m"):
            p0, p1 = np.asarray(d["pick_m"]), np.asarray(d["place_m"])
            rec.log("world/action/pick", rr.Points3D([p0], colors=[[255, 60, 60]], radii=0.008))
            rec.log("world/action/place", rr.Points3D([p1], colors=[[60, 255, 60]], radii=0.008))
            rec.log("world/action/move", rr.Arrows3D(origins=[p0], vectors=[p1 - p0], colors=[[255, 200, 0]]))
        if d.get("place_uv"):
            rec.log("world/camera/rgb/place", rr.Points2D([d["place_uv"]], colors=[[60, 255, 60]], radii=6.0))
        what = "done" if d.get("done") else f"pick {d.get('pick_index')} θ {d.get('theta_deg')}° place px {d.get('place_uv')}"
        rec.log("log/decisions", rr.TextLog(f"step {step}: {what} (done p {d.get('done_prob', 0):.3f}; action seq {d.get('action_seq')}; outcome {d.get('outcome')})"))
        overlay = os.path.join(inf, f"step_{step:03d}.png")
        if os.path.isfile(overlay):
            rec.log("policy/overlay", rr.Image(np.asarray(Image.open(overlay).convert("RGB"))))
        rec.log("latency/infer_ms", rr.Scalars([float(d["infer_ms"])]))
        rec.log("latency/input_age_ms", rr.Scalars([float(d["input_age_ms"])]))
        rec.log("policy/done_prob", rr.Scalars([float(d.get("done_prob") or 0.0)]))
        if d.get("place_prob") is not None:
            rec.log("policy/place_prob", rr.Scalars([float(d["place_prob"])]))
        logged += 1
    rec.flush()
    print(f"rerun_log: {logged} decisions of {a.run_dir} → {out}")


if __name__ == "__main__":
    main()

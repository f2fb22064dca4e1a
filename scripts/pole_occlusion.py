#!/usr/bin/env python3
"""How much of the rope the pole hides from the wrist camera, from recorded episodes
(docs/demos-format.md) and for camera positions shifted from the recorded one.

For every step, each vertex of the ground-truth centreline (and the expert's pick point) is
tested against the pole cylinder along the ray from the camera, and against the image bounds;
the camera keeps its recorded orientation and moves by each offset (base frame, m).

usage: scripts/pole_occlusion.py DIR [DIR ...] [--pole-height-m 0.25] [--offset DX,DY,DZ ...]
DIR: a `hitch demos` output directory (its episode_NNNN/) or one episode directory.
"""
import argparse
import glob
import json
import os

import numpy as np


def hidden(cam, pts, pole_xy, radius, z0, z1):
    """True where the segment cam → point meets the solid pole before the point."""
    d = pts - cam
    cx, cy = cam[0] - pole_xy[0], cam[1] - pole_xy[1]
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = 2 * (cx * d[:, 0] + cy * d[:, 1])
    c = cx * cx + cy * cy - radius * radius
    disc = b * b - 4 * a * c
    ok = disc > 0
    sq = np.sqrt(np.where(ok, disc, 0.0))
    out = np.zeros(len(pts), bool)
    with np.errstate(divide="ignore", invalid="ignore"):
        for t in ((-b - sq) / (2 * a), (-b + sq) / (2 * a)):
            z = cam[2] + t * d[:, 2]
            out |= ok & (t > 0) & (t < 0.98) & (z >= z0) & (z <= z1)
        t = (z1 - cam[2]) / d[:, 2]
        x = cam[0] + t * d[:, 0] - pole_xy[0]
        y = cam[1] + t * d[:, 1] - pole_xy[1]
        out |= (t > 0) & (t < 0.98) & (x * x + y * y <= radius * radius)
    return out


def in_view(base_from_camera, pts, k, w, h):
    rot, t = base_from_camera[:3, :3], base_from_camera[:3, 3]
    pc = (pts - t) @ rot
    with np.errstate(divide="ignore", invalid="ignore"):
        u = k["fx_px"] * pc[:, 0] / pc[:, 2] + k["cx_px"]
        v = k["fy_px"] * pc[:, 1] / pc[:, 2] + k["cy_px"]
    return (pc[:, 2] > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)


def episodes(dirs):
    for d in dirs:
        if os.path.isfile(os.path.join(d, "episode.json")):
            yield d
        else:
            yield from sorted(glob.glob(os.path.join(d, "episode_*")))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dirs", nargs="+")
    ap.add_argument("--pole-height-m", type=float, default=0.25)
    ap.add_argument("--end-m", type=float, default=0.10, help="the working end's stretch, m")
    ap.add_argument("--offset", action="append", default=[], help="DX,DY,DZ m (repeatable; 0,0,0 always)")
    a = ap.parse_args()
    offsets = [(0.0, 0.0, 0.0)] + [tuple(float(x) for x in o.split(",")) for o in a.offset]
    rows = {o: [] for o in offsets}
    n_eps = 0
    for ep in episodes(a.dirs):
        js = json.load(open(os.path.join(ep, "episode.json")))
        n_eps += 1
        k, w, h = js["image"]["intrinsics"], js["image"]["width_px"], js["image"]["height_px"]
        pole = js["scenario"]["pole"]
        pxy, r = np.array(pole["xy_m"]), pole["radius_m"]
        z0 = js["action_space"]["table_z_m"]
        z1 = z0 + a.pole_height_m
        for st in js["steps"]:
            z = np.load(os.path.join(ep, st["observation"]))
            pts, cam_t = z["centreline"].astype(float), z["base_from_camera"]
            s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
            end = s >= s[-1] - a.end_m
            act = st.get("action") or {}
            pick = np.array([act["expert_pick_m"]]) if act.get("expert_pick_m") else None
            for o in offsets:
                t2 = cam_t.copy()
                t2[:3, 3] = cam_t[:3, 3] + np.array(o)
                vis = in_view(t2, pts, k, w, h) & ~hidden(t2[:3, 3], pts, pxy, r, z0, z1)
                ph = np.nan
                if pick is not None:
                    ph = float(not (in_view(t2, pick, k, w, h) & ~hidden(t2[:3, 3], pick, pxy, r, z0, z1))[0])
                rows[o].append((1 - vis.mean(), 1 - vis[end].mean(), st["index"] == 0 and not in_view(t2, pts, k, w, h).all(), ph))
    print(f"{n_eps} episodes, {len(rows[offsets[0]])} steps")
    print(f"| camera offset (m) | rope not visible (mean) | last {a.end_m * 100:.0f} cm not visible (mean) | steps with > half of it hidden | initial states not wholly in view | expert pick point not visible |")
    print("| --- | --- | --- | --- | --- | --- |")
    for o in offsets:
        v = np.array(rows[o], dtype=float)
        picks = v[~np.isnan(v[:, 3]), 3]
        print(f"| {o[0]:+.2f}, {o[1]:+.2f}, {o[2]:+.2f} | {v[:, 0].mean():.3f} | {v[:, 1].mean():.3f} | {int((v[:, 1] > 0.5).sum())} | {int(v[:, 2].sum())} | {int(picks.sum())}/{len(picks)} |")


if __name__ == "__main__":
    main()

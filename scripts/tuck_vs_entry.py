#!/usr/bin/env python3
"""Where the tail ends against where the loaded strand enters the turn, per formed episode of a
`hitch demos` directory (bench/README.md, "Why no expert tie holds").

Pole frame from the last observation's ground-truth centreline: the hole sits on the pole surface
and the first segment leaves it radially, so the pole axis is `--pole-radius` behind the first
point; α is unwrapped from the exit direction in the wrap sense. The entry is the first vertex
past the hole leg (α > 30°) within pole radius + rope diameter of the axis — where the pull test
grasps. A tail that never passes α_entry + 360° is not under the loaded strand.

usage: .venv/bin/python scripts/tuck_vs_entry.py DIR [--pole-radius 0.04] [--rope-diameter 0.01]
"""
import argparse
import glob
import json
import math
import os

import numpy as np

ap = argparse.ArgumentParser()
ap.add_argument("dir")
ap.add_argument("--pole-radius", type=float, default=0.04)
ap.add_argument("--rope-diameter", type=float, default=0.01)
a = ap.parse_args()
rows = []
for ep in sorted(glob.glob(os.path.join(a.dir, "episode_*"))):
    try:
        e = json.load(open(os.path.join(ep, "episode.json")))
    except FileNotFoundError:
        continue
    if not e["summary"].get("formed"):
        continue
    c = np.load(sorted(glob.glob(os.path.join(ep, "step_*.npz")))[-1])["centreline"]
    u = c[1, :2] - c[0, :2]
    u /= np.linalg.norm(u)
    centre = c[0, :2] - a.pole_radius * u
    rho = np.linalg.norm(c[:, :2] - centre, axis=1)
    alpha = np.unwrap(np.arctan2(c[:, 1] - centre[1], c[:, 0] - centre[0]) - math.atan2(u[1], u[0]))
    alpha = np.degrees(alpha * (np.sign(alpha[-1] - alpha[0]) or 1.0))
    entry = next((k for k in range(3, len(c)) if rho[k] < a.pole_radius + a.rope_diameter and alpha[k] > 30), None)
    rows.append((os.path.basename(ep), None if entry is None else float(alpha[entry]), float(alpha[-1])))
for name, ent, tail in rows:
    print(f"{name}: entry {'-' if ent is None else f'{ent:.0f}°'}, tail end {tail:.0f}°")
past = sum(1 for _, ent, tail in rows if ent is not None and tail > ent + 360)
print(f"{len(rows)} formed episodes; tail past the loaded strand (α_entry + 360°) in {past}; no entry found in "
      f"{sum(1 for r in rows if r[1] is None)}")

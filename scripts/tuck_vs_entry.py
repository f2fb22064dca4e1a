#!/usr/bin/env python3
"""Where the tail ends against where the loaded strand enters the turn, per formed episode of a
`hitch demos` directory (bench/README.md, "Why no expert tie holds"), with the pull test's
outcome.

Pole frame: `episode.json`'s `scenario.pole` where it is recorded (ground truth), else from the
last observation's centreline: the hole sits on the pole surface and the first segment leaves it
radially, so the pole axis is `--pole-radius` behind the first point. α is unwrapped from the exit
direction in the wrap sense. The entry is the first vertex past the hole leg (α > 30°) within pole
radius + rope diameter of the axis. A tail that never passes α_entry + 360° is not under the
loaded strand. Per episode also: the end's α after every action (the dresses' effect), the
rope's length from α = 180° (the snug pull's load point) to the end, and that length less the
pole-hugging arc it spans (rope in the turn beyond the tightest wrap: what a load can draw
through the nip).

usage: .venv/bin/python scripts/tuck_vs_entry.py DIR [--pole-radius 0.04] [--rope-diameter 0.01]
(DIR holds `episode_*` directories, as `hitch demos` writes them, or `seed_*`, as
`expert_tie` with EPDIR writes them)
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


def polar(c, pole):
    """ρ and unwrapped α (degrees, wrap sense) of every vertex."""
    if pole is not None:
        centre = np.array(pole["xy_m"])
        exit_rad, sense = pole["exit_rad"], pole["wrap_sense"]
    else:
        u = c[1, :2] - c[0, :2]
        u /= np.linalg.norm(u)
        centre = c[0, :2] - a.pole_radius * u
        exit_rad, sense = math.atan2(u[1], u[0]), None
    d = c[:, :2] - centre
    rho = np.linalg.norm(d, axis=1)
    # From the first vertex's angle wrapped into (−π, π] (the hole exit, α ≈ 0), unwrapped on.
    raw = np.arctan2(d[:, 1], d[:, 0]) - exit_rad
    alpha = np.unwrap(np.angle(np.exp(1j * raw)))
    if sense is None:
        sense = np.sign(alpha[-1] - alpha[0]) or 1.0
    return rho, np.degrees(alpha * sense)


rows = []
dirs = sorted(glob.glob(os.path.join(a.dir, "episode_*")) + glob.glob(os.path.join(a.dir, "seed_*")))
for ep in dirs:
    try:
        e = json.load(open(os.path.join(ep, "episode.json")))
    except FileNotFoundError:
        continue
    s = e["summary"]
    if not s.get("formed"):
        continue
    pole = e["scenario"].get("pole")
    radius = pole["radius_m"] if pole else a.pole_radius
    steps = sorted(glob.glob(os.path.join(ep, "step_*.npz")))
    ends = []
    for f in steps[1:]:
        rho, alpha = polar(np.load(f)["centreline"].astype(np.float64), pole)
        ends.append(alpha[-1])
    c = np.load(steps[-1])["centreline"].astype(np.float64)
    rho, alpha = polar(c, pole)
    entry = next((k for k in range(3, len(c)) if rho[k] < radius + a.rope_diameter and alpha[k] > 30), None)
    seg = np.linalg.norm(np.diff(c, axis=0), axis=1)
    k180 = int(np.argmin(np.abs(alpha - 180.0)))
    length = float(seg[k180:].sum())
    hug = math.radians(alpha[-1] - alpha[k180]) * (radius + a.rope_diameter / 2)
    phases = [st["action"]["phase"] for st in e["steps"] if st.get("action")]
    rows.append(dict(name=os.path.basename(ep), seed=s["seed"], holds=s.get("holds"), slip=s.get("pull_slip_m"),
                     reasons=s.get("holds_reasons", []), actions=s["actions"], dresses=phases.count("dress"),
                     entry=None if entry is None else float(alpha[entry]), end=float(alpha[-1]), ends=ends,
                     length=length, excess=length - hug))
for r in rows:
    ent = "-" if r["entry"] is None else f"{r['entry']:.0f}°"
    past = "-" if r["entry"] is None else f"{r['end'] - r['entry'] - 360:+.0f}°"
    slip = "-" if r["slip"] is None else f"{100 * r['slip']:.1f} cm"
    ends = " ".join(f"{x:.0f}" for x in r["ends"])
    print(f"{r['name']} (seed {r['seed']}): holds {r['holds']}, slip {slip}, {r['actions']} actions "
          f"({r['dresses']} dresses); entry {ent}, tail end {r['end']:.0f}° (past the loaded strand {past}); "
          f"180°→end {100 * r['length']:.1f} cm, over the hugging arc {100 * r['excess']:.1f} cm; end after each action: {ends}")
past = sum(1 for r in rows if r["entry"] is not None and r["end"] > r["entry"] + 360)
print(f"{len(rows)} formed episodes; tail past the loaded strand (α_entry + 360°) in {past}; no entry found in "
      f"{sum(1 for r in rows if r['entry'] is None)}")

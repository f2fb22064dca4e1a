"""`hitch-ray demos` on a local Ray instance writes the same episodes as `hitch demos`: the
committed fixture is `hitch demos --episodes 2 --seed 1`, and the Ray run of the same two seeds
gives identical step files and labels."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
FIXTURE = REPO / "tests/fixtures/demos"


def test_hitch_ray_demos_writes_the_same_episodes_as_hitch_demos(tmp_path):
    hitch = os.environ.get("HITCH_BIN") or str(REPO / "target/debug/hitch")
    out = tmp_path / "ray"
    p = subprocess.run(
        [sys.executable, "-m", "robohitch_training.ray_driver", "demos", "--episodes", "2", "--seed", "1", "--out", str(out), "--no-pull", "--hitch", hitch, "--num-cpus", "2"],
        cwd=REPO, capture_output=True, text=True, timeout=1500,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    m = json.loads((out / "manifest.json").read_text())
    want = json.loads((FIXTURE / "manifest.json").read_text())
    assert [(e["episode"], e["seed"], e["stratum"], e["dir"], e["actions"], e["formed"]) for e in m["episodes"]] == [
        (e["episode"], e["seed"], e["stratum"], e["dir"], e["actions"], e["formed"]) for e in want["episodes"]
    ]
    for e in m["episodes"]:
        a = json.loads((out / e["dir"] / "episode.json").read_text())
        b = json.loads((FIXTURE / e["dir"] / "episode.json").read_text())
        assert a["steps"] == b["steps"], e["dir"]
        for s in a["steps"]:
            za, zb = np.load(out / e["dir"] / s["observation"]), np.load(FIXTURE / e["dir"] / s["observation"])
            for k in ("rgb", "depth", "keypoints", "keypoint_pixels", "keypoint_grasp_yaw", "base_from_camera", "centreline"):
                assert np.array_equal(za[k], zb[k]), (e["dir"], s["observation"], k)

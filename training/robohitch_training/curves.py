"""Loss curves of several training runs on one PNG (the paper's ablation figure).

    python -m robohitch_training.curves --out models/ablations_loss.png RUN_result.json ...
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .train import plot_curves


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", type=Path, nargs="+", help="<name>_result.json files of train runs")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    curves = {}
    for r in args.results:
        d = json.loads(r.read_text())
        curves[f"{d['variant']} ({d['experiment']})"] = d["curves"]
    plot_curves(curves, args.out, "RoboHitch ablations: A keypoints, B RGB, C concatenation, D cross-attention")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

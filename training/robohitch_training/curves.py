"""Loss curves of several training runs on one PNG (the paper's ablation figure), and their
offline metrics as one Markdown table.

    python -m robohitch_training.curves --out models/ablations_loss.png [--table T.md] RUN_result.json ...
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
    ap.add_argument("--table", type=Path, help="also write the offline metrics as Markdown here")
    args = ap.parse_args(argv)
    curves, rows = {}, []
    for r in args.results:
        d = json.loads(r.read_text())
        curves[f"{d['variant']} ({d['experiment']})"] = d["curves"]
        rows.append(d)
    plot_curves(curves, args.out, "RoboHitch ablations: A keypoints, B RGB, C concatenation, D cross-attention")
    print(f"wrote {args.out}")
    lines = [
        "| variant | pick top-1 | pick within 2 cm | rotation exact | rotation ±1 bin | place error median (px, 640×480) | done accuracy | epochs | training (min) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for d in sorted(rows, key=lambda d: d["variant"]):
        v = d["validation"]
        pct = lambda k: f"{100 * v[k]:.1f} %"
        lines.append(f"| {d['variant']} | {pct('pick_top1')} | {pct('pick_within_2cm')} | {pct('rotation_exact')} | {pct('rotation_within_1')} | {v['place_error_median_px']:.1f} | {pct('done_accuracy')} | {d['epochs_run']} | {d['training_time_s'] / 60:.0f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.table:
        args.table.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

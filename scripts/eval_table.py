#!/usr/bin/env python3
"""The paper-style table from `hitch eval` reports: one row per policy, one column per scenario,
each cell "formed and holds k/n (p %, Wilson 95 % lo–hi), median actions".

    scripts/eval_table.py NAME=DIR/report.json ...   (NAME: "policy/scenario", e.g. D/default)
"""
import json
import sys
from pathlib import Path


def main(args):
    if not args:
        print(__doc__)
        return 2
    cells, policies, scenarios = {}, [], []
    for a in args:
        name, _, path = a.partition("=")
        policy, _, scenario = name.partition("/")
        r = json.loads(Path(path).read_text())
        s = r["summary"]
        cells[(policy, scenario)] = f"{s['success']}/{s['trials']} ({100 * s['success_rate']:.0f} %, {100 * s['wilson95'][0]:.0f}–{100 * s['wilson95'][1]:.0f}), {s['median_actions']:g}"
        policies += [policy] if policy not in policies else []
        scenarios += [scenario] if scenario not in scenarios else []
    print("| policy | " + " | ".join(scenarios) + " |")
    print("| --- |" + " --- |" * len(scenarios))
    for p in policies:
        print(f"| {p} | " + " | ".join(cells.get((p, s), "–") for s in scenarios) + " |")
    print("\nEach cell: formed and holds k/n (success %, Wilson 95 % interval), median actions.")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

#!/usr/bin/env python3
"""Percentile-distribution plots of a `hitch bench` run: one PNG per stage (every implementation
measured for it, ours and its peers), latency on a log scale against the percentile on the
classic HdrHistogram axis 1/(1 - q) (tails stretched out), units and a legend.

    python bench/python/plot.py DIR/results.json      # writes DIR/<stage>.png
"""
import json
import os
import sys
from collections import OrderedDict

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import FuncFormatter, LogLocator, NullLocator  # noqa: E402

TICKS = [0.0, 0.5, 0.9, 0.99, 0.999, 0.9999, 0.99999]


def x_of(q):
    return 1.0 / max(1.0 - q, 1e-6)


def unit_for(max_ns):
    """The unit the axis reads best in: (name, ns per unit)."""
    for name, scale in (("µs", 1e3), ("ms", 1e6), ("s", 1e9)):
        if max_ns / scale < 5e3:
            return name, scale
    return "s", 1e9


def human(ns):
    for name, scale in (("ns", 1.0), ("µs", 1e3), ("ms", 1e6)):
        if ns < 1e4 * scale:
            return f"{ns / scale:.4g} {name}"
    return f"{ns / 1e9:.4g} s"


def main():
    path = sys.argv[1]
    out_dir = os.path.dirname(os.path.abspath(path))
    res = json.load(open(path))
    stages = OrderedDict()
    for s in res["stages"]:
        if "distribution" in s:
            stages.setdefault(s["name"], []).append(s)
    written = []
    for name, entries in stages.items():
        fig, ax = plt.subplots(figsize=(7.5, 4.6), dpi=110)
        top = 0.0
        unit, scale = unit_for(max(e["max_ns"] for e in entries))
        for e in entries:
            pts = [(q, v) for q, v in e["distribution"] if q < 1.0]
            # Only up to the quantile the sample count resolves (plus the max as its own point).
            qmax = 1.0 - 1.0 / max(e["count"], 1)
            pts = [(q, v) for q, v in pts if q <= qmax] or pts[:1]
            xs = [x_of(q) for q, _ in pts]
            ys = [max(v, 1) / scale for _, v in pts]
            label = f"{e['impl']} (n={e['count']}, p50 {human(e['p50_ns'])}, max {human(e['max_ns'])})"
            line, = ax.plot(xs, ys, marker=".", label=label)
            ax.plot([xs[-1] * 1.6], [max(e["max_ns"], 1) / scale], marker="x", color=line.get_color())
            top = max(top, xs[-1])
        ax.set_xscale("log")
        ax.set_yscale("log")
        ticks = [t for t in TICKS if x_of(t) <= max(top, 2.0) * 1.7]
        ax.set_xticks([x_of(t) for t in ticks])
        ax.set_xticklabels([f"{100 * t:g} %" for t in ticks])
        ax.xaxis.set_minor_locator(NullLocator())
        ax.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
        ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.yaxis.set_minor_locator(NullLocator())
        ax.set_xlabel("percentile (× = max)")
        ax.set_ylabel(f"latency [{unit}] (log)")
        ax.set_title(f"{name}\n{res['commit']} · {res['date']}", fontsize=9)
        ax.grid(True, which="major", alpha=0.3)
        # Below the axes: never over a curve.
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=2, frameon=False)
        fig.tight_layout()
        fn = name.replace("/", "_") + ".png"
        fig.savefig(os.path.join(out_dir, fn))
        plt.close(fig)
        written.append(fn)
    print(f"plot.py: {len(written)} plots in {out_dir}", file=sys.stderr)


if __name__ == "__main__":
    main()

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
        fig, ax = plt.subplots(figsize=(7, 4.2), dpi=110)
        top = 0.0
        for e in entries:
            pts = [(q, v) for q, v in e["distribution"] if q < 1.0]
            # Only up to the quantile the sample count resolves (plus the max as its own point).
            qmax = 1.0 - 1.0 / max(e["count"], 1)
            pts = [(q, v) for q, v in pts if q <= qmax] or pts[:1]
            xs = [x_of(q) for q, _ in pts]
            ys = [max(v, 1) / 1e3 for _, v in pts]
            label = f"{e['impl']} (n={e['count']}, p50 {e['p50_ns'] / 1e3:.4g} µs)"
            line, = ax.plot(xs, ys, marker=".", label=label)
            ax.plot([x_of(min(qmax, 0.999999))], [max(e["max_ns"], 1) / 1e3], marker="x", color=line.get_color())
            top = max(top, xs[-1])
        ax.set_xscale("log")
        ax.set_yscale("log")
        ticks = [t for t in TICKS if x_of(t) <= max(top, 2.0) * 1.01]
        ax.set_xticks([x_of(t) for t in ticks])
        ax.set_xticklabels([f"{100 * t:g} %" for t in ticks])
        ax.xaxis.set_minor_locator(NullLocator())
        ax.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
        ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.yaxis.set_minor_locator(NullLocator())
        ax.set_xlabel("percentile (× = max)")
        ax.set_ylabel("latency [µs] (log)")
        ax.set_title(f"{name}\n{res['commit']} · {res['date']}", fontsize=9)
        ax.grid(True, which="major", alpha=0.3)
        ax.legend(fontsize=7, loc="upper left")
        fig.tight_layout()
        fn = name.replace("/", "_") + ".png"
        fig.savefig(os.path.join(out_dir, fn))
        plt.close(fig)
        written.append(fn)
    print(f"plot.py: {len(written)} plots in {out_dir}", file=sys.stderr)


if __name__ == "__main__":
    main()

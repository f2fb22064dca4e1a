#!/usr/bin/env python3
"""Times peer implementations on one cloud, one thread: scikit-learn DBSCAN and KMeans, the PyPI
`dbscan` package (Wang–Gu–Shun grid method) and Open3D `cluster_dbscan`. Prints JSON with the
per-repetition times in ns. Thread limits (OMP_NUM_THREADS=1, …) are set by the caller before
numpy loads; this script also pins itself to the CPU ours ran on (--cpu).

K-means is timed per cluster on the caller's DBSCAN labels and keypoint allocation, with the same
number of k-means++ restarts as the caller uses.
"""
import argparse
import json
import os
import time

import numpy as np


def timed(fn, reps):
    fn()  # warm-up (first-call imports and allocations), not timed
    out = []
    for _ in range(reps):
        t = time.perf_counter_ns()
        fn()
        out.append(time.perf_counter_ns() - t)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cloud", required=True)
    ap.add_argument("--eps", type=float, default=0.015)
    ap.add_argument("--min-samples", type=int, default=10)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--labels", help="our DBSCAN labels (for the K-means comparison)")
    ap.add_argument("--kmeans", default="", help="cluster:k,cluster:k,…")
    ap.add_argument("--n-init", type=int, default=10)
    ap.add_argument("--cpu", type=int, default=1, help="the CPU ours runs on")
    a = ap.parse_args()
    try:
        os.sched_setaffinity(0, {a.cpu})
    except OSError:
        pass
    P = np.load(a.cloud)
    res = {}
    from sklearn.cluster import DBSCAN, KMeans
    res["sklearn_dbscan"] = timed(lambda: DBSCAN(eps=a.eps, min_samples=a.min_samples, n_jobs=1).fit(P), a.reps)
    # scikit-learn's K-means before the other peers run in this process: after them it measured
    # 1.5x slower (5k cloud, 20 clusters: 118-130 ms after the PyPI dbscan and Open3D runs, 79-81 ms
    # before), which is not K-means' own time.
    if a.labels and a.kmeans:
        L = np.load(a.labels)
        jobs = [(int(c), int(k)) for c, k in (x.split(":") for x in a.kmeans.split(",") if x)]
        P64 = P.astype(np.float64)
        sets = [(P64[L == c], k) for c, k in jobs]

        def km():
            for pts, k in sets:
                KMeans(n_clusters=k, init="k-means++", n_init=a.n_init, random_state=0).fit(pts)

        res["sklearn_kmeans"] = timed(km, a.reps)
    try:
        import dbscan as pypi_dbscan
        P64 = P.astype(np.float64)
        res["pypi_dbscan"] = timed(lambda: pypi_dbscan.DBSCAN(P64, eps=a.eps, min_samples=a.min_samples), max(a.reps, 10))
    except ImportError as e:
        res["pypi_dbscan_error"] = str(e)
    try:
        import open3d as o3d
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P.astype(np.float64)))
        res["open3d_dbscan"] = timed(lambda: pcd.cluster_dbscan(eps=a.eps, min_points=a.min_samples), a.reps)
    except Exception as e:  # noqa: BLE001 - report any import/runtime failure of the peer
        res["open3d_error"] = str(e)
    print(json.dumps(res))


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""Checks `hitch cluster` outputs against scikit-learn and numpy (pinned in scripts/requirements.txt).

- DBSCAN: core flags and noise identical to sklearn.cluster.DBSCAN; the partition of core points
  identical up to relabelling; every border point labelled with a cluster that has a core point
  within eps of it.
- K-means: per cluster, our inertia (points to our centroids of that cluster) ≤ 1.01 × sklearn's
  KMeans(k-means++, best of n_init) on the same points with the same k.
- SVD: each keypoint's axis equals numpy's v1 of the centred r-neighbourhood of the nearest cluster
  point, within 1e-5 rad (sign-agnostic).

Prints one JSON report; exit status 1 when a check fails.
"""
import argparse
import json
import sys

import numpy as np
from sklearn.cluster import DBSCAN, KMeans
from sklearn.neighbors import NearestNeighbors


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cloud", required=True)
    ap.add_argument("--labels", required=True)
    ap.add_argument("--core", required=True)
    ap.add_argument("--eps", type=float, required=True)
    ap.add_argument("--min-samples", type=int, required=True)
    ap.add_argument("--keypoints")
    ap.add_argument("--keypoint-clusters")
    ap.add_argument("--axes")
    ap.add_argument("--svd-radius", type=float, default=0.01)
    ap.add_argument("--n-init", type=int, default=10)
    a = ap.parse_args()

    P = np.load(a.cloud)
    L = np.load(a.labels).astype(np.int64)
    C = np.load(a.core).astype(bool)
    rep = {"cloud": a.cloud, "points": int(len(P)), "failures": []}
    fail = rep["failures"].append

    db = DBSCAN(eps=a.eps, min_samples=a.min_samples).fit(P)
    core_sk = np.zeros(len(P), bool)
    core_sk[db.core_sample_indices_] = True
    rep["sklearn_clusters"] = int(db.labels_.max() + 1)
    rep["ours_clusters"] = int(L.max() + 1)
    if not np.array_equal(C, core_sk):
        fail(f"core flags differ at {int((C != core_sk).sum())} points")
    if not np.array_equal(L == -1, db.labels_ == -1):
        fail(f"noise differs at {int(((L == -1) != (db.labels_ == -1)).sum())} points")
    # Partition of core points, up to relabelling: a bijection between label sets.
    ours, theirs = L[core_sk], db.labels_[core_sk]
    pairs = set(zip(ours.tolist(), theirs.tolist()))
    if len(pairs) != len(set(ours.tolist())) or len(pairs) != len(set(theirs.tolist())):
        fail("core-point partition differs from sklearn's")
    # Border points: adjacent to a core point of their cluster.
    border = np.where((L != -1) & ~C)[0]
    if len(border):
        nn = NearestNeighbors(radius=a.eps).fit(P[C])
        core_idx = np.where(C)[0]
        neigh = nn.radius_neighbors(P[border], return_distance=False)
        bad = sum(1 for b, nb in zip(border, neigh) if L[b] not in set(L[core_idx[nb]].tolist()))
        if bad:
            fail(f"{bad} border points not adjacent to a core point of their cluster")
    rep["border_points"] = int(len(border))

    if a.keypoints:
        K = np.load(a.keypoints).astype(np.float64)
        KC = np.load(a.keypoint_clusters).astype(np.int64)
        A = np.load(a.axes).astype(np.float64)
        P64 = P.astype(np.float64)
        km = []
        for c in sorted(set(KC.tolist())):
            pts = P64[L == c]
            cent = K[KC == c]
            d2 = ((pts[:, None, :] - cent[None, :, :]) ** 2).sum(-1).min(1)
            ours_inertia = float(d2.sum())
            sk = KMeans(n_clusters=len(cent), init="k-means++", n_init=a.n_init, random_state=0).fit(pts)
            ratio = ours_inertia / sk.inertia_ if sk.inertia_ > 0 else 1.0
            km.append({"cluster": c, "points": int(len(pts)), "k": int(len(cent)), "ours": ours_inertia,
                       "sklearn": float(sk.inertia_), "ratio": ratio})
            if ratio > 1.01:
                fail(f"cluster {c}: inertia {ours_inertia:.6g} is {ratio:.4f}x sklearn's {sk.inertia_:.6g}")
        rep["kmeans"] = km
        worst = 0.0
        for i, (q, c) in enumerate(zip(K, KC)):
            pts = P64[L == c]
            pc = pts[np.argmin(((pts - q) ** 2).sum(1))]
            nb = pts[((pts - pc) ** 2).sum(1) < a.svd_radius ** 2]
            if len(nb) < 2:
                continue
            _, _, vt = np.linalg.svd(nb - nb.mean(0))
            v1 = vt[0]
            ang = float(np.arccos(min(1.0, abs(float(np.dot(v1, A[i])) / np.linalg.norm(A[i])))))
            worst = max(worst, ang)
        rep["svd_worst_angle_rad"] = worst
        if worst > 1e-5:
            fail(f"SVD axis differs from numpy by {worst:.3g} rad")
    print(json.dumps(rep))
    sys.exit(1 if rep["failures"] else 0)


if __name__ == "__main__":
    main()

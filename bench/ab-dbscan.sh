#!/usr/bin/env bash
# A/B of two bench-perception binaries on the shared clouds' DBSCAN, alternated so that both see
# the same drift of a shared machine; prints each binary's p50 per round and their minimum.
# usage: bench/ab-dbscan.sh REPS ROUNDS "5k 20k 60k native640" BIN_A BIN_B [BIN_C ...]
# (copy target/release/bench-perception aside after building each version.)
# AB_FLAGS (default "--reshuffle --evict-kib 8192"): each run on a fresh permutation of the cloud
# with DBSCAN's buffers cold, as frames come; back to back on one order the branch predictor
# learns the run (5k: 2–3× faster than in the full run). Binaries before b8a2907 (2026-12-20): AB_FLAGS="".
set -euo pipefail
flags=${AB_FLAGS---reshuffle --evict-kib 8192}
reps=$1 rounds=$2 clouds=$3
shift 3
for _ in $(seq "$rounds"); do
  for bin in "$@"; do
    for cloud in $clouds; do
      # shellcheck disable=SC2086
      p50=$(taskset -c 1 "$bin" --only-dbscan "$cloud" --reps "$reps" $flags | awk '/ours dbscan/ {print $5}')
      echo "$bin $cloud $p50"
    done
  done
done | awk '{k = $1 " " $2; if (!(k in m) || $3 < m[k]) m[k] = $3; all[k] = all[k] " " $3}
            END {for (k in m) print k, "min", m[k], "µs; all:" all[k]}' | sort

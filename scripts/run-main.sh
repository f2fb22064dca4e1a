#!/usr/bin/env bash
# The main job: the process set on this machine (configs/sim.toml), for DURATION_S seconds,
# then the latency summary. Today capture replays a recording (a synthetic one is generated on
# first use); the simulated cell replaces it when it lands.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
./scripts/setup.sh
export IOX2_LOG_LEVEL="${IOX2_LOG_LEVEL:-Error}"
cargo build --locked --release --workspace --bins
rec=runs/recordings/synthetic
if [ ! -f "$rec/recording.json" ]; then
  ./target/release/hitch record --synthetic --frames 60 --seed 1 --out "$rec"
fi
exec ./target/release/hitch up --config configs/sim.toml --duration-s "${DURATION_S:-10}"

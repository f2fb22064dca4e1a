#!/usr/bin/env bash
# The main job: the full process set on the simulated cell (configs/sim.toml: hitch sim serves
# the UR controller on 127.0.0.1 and renders the wrist camera; capture → perception → the expert
# (the action source until a policy ships) → servo over RTDE), in real time, until the expert has
# tied the hitch (about 2.5 min) or DURATION_S seconds; then the outcome and the latency summary.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
./scripts/setup.sh
export IOX2_LOG_LEVEL="${IOX2_LOG_LEVEL:-Error}"
cargo build --locked --release --workspace --bins
exec ./target/release/hitch up --config configs/sim.toml --until-exit expert --duration-s "${DURATION_S:-600}"

#!/usr/bin/env bash
# The main job: the full process set on the simulated cell (configs/sim.toml: hitch sim serves
# the UR controller on 127.0.0.1 and renders the wrist camera; capture → perception → inference
# (the shipped policy, models/robohitch.onnx) → servo over RTDE), in real time, until the policy's
# done classifier fires (or inference.max_actions, or DURATION_S seconds); then the outcome, the
# verdict on the cell's ground truth and the latency summary. ACTION_SOURCE=expert runs the
# scripted expert instead.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
./scripts/setup.sh
export IOX2_LOG_LEVEL="${IOX2_LOG_LEVEL:-Error}"
cargo build --locked --release --workspace --bins
source="${ACTION_SOURCE:-model}"
case "$source" in
  model) until=inference ;;
  expert) until=expert ;;
  *) echo "ACTION_SOURCE must be model or expert, not $source" >&2; exit 2 ;;
esac
exec ./target/release/hitch up --config configs/sim.toml --action-source "$source" --until-exit "$until" --duration-s "${DURATION_S:-600}"

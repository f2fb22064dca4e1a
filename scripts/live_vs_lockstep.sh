#!/usr/bin/env bash
# The live path against the lock-step evaluation: each seed of a `hitch eval` report run again
# through the full real-time process set (`hitch up`, the same world: sim.seed and the stratum
# the evaluation gave it), then both verdicts on "formed" side by side.
#   scripts/live_vs_lockstep.sh EVAL_DIR N [OUT_DIR]   (the first N trials of EVAL_DIR/report.json)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
eval_dir="$1"; n="$2"; out="${3:-runs/live}"
mkdir -p "$out"
model=$(.venv/bin/python -c "import json,sys; print(json.load(open(sys.argv[1]))['model'] or '')" "$eval_dir/report.json")
agree=0; total=0
while read -r seed stratum formed; do
  dir="$out/seed_$seed"
  rm -rf "$dir"
  ./target/release/hitch up --config configs/sim.toml --action-source model --until-exit inference --duration-s 900 --quiet \
    --run-dir "$dir" --set "sim.seed=$seed" --set "sim.initial_state=\"$stratum\"" ${model:+--set "inference.model_path=\"$model\""} || true
  live=$(.venv/bin/python -c "import json,sys; print(str(json.load(open(sys.argv[1]))['formed']).lower())" "$dir/verdict.json" 2>/dev/null || echo none)
  total=$((total + 1)); [ "$live" = "$formed" ] && agree=$((agree + 1))
  echo "seed $seed ($stratum): lock-step formed $formed, live formed $live"
done < <(.venv/bin/python -c "
import json,sys
r=json.load(open(sys.argv[1]))
for t in r['trials'][:int(sys.argv[2])]: print(t['seed'], t['stratum'], str(t['formed']).lower())" "$eval_dir/report.json" "$n")
echo "agree on formed: $agree/$total"

#!/usr/bin/env bash
# The whole test suite, as CI runs it. The end-to-end tests start the real binaries, so those are
# built first (an integration test cannot make cargo build another package's binaries).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
./scripts/setup.sh
export IOX2_LOG_LEVEL="${IOX2_LOG_LEVEL:-Error}"
cargo build --locked --workspace --bins
cargo test --locked --workspace
# The policy's training package: model properties, ONNX parity, a tiny training run (training/tests).
.venv/bin/python -m pytest -q -p no:cacheprovider training/tests
# The benchmark harness's short run (bench/README.md): ours and a peer for every stage family,
# guarded against bench/baseline.json; release, because the ratios guard the optimised code.
cargo build --locked --release -p hitch -p hitch_bench
./target/release/hitch bench --quick --out target/bench-quick
# Fault injection (docs/faults.md): every fault twice on fresh process sets, judged from outside
# (the debug binaries built above; `make fault` runs 20 each on release ones).
./target/debug/hitch faults --runs 2 --out target/faults-ci
# Coverage-guided fuzzing (docs/fuzzing.md): each target 12 s from its committed corpus.
./scripts/fuzz.sh 12

#!/usr/bin/env bash
# Coverage-guided fuzzing on stable Rust: libFuzzer (the pinned libfuzzer-sys crate) with
# SanitizerCoverage, the build cargo-fuzz makes with `--sanitizer none`, of fuzz/fuzz_targets/*
# (docs/fuzzing.md). Each target starts from its committed corpus (fuzz/corpus/<target>); a
# crash, a hang (-timeout) or an oversized allocation (hitch_fuzz::Capped) fails the run and
# leaves the input in target/fuzz/artifacts/<target>/.
#
#   scripts/fuzz.sh [SECONDS_PER_TARGET] [TARGET...]     time-boxed (CI: 12 s x 5 targets)
#   FUZZ_RUNS=10000000 scripts/fuzz.sh 0 rtde_codec      a fixed number of executions
#   FUZZ_MERGE=1 ...                                     keep new coverage in the corpus
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
secs="${1:-12}"
shift || true
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=(rtde_codec rtde_server npy_npz recording config)
export RUSTFLAGS="--cfg fuzzing -Cpasses=sancov-module -Cllvm-args=-sanitizer-coverage-level=4 -Cllvm-args=-sanitizer-coverage-inline-8bit-counters -Cllvm-args=-sanitizer-coverage-pc-table -Cllvm-args=-sanitizer-coverage-trace-compares"
# An explicit --target keeps RUSTFLAGS off the host's build scripts and proc macros.
host="$(rustc -vV | sed -n 's/^host: //p')"
cargo build --locked --release --manifest-path fuzz/Cargo.toml --target-dir target/fuzz --target "$host" --bins
bin="target/fuzz/$host/release"
status=0
for t in "${targets[@]}"; do
  corpus="fuzz/corpus/$t"
  art="target/fuzz/artifacts/$t"
  mkdir -p "$corpus" "$art"
  # New inputs go to a scratch directory unless FUZZ_MERGE=1 (the committed corpus stays put).
  work="$(mktemp -d)"
  limit=(-max_total_time="$secs")
  [ -n "${FUZZ_RUNS:-}" ] && limit=(-runs="$FUZZ_RUNS")
  budget="$secs s"
  [ -n "${FUZZ_RUNS:-}" ] && budget="$FUZZ_RUNS executions"
  echo "[fuzz] $t: $budget, corpus $(ls "$corpus" | wc -l) inputs"
  # -close_fd_mask=2: the readers' own stderr messages (malformed input) stay quiet.
  if ! "$bin/$t" "${limit[@]}" -timeout=5 -rss_limit_mb=2048 -max_len=65536 \
      -close_fd_mask=2 -print_final_stats=1 -artifact_prefix="$art/" "$work" "$corpus" 2>"$art/log.txt"; then
    echo "[fuzz] $t FAILED: $(grep -m1 -E 'ERROR|crash|timeout|abort' "$art/log.txt" || true) (input in $art/)"
    tail -30 "$art/log.txt"
    status=1
  fi
  grep -E "^stat::number_of_executed_units|^stat::peak_rss_mb|^stat::new_units_added" "$art/log.txt" | sed "s/^/[fuzz] $t /" || true
  grep -E "^#[0-9]+ *DONE" "$art/log.txt" | tail -1 | sed "s/^/[fuzz] $t /" || true
  if [ -n "${FUZZ_MERGE:-}" ]; then
    "$bin/$t" -merge=1 -close_fd_mask=2 "$corpus" "$work" 2>/dev/null || true
  fi
  rm -rf "$work"
done
exit $status

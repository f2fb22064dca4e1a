# The two commands of the README. Both set the project up first (scripts/setup.sh: pinned
# Python packages in .venv, ONNX Runtime and MuJoCo libraries in .native/), idempotently.

.PHONY: run test setup bench

## The main job: the full process set, printing its latency summary.
run:
	./scripts/run-main.sh

## The whole test suite.
test:
	./scripts/test.sh

setup:
	./scripts/setup.sh

## Benchmarks (release build; numbers depend on the machine, see bench/README.md).
bench:
	./scripts/setup.sh
	cargo build --release --locked -p hitch_bench
	./target/release/bench-bus-latency

# The two commands of the README. Both set the project up first (scripts/setup.sh: pinned
# Python packages in .venv, ONNX Runtime and MuJoCo libraries in .native/), idempotently.

.PHONY: run test setup bench train ablations eval fault fuzz

## The main job: the full process set, printing its latency summary.
run:
	./scripts/run-main.sh

## The whole test suite.
test:
	./scripts/test.sh

setup:
	./scripts/setup.sh

## The latency benchmark harness, full run (release build; bench/README.md): every stage beside
## its peers into bench/results/<date>/ (results.json, .hdr, .hlog, plots, report.md), guarded
## against bench/baseline.json. Installs the perception peers (scripts/bench-requirements.txt;
## Open3D needs Debian's libusb-1.0-0).
BENCH_OUT ?= bench/results/$(shell date -u +%Y-%m-%d)
bench:
	./scripts/setup.sh
	command -v apt-get >/dev/null && (dpkg -s libusb-1.0-0 >/dev/null 2>&1 || apt-get install -y -q libusb-1.0-0) || true
	.venv/bin/python -m pip install --quiet --disable-pip-version-check -r scripts/bench-requirements.txt
	cargo build --release --locked --workspace --bins
	IOX2_LOG_LEVEL=Error ./target/release/hitch bench --out $(BENCH_OUT)

## Train the default policy (training/configs/d.toml) on demonstrations (DATA: `hitch demos`
## directories or a compact .npz) and ship it: models/robohitch.onnx, .pt, .json (card), _loss.png.
DATA ?= runs/demos
train:
	./scripts/setup.sh
	.venv/bin/python -m robohitch_training.train --config training/configs/d.toml --data $(DATA) --out runs/training/robohitch --ship models

## Ablations A-C on the same data and split, and the loss curves of A-D on one PNG.
ablations:
	./scripts/setup.sh
	for v in a b c; do .venv/bin/python -m robohitch_training.train --config training/configs/$$v.toml --data $(DATA) --out runs/training/ablations --ship runs/training/ablations/models || exit 1; done
	.venv/bin/python -m robohitch_training.curves --out models/ablations_loss.png --table models/ablations.md runs/training/ablations/ablation_A_result.json runs/training/ablations/ablation_B_result.json runs/training/ablations/ablation_C_result.json runs/training/robohitch/robohitch_result.json

## Closed-loop evaluation of the shipped model on 50 held-out seeds (10001-10050).
TRIALS ?= 50
eval:
	./scripts/setup.sh
	cargo build --release --locked -p hitch
	./target/release/hitch eval --trials $(TRIALS) --seed 10001 --out runs/eval/model

## Fault injection (docs/faults.md): every fault FAULT_RUNS times, each on a fresh process set
## (release binaries), the fault x outcome table in runs/faults/report.md (CI runs 2 per fault).
FAULT_RUNS ?= 20
fault:
	./scripts/setup.sh
	cargo build --release --locked --workspace --bins
	IOX2_LOG_LEVEL=Error ./target/release/hitch faults --runs $(FAULT_RUNS) --out runs/faults

## Coverage-guided fuzzing (docs/fuzzing.md): 10 M executions of each target, new coverage kept
## in fuzz/corpus/ (CI runs 12 s per target).
fuzz:
	FUZZ_RUNS=10000000 FUZZ_MERGE=1 ./scripts/fuzz.sh 0

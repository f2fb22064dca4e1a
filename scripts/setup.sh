#!/usr/bin/env bash
# Idempotent project setup: a project-local Python environment with pinned packages, and the
# pinned native libraries (ONNX Runtime, MuJoCo) extracted from those wheels into .native/.
# Nothing here is needed at build time except .native/ for crates that link MuJoCo; no build
# script downloads anything.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
venv="$root/.venv"
native="$root/.native/lib"
stamp="$venv/.robohitch-requirements"
py="${PYTHON:-python3}"

if [ ! -x "$venv/bin/python" ]; then
  echo "[setup] creating $venv"
  "$py" -m venv "$venv"
fi
if ! cmp -s scripts/requirements.txt "$stamp" 2>/dev/null; then
  echo "[setup] installing pinned Python packages (scripts/requirements.txt)"
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check --upgrade pip==24.3.1
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r scripts/requirements.txt
  cp scripts/requirements.txt "$stamp"
fi
# The policy's training package (training/: torch, onnx, …), installed editable.
tstamp="$venv/.robohitch-training-requirements"
if ! cmp -s training/requirements.txt "$tstamp" 2>/dev/null || [ ! -f "$venv/.robohitch-training-installed" ]; then
  echo "[setup] installing the training package (training/requirements.txt; torch is large, pip caches it)"
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r training/requirements.txt
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e training
  cp training/requirements.txt "$tstamp"
  touch "$venv/.robohitch-training-installed"
fi

mkdir -p "$native"
site="$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
ort_lib="$(ls "$site"/onnxruntime/capi/libonnxruntime.so.* 2>/dev/null | head -n1 || true)"
mj_lib="$site/mujoco/libmujoco.so.3.17.0"
[ -n "$ort_lib" ] || { echo "[setup] libonnxruntime.so not found in the onnxruntime wheel" >&2; exit 1; }
[ -f "$mj_lib" ] || { echo "[setup] libmujoco.so.3.17.0 not found in the mujoco wheel" >&2; exit 1; }
ln -sfn "$ort_lib" "$native/libonnxruntime.so"
ln -sfn "$mj_lib" "$native/libmujoco.so.3.17.0"
ln -sfn "libmujoco.so.3.17.0" "$native/libmujoco.so"
mkdir -p "$root/.native/mujoco_plugin"
for p in "$site"/mujoco/plugin/*.so; do [ -e "$p" ] && ln -sfn "$p" "$root/.native/mujoco_plugin/$(basename "$p")"; done
echo "[setup] ok: .venv and .native/ ready"

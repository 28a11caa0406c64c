#!/usr/bin/env bash
# The prepared GPU check (issue 14; scripts/gpu_check.py says what it measures). Aimed at a lent NVIDIA
# device machine (Python 3.12 with a CUDA torch, numpy, Pillow, safetensors, tqdm; no network), and at any
# machine with CUDA and this project installed.
#
# Here, once per session (the wheels travel with the working tree, git-ignored; the ICT template ships in core/data/ict):
#   bash scripts/gpu_check.sh --prepare        # .gpu/wheels (xatlas, OpenEXR, pypng for cp312)
# Then on the device (well inside its 10-minute command limit; about 5 minutes expected on an H100):
#   run(command="bash scripts/gpu_check.sh", carry=[".gpu"], timeout_s=540)
# It writes $OUT/gpu_check.json (else runs/gpu_check/gpu_check.json) and prints a summary.
set -euo pipefail
cd "$(dirname "$0")/.."

if [ "${1:-}" = "--prepare" ]; then
  grep -qx '/.gpu/' .git/info/exclude 2>/dev/null || echo '/.gpu/' >> .git/info/exclude
  mkdir -p .gpu/wheels
  PY=${PYTHON:-.venv/bin/python}
  for spec in "xatlas==0.0.11" "OpenEXR==3.5.3" "pypng==0.20220715.0"; do
    "$PY" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
      --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
      --platform any -d .gpu/wheels "$spec"
  done
  du -sh .gpu
  exit 0
fi

PY=${PYTHON:-python3}
if ! "$PY" -c "import xatlas, OpenEXR, png" 2>/dev/null && ls .gpu/wheels/*.whl >/dev/null 2>&1; then
  "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/dora_site \
    .gpu/wheels/*.whl
  export PYTHONPATH=/tmp/dora_site${PYTHONPATH:+:$PYTHONPATH}
fi
# the repository root is the package dora_face (pyproject's package-dir)
mkdir -p /tmp/dora_pkg && ln -sfn "$PWD" /tmp/dora_pkg/dora_face
export PYTHONPATH=/tmp/dora_pkg:${PYTHONPATH:-}
export PYTHONUNBUFFERED=1 XDG_CACHE_HOME=${XDG_CACHE_HOME:-/tmp/dora_cache}
command -v nvidia-smi >/dev/null && nvidia-smi -L || true
exec "$PY" scripts/gpu_check.py --out "${OUT:-runs/gpu_check}" "$@"

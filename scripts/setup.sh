#!/usr/bin/env bash
# Set up DoRA Face Capture for development on a fresh machine (Linux, Python 3.11):
# system libraries for bpy (when missing), a virtual environment in .venv, torch, the project with its dev extra.
# Idempotent: a second run installs nothing new.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3

# bpy (Blender as a Python module) needs a few X/GL client libraries even headless (BLENDER_FACTS.md).
missing=()
for pair in libX11.so.6:libx11-6 libXrender.so.1:libxrender1 libXfixes.so.3:libxfixes3 libXi.so.6:libxi6 \
            libxkbcommon.so.0:libxkbcommon0 libSM.so.6:libsm6 libICE.so.6:libice6 libGL.so.1:libgl1; do
  lib=${pair%%:*}; pkg=${pair##*:}
  ldconfig -p 2>/dev/null | grep -q "$lib" || missing+=("$pkg")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing system libraries for bpy: ${missing[*]}"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}"
fi

[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
# torch first: on this machine kind 2.13.0 is a CPU build on local disk (no multi-GB CUDA download);
# the project's torch range accepts it, so the next step installs no other torch.
.venv/bin/python -m pip install -q "torch==2.13.0"
.venv/bin/python -m pip install -q -e ".[dev]"
# the reference of tests/test_import_prior.py: k-diffusion's own image_v1 (MIT); --no-deps, its heavy
# dependencies are stubbed by the test and nothing of ours imports it
.venv/bin/python -m pip install -q --no-deps "k-diffusion==0.1.1.post1"
.venv/bin/python -c "import torch, bpy, pytest, dora_face.core.render; print('setup: ok (torch', torch.__version__, '+ bpy', bpy.app.version_string + ')')"

# ---- The `capture` extra (issue 11), for `dora cameras frames` and `dora register` without
# --landmarks, `dora cameras calibrate --method sfm`, and the tests that need it (tests/test_registration_video.py,
# test_registration_detector.py, test_registration_sfm.py). mediapipe==0.10.14 + PyAV + pycolmap 4.2.1: about
# 920 MB and 1 min more. On by default, so that the whole test
# suite runs (CI included); DORA_CAPTURE=0 makes a lean environment without them.
if [ "${DORA_CAPTURE:-1}" = "1" ]; then
  .venv/bin/python -m pip install -q -e ".[dev,capture]"
  .venv/bin/python -c "import mediapipe, av, pycolmap, numpy; assert int(numpy.__version__.split('.')[0]) < 2, 'bpy needs numpy < 2'; print('setup: capture extra ok (mediapipe', mediapipe.__version__ + ', av', av.__version__ + ', pycolmap', pycolmap.__version__ + ')')"
fi

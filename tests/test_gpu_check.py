"""scripts/gpu_check.sh, the prepared GPU check (issue 14), runs its whole flow here with --dry-run (the CPU on
both sides, tiny sizes), so that it has not rotted when a device is lent: the equivalence passes for identical
devices and the JSON holds every number the docs quote."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def test_gpu_check_dry_run_writes_its_numbers(tmp_path):
    env = dict(os.environ, OUT=str(tmp_path), PYTHON=sys.executable, XDG_CACHE_HOME=str(tmp_path / "cache"),
               OMP_NUM_THREADS="1")
    proc = subprocess.run(["bash", str(REPO / "scripts" / "gpu_check.sh"), "--dry-run"], env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    res = json.loads((tmp_path / "gpu_check.json").read_text())
    eq = res["equivalence"]
    assert eq["ok"] and eq["devices"] == ["cpu", "cpu"]
    assert eq["diffuse_psnr"] == float("inf") and eq["normal_max_angle_deg"] < 1e-3  # same device: bit-identical
    (row,) = res["timing"]
    # the extrapolation is its own arithmetic on the measured parts (timings are not asserted: a benchmark's job)
    assert row["resolution"] == 64 and row["steps_timed"] >= 1
    assert row["extrapolated_50_steps_min"] == pytest.approx((row["setup_s"] + 50 * row["step_s"]) / 60, rel=1e-12)
    assert row["setup_s"] <= row["stage_s"]["total"] and row["step_s"] * row["steps_timed"] <= row["stage_s"]["sample"]
    assert "equivalence cpu vs cpu" in proc.stdout and "per DPS step" in proc.stdout


def test_gpu_check_refuses_without_cuda_in_one_line(tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA: the refusal is what a CPU-only machine says")
    env = dict(os.environ, OUT=str(tmp_path), PYTHON=sys.executable)
    proc = subprocess.run(["bash", str(REPO / "scripts" / "gpu_check.sh")], env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "CUDA is not available" in proc.stderr and "Traceback" not in proc.stderr

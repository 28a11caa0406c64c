"""`dora bench memory`: the up-front estimate (core/resources.py) against the peak each run measures.

For a few runs of different size (frame size, views, map resolution, method) it runs `dora reconstruct` in a
fresh process, each on a synthetic capture made once under --work, with one sampling step per posterior sample
and two refinement iterations (the peak is reached in the first step and the first iteration; the time is not the point here),
and prints the estimate that run printed before sampling beside the peak it measured at the end (report.json:
`estimate.peak_gb`, `peak_rss_gb`, the process's own VmHWM) and their ratio. docs/reconstruction.md,
"Memory known up front", keeps the figures.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

# (name, frame width, height, training views, map resolution, method)
RUNS = (
    ("demo frames, 1K", 960, 720, 20, 1024, "dps"),
    ("demo frames, 8 views, 1K", 960, 720, 8, 1024, "dps"),
    ("demo frames, 512", 960, 720, 20, 512, "dps"),
    ("640x480, 1K", 640, 480, 20, 1024, "dps"),
    ("demo frames, 1K, optimize", 960, 720, 20, 1024, "optimize"),
    ("demo frames, 2K", 960, 720, 20, 2048, "dps"),  # the slowest: 64 windows a step
)


def _capture(work: Path, width: int, height: int) -> Path:
    from ..core.synth import SynthConfig, make_synthetic_capture

    d = work / f"capture_{width}x{height}"
    if not (d / "transforms.json").is_file():
        make_synthetic_capture(d, SynthConfig(seed=11, views=24, width=width, height=height, map_resolution=256),
                               force=True)
    return d


def bench_memory(work: Path, steps: int = 1, refine: int = 2) -> dict:
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    for name, w, h, views, res, method in RUNS:
        cap = _capture(work, w, h)
        out = work / f"out_{len(rows)}"
        cmd = [sys.executable, "-m", "dora_face.core.cli", "reconstruct", str(cap), "--out", str(out), "--force",
               "--views", str(views), "--resolution", str(res), "--method", method, "--steps", str(steps)]
        if method == "dps":
            cmd += ["--refine", str(refine)]
        t = time.perf_counter()
        r = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ))
        wall = time.perf_counter() - t
        if r.returncode != 0:
            raise RuntimeError(f"{name}: dora reconstruct failed:\n{r.stderr[-2000:]}")
        rep = json.loads((out / "report.json").read_text())
        est, peak = rep["estimate"]["peak_gb"], rep["peak_rss_gb"]
        rows.append({"run": name, "frames": f"{views} x {w}x{h}", "resolution": res, "method": method,
                     "face_pixels_M": rep["estimate"]["job"]["pixels"] / 1e6, "estimate_gb": est,
                     "measured_gb": peak, "ratio": est / peak, "wall_s": wall})
        print(f"{name:28s} {rows[-1]['frames']:>14s} {res:5d} {method:8s} {rows[-1]['face_pixels_M']:5.2f} M px  "
              f"estimate {est:5.2f} GB  measured {peak:5.2f} GB  ratio {est / peak:4.2f}  ({wall:.0f} s)",
              flush=True)
    worst = max(abs(r["ratio"] - 1) for r in rows)
    print(f"largest gap between the estimate and the measured peak: {100 * worst:.0f} %")
    return {"rows": rows, "worst": worst}

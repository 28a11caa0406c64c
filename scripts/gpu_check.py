"""The prepared GPU check (issue 14): CPU-vs-CUDA equivalence, then 1K and 4K step timings and peak CUDA memory.

    bash scripts/gpu_check.sh            # on a machine with CUDA (see the .sh for the lent device)
    python scripts/gpu_check.py --dry-run --out runs/gpu_check   # here: the same flow, CPU on both sides, tiny

1. Equivalence: one small synthetic capture, reconstructed twice with the same seed and the same tiling, on
   the CPU and on CUDA (the initial noise is drawn on the CPU, so both start from the same state); the maps must
   agree within bf16 tolerance (PSNR between the two results above --min-psnr dB on each map).
2. Timing: the benchmark's capture (20 views of 960x720) reconstructed on CUDA at 1K and at 4K for a few DPS
   steps; the mean step time, extrapolated to the default 50 steps, and peak CUDA memory.

It writes every number to OUT/gpu_check.json and prints a summary. Nothing here is a pass/fail test of speed;
the equivalence is the one assertion (exit status 1 when it fails).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(1.0 / mse)


def _reconstruct(capture: Path, out: Path, device: str, **kw) -> dict:
    from dora_face.core.api import ReconstructConfig, reconstruct

    cfg = ReconstructConfig(capture=capture, out=out, device=device, force=True, seed=0, preview_every=0, **kw)
    t0 = time.perf_counter()
    res = reconstruct(cfg)
    rep = res.report
    rep["wall_s"] = time.perf_counter() - t0
    return rep


def equivalence(work: Path, devices: tuple[str, str], size: dict, min_psnr: float) -> dict:
    from dora_face.core.maps import read_maps
    from dora_face.core.synth import SynthConfig, make_synthetic_capture

    cap = work / "eq_capture"
    make_synthetic_capture(cap, SynthConfig(seed=1, views=size["views"], width=size["width"], height=size["height"],
                                            map_resolution=size["map"]), force=True)
    kw = dict(resolution=size["map"], steps=size["steps"], refine=size["refine"], views=size["views"],
              patch=size["map"] // 4, pad=size["map"] // 16)
    maps, reps = [], []
    for dev in devices:
        reps.append(_reconstruct(cap, work / f"eq_{dev}_{len(reps)}", dev, **kw))
        maps.append(read_maps(work / f"eq_{dev}_{len(reps) - 1}"))
    a, b = maps
    out = {"devices": list(devices), "settings": kw,
           "diffuse_psnr": _psnr(np.asarray(a.diffuse), np.asarray(b.diffuse)),
           "specular_psnr": _psnr(np.asarray(a.specular), np.asarray(b.specular)),
           "normal_max_angle_deg": _max_angle(np.asarray(a.normal), np.asarray(b.normal)),
           "chi2": [r["fit"].get("chi2") for r in reps], "wall_s": [r["wall_s"] for r in reps]}
    out["ok"] = min(out["diffuse_psnr"], out["specular_psnr"]) >= min_psnr
    return out


def _max_angle(n1: np.ndarray, n2: np.ndarray) -> float:
    def unit(n):
        n = np.moveaxis(n, 0, -1).reshape(-1, 3).astype(np.float64)  # [3, H, W] -> [HW, 3]
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)

    c = np.clip((unit(n1) * unit(n2)).sum(1), -1, 1)
    return float(np.degrees(np.arccos(c)).max())


def timing(work: Path, device: str, resolutions: list[int], steps: int, capture_size: dict) -> list[dict]:
    from dora_face.core.synth import SynthConfig, make_synthetic_capture

    cap = work / "timing_capture"
    make_synthetic_capture(cap, SynthConfig(seed=0, views=capture_size["views"], width=capture_size["width"],
                                            height=capture_size["height"], map_resolution=capture_size["map"]),
                           force=True)
    rows = []
    for n in resolutions:
        rep = _reconstruct(cap, work / f"t_{n}", device, resolution=n, steps=steps, refine=0,
                           views=capture_size["views"])
        st = rep["step_timings_s"]
        step = st.get("total") or sum(v for k, v in st.items() if k != "total")
        setup = sum(v for k, v in rep["timings_s"].items() if k in ("load", "raster", "lighting"))
        rows.append({"resolution": n, "steps_timed": steps, "step_s": step, "step_parts_s": st,
                     "setup_s": setup, "stage_s": rep["timings_s"],
                     "extrapolated_50_steps_min": (setup + 50 * step) / 60, "peak_cuda_gb": rep.get("peak_cuda_gb"),
                     "peak_rss_gb": rep.get("peak_rss_gb"), "tiling": rep["settings"].get("patch_used") or
                     [rep["settings"].get("patch"), rep["settings"].get("pad")]})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("runs/gpu_check"))
    ap.add_argument("--dry-run", action="store_true", help="no CUDA: CPU on both sides, tiny sizes (tests the flow)")
    ap.add_argument("--steps", type=int, default=3, help="DPS steps timed per resolution")
    ap.add_argument("--min-psnr", type=float, default=35.0, help="equivalence bound between the two devices (dB)")
    ap.add_argument("--no-4k", action="store_true")
    args = ap.parse_args(argv)

    import torch

    args.out.mkdir(parents=True, exist_ok=True)
    info = {"torch": torch.__version__, "cuda_available": torch.cuda.is_available(), "dry_run": args.dry_run}
    if not args.dry_run:
        if not torch.cuda.is_available():
            print("gpu_check: CUDA is not available on this machine (torch " + torch.__version__ + "); "
                  "use --dry-run to test the flow on the CPU.", file=sys.stderr)
            return 2
        info["gpu"] = torch.cuda.get_device_name(0)
        info["capability"] = list(torch.cuda.get_device_capability(0))
    dev = "cpu" if args.dry_run else "cuda"
    result = {"info": info}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="dora_gpu_check_") as tmp:
        work = Path(tmp)
        small = dict(views=4, width=64, height=48, map=64, steps=2, refine=1) if args.dry_run else \
            dict(views=8, width=320, height=240, map=256, steps=6, refine=5)
        eq = equivalence(work, ("cpu", dev), small, args.min_psnr)
        result["equivalence"] = eq
        print(f"equivalence cpu vs {dev} ({small['map']}^2, {small['steps']} steps + {small['refine']} refine): "
              f"diffuse {eq['diffuse_psnr']:.1f} dB, specular {eq['specular_psnr']:.1f} dB, normals max "
              f"{eq['normal_max_angle_deg']:.2f} deg apart, chi^2 {eq['chi2']}: {'ok' if eq['ok'] else 'FAILED'}",
              flush=True)
        (args.out / "gpu_check.json").write_text(json.dumps(result, indent=2))
        if args.dry_run:
            cs, res_list, steps = dict(views=4, width=96, height=72, map=64), [64], 2
        else:
            cs, res_list, steps = dict(views=20, width=960, height=720, map=1024), [1024] + ([] if args.no_4k
                                                                                           else [4096]), args.steps
        result["timing"] = timing(work, dev, res_list, steps, cs)
        for r in result["timing"]:
            print(f"{dev} {r['resolution']}^2, {cs['views']} views {cs['width']}x{cs['height']}: "
                  f"{r['step_s']:.2f} s per "
                  f"DPS step ({', '.join(f'{k} {v:.2f}' for k, v in r['step_parts_s'].items())}), setup "
                  f"{r['setup_s']:.1f} s -> 50 steps ~{r['extrapolated_50_steps_min']:.1f} min; peak CUDA "
                  f"{r['peak_cuda_gb'] if r['peak_cuda_gb'] is None else round(r['peak_cuda_gb'], 2)} GB, peak RSS "
                  f"{r['peak_rss_gb']:.2f} GB", flush=True)
    result["wall_s"] = time.perf_counter() - t0
    (args.out / "gpu_check.json").write_text(json.dumps(result, indent=2))
    print(f"gpu_check: {result['wall_s']:.0f} s; numbers in {args.out / 'gpu_check.json'}")
    return 0 if eq["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())

"""What the registered mesh costs a reconstruction (prints numbers; not a test): issue 11's "within 1 dB".

For each seed, a synthetic sweep (`dora synth`, true cameras) is reconstructed twice with the same settings:
once from the true mesh and masks, once from `dora register --keep-scale` (MediaPipe landmarks, the refinement
against the outlines, the masks from the registered mesh). Each is scored by `dora evaluate` on its own
held-out frames and masks; the gap is the difference in held-out PSNR. Also prints the registered mesh's
vertex error over the ICT face region (mm).

    python scripts/bench_registration_gap.py --work runs/gap            # seeds 0 1 2, 20 views 960x720
    python scripts/bench_registration_gap.py --work runs/gap --register-args --no-refine

Needs the capture extra (MediaPipe). Everything is cached in --work (delete a folder to redo it).
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import numpy as np


def main() -> None:
    from dora_face.core.cli import main as dora
    from dora_face.core.mesh import read_obj

    ap = argparse.ArgumentParser()
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--width", type=int, default=960)
    ap.add_argument("--height", type=int, default=720)
    ap.add_argument("--reconstruct-args", default="--method optimize --resolution 128 --steps 60 --views 8 "
                    "--holdout 4 --seed 0", help="the same for both reconstructions")
    ap.add_argument("--register-args", default="", help="extra `dora register` options")
    a = ap.parse_args()
    rows = []
    for seed in a.seeds:
        root = a.work / f"seed{seed}"
        true, reg = root / "true", root / "registered"
        if not (true / "transforms.json").is_file():
            assert dora(["synth", str(true), "--seed", str(seed), "--views", str(a.views), "--width", str(a.width),
                         "--height", str(a.height), "--force"]) == 0
        t0 = time.perf_counter()
        if not (reg / "registration.json").is_file():
            shutil.rmtree(reg, ignore_errors=True)
            reg.mkdir(parents=True)
            for name in ("image", "transforms.json", "lighting.json"):
                src = true / name
                (shutil.copytree if src.is_dir() else shutil.copy2)(src, reg / name)
            assert dora(["register", str(reg), "--keep-scale", *a.register_args.split()]) == 0
        t_reg = time.perf_counter() - t0
        e = 10 * np.linalg.norm(read_obj(reg / "mesh.obj").vertices[:9409] - read_obj(true / "mesh.obj").vertices[:9409],
                                axis=1)
        psnr = {}
        for name, cap in (("true", true), ("registered", reg)):
            out = root / f"recon_{name}"
            if not (out / "eval.json").is_file():
                assert dora(["reconstruct", str(cap), "--out", str(out), "--force", *a.reconstruct_args.split()]) == 0
                assert dora(["evaluate", str(cap), str(out), "--json", str(out / "eval.json")]) == 0
            ev = json.loads((out / "eval.json").read_text())
            assert ev["image_metrics_on"] == "held-out views"
            psnr[name] = (ev["psnr"], ev["ssim"])
        gap = psnr["true"][0] - psnr["registered"][0]
        rows.append((e.mean(), np.percentile(e, 95), psnr["true"][0], psnr["registered"][0], gap))
        print(f"seed {seed}: mesh {e.mean():.2f} mm (p95 {np.percentile(e, 95):.2f}); held-out PSNR true mesh "
              f"{psnr['true'][0]:.2f} dB / {psnr['true'][1]:.3f}, registered {psnr['registered'][0]:.2f} dB / "
              f"{psnr['registered'][1]:.3f}: gap {gap:.2f} dB (register {t_reg:.0f} s)", flush=True)
    r = np.asarray(rows)
    print(f"== {len(r)} seeds, {a.views} views {a.width}x{a.height}: mesh {r[:, 0].mean():.2f} mm (p95 "
          f"{r[:, 1].mean():.2f}); held-out PSNR true mesh {r[:, 2].mean():.2f}, registered {r[:, 3].mean():.2f}: "
          f"gap {r[:, 4].mean():.2f} dB (max {r[:, 4].max():.2f})")


if __name__ == "__main__":
    main()

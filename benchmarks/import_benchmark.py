"""Per-step time and peak memory of an imported image_v1 prior at 1K:
`python -m dora_face.benchmarks.import_benchmark [--prior F.safetensors | --standin NAME] [--size 1024]`.

One DPS step's denoiser work on one window: forward under bf16 autocast and
the backward to the input only (weights frozen), with and without
activation checkpointing, each in a fresh process so that its peak RSS
(VmHWM) is its own. WildCap's real config.json is not public here, so
without `--prior` a stand-in with random weights is used:

- `paper256`: image_v1 at the sizes of a 256^2 k-diffusion UNet (this project's `paper`
  preset: channels 128-256-256-512-512-512, depths 2-2-2-2-4-4, self-attention at the two
  lowest levels, mapping 256), with WildCap's condition (posenc, L = 8).
- `small32`: k-diffusion's published configs/config_32x32_small.json (channels 128-256-512,
  depths 2-4-4, attention from level 1): at a 1K window its attention has 262 k tokens,
  so it is only listed, not run, above 256^2.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import torch

from ..core.maps import uv_grid
from ..core.resources import peak_rss_bytes

STANDINS = {
    "paper256": {"channels": [128, 256, 256, 512, 512, 512], "depths": [2, 2, 2, 2, 4, 4],
                 "self_attn_depths": [False, False, False, False, True, True], "mapping_out": 256,
                 "cond": {"type": "posenc", "pos_enc_freq": 8}},
    "small32": {"channels": [128, 256, 512], "depths": [2, 4, 4], "self_attn_depths": [False, True, True],
                "mapping_out": 256, "cond": {"type": "posenc", "pos_enc_freq": 8}},
}


def standin_prior(name: str):
    from ..core.prior.wildcap import ImportedPrior, config_from_kdiffusion

    s = STANDINS[name]
    raw = {"model": {"type": "image_v1", "input_channels": 7, "patch_size": 1, "augment_wrapper": True,
                     "sigma_data": 0.5, "sigma_min": 0.002, "sigma_max": 80.0,
                     **{k: v for k, v in s.items() if k != "cond"}}, "cond": s["cond"]}
    torch.manual_seed(0)
    prior = ImportedPrior(config_from_kdiffusion(raw, f"stand-in {name}"))
    with torch.no_grad():
        for p in prior.parameters():
            p.copy_(torch.randn_like(p) * 0.02)
    return prior.eval().requires_grad_(False)


def run_one(args) -> dict:
    """In this process: time `--steps` DPS denoiser passes; report seconds and peak RSS."""
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.prior:
        from ..core.prior.checkpoint import load_prior

        prior = load_prior(args.prior)
    else:
        prior = standin_prior(args.standin)
    prior.set_checkpointing(bool(args.checkpointing))
    if args.bf16:
        prior.set_weight_dtype(torch.bfloat16)  # as the reconstruction does
    n = args.size
    x = torch.randn(1, 7, n, n)
    uv = uv_grid(n)[None]
    times = []
    for _ in range(args.steps):
        t0 = time.perf_counter()
        xx = x.clone().requires_grad_(args.mode == "dps")
        with torch.set_grad_enabled(args.mode == "dps"):
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bool(args.bf16)):
                y = prior(xx, torch.tensor([2.0]), uv)
            if args.mode == "dps":
                torch.autograd.grad(y.square().sum(), xx)
        times.append(time.perf_counter() - t0)
    return {"prior": args.prior or args.standin, "size": n, "mode": args.mode, "bf16": bool(args.bf16),
            "checkpointing": bool(args.checkpointing), "params_M": round(prior.n_params() / 1e6, 1),
            "seconds": [round(t, 2) for t in times], "peak_rss_gb": round(
                peak_rss_bytes() / 1024**3, 2), "threads": torch.get_num_threads()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m dora_face.benchmarks.import_benchmark", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--prior", default=None, help="a converted prior (default: a random-weight stand-in)")
    p.add_argument("--standin", choices=sorted(STANDINS), default="paper256")
    p.add_argument("--size", type=int, default=1024, help="window side (1024: the whole 1K map, the default tiling)")
    p.add_argument("--steps", type=int, default=2, help="passes per setting (the first includes warm-up)")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--modes", default="fwd,dps", help="fwd (no gradient) and/or dps (backward to the input)")
    p.add_argument("--one", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--mode", default="dps", help=argparse.SUPPRESS)
    p.add_argument("--checkpointing", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--bf16", type=int, default=1, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.one:
        print(json.dumps(run_one(args)), flush=True)
        return 0
    base = [sys.executable, "-m", __spec__.name, "--one", "--size", str(args.size), "--steps", str(args.steps),
            "--standin", args.standin] + (["--prior", args.prior] if args.prior else []) + \
        (["--threads", str(args.threads)] if args.threads else [])
    settings = []
    for mode in args.modes.split(","):
        # without checkpointing a 1K window needs ~30 GB (16x the 256^2 number): only measured at <= 256
        settings += [(mode, 1)] if mode == "fwd" or args.size > 256 else [(mode, 1), (mode, 0)]
    for mode, ckpt in settings:
        r = subprocess.run(base + ["--mode", mode, "--checkpointing", str(ckpt)], capture_output=True, text=True)
        print(r.stdout.strip() or f"{mode} checkpointing={ckpt}: failed (rc {r.returncode}) {r.stderr[-300:]}",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Size, FLOPs and speed of a prior: `python -m dora_face.training.benchmark [--config demo]`.

Prints the parameter count, the FLOPs of one forward pass (torch's
FlopCounterMode: matmuls, convolutions and attention, 2 FLOPs per
multiply-add) per 64^2 patch and per texel, and the wall time in float32 and
bf16 autocast of three passes:

- fwd:   denoiser forward without gradients (sampling),
- dps:   forward + backward to the input only, weights frozen (guided reconstruction),
- train: forward + backward with weight gradients (training),

at batch 8 of 64^2 and at 1 x 320^2 (and any `--sizes BxS`). Each number is
the fastest of `--reps` runs after one warm-up run.
"""

from __future__ import annotations

import argparse

import torch
from torch.utils.flop_counter import FlopCounterMode

from ..benchmarks.cases import best_time
from ..core.maps import uv_grid
from ..core.prior.config import PRESETS, get_config
from ..core.prior.edm import Prior


def forward_flops(prior: Prior, size: int) -> int:
    x = torch.zeros(1, prior.config.channels, size, size)
    uv = uv_grid(prior.config.map_resolution, 0, 0, size)[None] if size <= prior.config.map_resolution else \
        torch.rand(1, 2, size, size)
    with FlopCounterMode(display=False) as fc, torch.no_grad():
        prior(x, torch.ones(1), uv)
    return int(fc.get_total_flops())


def time_pass(prior: Prior, batch: int, size: int, mode: str, bf16: bool, reps: int = 4) -> float:
    """Seconds of the fastest of `reps` runs (after a warm-up) of one pass (fwd | dps | train)."""
    g = torch.Generator().manual_seed(0)
    x = torch.rand(batch, prior.config.channels, size, size, generator=g) * 2 - 1
    uv = torch.rand(batch, 2, size, size, generator=g)
    sigma = torch.ones(batch)
    prior.requires_grad_(mode == "train")

    def run():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            if mode == "fwd":
                with torch.no_grad():
                    return prior(x, sigma, uv)
            xx = x.clone().requires_grad_(mode == "dps")
            y = prior(xx, sigma, uv)
        y.square().sum().backward()
        prior.zero_grad(set_to_none=True)

    return best_time(run, reps)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m dora_face.training.benchmark", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="demo", choices=sorted(PRESETS))
    p.add_argument("--sizes", default="8x64,1x320", help="comma-separated BATCHxSIZE cases")
    p.add_argument("--modes", default="fwd,dps,train")
    p.add_argument("--reps", type=int, default=4)
    p.add_argument("--threads", type=int, default=None)
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = get_config(args.config)
    torch.manual_seed(0)
    prior = Prior(cfg)
    n = prior.n_params()
    f64 = forward_flops(prior, 64)
    print(f"config {cfg.preset}: widths {list(cfg.widths)}, depths {list(cfg.depths)}, attention at levels "
          f"{[i for i, a in enumerate(cfg.attn) if a]}, cond {cfg.cond} ({prior.cond_channels} channels)")
    print(f"parameters {n:,} ({n * 4 / 2**20:.1f} MiB float32)")
    print(f"forward FLOPs: {f64 / 1e9:.3f} G per 64x64 patch, {f64 / 64**2 / 1e3:.0f} k per texel; "
          f"{forward_flops(prior, 320) / 1e9:.2f} G per 320x320")
    print(f"threads {torch.get_num_threads()}; fastest of {args.reps} runs")
    for case in args.sizes.split(","):
        b, s = (int(v) for v in case.lower().split("x"))
        for mode in args.modes.split(","):
            res = {bf: time_pass(prior, b, s, mode, bf, args.reps) for bf in (False, True)}
            tex = b * s * s
            print(f"  {b} x {s}^2 {mode:5s}  fp32 {res[False] * 1e3:7.0f} ms ({tex / res[False] / 1e6:5.2f} Mtexel/s)"
                  f"   bf16 {res[True] * 1e3:7.0f} ms ({tex / res[True] / 1e6:5.2f} Mtexel/s)"
                  f"   bf16 speed-up {res[False] / res[True]:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

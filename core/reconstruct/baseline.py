"""The prior-free baseline (`method="optimize"`, CoRA-like): Adam on the full maps through the same renderer."""

from __future__ import annotations

import threading

import torch

from ..maps import model_to_maps
from ..render import Lights, MapRenderer, PixelSet
from .fit import adam_fit, total_variation

LR = 0.02  # Adam's learning rate (recorded in report.json)
SMOOTHNESS = 2e-3


def optimize_maps(px: PixelSet, lights: Lights, resolution: int, steps: int, roughness: float, seed: int = 0,
                  smooth: float = SMOOTHNESS, callback=None, cancel: threading.Event | None = None) -> torch.Tensor:
    """The prior-free comparison point: Adam on full maps through the same renderer, with a mild total-variation
    regularizer. Returns [7, N, N] in model space (like the sampler)."""
    dev = px.normal.device
    torch.manual_seed(seed)
    n = resolution
    sel = torch.nonzero(px.mask).reshape(-1)
    sub = px.subset(sel)
    mr = MapRenderer(sub, n)
    x = torch.zeros(7, n, n, device=dev)
    x[0:3] = 0.0  # sRGB 0.5
    x[3] = -0.2  # s = 0.4
    x[6] = 1.0  # flat normals
    x.requires_grad_(True)
    npx = max(len(sub), 1)

    def loss_fn():
        m = model_to_maps(x, roughness)
        mat = torch.cat([m.diffuse, m.specular, m.normal, m.roughness], 0)
        err = mr.sse(mat, lights)
        return err / npx + smooth * total_variation(x, "sum") / (n * n), float(err.detach())

    on_step = None if callback is None else (lambda it, err: callback(it, steps, err, x.detach()))
    adam_fit([{"params": [x], "lr": LR}], steps, loss_fn, eta_min=0.002, cancel=cancel, on_step=on_step)
    return x.detach()


def quick_fit(px: PixelSet, lights: Lights, resolution: int, roughness: float, seed: int = 0,
              cancel: threading.Event | None = None) -> torch.Tensor:
    """The sampler's warm start: optimize_maps at N/4 on a fixed random 300k-pixel subset (seconds, not minutes),
    resampled to N. Model space [7, N, N]."""
    from ..maps import resample

    sel = torch.nonzero(px.mask).reshape(-1)
    if len(sel) > 300_000:
        g = torch.Generator().manual_seed(seed)
        sel = sel[torch.randperm(len(sel), generator=g)[:300_000].to(sel.device)]
    n = max(16, resolution // 4)
    return resample(optimize_maps(px.subset(sel), lights, n, 150, roughness, seed=seed, cancel=cancel), resolution)

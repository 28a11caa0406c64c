"""A guidance without the denoiser's Jacobian (`--guidance prox`): per step, a proximal data step on the
denoised estimate, then a re-noising to the next noise level, after DiffPIR (Zhu et al., CVPR 2023) with DAPS'
anchor width r_t proportional to sigma_t (Zhang et al., CVPR 2025).

For one patch at one sampler step (model space; everything else, the tiling, the feathered blend, the consensus
of samples and the data-consistency phase, is what `--guidance dps` uses, core/posterior.py):

    x0_hat   = D(x_t, sigma_t, uv)                              under torch.no_grad(): no graph, no backward
    w        = zeta_t / sqrt(L_pho(x0_hat))                     DPS' normalized step length (core/posterior.py)
    x0_tilde = argmin_x  w L_pho(x) + |x - x0_hat|^2 / (2 r_t^2),   r_t = r sigma_t
    x_{t-1}  = x0_tilde + sigma_{t-1} (sqrt(1 - eta) eps_hat + sqrt(eta) eps),  eps_hat = (x_t - x0_tilde) / sigma_t

The argmin is approximated by `iters` forward-backward (proximal gradient) steps of unit length from x0_hat:
v = x - w grad L_pho(x), then the exact proximal map of the Gaussian pull, x = (r_t^2 v + x0_hat) / (r_t^2 + 1).
Their fixed point is the argmin whatever the step (tested on a quadratic data term against the closed form), and
with one step and no pull the data step is exactly `--guidance x0`'s gradient, taken on x0_hat instead of x_t.
Only the renderer is differentiated, with respect to the maps (the patch context's `patch_losses`, the fused
renderer's cheap backward); the denoiser runs forward only. r_t shrinks with the noise: early, x0_hat is a
blurry guess and the frames may move it far; late, x_t has already absorbed the frames and x0_hat is trusted
(DiffPIR's rho_t = lambda sigma_n^2 / sigma_t^2 is the same pull). eta = 0 is DDIM from x0_tilde (DiffPIR's
deterministic end; zeta' = 0 is then plain DDIM); eta = 1 replaces the predicted noise by fresh noise (DAPS'
decoupled re-noising). The fresh noise is drawn for the full map, so overlapping windows see the same noise.

Arrays: maps [C, N, N], patches [B, C, p+, p+], as in core/posterior.py.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

import torch

from .errors import SettingsError, check_cancel
from .sampling import ddim_step
from .tiling import Blender, split_patches


@dataclass
class Prox:
    """The proximal guidance's own settings (zeta', its taper and the tiling are the Guide's)."""

    iters: int = 2  # forward-backward steps per sampler step (each: one render and its backward per window)
    r: float = 1.0  # r_t = r * sigma_t, the anchor's width (model units); <= 0: no anchor (pure gradient steps)
    eta: float = 0.0  # share of fresh noise in the re-noising: 0 DDIM from x0_tilde, 1 DAPS' fresh noise
    seed: int = 0  # the fresh noise's seed (eta > 0)

    def __post_init__(self):
        if self.iters < 1:
            raise SettingsError(f"the proximal guidance needs at least one step per sampler step (got {self.iters}).")
        if not 0.0 <= self.eta <= 1.0:
            raise SettingsError(f"the re-noising share eta must be in [0, 1] (got {self.eta}).")


def prox_solve(x0_hat: torch.Tensor, losses_fn: Callable[[torch.Tensor], torch.Tensor], zeta: float, r: float,
               iters: int) -> tuple[torch.Tensor, torch.Tensor, dict[str, float]]:
    """argmin_x w_b L_b(x) + |x - x0_hat_b|^2 / (2 r^2) for every patch b of x0_hat [B, C, h, w], w_b =
    zeta / sqrt(L_b(x0_hat)) (0 where L_b is 0), by `iters` unit forward-backward steps from x0_hat.
    losses_fn: [B, C, h, w] -> [B] (differentiable in its input). r <= 0: no anchor.
    Returns (x0_tilde, L(x0_hat) [B] detached, {"render": s, "backward": s})."""
    a = x0_hat.detach()
    x = a
    w = None
    l0 = None
    tm = {"render": 0.0, "backward": 0.0}
    r2 = r * r if r > 0 else math.inf
    for _ in range(iters):
        t0 = time.perf_counter()
        xg = x.detach().requires_grad_(True)
        with torch.enable_grad():
            losses = losses_fn(xg)
        t1 = time.perf_counter()
        if w is None:
            l0 = losses.detach()
            w = torch.where(l0 > 0, zeta / l0.clamp_min(1e-12).sqrt(), torch.zeros_like(l0))
            if zeta <= 0 or not bool((l0 > 0).any()):
                tm["render"] += t1 - t0
                return a.clone(), l0, tm
        grad, = torch.autograd.grad(losses.sum(), xg)
        with torch.no_grad():
            v = xg.detach() - w.view(-1, *([1] * (a.ndim - 1))).to(a.dtype) * grad
            x = v if math.isinf(r2) else (r2 * v + a) / (r2 + 1.0)
        tm["render"] += t1 - t0
        tm["backward"] += time.perf_counter() - t1
    return x.detach(), l0, tm


def renoise(x_t: torch.Tensor, x0: torch.Tensor, sigma: float, sigma_next: float, eta: float = 0.0,
            fresh: torch.Tensor | None = None) -> torch.Tensor:
    """x_{t-1} = x0 + sigma_next (sqrt(1 - eta) (x_t - x0) / sigma + sqrt(eta) fresh); eta = 0 is DDIM (eta_DDIM 0)."""
    if eta <= 0 or sigma_next <= 0:
        return ddim_step(x_t, x0, sigma, sigma_next)
    if fresh is None:
        raise ValueError("renoise with eta > 0 needs the fresh noise")
    eps_hat = (x_t - x0) / sigma
    return x0 + sigma_next * (math.sqrt(1.0 - eta) * eps_hat + math.sqrt(eta) * fresh)


def fresh_noise(shape: tuple[int, ...], seed: int, sigma: float, device, dtype) -> torch.Tensor:
    """N(0, I) for one step: seeded by the run's seed and the step's sigma (so a step is reproducible alone)."""
    s = (int(seed) * 1_000_003 + int(round(float(sigma) * 1e6))) % (2**63 - 1)
    g = torch.Generator(device="cpu").manual_seed(s)
    return torch.randn(shape, generator=g, dtype=torch.float32).to(device=device, dtype=dtype)


def prox_step(denoiser: Callable, x: torch.Tensor, sigma: float, sigma_next: float, ctx, zeta: float, prox: Prox,
              want_x0: bool = False, cancel: threading.Event | None = None,
              extra_args: dict[str, Any] | None = None) -> dict[str, Any]:
    """One step of the proximal guidance on the full map [C, N, N] (the module docstring), patch batch by patch
    batch through `ctx` (core/posterior.py's PatchContext), blended as `dps_step` blends. Returns dps_step's dict:
    {"x", "loss" (sum of L_pho(x0_hat) over patches), "denoised" (blended x0_hat or None), "timings"}."""
    extra_args = extra_args or {}
    r_t = prox.r * sigma if prox.r > 0 else 0.0
    xp_all = split_patches(x, ctx.patches)
    fresh_all = None
    if prox.eta > 0 and sigma_next > 0:
        fresh_all = split_patches(fresh_noise(tuple(x.shape), prox.seed, sigma, x.device, x.dtype), ctx.patches)
    out = Blender(x.shape[0], ctx.resolution, x.dtype, x.device)
    x0_blend = Blender(x.shape[0], ctx.resolution, x.dtype, x.device) if want_x0 else None
    total = 0.0
    tm = {"denoise": 0.0, "render": 0.0, "backward": 0.0, "blend": 0.0}
    for b0 in range(0, len(ctx.patches), ctx.batch):
        check_cancel(cancel)  # per batch of patches, as dps_step
        ids = list(range(b0, min(b0 + ctx.batch, len(ctx.patches))))
        xp = xp_all[ids]
        sig = torch.full((len(ids),), sigma, device=x.device)
        t0 = time.perf_counter()
        with torch.no_grad():
            with torch.autocast(ctx.device.type, dtype=torch.bfloat16, enabled=ctx.bf16):
                x0 = denoiser(xp, sig, ctx.uv_patches[ids], **extra_args)
            x0 = x0.to(x.dtype)
        t1 = time.perf_counter()
        x0t, losses, tp = prox_solve(x0, lambda m: ctx.patch_losses(m, ids), zeta, r_t, prox.iters)
        t3 = time.perf_counter()
        with torch.no_grad():
            fresh = None if fresh_all is None else fresh_all[ids]
            nxt = renoise(xp, x0t, sigma, sigma_next, prox.eta, fresh)
            w = None if ctx.weights is None else [ctx.weights[k] for k in ids]
            out.add(nxt, [ctx.patches[k] for k in ids], w)
            if x0_blend is not None:
                x0_blend.add(x0, [ctx.patches[k] for k in ids], w)
        total += float(losses.sum())
        tm["denoise"] += t1 - t0
        tm["render"] += tp["render"]
        tm["backward"] += tp["backward"]
        tm["blend"] += time.perf_counter() - t3
    t4 = time.perf_counter()
    x_next = out.result()
    tm["blend"] += time.perf_counter() - t4
    return {"x": x_next, "loss": total, "denoised": x0_blend.result() if want_x0 else None, "timings": tm}

"""The lighting fit: what lighting.json lacks (flash intensity, SH), estimated from the frames."""

from __future__ import annotations

import math
import threading

import numpy as np
import torch

from ..capture import Lighting
from ..render import Lights, MapRenderer, PixelSet
from .fit import adam_fit, total_variation


def estimate_lighting(px: PixelSet, given: Lighting, steps: int = 400, resolution: int = 64, seed: int = 0,
                      cancel: threading.Event | None = None) -> tuple[Lighting, dict]:
    """Estimate what lighting.json lacks (flash intensity and/or SH) by Adam over the frames, jointly with
    smooth low-resolution diffuse and specular albedo maps (flat normals, the capture's roughness).

    The flash intensity and the albedos share one global scale (doubling both halves nothing in the
    images), so when the flash is unknown it is taken white (phone JPEGs are white-balanced) and the scale
    is fixed by making the median diffuse luminance of the observed face 0.25, a typical skin value.
    """
    dev = px.normal.device
    n = resolution
    sel = torch.nonzero(px.mask).reshape(-1)
    if len(sel) > 300_000:  # a fixed random subset is plenty for 9 + 3 parameters and two small maps
        g = torch.Generator().manual_seed(seed)
        sel = sel[torch.randperm(len(sel), generator=g)[:300_000].to(dev)]
    sub = px.subset(sel)
    mr = MapRenderer(sub, n)
    albedo_logit = _initial_albedo_logit(sub, mr, given, n).requires_grad_(True)
    spec_logit = torch.full((1, n, n), -0.4, device=dev, requires_grad=True)
    if given.sh is not None:
        sh = torch.as_tensor(given.sh, dtype=torch.float32, device=dev)
    else:
        sh = torch.zeros(9, 3, device=dev)
        sh[0] = -0.3
        sh.requires_grad_(True)
    est_flash = given.flash_intensity is None
    log_flash = torch.tensor(math.log(2500.0), device=dev, requires_grad=est_flash)
    groups = [{"params": [albedo_logit, spec_logit], "lr": 0.05}]
    if given.sh is None:
        groups.append({"params": [sh], "lr": 0.01})
    if est_flash:
        groups.append({"params": [log_flash], "lr": 0.01})
    const = torch.zeros(4, n, n, device=dev)
    const[2] = 1.0  # flat tangent-space normal
    const[3] = given.roughness
    lum_w = torch.tensor([0.2126, 0.7152, 0.0722], device=dev).view(3, 1, 1)

    def loss_fn():
        albedo = torch.sigmoid(albedo_logit)
        if est_flash:
            albedo = albedo * (0.25 / (albedo * lum_w).sum(0).median().clamp_min(1e-4))
        maps = torch.cat([albedo.clamp(0, 1), torch.sigmoid(spec_logit), const], 0)
        flash = torch.exp(log_flash).expand(3) if est_flash else \
            torch.as_tensor(given.flash_intensity, dtype=torch.float32, device=dev)
        sse = mr.sse(maps, Lights(flash, sh, given.softplus_beta, given.transfer))
        # smoothness keeps the low-resolution maps from explaining shading
        loss = sse / max(sub.target.numel(), 1) + 1e-3 * (total_variation(albedo_logit) + total_variation(spec_logit))
        return loss, float(loss.detach())

    history = adam_fit(groups, steps, loss_fn, eta_min=1e-4, cancel=cancel)
    flash_v = np.repeat(math.exp(float(log_flash.detach())), 3) if est_flash else np.asarray(given.flash_intensity, float)
    out = Lighting(flash_intensity=flash_v, sh=sh.detach().cpu().double().numpy(), softplus_beta=given.softplus_beta,
                   transfer=given.transfer, roughness=given.roughness)
    return out, {"estimated": [k for k, v in (("flash_intensity", est_flash), ("sh", given.sh is None)) if v],
                 "loss_first": history[0], "loss_last": history[-1], "steps": steps, "resolution": n}


def _initial_albedo_logit(sub: PixelSet, mr: MapRenderer, given: Lighting, n: int) -> torch.Tensor:
    """A data-driven start: per texel, the mean of I_lin / F over the pixels that see it, where F is the flash
    shading of a white Lambert-like surface (ambient ignored), so the joint fit starts near the right colours."""
    from ..render import decode

    dev = sub.normal.device
    flash = torch.as_tensor(given.flash_intensity if given.flash_intensity is not None else [2500.0] * 3,
                            dtype=torch.float32, device=dev)
    white = torch.zeros(8, n, n, device=dev)
    white[0:3] = 1.0
    white[6] = 1.0
    white[7] = given.roughness
    with torch.no_grad():
        f = mr.render(white, Lights(flash, torch.full((9, 3), -10.0, device=dev), given.softplus_beta, 1.0),
                      flash_only=True)
        ratio = decode(sub.target, given.transfer) / f.clamp_min(1e-3)
        ok = (f > 0.02).all(1)
        X = (sub.X[ok] * n).long().clamp(0, n - 1)
        Y = (sub.Y[ok] * n).long().clamp(0, n - 1)
        idx = Y * n + X
        acc = torch.zeros(n * n, 3, device=dev).index_add_(0, idx, ratio[ok].clamp(0, 1))
        cnt = torch.zeros(n * n, device=dev).index_add_(0, idx, torch.ones(len(idx), device=dev))
        mean = acc.sum(0) / cnt.sum().clamp_min(1)
        c = torch.where(cnt[:, None] > 0, acc / cnt.clamp_min(1)[:, None], mean).clamp(0.02, 0.95)
        c = c.T.reshape(3, n, n)
    return torch.logit(c)

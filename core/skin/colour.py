"""Skin colour: the chromophore absorption model from melanin, blood, yellowing and venous tint to linear albedo."""

from __future__ import annotations

import torch

# Fitted (least squares) so that melanin 0 .. 20 spans measured skin albedos from
# very light (sRGB ~228,188,170) to very dark (~58,38,28): the optical density
# D = s * ln(1 + mel * eps / s) saturates in green and blue first, which is what
# makes dark skin brown rather than orange under a plain Beer-Lambert law.
_C0 = torch.tensor([0.80, 0.56, 0.46])                 # bloodless, melanin-free base albedo
_EPS_MEL = torch.tensor([1.0, 1.72, 2.87])
_MEL_SAT = 0.873
_EPS_HB = torch.tensor([0.10, 0.55, 0.45])             # oxy-haemoglobin: absorbs green and blue
_EPS_YEL = torch.tensor([0.0, 0.25, 1.0])              # carotene / pheomelanin-like yellowing
_EPS_DEOXY = torch.tensor([0.30, 0.22, 0.05])          # venous tint (under-eye): darkens red/green


def chromophores_to_albedo(mel: torch.Tensor, hb: torch.Tensor, yel: torch.Tensor,
                           deoxy: torch.Tensor | float = 0.0) -> torch.Tensor:
    """[3, H, W] linear albedo from per-texel chromophore maps [H, W] (all >= 0)."""
    e = lambda t: t.view(3, 1, 1)  # noqa: E731
    d_mel = _MEL_SAT * torch.log1p(mel[None] * e(_EPS_MEL) / _MEL_SAT)
    # blood shows less through dark epidermis (the light reaching the dermis is dimmer and redder)
    vis = 1.0 / (1.0 + 0.08 * mel[None])
    d = d_mel + e(_EPS_HB) * hb[None] * vis + e(_EPS_YEL) * yel[None] + e(_EPS_DEOXY) * deoxy * vis
    return (e(_C0) * torch.exp(-d)).clamp(0.0, 1.0)


def luminance(c: torch.Tensor) -> torch.Tensor:
    return 0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2]


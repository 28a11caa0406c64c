"""From height to the tangent-space normal."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def height_to_normal(h: torch.Tensor, strength: float = 1.0) -> torch.Tensor:
    """[3, N, N] unit tangent-space normal of a height field [N, N] given in UV length units.

    n = normalize(-k dh/du, -k dh/dv, 1) with central differences; row 0 is the
    top (largest v), so dh/dv is (row above - row below) / (2 / N).
    """
    n = h.shape[-1]
    hp = F.pad(h[None, None], (1, 1, 1, 1), mode="replicate")[0, 0]
    dhdu = (hp[1:-1, 2:] - hp[1:-1, :-2]) * (n / 2.0)
    dhdv = (hp[:-2, 1:-1] - hp[2:, 1:-1]) * (n / 2.0)
    nrm = torch.stack([-strength * dhdu, -strength * dhdv, torch.ones_like(h)])
    return nrm / nrm.norm(dim=0, keepdim=True)

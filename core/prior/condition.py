"""The prior's condition: where a patch sits in the UV layout (paper Sec. 4.2).

Input: the patch's raw UV map `[B, 2, h, w]`, texel-centre (u, v) in [0, 1]
as `core.maps.uv_grid` gives it (v = 0 is the bottom row of the map).
Output: `[B, C, h, w]` float32 channels concatenated to the UNet's input:

- `posenc` (default): NeRF positional encoding (Mildenhall et al. 2020),
  (2 uv - 1, sin(2^k pi uv), cos(2^k pi uv) for k < L), C = 2 + 4 L.
  The UV map is spatially low-frequency; the encoding makes it distinctive.
- `raw_uv`: 2 uv - 1 only, C = 2 (the paper's "w/o pos. enc." ablation).
- `none`: C = 0 (the "w/o UV cond." ablation).
"""

from __future__ import annotations

import math

import torch


def cond_channels(cond: str, octaves: int) -> int:
    return {"posenc": 2 + 4 * octaves, "raw_uv": 2, "none": 0}[cond]


def encode_uv(uv: torch.Tensor, cond: str = "posenc", octaves: int = 6) -> torch.Tensor:
    """[B, 2, h, w] raw uv -> [B, cond_channels, h, w] float32 (computed in float32 under autocast too)."""
    if uv.ndim != 4 or uv.shape[1] != 2:
        raise ValueError(f"uv must be [B, 2, h, w], got {tuple(uv.shape)}")
    uv = uv.float()
    if cond == "none":
        return uv.new_zeros(uv.shape[0], 0, *uv.shape[2:])
    feats = [uv * 2 - 1]
    if cond == "posenc":
        freqs = (2.0 ** torch.arange(octaves, dtype=torch.float32, device=uv.device)) * math.pi
        ang = uv[:, :, None] * freqs[None, None, :, None, None]  # [B, 2, L, h, w]
        ang = ang.flatten(1, 2)
        feats += [ang.sin(), ang.cos()]
    elif cond != "raw_uv":
        raise ValueError(f"unknown condition {cond!r}")
    return torch.cat(feats, dim=1)

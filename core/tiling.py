"""The tiling of the map into overlapping patch windows and their blend back (paper Sec. 5.2, Eq. 17, the Tiled
Diffusion blend; the feathered weights of core/posterior.py's docstring). Shared by every guidance
(core/posterior.py's DPS step, core/guidance.py's proximal step).

Arrays: maps [C, N, N], patches [B, C, p+, p+].
"""

from __future__ import annotations

import math

import torch

from .errors import SettingsError
from .render import Patch


def patch_grid(resolution: int, p: int, p_pad: int) -> list[Patch]:
    """Overlapping square patches of size p + 2 p_pad covering an N x N map.

    Tile (i, j) covers rows [i p, (i + 1) p) (the last tile is shifted to end at N);
    its patch extends p_pad beyond on every side, shifted to stay inside the map.
    With p_pad = 0 and p dividing N the patches are the disjoint tiles.
    """
    if p < 1:
        raise SettingsError(f"patch size p must be >= 1 (got {p}).")
    if p_pad < 0:
        raise SettingsError(f"padding p_pad must be >= 0 (got {p_pad}).")
    if p_pad >= p and p < resolution:
        raise SettingsError(f"p_pad ({p_pad}) must be smaller than p ({p}): the padding only makes neighbouring "
                            "patches overlap. Use e.g. --pad {p // 4}.")
    size = min(p + 2 * p_pad, resolution)
    n_tiles = max(1, math.ceil(resolution / p))
    starts = []
    for i in range(n_tiles):
        t0 = min(i * p, max(resolution - p, 0))
        s = min(max(t0 - p_pad, 0), resolution - size)
        starts.append(s)
    starts = sorted(set(starts))
    return [Patch(r, c, size) for r in starts for c in starts]


def split_patches(x: torch.Tensor, patches: list[Patch]) -> torch.Tensor:
    """[C, N, N] -> [B, C, p+, p+]."""
    return torch.stack([x[:, q.row0:q.row0 + q.size, q.col0:q.col0 + q.size] for q in patches])


def blend_patches(xp: torch.Tensor, patches: list[Patch], resolution: int) -> torch.Tensor:
    """[B, C, p+, p+] -> [C, N, N]: each texel is the mean of the patches covering it (binary masks M^ij)."""
    b = Blender(xp.shape[1], resolution, xp.dtype, xp.device)
    b.add(xp, patches)
    if bool((b.cnt == 0).any()):
        raise ValueError("patches do not cover the map")
    return b.result()


def feather_weights(patch: Patch, resolution: int, p_pad: int, margin: int | None = None) -> torch.Tensor:
    """[1, s, s] blend weights of a patch window: 1 inside; next to every window edge that is not a map edge,
    0 over the outer `margin` texels (where the UNet saw the least context), then a linear ramp up to the
    2 p_pad - margin mark. Neighbouring windows overlap by at least 2 p_pad, and two ramps that meet there
    sum to one (a partition of unity, as in Mixture of Diffusers' weighted tiles, which the paper cites)."""
    s = patch.size
    if p_pad <= 0:
        return torch.ones(1, s, s)
    m = p_pad // 4 if margin is None else margin
    m = min(m, p_pad - 1)
    d = torch.arange(s, dtype=torch.float64)
    ramp = lambda dist: ((dist - m + 0.5) / (2 * (p_pad - m))).clamp(0.0, 1.0)

    def profile(start: int) -> torch.Tensor:
        w = torch.ones(s, dtype=torch.float64)
        if start > 0:
            w = torch.minimum(w, ramp(d))
        if start + s < resolution:
            w = torch.minimum(w, ramp(s - 1 - d))
        return w

    return (profile(patch.row0)[:, None] * profile(patch.col0)[None, :]).float()[None]


class Blender:
    """Running blend: add patch results one batch at a time, then `result()`: the (weighted) mean of the
    patches covering each texel. `weights` (one [1, s, s] tensor per patch) default to the binary masks
    M^ij of the paper's Eq. 17."""

    def __init__(self, channels: int, resolution: int, dtype=torch.float32, device="cpu"):
        self.acc = torch.zeros(channels, resolution, resolution, dtype=dtype, device=device)
        self.cnt = torch.zeros(1, resolution, resolution, dtype=dtype, device=device)

    def add(self, xp: torch.Tensor, patches: list[Patch], weights: list[torch.Tensor] | None = None) -> None:
        for j, (q, t) in enumerate(zip(patches, xp)):
            sl = (slice(None), slice(q.row0, q.row0 + q.size), slice(q.col0, q.col0 + q.size))
            if weights is None:
                self.acc[sl] += t
                self.cnt[sl] += 1
            else:
                w = weights[j].to(t.dtype)
                self.acc[sl] += t * w
                self.cnt[sl] += w

    def result(self) -> torch.Tensor:
        return self.acc / torch.where(self.cnt > 0, self.cnt, torch.ones_like(self.cnt))

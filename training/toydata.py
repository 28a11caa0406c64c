"""Toy scan folders for tests and smoke runs (not skin: the procedural generator makes that).

A toy subject has a random skin tone, a red, low-specular lip blob, darker
brows and a shiny forehead at the template's reference positions, white
noise on the albedo and a tangent-space normal map from a smoothed random
height field. Everything is mirror-symmetric in u when `symmetric=True`
(normal x antisymmetric), which tests of the mirror augmentation rely on.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F

from ..core.maps import Maps, uv_grid, write_maps


def toy_subject(resolution: int, seed: int, symmetric: bool = False, regions: dict | None = None) -> Maps:
    n = resolution
    g = torch.Generator().manual_seed(seed)
    uv = uv_grid(n)
    u, v = uv[0], uv[1]
    if regions is None:
        from .dataset import reference_uvs

        regions = reference_uvs()

    def blob(c, su, sv):
        du = (u - c[0]).abs()
        if symmetric:
            du = torch.minimum(du, (1 - u - c[0]).abs())
        return torch.exp(-(du**2 / su**2 + (v - c[1]) ** 2 / sv**2))

    lip = blob(regions["lip"], 0.08, 0.03)
    brow = blob(regions["eyebrow"], 0.06, 0.015)
    fore = blob(regions["forehead"], 0.2, 0.06)
    tone = 0.25 + 0.5 * torch.rand(1, generator=g).item()
    base = torch.tensor([1.0, 0.72, 0.6])[:, None, None] * tone
    d = base + torch.tensor([0.25, -0.08, -0.05])[:, None, None] * lip - 0.6 * base * brow
    noise = torch.randn(3, n, n, generator=g)
    if symmetric:
        noise = (noise + noise.flip(-1)) / 2
    d = (d * (1 + 0.08 * noise)).clamp(0.01, 1)
    s = (0.45 - 0.35 * lip + 0.3 * fore - 0.2 * brow).clamp(0, 1)[None]
    h = torch.randn(1, 1, n, n, generator=g)
    if symmetric:
        h = (h + h.flip(-1)) / 2
    h = F.avg_pool2d(F.pad(h, (1, 1, 1, 1), mode="reflect"), 3, 1)[0, 0] * 2.0
    # the map's +x is +u (cols), +y is +v (up = decreasing rows)
    dx = (F.pad(h[None, None], (1, 1, 0, 0), mode="replicate")[0, 0, :, 2:] -
          F.pad(h[None, None], (1, 1, 0, 0), mode="replicate")[0, 0, :, :-2]) / 2
    dy = -(F.pad(h[None, None], (0, 0, 1, 1), mode="replicate")[0, 0, 2:, :] -
           F.pad(h[None, None], (0, 0, 1, 1), mode="replicate")[0, 0, :-2, :]) / 2
    nm = F.normalize(torch.stack([-dx, -dy, torch.ones_like(dx)]), dim=0)
    return Maps(d, s, nm, torch.full_like(s, 0.4))


def write_toy_dataset(root: str | Path, n_subjects: int, resolution: int, seed: int = 0,
                      symmetric: bool = False) -> Path:
    """root/subject_000 ... with the contract's PNGs (16-bit); returns root."""
    from .dataset import reference_uvs

    root = Path(root)
    regions = reference_uvs()
    for i in range(n_subjects):
        write_maps(root / f"subject_{i:03d}", toy_subject(resolution, seed + i, symmetric, regions), exr=False)
    return root

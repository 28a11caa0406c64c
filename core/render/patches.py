"""Rendering material maps into the pixels that see them.

`MapRenderer` renders a full N x N map into every pixel of a PixelSet. `PatchRenderer` is the paper's patch
rendering (Sec. 5.2, "Efficient Implementation"): a patch (row0, col0, size) renders exactly the pixels whose
(X, Y) fall inside it, sampling the patch tensor itself through the affine map X' = X - col0, Y' = Y - row0
(the closed-form translation of the UV coordinates; the scale is 1 at the full map's texel size). It equals
full-map rendering wherever the trilinear footprint stays inside the patch (at mip level l, about 2^(l-1)
texels from the border); nearer the border the patch's own edge texels are repeated (clamp-to-edge), as at
the border of the full map. The mip level is computed from the full map's resolution and clamped to the
levels the patch can build, so interior pixels agree exactly.

Both shade with render/fused.py (fused=True, the default `fused.FUSED`) or the eager reference
render/model.shade.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from . import fused as _fused
from .fused import shade_fused, squared_error
from .model import Lights, shade
from .pixels import PixelSet
from .texture import MipSampler, footprint_reach, lod_of, mip_levels_possible, mip_table

class MapRenderer:
    """Render a full N x N material map into every pixel of a PixelSet. fused: shade_fused / shade_sse
    (None: render.fused.FUSED), else the eager reference `shade`."""

    def __init__(self, px: PixelSet, resolution: int, max_level: int | None = None, dtype=torch.float32,
                 fused: bool | None = None):
        self.px = px
        self.fused = _fused.FUSED if fused is None else fused
        self.resolution = resolution
        self.max_level = mip_levels_possible(resolution, resolution) if max_level is None else max_level
        n = resolution
        self.sampler = MipSampler(px.X * n, px.Y * n, lod_of(px, n), n, n, self.max_level).to(dtype)

    def material(self, maps: torch.Tensor) -> torch.Tensor:
        """[K, 8] per-pixel material from maps [8, N, N]."""
        return self.sampler.sample(mip_table(maps, self.max_level))

    def render(self, maps: torch.Tensor, lights: Lights, flash_only: bool = False) -> torch.Tensor:
        """[K, 3] encoded pixel values."""
        return (shade_fused if self.fused else shade)(self.material(maps), self.px, lights, flash_only)

    def sse(self, maps: torch.Tensor, lights: Lights, flash_only: bool = False) -> torch.Tensor:
        """sum over the pixels of (render - px.target)^2, a scalar (fused: value and gradient in one pass)."""
        return squared_error(self.material(maps), self.px, lights, self.px.target, flash_only, self.fused)


@dataclass
class Patch:
    row0: int
    col0: int
    size: int  # square patch of size x size texels


class PatchRenderer:
    """Render patches of an N x N map directly into the pixels that see them (no padding to the full map).

    Per-patch pixel lists and lookups are built once. `render(k, patch_maps)`
    returns the encoded values of `pixels(k)` (indices into the PixelSet).
    """

    def __init__(self, px: PixelSet, resolution: int, patches: list[Patch], max_level: int | None = None,
                 dtype=torch.float32, only_masked: bool = False, interior_only: bool = False,
                 fused: bool | None = None):
        self.px = px
        self.fused = _fused.FUSED if fused is None else fused
        self.resolution = resolution
        self.patches = patches
        n = resolution
        X = px.X * n
        Y = px.Y * n
        lod = lod_of(px, n)
        self.index: list[torch.Tensor] = []
        self.samplers: list[MipSampler] = []
        self.levels: list[int] = []
        # Per patch only the pixels inside its window (their indices and margins): memory grows with the
        # pixels, not with pixels x patches (a dense [patches, pixels] table was 12 GB at 4K).
        cand, margins = [], []
        best_m = torch.full_like(X, -float("inf"), dtype=torch.float32)  # the deepest margin of a pixel so far
        best_k = torch.full(X.shape, -1, dtype=torch.long, device=X.device)
        for k, p in enumerate(patches):
            sel = (X >= p.col0) & (X < p.col0 + p.size) & (Y >= p.row0) & (Y < p.row0 + p.size)
            if only_masked:
                sel &= px.mask
            idx = torch.nonzero(sel).reshape(-1)
            # levels are aligned with the full map's only while the patch origin is a multiple of 2^l
            lv = min(mip_levels_possible(p.size, p.size), _alignment_levels(p.row0, p.col0))
            if max_level is not None:
                lv = min(lv, max_level)
            self.levels.append(lv)
            cand.append(idx)
            if interior_only:
                # distance to the nearest patch edge that is not a map edge (there the full map clamps too)
                x, y = X[idx], Y[idx]
                inf = torch.full_like(x, float("inf"))
                d = torch.stack([inf if p.col0 == 0 else x - p.col0, inf if p.row0 == 0 else y - p.row0,
                                 inf if p.col0 + p.size >= n else p.col0 + p.size - x,
                                 inf if p.row0 + p.size >= n else p.row0 + p.size - y]).amin(0)
                m = (d - footprint_reach(lod[idx], lv)).float()
                margins.append(m)
                deeper = m > best_m[idx]  # strict: ties stay with the first patch (as argmax does)
                best_m[idx[deeper]] = m[deeper]
                best_k[idx[deeper]] = k
        # Keep pixels whose texture footprint lies inside the patch: their render (and gradient) is exactly
        # the full map's. With overlapping patches the others are inside a neighbour; the rare pixel whose
        # footprint fits no patch (grazing views) goes to the patch where it is deepest inside.
        orphan = (best_m < 0) & (best_k >= 0)
        self.exact: list[torch.Tensor] = []  # per patch, over pixels(k): the render equals the full map's
        for k, p in enumerate(patches):
            idx = cand[k]
            if interior_only:
                keep = (margins[k] >= 0) | (orphan[idx] & (best_k[idx] == k))
                idx, exact = idx[keep], margins[k][keep] >= 0
            else:
                exact = torch.ones(len(idx), dtype=torch.bool)
            self.exact.append(exact)
            self.index.append(idx)
            self.samplers.append(MipSampler(X[idx] - p.col0, Y[idx] - p.row0, lod[idx], p.size, p.size,
                                            self.levels[k]).to(dtype))
        self._subsets: dict[int, PixelSet] = {}

    def pixels(self, k: int) -> torch.Tensor:
        return self.index[k]

    def render(self, k: int, patch_maps: torch.Tensor, lights: Lights, flash_only: bool = False) -> torch.Tensor:
        """[K_k, 3] encoded values for patch k's pixels from its material [8, size, size]."""
        mat = self.samplers[k].sample(mip_table(patch_maps, self.levels[k]))
        return (shade_fused if self.fused else shade)(mat, self._subset(k), lights, flash_only)

    def sse(self, k: int, patch_maps: torch.Tensor, lights: Lights, flash_only: bool = False) -> torch.Tensor:
        """sum over patch k's pixels of (render - target)^2, a scalar."""
        sub = self._subset(k)
        mat = self.samplers[k].sample(mip_table(patch_maps, self.levels[k]))
        return squared_error(mat, sub, lights, sub.target, flash_only, self.fused)

    def _subset(self, k: int) -> PixelSet:
        """Patch k's pixels, gathered once (with their bitangents) rather than at every render: the geometry
        is fixed, and re-gathering cost 0.35 s per DPS step at 1K."""
        sub = self._subsets.get(k)
        if sub is None:
            sub = self._subsets[k] = self.px.subset(self.index[k])
        return sub


def _alignment_levels(row0: int, col0: int) -> int:
    g = math.gcd(abs(row0), abs(col0))
    if g == 0:
        return 30
    return (g & -g).bit_length() - 1

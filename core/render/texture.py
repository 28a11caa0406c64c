"""Texture sampling (paper Sec. 5.2: "we adopt mipmapping in R"): a material map's mip pyramid as one
channels-last table, and trilinear lookups precomputed as (texel index, weight) pairs per pixel, because the
geometry never changes; sampling is one weighted gather forward and one sparse matmul backward.
"""

from __future__ import annotations

import warnings

import torch
import torch.nn.functional as F

from .pixels import PixelSet

def mip_levels_possible(h: int, w: int) -> int:
    """Number of times [h, w] halves exactly (the coarsest mip level index)."""
    n = 0
    while h % 2 == 0 and w % 2 == 0 and h > 1 and w > 1:
        h //= 2
        w //= 2
        n += 1
    return n


def mip_table(tex: torch.Tensor, max_level: int) -> torch.Tensor:
    """[T, C] channels-last concatenation of mip levels 0..max_level of tex [C, H, W] (2x2 box filter)."""
    return _MipTableFn.apply(tex, max_level)


class _MipTableFn(torch.autograd.Function):
    """The pyramid built in place in its channels-last table (each level the mean of the 2x2 texels below it),
    and its backward by hand, coarse to fine (each level's gradient plus a quarter of the next coarser one's,
    repeated 2x2): about two passes over level 0 each way, where avg_pool2d per level, the permutes, cat and
    their autograd backward (zero-filled per level) made about a dozen."""

    @staticmethod
    def forward(ctx, tex, max_level):
        c, h, w = tex.shape
        sizes = [(h >> lv, w >> lv) for lv in range(max_level + 1)]
        out = tex.new_empty(sum(a * b for a, b in sizes), c)
        off, prev = 0, None
        for hl, wl in sizes:
            dst = out[off:off + hl * wl].view(hl, wl, c)
            if prev is None:
                dst.copy_(tex.permute(1, 2, 0))
            else:
                q = prev.view(hl, 2, wl, 2, c)
                torch.add(q[:, 0, :, 0], q[:, 1, :, 0], out=dst)
                dst.add_(q[:, 0, :, 1]).add_(q[:, 1, :, 1]).mul_(0.25)
            prev, off = dst, off + hl * wl
        ctx.sizes = sizes
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        grad = grad.contiguous()
        c = grad.shape[1]
        offs = [0]
        for hl, wl in ctx.sizes:
            offs.append(offs[-1] + hl * wl)
        acc = None
        for lv in range(len(ctx.sizes) - 1, -1, -1):
            hl, wl = ctx.sizes[lv]
            g = grad[offs[lv]:offs[lv + 1]].view(hl, wl, c)
            if acc is None:
                acc = g
                continue
            g = g.clone()
            g.view(hl // 2, 2, wl // 2, 2, c).add_(acc[:, None, :, None, :], alpha=0.25)
            acc = g
        return acc.permute(2, 0, 1), None


class MipSampler:
    """Precomputed trilinear lookups: each pixel reads 8 texels (2 levels x 2x2) with fixed weights.

    X, Y: float64 [K] texel coordinates at level 0 of a texture of size (h, w);
    lod:  float64 [K] mip level (log2 of the footprint in level-0 texels).
    Border texels repeat (clamp to edge). `sample(table)` is one embedding_bag:
    fast forward and backward on CPU and CUDA, with gradients to the table.
    """

    def __init__(self, X: torch.Tensor, Y: torch.Tensor, lod: torch.Tensor, h: int, w: int, max_level: int):
        self.h, self.w, self.max_level = h, w, max_level
        lod = lod.clamp(0.0, float(max_level))
        l0 = torch.floor(lod).long().clamp(max=max_level)
        frac = lod - l0
        l1 = (l0 + 1).clamp(max=max_level)
        offsets = [0]
        for lv in range(max_level):
            offsets.append(offsets[-1] + (h >> lv) * (w >> lv))
        offsets = torch.as_tensor(offsets, dtype=torch.int64, device=X.device)
        idx, wts = [], []
        for lv, lw in ((l0, 1.0 - frac), (l1, frac)):
            scale = torch.pow(2.0, lv.double())
            hl = (h >> lv)
            wl = (w >> lv)
            x = X / scale - 0.5
            y = Y / scale - 0.5
            x0 = torch.floor(x)
            y0 = torch.floor(y)
            fx = x - x0
            fy = y - y0
            x0 = x0.long()
            y0 = y0.long()
            for dy, wy in ((0, 1 - fy), (1, fy)):
                for dx, wx in ((0, 1 - fx), (1, fx)):
                    xi = torch.minimum(torch.clamp(x0 + dx, min=0), wl - 1)
                    yi = torch.minimum(torch.clamp(y0 + dy, min=0), hl - 1)
                    idx.append(offsets[lv] + yi * wl + xi)
                    wts.append(lw * wy * wx)
        index = torch.stack(idx, 1)
        self.n_texels = int(offsets[-1] + (h >> max_level) * (w >> max_level))
        small = self.n_texels < 2**31 - 1
        self.index = index.to(torch.int32 if small else torch.int64).contiguous()
        self.weight = torch.stack(wts, 1)
        self._wt: torch.Tensor | None = None

    def to(self, dtype) -> "MipSampler":
        self.weight = self.weight.to(dtype)
        self._wt = None
        return self

    def transpose_csr(self, dtype) -> torch.Tensor:
        """W^T as a CSR matrix [T, K] (texel x pixel), built once: the backward pass is one sparse matmul."""
        if self._wt is None or self._wt.dtype != dtype:
            k = self.index.shape[0]
            flat = self.index.reshape(-1).long()
            order = torch.argsort(flat, stable=True)
            cols = torch.arange(k, device=flat.device).repeat_interleave(self.index.shape[1])[order]
            counts = torch.bincount(flat, minlength=self.n_texels)
            crow = torch.zeros(self.n_texels + 1, dtype=torch.int64, device=flat.device)
            crow[1:] = torch.cumsum(counts, 0)
            itype = self.index.dtype
            with warnings.catch_warnings():  # "sparse CSR support is in beta": we use only CSR @ dense
                warnings.simplefilter("ignore", UserWarning)
                self._wt = torch.sparse_csr_tensor(crow.to(itype), cols.to(itype),
                                                   self.weight.reshape(-1)[order].to(dtype),
                                                   size=(self.n_texels, k), check_invariants=False)
        return self._wt

    def sample(self, table: torch.Tensor) -> torch.Tensor:
        """[K, C] filtered values from a mip table [T, C] (see mip_table)."""
        return _SampleFn.apply(table, self)


class _SampleFn(torch.autograd.Function):
    """Forward: embedding_bag (a weighted gather). Backward: W^T @ grad as a CSR matmul, which is
    ~20x faster on CPU than embedding_bag's own sort-based backward."""

    @staticmethod
    def forward(ctx, table, sampler):
        ctx.sampler = sampler
        w = sampler.weight if sampler.weight.dtype == table.dtype else sampler.weight.to(table.dtype)
        return F.embedding_bag(sampler.index, table, per_sample_weights=w, mode="sum")

    @staticmethod
    def backward(ctx, grad):
        if not ctx.needs_input_grad[0]:
            return None, None
        wt = ctx.sampler.transpose_csr(grad.dtype)
        return wt @ grad.contiguous(), None


def lod_of(px: PixelSet, resolution: int) -> torch.Tensor:
    return torch.log2((px.rho * resolution).clamp_min(1e-12))


def footprint_reach(lod: torch.Tensor, max_level: int) -> torch.Tensor:
    """Texels (at level 0) from a lookup's centre to the far edge of the texels it reads: at level l the 2x2
    taps span 2 texels of size 2^l around a centre at least half a texel inside, so 1.5 * 2^l; the coarser
    trilinear level l1 = floor(lod) + 1 decides."""
    l1 = (torch.floor(lod.clamp(0, max_level)) + 1).clamp(max=max_level)
    return 1.5 * torch.pow(2.0, l1.double())

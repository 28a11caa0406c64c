"""One-time rasterization of the fixed mesh into per-view G-buffers (numpy, CPU).

The geometry and cameras never change during a reconstruction, so every view
is rasterized once (the paper's "Efficient Implementation", Sec. 5.2) into a
sparse G-buffer that lists only covered pixels. Rendering then never touches
triangles again: it samples the maps at the stored UVs.

Conventions
- Pixel (x, y) has its centre at (x + 0.5, y + 0.5); y grows downward; pixel
  index = y * W + x.
- Cameras follow transforms.json: camera-to-world, looking along -Z, +Y up.
- A G-buffer stores float32 arrays, one row per covered pixel (see `GBuffer`).
- Depth testing keeps the nearest surface; back faces are not culled (an open
  face mesh shows them, as Blender does); the facing flag is stored instead.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from .mesh import Mesh

# ============================================================================ 2D core


def rasterize_2d(
    xy: np.ndarray,
    tris: np.ndarray,
    height: int,
    width: int,
    inv_depth: np.ndarray | None = None,
    max_chunk: int = 1 << 22,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rasterize triangles given in pixel coordinates.

    xy:        float64 [V, 2] vertex positions in pixels (x right, y down; centres at +0.5)
    tris:      int [F, 3] vertex indices
    inv_depth: float64 [V] or None; 1/depth of each vertex (larger = nearer). With it,
               the nearest triangle wins per pixel; without, the last one does.
    Returns (pixel index int64 [K], triangle id int64 [K], screen-space barycentrics
    float64 [K, 3]) for the K covered pixels, sorted by pixel index.
    """
    xy = np.asarray(xy, dtype=np.float64)
    tris = np.asarray(tris, dtype=np.int64)
    tri_xy = xy[tris]  # [F, 3, 2]
    lo = np.ceil(tri_xy.min(1) - 0.5).astype(np.int64)
    hi = np.floor(tri_xy.max(1) - 0.5).astype(np.int64)
    lo = np.maximum(lo, 0)
    hi[:, 0] = np.minimum(hi[:, 0], width - 1)
    hi[:, 1] = np.minimum(hi[:, 1], height - 1)
    ext = hi - lo + 1
    ok = (ext > 0).all(1) & np.isfinite(tri_xy).all((1, 2))
    # Degenerate (zero-area) triangles cover nothing.
    a = tri_xy[:, 1] - tri_xy[:, 0]
    b = tri_xy[:, 2] - tri_xy[:, 0]
    area2 = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    ok &= np.abs(area2) > 1e-12
    ids = np.nonzero(ok)[0]
    if len(ids) == 0:
        e = np.zeros(0, dtype=np.int64)
        return e, e, np.zeros((0, 3))
    ids = ids[np.argsort(ext[ids, 0] * ext[ids, 1], kind="stable")]

    out_pix, out_tri, out_bary, out_key = [], [], [], []
    start = 0
    while start < len(ids):
        # grow the chunk while (count * the largest bbox) stays bounded
        area = ext[ids[start], 0] * ext[ids[start], 1]
        stop = start + max(1, max_chunk // max(area, 1))
        stop = min(stop, len(ids))
        while stop > start + 1:
            amax = ext[ids[stop - 1], 0] * ext[ids[stop - 1], 1]
            if (stop - start) * amax <= max_chunk:
                break
            stop = start + max(1, (stop - start) // 2)
        chunk = ids[start:stop]
        start = stop
        bw = int(ext[chunk, 0].max())
        bh = int(ext[chunk, 1].max())
        dy, dx = np.divmod(np.arange(bw * bh), bw)
        px = lo[chunk, 0:1] + dx[None]
        py = lo[chunk, 1:2] + dy[None]
        valid = (dx[None] < ext[chunk, 0:1]) & (dy[None] < ext[chunk, 1:2])
        ci, cj = np.nonzero(valid)
        t = chunk[ci]
        x = px[ci, cj] + 0.5
        y = py[ci, cj] + 0.5
        p0, p1, p2 = tri_xy[t, 0], tri_xy[t, 1], tri_xy[t, 2]
        inv = 1.0 / area2[t]
        l1 = ((x - p0[:, 0]) * (p2[:, 1] - p0[:, 1]) - (y - p0[:, 1]) * (p2[:, 0] - p0[:, 0])) * inv
        l2 = ((p1[:, 0] - p0[:, 0]) * (y - p0[:, 1]) - (p1[:, 1] - p0[:, 1]) * (x - p0[:, 0])) * inv
        l0 = 1.0 - l1 - l2
        eps = -1e-9
        inside = (l0 >= eps) & (l1 >= eps) & (l2 >= eps)
        if not inside.any():
            continue
        t = t[inside]
        bary = np.stack([l0[inside], l1[inside], l2[inside]], 1)
        pix = (py[ci, cj][inside] * width + px[ci, cj][inside]).astype(np.int64)
        out_pix.append(pix)
        out_tri.append(t)
        out_bary.append(bary)
        if inv_depth is not None:
            out_key.append((bary * inv_depth[tris[t]]).sum(1))
    if not out_pix:
        e = np.zeros(0, dtype=np.int64)
        return e, e, np.zeros((0, 3))
    pix = np.concatenate(out_pix)
    tri = np.concatenate(out_tri)
    bary = np.concatenate(out_bary)
    if inv_depth is not None:
        key = np.concatenate(out_key)
        order = np.lexsort((-key, pix))  # by pixel, nearest (largest 1/z) first
    else:
        order = np.lexsort((-np.arange(len(pix)), pix))  # by pixel, last drawn first
    pix, tri, bary = pix[order], tri[order], bary[order]
    first = np.ones(len(pix), dtype=bool)
    first[1:] = pix[1:] != pix[:-1]
    return pix[first], tri[first], bary[first]


def uv_coverage(mesh: Mesh, resolution: int) -> np.ndarray:
    """bool [N, N]: texels whose centre lies in some UV triangle (row 0 = top = v near 1)."""
    uv = mesh.corner_uv_coords
    xy = np.stack([uv[:, 0] * resolution, (1.0 - uv[:, 1]) * resolution], 1)
    pix, _, _ = rasterize_2d(xy, mesh.triangle_corners, resolution, resolution)
    mask = np.zeros(resolution * resolution, dtype=bool)
    mask[pix] = True
    return mask.reshape(resolution, resolution)

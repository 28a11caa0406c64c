"""The lips: the outer contour's distance field, the vertical lip lines, the mouth slit."""

from __future__ import annotations

import numpy as np
import torch

from .canvas import Canvas
from .primitives import TDT, catmull_rom, fixed_count, polyline_distance, strokes


def lip_distance(cv: Canvas) -> torch.Tensor:
    """Signed distance (UV, clamped to 0.04) to the smoothed outer lip contour, at the geometry resolution."""
    contour = catmull_rom(cv.L.mouth_outer, samples=12, closed=True)
    far = 0.04
    out = torch.full((cv.ng, cv.ng), far, dtype=TDT)
    lo, hi = contour.min(0) - far, contour.max(0) + far
    cols = np.nonzero((cv.Ug[0].numpy() >= lo[0]) & (cv.Ug[0].numpy() <= hi[0]))[0]
    rows = np.nonzero((cv.Vg[:, 0].numpy() >= lo[1]) & (cv.Vg[:, 0].numpy() <= hi[1]))[0]
    if len(cols) and len(rows):
        sl = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
        out[sl] = polyline_distance(cv.Ug[sl], cv.Vg[sl], contour, closed=True).clamp(max=far)
    return out


def lip_lines(cv: Canvas) -> tuple[torch.Tensor, torch.Tensor]:
    """(height <= 0, crease coverage) of the vertical lip lines: strokes from the mouth line to the contour."""
    L, r = cv.L, cv.rng("lip-lines")
    mid = L.inner_mid[np.argsort(L.inner_mid[:, 0])]
    out, amp = [], []
    for contour in (L.upper_lip, L.lower_lip):
        c = contour[np.argsort(contour[:, 0])]
        k = int(r.integers(70, 110))
        u = np.sort(r.uniform(c[0, 0] + 0.008, c[-1, 0] - 0.008, k))
        v_in, v_out = np.interp(u, mid[:, 0], mid[:, 1]), np.interp(u, c[:, 0], c[:, 1])
        f0, f1 = r.uniform(-0.05, 0.4, k), r.uniform(0.45, 1.05, k)
        tt = f0[:, None] + (f1 - f0)[:, None] * np.linspace(0, 1, 6)[None, :]
        uu = u[:, None] + ((u - L.mouth_c[0]) * 0.25)[:, None] * tt + r.normal(0, 0.0006, (k, 6))
        out.append(np.stack([uu, v_in[:, None] + (v_out - v_in)[:, None] * tt], -1))
        amp.append(r.uniform(0.2, 1.0, k))
    lines, a = np.concatenate(out), np.concatenate(amp)
    crease = strokes(cv.n, lines, a, 0.0005)
    return -2.0e-4 * crease - 1.0e-4 * strokes(cv.n, lines, a, 0.0015), crease.clamp(0, 1)

def mouth_line(cv: Canvas) -> torch.Tensor:
    """Coverage at N of the line where the lips meet (the UV mouth slit), for occlusion and wetness."""
    L = cv.L
    upper = L.lm[60:65]
    lower = np.concatenate([L.lm[60:61], L.lm[67:63:-1]])
    line = catmull_rom(0.5 * (upper + lower), samples=10)
    return strokes(cv.n, fixed_count(line, 60)[None], 1.0, 0.004)


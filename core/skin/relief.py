"""Surface relief as height: pores, the furrow network, wrinkles and folds, the residual anatomy."""

from __future__ import annotations

import math

import numpy as np
import torch

from .canvas import Canvas
from .primitives import (ASPECT, TDT, blob, catmull_rom, fixed_count, jittered_points, sample_field, splat, strokes,
                         voronoi_edges)


def pores(cv: Canvas, reg, lips_g) -> tuple[torch.Tensor, torch.Tensor]:
    """(depth >= 0, coverage 0..1) of the pores at N: jittered dots, denser and larger on nose and cheeks."""
    n, p = cv.n, cv.p
    r = cv.rng("pores")
    pts = jittered_points(r, 0.0032, aspect=ASPECT)
    dens = (0.55 + 0.45 * reg["nose"] + 0.35 * reg["cheeks"] + 0.15 * reg["forehead"] + 0.2 * reg["chin"]
            - 0.35 * reg["eyelid"] - 0.25 * reg["under_eye"] - 0.3 * reg["neck"] - 0.4 * reg["scalp"]
            - 0.3 * reg["ears"]).clamp(0.05, 1.0) * (1 - lips_g)
    big = (reg["nose"] * 0.8 + reg["cheeks"] * 0.55 + reg["chin"] * 0.3 + reg["forehead"] * 0.25).clamp(0, 1)
    keep = r.random(len(pts)) < sample_field(dens, pts)
    b = sample_field(big, pts[keep])
    pts = pts[keep]
    depth = r.lognormal(0.0, 0.35, len(pts)) * p.pore_strength
    large = r.random(len(pts)) < b
    h = torch.zeros(n, n, dtype=TDT)
    for sel, sig, amp in ((~large, 0.0004, 1.5e-4), (large, 0.0006, 2.4e-4)):
        splat(n, pts[sel, 0], pts[sel, 1], depth[sel] * amp, (sig, sig / ASPECT), out=h)
    return h, ((h / 2e-4).clamp(0, 1.5) / 1.5)

def furrows(cv: Canvas, reg) -> torch.Tensor:
    """Fine furrow network of the skin surface, <= 0: the straight edges of a Voronoi tiling (the
    polygonal plateaus of skin microrelief) plus the wavier zero-crossings of a noise field.

    Line widths are widened to >= ~0.7 texel with the depth lowered to keep
    the cross-section (band limit). A zero-crossing of unit-variance lattice
    noise of frequency f is about w / (1.67 f) wide in UV.
    """
    n = cv.n
    w0 = 0.00012                                   # half-width of a furrow (UV), ~35 um
    w = max(w0, 0.7 / n)
    g = (w0 / w) * torch.exp(-(voronoi_edges(n, 0.0026, cv.rng("furrow-cells"), ASPECT) / w) ** 2)
    f = 300.0
    a = cv.noise("furrow-a", f, 1, aniso=(1.0, ASPECT))
    wa = max(0.2, 1.67 * f * 0.7 / n)
    g += (0.5 * 0.2 / wa) * torch.exp(-(a / wa) ** 2)
    amt = cv.up(1.0 - 0.5 * reg["nose"] - 0.4 * reg["scalp"] + 0.3 * reg["under_eye"] + 0.3 * reg["neck"])
    return -g * amt * (5e-5 * (0.7 + 0.8 * cv.p.wrinkles))

def wrinkles(cv: Canvas) -> tuple[torch.Tensor, torch.Tensor]:
    """(height <= 0 at N, crease coverage 0..1): forehead, glabella, crow's feet, under-eye, folds, neck."""
    n, L, p = cv.n, cv.L, cv.p
    r = cv.rng("wrinkles")
    w = p.wrinkles
    fine, fine_a, broad, broad_a = [], [], [], []

    def wobbly(u0, u1, vfun, k=24, amp=0.002):
        uu = np.linspace(u0, u1, k)
        ph = r.uniform(0, 2 * np.pi, 3)
        wob = amp * (np.sin(uu * 37 + ph[0]) * 0.5 + np.sin(uu * 83 + ph[1]) * 0.3 + np.sin(uu * 151 + ph[2]) * 0.2)
        return np.stack([uu, vfun(uu) + wob], 1)

    # forehead: horizontal lines, broken into segments, deeper with age
    brow_top = L.brow_v + 0.035
    for i in range(int(r.integers(2, 5) + round(2 * w))):
        v0 = brow_top + 0.012 + i * r.uniform(0.011, 0.02)
        if v0 > 0.93:
            break
        bend = r.uniform(0.05, 0.3)
        u = 0.30 + r.uniform(-0.06, 0.04)
        while u < 0.7:
            u1 = min(u + r.uniform(0.06, 0.25), 0.72 + r.uniform(-0.04, 0.04))
            if u1 - u > 0.02:
                fine.append(wobbly(u, u1, lambda x, v0=v0, bend=bend: v0 - bend * (x - 0.5) ** 2, amp=0.0025))
                fine_a.append(r.uniform(0.4, 1.0) * (0.15 + w))
            u = u1 + r.uniform(0.0, 0.04)
    # glabella (frown) lines
    if w > 0.25 or r.random() < 0.3:
        for s in (-1, 1):
            if r.random() < 0.8:
                u0 = L.center_u + s * r.uniform(0.008, 0.022)
                vv = np.linspace(L.brow_v - 0.035, L.brow_v + 0.02, 8)
                fine.append(np.stack([u0 + s * 0.1 * (vv - vv[0]) + r.normal(0, 0.0008, 8), vv], 1))
                fine_a.append(r.uniform(0.5, 1.0) * (0.2 + w))
    # crow's feet: rays from the outer eye corners
    for s, c in zip((-1, 1), L.outer_corner):
        for ang in r.uniform(-1.0, 0.7, int(r.integers(2, 4) + round(6 * w))):
            ln = r.uniform(0.010, 0.035) * (0.6 + 0.6 * w)
            d = np.array([s * math.cos(ang), math.sin(ang) / ASPECT])
            t = np.linspace(0, 1, 8)[:, None]
            # rays start spread along the corner, not at one point
            start = c + np.array([s * r.uniform(0.008, 0.02), r.normal(-0.002, 0.006)])
            bend = r.uniform(-0.3, 0.3) * ln * (t * (1 - t)) * np.array([-d[1], d[0]])
            fine.append(start + t * ln * d + bend + r.normal(0, 0.0004, (8, 2)))
            fine_a.append(r.uniform(0.3, 1.0) * (0.08 + w))
    # under-eye lines follow the lower lid
    for eye in L.eyes:
        lower = eye[[0, 5, 4, 3]]
        for j in range(int(r.integers(0, 2) + round(1.5 * w))):
            line = catmull_rom(lower + [0, -(0.010 + 0.007 * j + r.uniform(0, 0.004))], samples=6)
            line[:, 1] -= r.uniform(0.0, 0.006) * np.sin(np.linspace(0, np.pi, len(line)))  # sag
            mid = line.mean(0)
            line = mid + (line - mid) * r.uniform(0.5, 0.95)
            a, b = sorted(r.uniform(0, 1, 2))
            seg = line[int(a * 0.4 * len(line)): max(int((0.6 + 0.4 * b) * len(line)), 4)]
            fine.append(seg + [r.normal(0, 0.004), 0])
            fine_a.append(r.uniform(0.2, 0.6) * (0.1 + w))
    # nasolabial folds: a broad groove with a crease in it
    for s, ala, mc in zip((-1, 1), L.alae, L.mouth_corners):
        pts = np.array([ala + [s * 0.018, 0.006], 0.5 * (ala + mc) + [s * 0.045, 0.0],
                        mc + [s * 0.038, -0.015], mc + [s * 0.03, -0.06 - 0.03 * w]])
        line = catmull_rom(pts, samples=8)
        broad.append(line)
        broad_a.append(r.uniform(0.7, 1.2) * (0.35 + w))
        fine.append(line[: int(len(line) * r.uniform(0.4, 0.9))])
        fine_a.append(r.uniform(0.3, 0.7) * (0.1 + w))
    # marionette lines for older subjects, neck rings for all
    if w > 0.3:
        for s, mc in zip((-1, 1), L.mouth_corners):
            broad.append(catmull_rom(np.array([mc + [s * 0.01, -0.008], mc + [s * 0.016, -0.04],
                                                mc + [s * 0.012, -0.07]]), samples=6))
            broad_a.append(0.6 * w)
    soft, soft_a = [], []  # wider, softer creases: neck rings
    for i in range(int(r.integers(1, 3) + round(2 * w))):
        v0 = L.jaw_v(np.array([0.5]))[0] - 0.07 - 0.035 * i + r.uniform(-0.01, 0.01)
        soft.append(wobbly(0.3 + r.uniform(-0.05, 0.05), 0.7 + r.uniform(-0.05, 0.05),
                           lambda x, v0=v0: v0 - 0.2 * (x - 0.5) ** 2, amp=0.003))
        soft_a.append(r.uniform(0.3, 0.8) * (0.15 + w))

    fine_l = np.stack([fixed_count(catmull_rom(ln, samples=4), 40) for ln in fine])
    fine_a = np.asarray(fine_a)
    narrow = strokes(n, fine_l, fine_a, 0.0006, taper=0.3)
    h = -2.5e-4 * narrow - 2.0e-4 * strokes(n, fine_l, fine_a, 0.0022)
    soft_l = np.stack([fixed_count(ln, 40) for ln in soft])
    h -= 1.5e-4 * strokes(n, soft_l, np.asarray(soft_a), 0.0015) + 3.0e-4 * strokes(n, soft_l, np.asarray(soft_a), 0.004)
    broad_l = np.stack([fixed_count(ln, 40) for ln in broad])
    h += cv.up(-8e-4 * strokes(cv.ng, broad_l, np.asarray(broad_a), 0.006), "bicubic")
    return h, narrow.clamp(0, 1)

def anatomy(cv: Canvas) -> torch.Tensor:
    """Height at the geometry resolution of the shape the template lacks: the residual folds a scan
    registered to the ICT mesh keeps in its normal map (lid creases, alar groove, mentolabial sulcus,
    philtrum, chin), with per-subject depth."""
    L, r, ng = cv.L, cv.rng("anatomy"), cv.ng
    lines, amp, sig = [], [], []

    def add(line, a, sg):
        lines.append(fixed_count(line, 24))
        amp.append(a)
        sig.append(sg)

    for eye in L.eyes:
        ring = catmull_rom(eye, samples=8, closed=True)
        top = ring[ring[:, 1] >= np.median(ring[:, 1])]
        top = top[np.argsort(top[:, 0])]
        c = top.mean(0)
        add(c + (top - c) * [1.15, 1.0] + [0, r.uniform(0.011, 0.017)], r.uniform(0.5, 1.0), 0.0025)  # lid crease
        bot = ring[ring[:, 1] < np.median(ring[:, 1])]
        bot = bot[np.argsort(bot[:, 0])]
        add(c + (bot - c) * [1.3, 1.0] - [0, r.uniform(0.018, 0.026)],             # infraorbital fold
            r.uniform(0.3, 0.8) * (0.5 + cv.p.wrinkles), 0.004)
    for s, ala in zip((-1, 1), L.alae):                                            # alar groove
        add(catmull_rom(np.array([ala + [s * 0.004, 0.035], ala + [s * 0.016, 0.018],
                                   ala + [s * 0.012, -0.002], ala + [0.0, -0.01]]), samples=8),
            r.uniform(0.7, 1.2), 0.003)
    lo = L.lm[57]                                                                   # mentolabial sulcus
    add(catmull_rom(np.array([lo + [-0.07, 0.0], lo + [0.0, -0.032 - r.uniform(0, 0.01)], lo + [0.07, 0.0]]),
                     samples=8), r.uniform(0.5, 1.0), 0.007)
    h = torch.zeros(ng, ng, dtype=TDT)
    for sg in sorted(set(sig)):
        k = [i for i, x in enumerate(sig) if x == sg]
        strokes(ng, np.stack([lines[i] for i in k]), np.asarray([amp[i] for i in k]) * -1.0e-3, sg, out=h)
    cols = sum(blob(cv.Ug, cv.Vg, (L.center_u + s * 0.017, L.lm[51, 1] + 0.017), (0.010, 0.022))
               for s in (-1, 1))
    chin = blob(cv.Ug, cv.Vg, (L.center_u, L.lm[8, 1] + 0.05), (0.06, 0.045))
    return h + 3.0e-4 * cols + r.uniform(0.5, 1.5) * 1.0e-3 * chin

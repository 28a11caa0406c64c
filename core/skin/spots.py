"""Pigment spots: freckles, age spots, moles (some raised), capillary dots."""

from __future__ import annotations

import torch

from .canvas import Canvas
from .primitives import ASPECT, TDT, jittered_points, sample_field, smoothstep, splat


def spots(cv: Canvas, reg, lips_g) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(melanin gain, mole height, mole cover, capillary blood) at N: freckles, age spots, moles, red dots."""
    n, p = cv.n, cv.p
    r = cv.rng("spots")
    gain = torch.zeros(n, n, dtype=TDT)
    face = (1 - reg["scalp"]) * (1 - 0.8 * reg["neck"]) * (1 - lips_g)
    if p.freckles > 0:
        pts = jittered_points(r, 0.005, aspect=ASPECT)
        cluster = smoothstep(-0.8, 0.8, cv.noise("freckle-cluster", 12, 3, res=cv.ng))
        where = ((0.9 * reg["cheeks"] + 1.0 * reg["nose"] + 0.35 * reg["forehead"] + 0.15) * face
                 * (0.3 + 0.7 * cluster))
        keep = r.random(len(pts)) < sample_field(where.clamp(0, 1), pts) * p.freckles * 0.7
        pts = pts[keep]
        a = r.lognormal(-0.4, 0.5, len(pts)) * 1.2
        for sig in (0.0009, 0.0013, 0.0018):   # irregular shapes: each freckle is two or three dots
            sel = r.random(len(pts)) < 0.6
            off = r.normal(0, 0.8 * sig, (int(sel.sum()), 2)) * [1, 1 / ASPECT]
            gain += splat(n, pts[sel, 0] + off[:, 0], pts[sel, 1] + off[:, 1], a[sel], (sig, sig / ASPECT))
    if p.wrinkles > 0.4:  # age spots (solar lentigines): few, larger, faint
        k = int(r.poisson(12 * p.wrinkles))
        pts = r.uniform([0.2, 0.35], [0.8, 0.95], (k, 2))
        keep = r.random(k) < sample_field(face * (reg["forehead"] + reg["cheeks"] + 0.3).clamp(0, 1), pts)
        gain += splat(n, pts[keep, 0], pts[keep, 1], r.uniform(0.3, 0.8, int(keep.sum())),
                      (0.005, 0.005 / ASPECT))
    # moles: rejection-sampled on facial skin, some raised
    mh = torch.zeros(n, n, dtype=TDT)
    mc = torch.zeros(n, n, dtype=TDT)
    cand = r.uniform([0.12, 0.18], [0.88, 0.93], (60, 2))
    ok = r.random(60) < sample_field(face * (1 - 0.9 * reg["eyelid"]), cand)
    for (u, v) in cand[ok][: p.n_moles]:
        sig = r.uniform(0.0012, 0.0028)
        c = splat(n, [u], [v], 1.0, (sig, sig / ASPECT), min_sigma_px=0.8)
        core = (c * 2.0).clamp(0, 1)
        gain += r.uniform(2.0, 6.0) * core
        mc += core
        mh += r.uniform(0.0, 1.0) ** 2 * 6.0e-4 * sig / 0.002 * c
    # capillaries: small red dots on nose and cheeks
    k = int(r.poisson(150 * (0.3 + p.cheek_redness + p.nose_redness)))
    pts = r.uniform([0.25, 0.45], [0.75, 0.75], (k, 2))
    keep = r.random(k) < sample_field(reg["nose_tip"] + 0.6 * reg["flush"], pts)
    cap = splat(n, pts[keep, 0], pts[keep, 1], r.uniform(0.3, 1.0, int(keep.sum())), (0.0008, 0.0008 / ASPECT))
    return gain, mh, mc.clamp(0, 1), cap


def blemishes(cv: Canvas, reg, lips_g, count: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(blood gain, height) at N of `count` red papules and healing spots on cheeks, chin, forehead and
    jaw (broad variant): a raised, reddened dot each, some with a darker centre."""
    n, r = cv.n, cv.rng("blemishes")
    blood = torch.zeros(n, n, dtype=TDT)
    h = torch.zeros(n, n, dtype=TDT)
    if count <= 0:
        return blood, h
    where = ((reg["cheeks"] + reg["chin"] + 0.6 * reg["forehead"] + 0.4 * reg["perioral"]).clamp(0, 1)
             * (1 - lips_g) * (1 - reg["scalp"]))
    cand = r.uniform([0.15, 0.2], [0.85, 0.9], (8 * count + 8, 2))
    ok = r.random(len(cand)) < sample_field(where, cand)
    for (u, v) in cand[ok][:count]:
        sig = r.uniform(0.0012, 0.0035)
        dot = splat(n, [u], [v], 1.0, (sig, sig / ASPECT), min_sigma_px=0.8)
        blood += r.uniform(0.5, 2.5) * dot
        h += r.uniform(0.0, 1.0) * 4e-4 * sig / 0.002 * dot
    return blood, h

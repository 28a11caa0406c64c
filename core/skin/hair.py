"""Hair: eyebrow strokes, the beard area and its stubble, the lash lines."""

from __future__ import annotations

import numpy as np
import torch

from .canvas import Canvas
from .primitives import ASPECT, TDT, catmull_rom, fixed_count, jittered_points, sample_field, smoothstep, strokes


def brow_hairs(cv: Canvas) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(pigmented coverage, grey coverage, blurred hair density at geometry res) of the eyebrows.

    Many thin curved strokes rooted in a band along the brow landmarks,
    thicker at the head; hairs lie towards the tail and converge on the
    band's centre line, and stand up at the head.
    """
    n, p = cv.n, cv.p
    r = cv.rng("brows")
    grey = float(np.clip((p.age - 45) / 30, 0, 0.4)) * r.random()
    lines_all, amp_all, grey_all = [], [], []
    for pts in cv.L.brows:
        curve = catmull_rom(pts, samples=12)                   # tail -> head
        seg = np.linalg.norm(np.diff(curve, axis=0), axis=1)
        cum = np.concatenate([[0], np.cumsum(seg)])
        k = int(480 * p.brow_density * p.brow_thickness)
        s = np.clip(np.sqrt(r.random(k)) * 1.04 - 0.02, 0, 1)   # more hairs towards the head
        at = s * cum[-1]
        pos = np.stack([np.interp(at, cum, curve[:, 0]), np.interp(at, cum, curve[:, 1])], 1)
        tan = np.stack([np.interp(at, cum[1:], np.diff(curve[:, 0]) / seg),
                        np.interp(at, cum[1:], np.diff(curve[:, 1]) / seg)], 1)
        tan /= np.linalg.norm(tan, axis=1, keepdims=True)
        nrm = np.stack([-tan[:, 1], tan[:, 0]], 1)
        nrm *= np.sign(nrm[:, 1:2] + 1e-9)                      # towards +v (the forehead)
        half = 0.5 * p.brow_thickness * (0.010 + 0.030 * s ** 0.7)
        o = np.clip(r.normal(0, 0.5, k), -1, 1)                 # across the band, denser in the middle
        root = pos + nrm * ((o - 0.2) * half)[:, None]
        back = -tan                                             # towards the tail
        ang = 0.12 - 0.4 * o + r.normal(0, 0.12, k)
        d = back * np.cos(ang)[:, None] + nrm * np.sin(ang)[:, None]
        head = np.clip((s - 0.82) / 0.18, 0, 1)[:, None]
        up = np.array([0.0, 1.0]) + 0.4 * back
        up /= np.linalg.norm(up, axis=1, keepdims=True)
        d = d * (1 - head) + up * head
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        length = r.uniform(0.016, 0.030, k) * (1 + 0.25 * p.masculinity) * (0.75 - 0.25 * head[:, 0]
                                                                             + 0.35 * (1 - np.abs(o)))
        bend = r.normal(0, 0.12, k) - 0.15 * o
        t = np.linspace(0, 1, 6)[None, :, None]
        dn = np.stack([-d[:, 1], d[:, 0]], 1)
        lines_all.append(root[:, None] + t * (length[:, None, None] * d[:, None])
                         + (bend * length)[:, None, None] * (t ** 2) * dn[:, None])
        amp_all.append(r.uniform(0.6, 1.0, k) * (1 - 0.6 * np.clip(np.abs(o) - 0.5, 0, 1)))
        grey_all.append(r.random(k) < grey)
    lines, amp, g = np.concatenate(lines_all), np.concatenate(amp_all), np.concatenate(grey_all)
    cov = strokes(n, lines[~g], amp[~g], 0.00035, taper=0.5)
    cov_grey = strokes(n, lines[g], 0.6 * amp[g], 0.0003, taper=0.6)  # unpigmented hairs: thin, translucent
    dens = strokes(cv.ng, lines, amp * 0.08, 0.004)
    return cov, cov_grey, dens


def beard_mask(cv: Canvas) -> torch.Tensor:
    """Where stubble grows: cheeks below a line from the sideburn to the nose, chin, upper neck."""
    L, U, V = cv.L, cv.Ug, cv.Vg
    side_r, side_l = 0.5 * (L.lm[0] + L.lm[1]), 0.5 * (L.lm[16] + L.lm[15])
    ala_r, ala_l = L.alae
    pts = np.array([[0.0, side_r[1] + 0.06], side_r, L.lm[3] + [0.07, 0.035], ala_r + [-0.04, -0.03],
                    [L.center_u, L.lm[33, 1] - 0.012], ala_l + [0.04, -0.03], L.lm[13] + [-0.07, 0.035],
                    side_l, [1.0, side_l[1] + 0.06]])
    top = torch.from_numpy(np.interp(U[0].numpy(), pts[:, 0], pts[:, 1]).astype(np.float32))[None, :]
    wv = 0.012 * cv.noise("beard-warp", 8, 3, res=cv.ng)
    m = (1 - smoothstep(-0.04, 0.01, V + wv - top)) * smoothstep(-0.15, -0.05, V + wv - cv.jaw_row())
    return m * smoothstep(0.035, 0.10, U) * (1 - smoothstep(0.90, 0.965, U))


def stubble(cv: Canvas, beard: torch.Tensor, lips_g: torch.Tensor) -> torch.Tensor:
    """Coverage at N of short beard hairs (dots and dashes pointing down), zeros without stubble."""
    n, p = cv.n, cv.p
    if not p.has_stubble:
        return torch.zeros(n, n, dtype=TDT)
    r = cv.rng("stubble")
    pts = jittered_points(r, 0.0042, lo=(0.0, 0.0), hi=(1.0, 0.62), aspect=ASPECT)
    keep = r.random(len(pts)) < sample_field(beard * (1 - lips_g), pts) * p.stubble_density
    pts = pts[keep]
    k = len(pts)
    if k == 0:
        return torch.zeros(n, n, dtype=TDT)
    ang = -np.pi / 2 + r.normal(0, 0.5, k) + (pts[:, 0] - 0.5) * 1.5
    d = np.stack([np.cos(ang), np.sin(ang) / ASPECT], 1)
    length = r.uniform(0.0008, 0.0028, k)
    t = np.linspace(0, 1, 3)[None, :, None]
    return strokes(n, pts[:, None] + t * (length[:, None, None] * d[:, None]), r.uniform(0.5, 1.0, k), 0.00045)

def lash_lines(cv: Canvas) -> torch.Tensor:
    """Coverage at N of the dark lash line along the lid margins (upper darker)."""
    lines, amp = [], []
    for eye in cv.L.eyes:
        ring = catmull_rom(eye, samples=8, closed=True)
        mid = np.median(ring[:, 1])
        for sel, dv, a in ((ring[:, 1] >= mid - 1e-4, 0.001, 1.0), (ring[:, 1] < mid, -0.0015, 0.25)):
            part = ring[sel]
            lines.append(fixed_count(part[np.argsort(part[:, 0])] + [0, dv], 40))
            amp.append(a)
    return strokes(cv.n, np.stack(lines), np.asarray(amp), 0.0013).clamp(0, 1)


def hairline(cv: Canvas, amount: float) -> torch.Tensor:
    """Coverage at N of scalp hair over the top of the forehead (broad variant): short strokes growing up
    from a noisy line that comes down the forehead with `amount` (0..1), denser above it."""
    n, r = cv.n, cv.rng("hairline")
    line_v = 0.95 - 0.07 * amount
    pts = jittered_points(r, 0.0035, lo=(0.08, line_v - 0.03), hi=(0.92, 1.0), aspect=ASPECT)
    wobble = 0.012 * np.sin(pts[:, 0] * 23 + r.uniform(0, 6.3)) + 0.006 * np.sin(pts[:, 0] * 61 + r.uniform(0, 6.3))
    edge = line_v + wobble + 0.06 * (pts[:, 0] - cv.L.center_u) ** 2 * 4  # recedes at the temples
    keep = r.random(len(pts)) < np.clip((pts[:, 1] - edge) / 0.015 + 0.5, 0, 1)
    pts = pts[keep]
    k = len(pts)
    if k == 0:
        return torch.zeros(n, n, dtype=TDT)
    ang = np.pi / 2 + r.normal(0, 0.35, k) + (pts[:, 0] - 0.5) * 1.2
    d = np.stack([np.cos(ang), np.sin(ang) / ASPECT], 1)
    length = r.uniform(0.006, 0.02, k)
    t = np.linspace(0, 1, 4)[None, :, None]
    return strokes(n, pts[:, None] + t * (length[:, None, None] * d[:, None]), r.uniform(0.5, 1.0, k), 0.0004,
                   taper=0.4).clamp(0, 1.5)

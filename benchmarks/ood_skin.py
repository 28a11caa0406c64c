"""An out-of-distribution skin texture model for the fidelity benchmark.

Why a second model: the demo prior is trained on the procedural
skin of core/skin/, so a benchmark whose truth comes from that generator only measures how
well the prior recalls its own training data. This module shares no code and
no parameters with it (now split into core/skin/), and it is built on other principles:

- Colour is colorimetric, not physiological: each subject has a base CIELAB
  colour (L* from about 80 for very light skin to about 22 for very dark, hue
  angle and chroma per subject); blotches, redness, dark circles, lips,
  eyelids, folds, blemishes, freckles, moles and makeup are offsets or
  replacements in L*a*b*, converted to linear sRGB (D65) at the end. Hair
  (brows, stubble) is composited over it in linear RGB.
- Specular albedo spans about 0.15-0.9: a per-subject level times
  exp(contrast * region), where the region map lifts the T-zone, the nose and
  the lips and lowers the cheeks, the jaw and hair; oil patches and pores
  modulate it. The procedural prior's skin stays near 0.17-0.40.
- Normal detail is a sum of band-limited random height fields at several
  scales (pores, fine anisotropic texture, mid-scale bumps, a coarse
  undulation, each with a random weight) plus feature creases and bumps, and
  the whole is scaled so that the mean deviation from the flat normal over the
  skin is the subject's target, 0.5 to 4 degrees.

Everything is placed with the ICT template's 68 landmarks in its UV layout
(u right, v up; row 0 of a map is v near 1) and is deterministic per seed:
each feature draws from its own numpy stream keyed by (seed, name).

`python -m dora_face.benchmarks.ood_skin --contact-sheet docs/images/ood_contact_sheet.jpg --resolution 192`
writes the contact sheet of docs/reconstruction.md.
"""

from __future__ import annotations

import argparse
import math
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..core.maps import DEFAULT_ROUGHNESS, Maps
from ..core.mesh import Template, load_template

# Smooth fields (regions, distances) are built at most at this resolution and upsampled.
_GEOM = 512
SPECULAR_RANGE = (0.15, 0.9)
NORMAL_DEG_RANGE = (0.5, 4.0)


@dataclass
class OODParams:
    tone: float            # 0 = very light .. 1 = very dark
    hue: float             # CIELAB hue angle of the base colour (deg)
    chroma: float          # CIELAB chroma of the base colour
    blotch: float          # L*/a* low-frequency variation amplitude
    redness: float         # cheek / nose redness (a* offset)
    dark_circles: float    # under-eye L* drop
    lip_dl: float          # lip L* offset
    lip_da: float          # lip a* offset
    brow_color: tuple      # linear RGB of the brow hair
    brow_density: float
    stubble: float         # 0 = none .. 1 = dense
    freckles: int          # number of freckles
    moles: int
    blemishes: int
    makeup: str            # none | lipstick | blush | eyeshadow | foundation | full
    spec_level: float      # specular albedo at region 0
    spec_contrast: float   # log-scale contrast of the specular region map
    normal_deg: float      # mean deviation of the normal from flat over the skin (deg)
    scale_weights: tuple   # pores, fine, mid, coarse, creases


def _rng(seed: int, name: str) -> np.random.Generator:
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(name.encode())])


def sample_params(seed: int, tone: float | None = None, normal_deg: float | None = None) -> OODParams:
    """A subject's parameters; `tone` and `normal_deg` override the drawn ones (the benchmark fixes them)."""
    r = _rng(seed, "params")
    t = float(r.uniform(0, 1)) if tone is None else float(tone)
    dark_hair = t > 0.45 or r.random() < 0.6
    brow = np.array([0.018, 0.013, 0.010]) * r.uniform(0.7, 1.5) if dark_hair else \
        np.array([0.20, 0.12, 0.06]) * r.uniform(0.6, 1.3)
    return OODParams(
        tone=t,
        hue=float(r.uniform(48, 68) - 6 * t),
        chroma=float(14 + 9 * math.sin(math.pi * t) + r.uniform(-3, 4)),
        blotch=float(r.uniform(0.8, 3.0)),
        redness=float(r.uniform(1.0, 9.0) * (1 - 0.6 * t)),
        dark_circles=float(r.uniform(1.0, 7.0)),
        lip_dl=float(r.uniform(-14, 3)),
        lip_da=float(r.uniform(6, 20)),
        brow_color=tuple(float(v) for v in brow),
        brow_density=float(r.uniform(0.5, 1.0)),
        stubble=float(r.uniform(0.3, 1.0)) if r.random() < 0.4 else 0.0,
        freckles=int(r.choice([0, 0, 150, 600, 1800]) * (1 - 0.7 * t)),
        moles=int(r.integers(0, 9)),
        blemishes=int(r.integers(0, 30)),
        makeup=str(r.choice(["none", "none", "lipstick", "blush", "eyeshadow", "foundation", "full"])),
        spec_level=float(r.uniform(0.28, 0.55)),
        spec_contrast=float(r.uniform(0.3, 0.75)),
        normal_deg=float(math.exp(r.uniform(math.log(0.5), math.log(4.0)))) if normal_deg is None else float(normal_deg),
        scale_weights=tuple(float(v) for v in r.uniform([0.4, 0.2, 0.1, 0.0, 0.3], [1.0, 0.8, 0.6, 0.25, 1.0])),
    )


# ============================================================================ colour


_WHITE = np.array([0.95047, 1.0, 1.08883])
_XYZ_TO_RGB = torch.tensor([[3.2404542, -1.5371385, -0.4985314],
                            [-0.9692660, 1.8760108, 0.0415560],
                            [0.0556434, -0.2040259, 1.0572252]], dtype=torch.float64)


def lab_to_linear_rgb(lab: torch.Tensor) -> torch.Tensor:
    """CIELAB (D65) [3, ...] -> linear sRGB [3, ...] (unclipped)."""
    L, a, b = lab[0], lab[1], lab[2]
    fy = (L + 16) / 116
    fx, fz = fy + a / 500, fy - b / 200
    d = 6 / 29

    def finv(f):
        return torch.where(f > d, f**3, 3 * d * d * (f - 4 / 29))

    xyz = torch.stack([finv(fx) * _WHITE[0], finv(fy) * _WHITE[1], finv(fz) * _WHITE[2]])
    return torch.einsum("ij,j...->i...", _XYZ_TO_RGB.to(lab.dtype), xyz)


def base_lab(p: OODParams) -> tuple[float, float, float]:
    L = 80.0 - 58.0 * p.tone
    h = math.radians(p.hue)
    return L, p.chroma * math.cos(h), p.chroma * math.sin(h)


# ============================================================================ fields


def _uv(n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(u, v) texel centres [n, n], row 0 = top (v near 1)."""
    c = (torch.arange(n, dtype=torch.float64) + 0.5) / n
    return c[None, :].expand(n, n), (1 - c)[:, None].expand(n, n)


def noise(seed: int, name: str, n: int, ku: int, kv: int | None = None) -> torch.Tensor:
    """Band-limited noise [n, n] of unit variance: a ku x kv lattice of white noise, bicubic-upsampled
    (or area-averaged where the lattice is finer than the map), so the field is a function of (u, v)."""
    kv = kv or ku
    lat = torch.as_tensor(_rng(seed, name).standard_normal((1, 1, kv, ku)))
    if ku >= n and kv >= n:
        x = F.interpolate(lat, size=(n, n), mode="area")
    else:
        x = F.interpolate(lat, size=(n, n), mode="bicubic", align_corners=False)
    x = x[0, 0]
    return (x - x.mean()) / x.std().clamp_min(1e-12)


def _up(x: torch.Tensor, n: int) -> torch.Tensor:
    if x.shape[-1] == n:
        return x
    return F.interpolate(x[None, None], size=(n, n), mode="bilinear", align_corners=False)[0, 0]


def _smooth(x: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    t = ((x - lo) / (hi - lo)).clamp(0, 1)
    return t * t * (3 - 2 * t)


def polyline_distance(u: torch.Tensor, v: torch.Tensor, pts: np.ndarray) -> torch.Tensor:
    """Distance (UV units) from every texel to the polyline through pts [K, 2]."""
    p = torch.as_tensor(pts, dtype=torch.float64)
    a, b = p[:-1], p[1:]
    P = torch.stack([u.reshape(-1), v.reshape(-1)], 1)
    best = torch.full((P.shape[0],), float("inf"), dtype=torch.float64)
    for k in range(len(a)):
        ab = b[k] - a[k]
        t = (((P - a[k]) @ ab) / (ab @ ab).clamp_min(1e-12)).clamp(0, 1)
        d = (P - a[k] - t[:, None] * ab).norm(dim=1)
        best = torch.minimum(best, d)
    return best.reshape(u.shape)


def inside_polygon(u: torch.Tensor, v: torch.Tensor, pts: np.ndarray) -> torch.Tensor:
    """bool [n, n]: texel centre inside the closed polygon pts [K, 2] (even-odd rule)."""
    p = torch.as_tensor(pts, dtype=torch.float64)
    q = torch.roll(p, -1, 0)
    inside = torch.zeros(u.shape, dtype=torch.bool)
    for k in range(len(p)):
        (x1, y1), (x2, y2) = p[k], q[k]
        cond = (y1 > v) != (y2 > v)
        xc = x1 + (v - y1) * (x2 - x1) / (y2 - y1 + 1e-300)
        inside ^= cond & (u < xc)
    return inside


def soft_region(u, v, pts, width: float) -> torch.Tensor:
    """A polygon with a soft edge `width` wide (1 inside, 0 outside)."""
    d = polyline_distance(u, v, np.vstack([pts, pts[:1]]))
    s = torch.where(inside_polygon(u, v, pts), d, -d)
    return _smooth(s, -width / 2, width / 2)


def gauss_blob(u, v, c, ru: float, rv: float) -> torch.Tensor:
    return torch.exp(-0.5 * (((u - c[0]) / ru) ** 2 + ((v - c[1]) / rv) ** 2))


def splat_dots(n: int, pos: np.ndarray, amp: np.ndarray, radius: np.ndarray) -> torch.Tensor:
    """Sum of Gaussian dots [n, n] (UV positions, amplitudes, radii in UV): impulses blurred per radius group."""
    out = torch.zeros(n, n, dtype=torch.float64)
    if len(pos) == 0:
        return out
    groups = np.clip(np.round(np.log2(np.maximum(radius * n, 0.6) / 0.6) * 2), 0, 12).astype(int)
    for g in np.unique(groups):
        sel = groups == g
        img = torch.zeros(n * n, dtype=torch.float64)
        cx = np.clip((pos[sel, 0] * n).astype(int), 0, n - 1)
        cy = np.clip(((1 - pos[sel, 1]) * n).astype(int), 0, n - 1)
        img.index_add_(0, torch.as_tensor(cy * n + cx), torch.as_tensor(amp[sel], dtype=torch.float64))
        sigma = 0.6 * 2 ** (g / 2)
        r = int(math.ceil(3 * sigma))
        k = torch.exp(-0.5 * (torch.arange(-r, r + 1, dtype=torch.float64) / sigma) ** 2)
        k = k / k.sum()  # keeps the dot's integral; peak = amp / (2 pi sigma^2)
        x = img.reshape(1, 1, n, n)
        x = F.conv2d(F.pad(x, (r, r, 0, 0)), k.view(1, 1, 1, -1))
        x = F.conv2d(F.pad(x, (0, 0, r, r)), k.view(1, 1, -1, 1))
        out += x[0, 0] * (2 * math.pi * sigma**2)  # so `amp` is the peak height
    return out


def _sample_points(r: np.random.Generator, weight: torch.Tensor, count: int) -> np.ndarray:
    """count UV points drawn with density proportional to weight [g, g] (jittered inside texels)."""
    g = weight.shape[-1]
    w = weight.reshape(-1).clamp_min(0).numpy()
    if count == 0 or w.sum() <= 0:
        return np.zeros((0, 2))
    idx = r.choice(len(w), size=count, p=w / w.sum())
    iy, ix = np.divmod(idx, g)
    u = (ix + r.random(count)) / g
    v = 1 - (iy + r.random(count)) / g
    return np.stack([u, v], 1)


# ============================================================================ the face layout


@dataclass
class Layout:
    """Smooth region maps [g, g] (g = min(N, 512)) built from the landmarks."""
    skin: torch.Tensor
    lips: torch.Tensor
    brows: torch.Tensor
    eyelids: torch.Tensor
    under_eye: torch.Tensor
    cheeks: torch.Tensor
    nose: torch.Tensor
    tzone: torch.Tensor
    beard: torch.Tensor
    folds: torch.Tensor        # nasolabial crease profile (1 on the crease line)
    forehead_lines: torch.Tensor
    crows: torch.Tensor


def face_layout(template: Template, g: int, seed: int) -> Layout:
    L = template.landmark_uvs
    u, v = _uv(g)
    r = _rng(seed, "layout")
    jaw = L[0:17]
    skin = soft_region(u, v, np.vstack([jaw, [[0.86, 0.95], [0.14, 0.95]]]), 0.04)
    lips = soft_region(u, v, L[48:60], 0.006)
    mouth = soft_region(u, v, L[60:68], 0.004)
    lips = (lips - mouth).clamp(0, 1)
    # Brows: a thick band along each brow's landmarks, thicker towards the inner end.
    brows = torch.zeros(g, g, dtype=torch.float64)
    thick = r.uniform(0.010, 0.018)
    for ids, inner_last in ((range(17, 22), True), (range(22, 27), False)):
        pts = L[list(ids)] + np.array([0.0, r.uniform(-0.004, 0.006)])
        d = polyline_distance(u, v, pts)
        brows = torch.maximum(brows, 1 - _smooth(d, thick * 0.6, thick))
    eyelids = torch.zeros_like(brows)
    under = torch.zeros_like(brows)
    crows = torch.zeros_like(brows)
    for ids, outer in ((range(36, 42), 36), (range(42, 48), 45)):
        e = L[list(ids)]
        c = e.mean(0)
        wu = np.ptp(e[:, 0])
        eyelids = torch.maximum(eyelids, gauss_blob(u, v, c + [0, 0.018], wu * 0.75, 0.017) * (v > c[1]).double())
        under = torch.maximum(under, gauss_blob(u, v, c - [0, 0.022], wu * 0.7, 0.012))
        side = -1 if outer == 36 else 1
        ang = torch.atan2(v - L[outer][1], side * (u - L[outer][0]))
        rr = torch.hypot(u - L[outer][0], v - L[outer][1])
        crows = torch.maximum(crows, torch.cos(ang * 9) ** 8 * _smooth(rr, 0.008, 0.015) * (1 - _smooth(rr, 0.03, 0.05))
                              * (side * (u - L[outer][0]) > 0).double())
    cheeks = gauss_blob(u, v, (L[2] + L[31]) / 2 + [0.02, 0.02], 0.07, 0.06) + \
        gauss_blob(u, v, (L[14] + L[35]) / 2 + [-0.02, 0.02], 0.07, 0.06)
    nose = soft_region(u, v, np.array([L[27] + [-0.02, 0], L[31] + [-0.025, -0.01], L[35] + [0.025, -0.01],
                                       L[27] + [0.02, 0]]), 0.03)
    tzone = torch.clamp(nose + _smooth(v, 0.80, 0.86) * gauss_blob(u, v, (0.5, 0.9), 0.2, 1.0), 0, 1)
    beard = _smooth(L[33][1] - 0.006 - v, 0, 0.02) * skin * (1 - lips) * \
        (1 - cheeks.clamp(0, 1) * 0.8) * _smooth(v, 0.24, 0.30)
    folds = torch.zeros_like(brows)
    for wing, corner, s in ((31, 48, -1), (35, 54, 1)):
        a = L[wing] + [s * 0.022, 0.004]
        b = L[corner] + [s * 0.018, -0.004]
        c = b + [s * 0.012, -0.04]
        d = polyline_distance(u, v, np.array([a, (a + b) / 2 + [s * 0.008, 0], b, c]))
        folds = torch.maximum(folds, torch.exp(-0.5 * (d / 0.006) ** 2))
    fl = torch.zeros_like(brows)
    for k in range(int(r.integers(2, 5))):
        v0 = 0.85 + 0.025 * k + r.uniform(-0.005, 0.005)
        line = v0 + 0.006 * torch.sin(2 * math.pi * u * r.uniform(2, 4) + r.uniform(0, 6))
        fl = torch.maximum(fl, torch.exp(-0.5 * ((v - line) / 0.0035) ** 2) * gauss_blob(u, v, (0.5, v0), 0.13, 1))
    return Layout(skin, lips, brows, eyelids, under, cheeks.clamp(0, 1), nose, tzone, beard, folds, fl, crows)


# ============================================================================ the subject


def height_to_normal(h: torch.Tensor, target_deg: float, weight: torch.Tensor) -> torch.Tensor:
    """Tangent-space normals [3, n, n] of the height field h (UV units, v up), scaled so that the
    weight-averaged angle from +Z is target_deg."""
    n = h.shape[-1]
    gy, gx = torch.gradient(h)  # along rows (v decreasing) and columns (u increasing), per texel
    du, dv = gx * n, -gy * n
    mag = torch.hypot(du, dv)
    w = weight / weight.sum()
    tgt = math.radians(target_deg)
    lo, hi = 0.0, 1.0
    while float((torch.atan(hi * mag) * w).sum()) < tgt:
        hi *= 2
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if float((torch.atan(mid * mag) * w).sum()) < tgt:
            lo = mid
        else:
            hi = mid
    s = 0.5 * (lo + hi)
    nrm = torch.stack([-s * du, -s * dv, torch.ones_like(du)])
    return nrm / nrm.norm(dim=0, keepdim=True)


def ood_subject(seed: int, resolution: int = 1024, template: Template | None = None,
                params: OODParams | None = None, tone: float | None = None) -> tuple[Maps, OODParams]:
    """(Maps, parameters) of subject `seed` at N x N."""
    template = template or load_template()
    p = params or sample_params(seed, tone)
    n = int(resolution)
    g = min(n, _GEOM)
    lay = face_layout(template, g, seed)
    up = lambda x: _up(x, n)
    u, v = _uv(n)
    ug, vg = _uv(g)
    skin = up(lay.skin)

    # ---- diffuse, in CIELAB
    L0, a0, b0 = base_lab(p)
    Lm = torch.full((n, n), L0, dtype=torch.float64)
    am = torch.full((n, n), a0, dtype=torch.float64)
    bm = torch.full((n, n), b0, dtype=torch.float64)
    bl = 0.6 * noise(seed, "blotch_lo", n, 12) + 0.4 * noise(seed, "blotch_mid", n, 48)
    Lm += p.blotch * bl * (1 - 0.4 * p.tone)
    am += 0.7 * p.blotch * noise(seed, "blotch_a", n, 30)
    bm += 0.5 * p.blotch * noise(seed, "blotch_b", n, 20)
    fine = noise(seed, "albedo_fine", n, 400)
    Lm += 0.6 * fine
    cheeks, nose = up(lay.cheeks), up(lay.nose)
    am += p.redness * (cheeks + 0.7 * nose) * (0.7 + 0.3 * noise(seed, "redness", n, 60).clamp(-1, 1))
    Lm -= p.dark_circles * up(lay.under_eye) * (1 - 0.5 * p.tone)
    bm -= 0.4 * p.dark_circles * up(lay.under_eye)
    eyelids = up(lay.eyelids)
    Lm -= 3.0 * eyelids
    am += 2.0 * eyelids
    folds = up(lay.folds)
    Lm -= 2.5 * folds
    lips = up(lay.lips)
    Lm += p.lip_dl * lips
    am += p.lip_da * lips
    bm -= 0.2 * p.lip_da * lips
    # neck and ears fall off a little in colour
    Lm -= 3 * (1 - skin)

    r = _rng(seed, "dots")
    # freckles: small, dense on the nose and the cheeks
    fw = (lay.cheeks * 1.5 + lay.nose + 0.15) * lay.skin * (1 - lay.lips)
    fpos = _sample_points(r, fw, p.freckles)
    frad = r.uniform(0.0007, 0.0022, len(fpos))
    Lm -= splat_dots(n, fpos, r.uniform(5, 16, len(fpos)) * (1 - 0.5 * p.tone), frad)
    bm += splat_dots(n, fpos, r.uniform(2, 6, len(fpos)), frad)
    # moles: few, darker, raised
    mpos = _sample_points(r, lay.skin * (1 - lay.lips) * (1 - lay.brows), p.moles)
    mrad = r.uniform(0.0015, 0.0045, len(mpos))
    mole = splat_dots(n, mpos, np.ones(len(mpos)), mrad).clamp(0, 1)
    # blemishes: red, slightly raised spots, mostly on the chin, the forehead and the cheeks
    bw = (lay.beard + lay.tzone + lay.cheeks + 0.1) * lay.skin * (1 - lay.lips)
    bpos = _sample_points(r, bw, p.blemishes)
    brad = r.uniform(0.0015, 0.005, len(bpos))
    blem = splat_dots(n, bpos, r.uniform(0.4, 1.0, len(bpos)), brad).clamp(0, 1)
    am += 14 * blem
    Lm -= 5 * blem

    # makeup
    mr = _rng(seed, "makeup")
    if p.makeup in ("foundation", "full"):
        k = mr.uniform(0.4, 0.7)
        Lm = L0 + 1.5 + (Lm - L0) * k
        am = a0 + (am - a0) * k
        bm = b0 + 1.0 + (bm - b0) * k
    if p.makeup in ("blush", "full"):
        am += mr.uniform(6, 14) * cheeks
        Lm -= 1.5 * cheeks
    if p.makeup in ("eyeshadow", "full"):
        c = [(35, 8, 20), (45, 5, -30), (40, 25, -20), (60, 3, 35)][int(mr.integers(0, 4))]
        o = mr.uniform(0.4, 0.8) * eyelids
        Lm, am, bm = Lm * (1 - o) + c[0] * o, am * (1 - o) + c[1] * o, bm * (1 - o) + c[2] * o
    if p.makeup in ("lipstick", "full"):
        c = [(40, 55, 30), (58, 42, 6), (30, 35, 2), (L0 - 4, a0 + 10, b0 + 6)][int(mr.integers(0, 4))]
        o = mr.uniform(0.7, 0.95) * lips
        Lm, am, bm = Lm * (1 - o) + c[0] * o, am * (1 - o) + c[1] * o, bm * (1 - o) + c[2] * o
    # moles after makeup (foundation does not hide them fully)
    Lm = Lm * (1 - 0.8 * mole) + (0.45 * L0) * 0.8 * mole
    diffuse = lab_to_linear_rgb(torch.stack([Lm, am, bm]).clamp(min=torch.tensor([1.0, -60, -60], dtype=torch.float64)
                                                                    .view(3, 1, 1)))

    # hair over the skin, in linear RGB
    hair = torch.as_tensor(p.brow_color, dtype=torch.float64).view(3, 1, 1)
    streak = noise(seed, "brow_streaks", n, 110, 520)  # elongated along u: hairs run along the brow
    brow_a = up(lay.brows) * p.brow_density * _smooth(streak, -0.9, 0.6)
    stub_a = torch.zeros(n, n, dtype=torch.float64)
    if p.stubble > 0:
        sdots = _smooth(noise(seed, "stubble", n, 700), 0.3, 1.3)
        stub_a = up(lay.beard) * p.stubble * sdots * 0.8
    alpha = (brow_a + stub_a * (1 - brow_a)).clamp(0, 1)
    diffuse = diffuse * (1 - alpha) + hair * alpha
    diffuse = diffuse.clamp(0.004, 0.95)

    # ---- specular
    region = (1.0 * up(lay.tzone) + 0.4 * nose + 0.8 * lips - 0.5 * cheeks - 0.5 * (1 - skin)
              - 0.4 * up(lay.beard) - 0.3 * up(lay.under_eye))
    if p.makeup in ("foundation", "full"):
        region = region - 0.4  # matte foundation
    if p.makeup in ("lipstick", "full"):
        region = region + 0.6 * lips
    oil = noise(seed, "oil", n, 24)
    pores = noise(seed, "pores", n, 650)
    logs = math.log(p.spec_level) + p.spec_contrast * region + 0.12 * oil + 0.08 * pores
    spec = torch.exp(logs)
    spec = spec * (1 - 0.85 * alpha) + 0.1 * alpha  # hair is not shiny skin
    spec = spec * (1 - 0.3 * mole)
    spec = spec.clamp(*SPECULAR_RANGE)

    # ---- normals: height fields at several scales, then the mean deviation set to the target
    w_pore, w_fine, w_mid, w_coarse, w_crease = p.scale_weights
    pore_gain = (0.5 + 1.2 * nose + 0.8 * cheeks) * (1 - 0.85 * lips)
    hp = -torch.relu(pores - 0.3) * pore_gain / 650            # pits, ~1.5 mUV apart
    hf = noise(seed, "fine", n, 260, 130) / 260 * (1 - 0.5 * lips)
    hl = noise(seed, "lip_lines", n, 70, 500) * lips / 300     # vertical lip lines
    hm = noise(seed, "mid", n, 70) / 70
    hc = noise(seed, "coarse", n, 10) / 10
    hk = -(folds * 0.012 + up(lay.forehead_lines) * 0.004 + up(lay.crows) * 0.003)
    bumps = (blem * 0.004 + mole * 0.004) / 1.0
    stub_h = stub_a * 0.0015
    parts = [(hp, w_pore), (hf, w_fine), (hl, 0.5 * w_fine), (hm, w_mid), (hc, w_coarse)]
    h = torch.zeros(n, n, dtype=torch.float64)
    for part, w in parts:
        gy, gx = torch.gradient(part)
        rms = float(torch.sqrt((gx**2 + gy**2)[skin > 0.5].mean()).clamp_min(1e-12)) * n
        h += w * part / rms
    gy, gx = torch.gradient(hk + bumps + stub_h)
    rms_k = float(torch.sqrt((gx**2 + gy**2)[skin > 0.5].mean()).clamp_min(1e-12)) * n
    h += w_crease * 0.5 * (hk + bumps + stub_h) / rms_k
    normal = height_to_normal(h, p.normal_deg, (skin > 0.5).double())

    maps = Maps(diffuse.float(), spec[None].float(), normal.float(),
                torch.full((1, n, n), DEFAULT_ROUGHNESS, dtype=torch.float32))
    return maps, p


def ood_maps(seed: int, resolution: int = 1024, template: Template | None = None, tone: float | None = None) -> Maps:
    return ood_subject(seed, resolution, template, tone=tone)[0]


# ============================================================================ contact sheet


def contact_sheet(path: Path, seeds=None, tones=None, resolution: int = 256, template: Template | None = None) -> Path:
    """Rows: diffuse (sRGB), specular, normal ((n + 1) / 2) of a few subjects from light to dark."""
    from ..core.fileio import linear_to_srgb, write_image_8bit

    template = template or load_template()
    tones = tones if tones is not None else [0.05, 0.25, 0.45, 0.65, 0.85, 1.0]
    seeds = seeds if seeds is not None else [7000 + k for k in range(len(tones))]
    cols = []
    for s, t in zip(seeds, tones):
        m = ood_maps(s, resolution, template, tone=t)
        hwc = lambda x: x.numpy().transpose(1, 2, 0)
        cols.append(np.concatenate([hwc(linear_to_srgb(m.diffuse)), np.repeat(hwc(m.specular), 3, 2),
                                    hwc((m.normal + 1) / 2)], 0))
    write_image_8bit(path, np.concatenate(cols, 1))
    return Path(path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="The OOD skin texture model: write a contact sheet or one subject's maps.")
    ap.add_argument("--contact-sheet", type=Path, default=None)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--seed", type=int, default=None, help="write this subject's maps into --out")
    ap.add_argument("--tone", type=float, default=None)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    if a.contact_sheet:
        print(contact_sheet(a.contact_sheet, resolution=a.resolution))
    if a.seed is not None:
        from ..core.maps import write_maps

        maps, p = ood_subject(a.seed, a.resolution, tone=a.tone)
        write_maps(a.out or Path(f"ood_{a.seed}"), maps)
        print(asdict(p))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

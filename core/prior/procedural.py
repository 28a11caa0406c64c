"""Procedural Light-Stage-like facial reflectance maps (the demo prior's training data).

Real Light Stage scans cannot ship, so the demo prior is trained on, and the
synthetic captures use as ground truth, skin made here: `generate_subject(seed)`
returns `Maps` in the ICT UV layout, placed with the template's 68 Multi-PIE
landmarks.

The model, in one paragraph: per texel, a skin chromophore state (melanin
optical density `mel`, blood `hb`, a yellow "carotene/pheomelanin" term `yel`,
a venous tint) goes through an empirical absorption model, fitted to measured
skin albedos from very light to very dark, to the linear diffuse albedo; hairs
(brows, stubble, lashes) are composited over it. A height field
(pores, a furrow network, wrinkles and folds whose depth grows with age, lip
lines, moles, hair) gives the tangent-space normal, and the specular albedo is a
regional T-zone map modulated by pores, cavities and oil blotches.

Conventions
- Everything is a function of (u, v), never of texel indices: feature sizes,
  landmark placement and the random lattices and dot positions are defined in UV
  units, and a map of N x N texels samples them at the texel centres
  (`maps.uv_grid`: row 0 is the top row, v near 1). Detail finer than a texel is
  band-limited (noise octaves fade out before Nyquist; dots and strokes are
  blurred to at least ~0.6 texel), so a subject at 256 looks like its 4K map
  downsampled.
- Maps as in `core.maps`: diffuse [3, N, N] linear albedo in [0, 1]; specular
  [1, N, N] in [0, 1] (F0 = 0.08 s); normal [3, N, N] unit tangent-space
  (MikkTSpace, OpenGL: +X = increasing u, +Y = increasing v); roughness 0.4.
- The height field `h` is in UV length units; the normal is
  normalize(-dh/du, -dh/dv, 1): on the +u side of a bump the normal leans to +u
  (away from the bump), on the +u side of a pore (a pit) to -u.
- Randomness: every feature draws from its own numpy stream keyed by
  (seed, name), so adding a feature does not change the others, and nothing
  depends on the resolution.
"""

from __future__ import annotations

import argparse
import math
import shutil
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..errors import SettingsError
from ..fileio import linear_to_srgb, write_image_8bit, write_json
from ..maps import DEFAULT_ROUGHNESS, Maps, uv_grid, write_maps
from ..mesh import Template, load_template

__all__ = ["SubjectParams", "Subject", "sample_params", "generate", "generate_subject", "height_to_normal",
           "chromophores_to_albedo", "lattice_noise", "fbm", "voronoi_edges", "splat", "strokes", "write_dataset", "make_dataset",
           "contact_sheet", "closeups", "write_doc_images", "add_commands"]

# Geometry fields (signed distances, region masks) are smooth, so they are built at
# most at this resolution and upsampled; fine detail is always drawn at N.
_GEOMETRY_RES = 512
# The ICT layout maps about 25 cm of face to one UV unit along u and about 35 cm along v
# (forehead, nose, mouth, chin): round skin features are this much flatter in v.
_ASPECT = 1.4
_TDT = torch.float32


# ============================================================================ parameters


@dataclass
class SubjectParams:
    """The sampled parameters of one subject (written to params.json)."""

    seed: int
    skin_tone: float          # 0 = very light .. 1 = very dark (melanin optical density mapped from it)
    melanin: float            # epidermal melanin optical density (empirical units)
    yellowness: float         # olive/yellow undertone
    blood: float              # baseline dermal blood (relative)
    age: float                # years; drives wrinkle depth, pore size, spots
    masculinity: float        # 0..1: brow thickness, pores, oiliness, beard
    has_stubble: bool
    stubble_density: float
    freckles: float           # 0 = none
    n_moles: int
    cheek_redness: float
    nose_redness: float
    under_eye_darkness: float
    oiliness: float           # specular scale
    pore_strength: float
    brow_density: float
    brow_thickness: float
    hair_color: list          # linear RGB albedo of brow/beard hair
    lip_blood: float
    lip_melanin: float        # lip melanin relative to skin
    wrinkles: float           # 0..1, from age

    def to_json(self) -> dict:
        return asdict(self)


def _rng(seed: int, name: str) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, zlib.crc32(name.encode())]))


def sample_params(seed: int) -> SubjectParams:
    """Draw a subject's parameters (deterministic for a seed)."""
    r = _rng(seed, "params")
    tone = float(r.random() ** 1.25)  # a little more weight on light and medium tones
    mel = 0.1 * (math.exp(tone * math.log(201.0)) - 1.0)
    male = r.random() < 0.5
    masc = float(r.uniform(0.6, 1.0) if male else r.uniform(0.0, 0.4))
    age = float(r.uniform(18, 75))
    wr = float(np.clip((age - 22) / 50, 0, 1) ** 1.2)
    freckle_p = 0.5 if tone < 0.3 else (0.2 if tone < 0.55 else 0.06)
    freckles = float(r.uniform(0.25, 1.0)) if r.random() < freckle_p else 0.0
    has_stubble = bool(male and r.random() < 0.6)
    # hair: darker skin -> darker hair; light skin -> anything from black to blond/red
    hr = r.random()
    if tone > 0.5 or hr < 0.35:
        hair = np.array([0.025, 0.020, 0.017]) * r.uniform(0.7, 1.4)
    elif hr < 0.7:
        hair = np.array([0.10, 0.060, 0.035]) * r.uniform(0.6, 1.3)
    elif hr < 0.88:
        hair = np.array([0.30, 0.21, 0.12]) * r.uniform(0.7, 1.1)
    else:
        hair = np.array([0.26, 0.09, 0.035]) * r.uniform(0.8, 1.2)
    return SubjectParams(
        seed=int(seed), skin_tone=tone, melanin=mel,
        yellowness=float(r.uniform(0.0, 0.35) * (1.0 - 0.5 * tone)),
        blood=float(r.uniform(0.7, 1.35) * (1 + 0.15 * masc)),
        age=age, masculinity=masc, has_stubble=has_stubble,
        stubble_density=float(r.uniform(0.5, 1.0)) if has_stubble else 0.0,
        freckles=freckles, n_moles=int(r.poisson(3.0)),
        cheek_redness=float(r.uniform(0.0, 1.0) ** 1.5),
        nose_redness=float(r.uniform(0.1, 1.0)),
        under_eye_darkness=float(r.uniform(0.2, 1.0)),
        oiliness=float(r.uniform(0.75, 1.25) * (1 + 0.1 * masc)),
        pore_strength=float(r.uniform(0.7, 1.3) * (1 + 0.25 * masc) * (1 + 0.3 * wr)),
        brow_density=float(r.uniform(0.6, 1.0)),
        brow_thickness=float(r.uniform(0.75, 1.05) * (1 + 0.25 * masc)),
        hair_color=[float(x) for x in hair],
        lip_blood=float(r.uniform(2.0, 3.5)),
        lip_melanin=float(r.uniform(0.5, 0.9)),
        wrinkles=wr,
    )


# ============================================================================ colour model

# Fitted (least squares) so that melanin 0 .. 20 spans measured skin albedos from
# very light (sRGB ~228,188,170) to very dark (~58,38,28): the optical density
# D = s * ln(1 + mel * eps / s) saturates in green and blue first, which is what
# makes dark skin brown rather than orange under a plain Beer-Lambert law.
_C0 = torch.tensor([0.80, 0.56, 0.46])                 # bloodless, melanin-free base albedo
_EPS_MEL = torch.tensor([1.0, 1.72, 2.87])
_MEL_SAT = 0.873
_EPS_HB = torch.tensor([0.10, 0.55, 0.45])             # oxy-haemoglobin: absorbs green and blue
_EPS_YEL = torch.tensor([0.0, 0.25, 1.0])              # carotene / pheomelanin-like yellowing
_EPS_DEOXY = torch.tensor([0.30, 0.22, 0.05])          # venous tint (under-eye): darkens red/green


def chromophores_to_albedo(mel: torch.Tensor, hb: torch.Tensor, yel: torch.Tensor,
                           deoxy: torch.Tensor | float = 0.0) -> torch.Tensor:
    """[3, H, W] linear albedo from per-texel chromophore maps [H, W] (all >= 0)."""
    e = lambda t: t.view(3, 1, 1)  # noqa: E731
    d_mel = _MEL_SAT * torch.log1p(mel[None] * e(_EPS_MEL) / _MEL_SAT)
    # blood shows less through dark epidermis (the light reaching the dermis is dimmer and redder)
    vis = 1.0 / (1.0 + 0.08 * mel[None])
    d = d_mel + e(_EPS_HB) * hb[None] * vis + e(_EPS_YEL) * yel[None] + e(_EPS_DEOXY) * deoxy * vis
    return (e(_C0) * torch.exp(-d)).clamp(0.0, 1.0)


def _luminance(c: torch.Tensor) -> torch.Tensor:
    return 0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2]


# ============================================================================ noise


def _bspline_taps(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Cubic B-spline taps for lattice coordinate x: (indices [n,4] into a lattice padded by 1, weights [n,4]).

    The weights are normalized to unit L2 norm so that interpolated white noise
    has unit variance everywhere (no lattice-aligned variance ripple).
    """
    i = torch.floor(x)
    t = x - i
    t2, t3 = t * t, t * t * t
    w = torch.stack([(1 - t) ** 3, 3 * t3 - 6 * t2 + 4, -3 * t3 + 3 * t2 + 3 * t + 1, t3], 1) / 6
    w = w / w.norm(dim=1, keepdim=True)
    idx = i.long()[:, None] + torch.arange(-1, 3)[None] + 1
    return idx, w


def lattice_noise(n: int, freq: float | tuple[float, float], rng: np.random.Generator) -> torch.Tensor:
    """[n, n] smooth unit-variance noise with `freq` lattice cells per UV unit (u, v may differ: anisotropic).

    B-spline-interpolated Gaussian lattice, evaluated separably at the texel
    centres: it only depends on (u, v), so every resolution sees the same field.
    """
    fu, fv = (freq, freq) if np.isscalar(freq) else freq
    ku, kv = int(math.ceil(fu)) + 4, int(math.ceil(fv)) + 4
    lat = torch.from_numpy(rng.standard_normal((kv, ku)).astype(np.float32))
    ou, ov = rng.random(2)
    c = (torch.arange(n, dtype=torch.float64) + 0.5) / n
    iu, wu = _bspline_taps(c * fu + ou)
    iv, wv = _bspline_taps((1.0 - c) * fv + ov)
    wu, wv = wu.to(_TDT), wv.to(_TDT)
    if max(ku, kv) <= 64:  # few lattice cells: dense matrices are fastest
        mu = torch.zeros(n, ku, dtype=_TDT).scatter_add_(1, iu, wu)
        mv = torch.zeros(n, kv, dtype=_TDT).scatter_add_(1, iv, wv)
        return mv @ lat @ mu.T
    rows = sum(wv[:, k, None] * lat.index_select(0, iv[:, k]) for k in range(4))        # [n, ku]
    out = rows.index_select(1, iu[:, 0]) * wu[None, :, 0]
    for k in range(1, 4):
        out.addcmul_(rows.index_select(1, iu[:, k]), wu[None, :, k])
    return out                                                                           # [n, n]


def fbm(n: int, seed: int, name: str, base_freq: float, octaves: int, gain: float = 0.5,
        lacunarity: float = 2.0, aniso: tuple[float, float] = (1.0, 1.0), coarse_res: int | None = None) -> torch.Tensor:
    """[n, n] fractal sum of `lattice_noise` octaves, unit variance at full bandwidth.

    Octaves whose lattice is finer than ~1 texel fade out (band limit), so a
    low resolution gets the blurred version of the same field. With
    `coarse_res`, octaves coarse enough for that resolution are evaluated there
    and upsampled (bicubic), which is the same field at a fraction of the cost.
    """
    out = torch.zeros(n, n, dtype=_TDT)
    coarse = None
    norm = 0.0
    for k in range(octaves):
        f = base_freq * lacunarity ** k
        a = gain ** k
        norm += a * a
        fmax = f * max(aniso)
        fade = float(np.clip((n - fmax) / (0.5 * n), 0.0, 1.0))
        rng = _rng(seed, f"{name}/{k}")
        if fade <= 0:
            continue
        if coarse_res is not None and coarse_res < n and fmax <= coarse_res / 4:
            if coarse is None:
                coarse = torch.zeros(coarse_res, coarse_res, dtype=_TDT)
            coarse += (a * fade) * lattice_noise(coarse_res, (f * aniso[0], f * aniso[1]), rng)
        else:
            out += (a * fade) * lattice_noise(n, (f * aniso[0], f * aniso[1]), rng)
    if coarse is not None:
        out += F.interpolate(coarse[None, None], size=(n, n), mode="bicubic", align_corners=False)[0, 0]
    return out / math.sqrt(norm)


def voronoi_edges(n: int, cell: float, rng: np.random.Generator, aspect: float = 1.0,
                  chunk_rows: int = 256) -> torch.Tensor:
    """[n, n] distance (UV, along u) to the nearest edge of a jittered-grid Voronoi tiling, via F2 - F1.

    Cells are `cell` wide in u and `cell / aspect` in v, with one random feature
    point each (drawn once, independent of n); distances are measured with v
    scaled by `aspect`, so the cells are round in the face's own metric.
    """
    ku, kv = int(math.ceil(1.0 / cell)) + 3, int(math.ceil(aspect / cell)) + 3
    pu = torch.from_numpy(rng.random((kv, ku)).astype(np.float32))
    pv = torch.from_numpy(rng.random((kv, ku)).astype(np.float32))
    c = (torch.arange(n, dtype=torch.float64) + 0.5) / n
    xu = (c / cell).float()                               # lattice coordinates, u along columns
    xv = ((1.0 - c) * aspect / cell).float()              # v along rows (row 0 = top)
    iu, iv = torch.floor(xu).long(), torch.floor(xv).long()
    out = torch.empty(n, n, dtype=_TDT)
    for r0 in range(0, n, chunk_rows):
        rows = slice(r0, min(r0 + chunk_rows, n))
        f1 = torch.full((rows.stop - r0, n), 1e9, dtype=_TDT)
        f2 = f1.clone()
        for dy in (-1, 0, 1):
            cy = (iv[rows] + dy + 1)[:, None]                 # +1: the lattice is padded by one cell
            for dx in (-1, 0, 1):
                cx = (iu + dx + 1)[None, :]
                du = (cx - 1).float() + pu[cy, cx] - xu[None, :]
                dv = (cy - 1).float() + pv[cy, cx] - xv[rows, None]
                d = du * du + dv * dv                         # squared: one sqrt per texel at the end
                f2 = torch.minimum(f2, torch.maximum(f1, d))
                f1 = torch.minimum(f1, d)
        out[rows] = (f2.sqrt_() - f1.sqrt_()) * (0.5 * cell)  # half the F2-F1 gap ~ distance to the edge
    return out


# ============================================================================ dots and strokes


def _gauss_kernel(sigma: float) -> torch.Tensor:
    r = max(1, int(math.ceil(3.0 * sigma)))
    x = torch.arange(-r, r + 1, dtype=_TDT)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def _gauss_blur(img: torch.Tensor, sigma: float, sigma_rows: float | None = None) -> torch.Tensor:
    """Separable Gaussian blur of [H, W] (zero padding); sigma along columns (u) and rows (v), in texels.

    Wide blurs (both sigmas >= 4 texels) run on a 2^k-times smaller image and are
    upsampled: their result is smooth, and 4K maps would otherwise pay for
    50-tap kernels over 16 M texels.
    """
    sigma_rows = sigma if sigma_rows is None else sigma_rows
    f = 1
    while min(sigma, sigma_rows) / (2 * f) >= 2.0 and min(img.shape) >= 8 * f:
        f *= 2
    if f > 1:
        h, w = img.shape
        ph, pw = (-h) % f, (-w) % f
        small = F.avg_pool2d(F.pad(img[None, None], (0, pw, 0, ph)), f)[0, 0]
        small = _gauss_blur(small, sigma / f, sigma_rows / f)
        up = F.interpolate(small[None, None], scale_factor=f, mode="bilinear", align_corners=False)[0, 0]
        return up[:h, :w]
    y = img[None, None]
    if sigma >= 0.05:
        k = _gauss_kernel(sigma)
        y = F.conv2d(y, k.view(1, 1, 1, -1), padding=(0, len(k) // 2))
    if sigma_rows >= 0.05:
        k = _gauss_kernel(sigma_rows)
        y = F.conv2d(y, k.view(1, 1, -1, 1), padding=(len(k) // 2, 0))
    return y[0, 0]


def splat(n: int, u: np.ndarray, v: np.ndarray, amp: np.ndarray | float, sigma_uv: float | tuple[float, float],
          min_sigma_px: float = 0.6, out: torch.Tensor | None = None) -> torch.Tensor:
    """[n, n] sum of Gaussian dots of peak `amp` and radius `sigma_uv` (or (sigma_u, sigma_v)) at UV points.

    Dots are splatted bilinearly and blurred; below `min_sigma_px` texels the
    blur is wider and the peak lower, with the same integral (band limit).
    Only the bounding box of the dots is blurred. With `out`, adds into it.
    """
    if out is None:
        out = torch.zeros(n, n, dtype=_TDT)
    u = np.asarray(u, np.float64).ravel()
    v = np.asarray(v, np.float64).ravel()
    if u.size == 0:
        return out
    amp = np.asarray(amp, np.float64)
    amp = amp.ravel() if amp.size == u.size else np.broadcast_to(amp, u.shape)
    su, sv = (sigma_uv, sigma_uv) if np.isscalar(sigma_uv) else sigma_uv
    su_eff, sv_eff = max(su * n, min_sigma_px), max(sv * n, min_sigma_px)
    w = amp * 2 * math.pi * (su * n) * (sv * n)
    x, y = u * n - 0.5, (1.0 - v) * n - 0.5
    m = int(math.ceil(3 * max(su_eff, sv_eff))) + 2
    c0, c1 = max(int(np.floor(x.min())) - m, 0), min(int(np.ceil(x.max())) + m, n - 1)
    r0, r1 = max(int(np.floor(y.min())) - m, 0), min(int(np.ceil(y.max())) + m, n - 1)
    if c1 < c0 or r1 < r0:
        return out
    h, wd = r1 - r0 + 1, c1 - c0 + 1
    xs, ys = x - c0, y - r0
    x0, y0 = np.floor(xs), np.floor(ys)
    fx, fy = xs - x0, ys - y0
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    acc = np.zeros(h * wd)
    for dy, dx, ww in ((0, 0, (1 - fx) * (1 - fy)), (0, 1, fx * (1 - fy)), (1, 0, (1 - fx) * fy), (1, 1, fx * fy)):
        xi, yi = x0 + dx, y0 + dy
        ok = (xi >= 0) & (xi < wd) & (yi >= 0) & (yi < h)
        acc += np.bincount(yi[ok] * wd + xi[ok], weights=(w * ww)[ok], minlength=h * wd)
    box = torch.from_numpy(acc.reshape(h, wd).astype(np.float32))
    out[r0:r1 + 1, c0:c1 + 1] += _gauss_blur(box, su_eff, sv_eff)
    return out


def _resample_polylines(pts: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Polylines [S, P, 2] resampled to M points each, evenly along each one's length, M chosen so that the
    longest is sampled every <= `spacing` (UV). Returns (points [S, M, 2], t [S, M] in 0..1, lengths [S])."""
    seg = np.linalg.norm(np.diff(pts, axis=1), axis=2)          # [S, P-1]
    length = seg.sum(1)
    m = max(2, int(math.ceil(length.max() / spacing)) + 1)
    t = np.linspace(0.0, 1.0, m)
    cum = np.cumsum(seg, 1) / np.maximum(length[:, None], 1e-12)  # [S, P-1], end of each segment
    k = np.minimum((cum[:, None, :] < t[None, :, None]).sum(-1), seg.shape[1] - 1)   # segment of each sample
    start = np.take_along_axis(cum, k, 1) - np.take_along_axis(seg / np.maximum(length[:, None], 1e-12), k, 1)
    frac = (t[None] - start) / np.maximum(np.take_along_axis(seg / np.maximum(length[:, None], 1e-12), k, 1), 1e-12)
    frac = np.clip(frac, 0.0, 1.0)[..., None]
    a = np.take_along_axis(pts, k[..., None], 1)
    b = np.take_along_axis(pts, k[..., None] + 1, 1)
    return a + (b - a) * frac, np.broadcast_to(t, (len(pts), m)), length


def strokes(n: int, pts: np.ndarray, amp: np.ndarray | float, sigma_uv: float,
            taper: float = 0.0, min_sigma_px: float = 0.6, out: torch.Tensor | None = None) -> torch.Tensor:
    """[n, n] Gaussian-profile lines of peak `amp` (per stroke) along polylines `pts` [S, P, 2] (UV).

    `taper` in [0, 1] fades each stroke towards its end (hair tips).
    """
    pts = np.asarray(pts, np.float64)
    if pts.size == 0:
        return torch.zeros(n, n, dtype=_TDT) if out is None else out
    s_eff = max(sigma_uv * n, min_sigma_px) / n
    spacing = min(0.5 / n, 0.5 * s_eff)
    p, t, length = _resample_polylines(pts, spacing)
    amp = np.broadcast_to(np.asarray(amp, np.float64), (len(pts),))
    ds = length / (p.shape[1] - 1)                               # UV spacing of each stroke's points
    # a line of dots spaced ds with peak a has a line density a*sqrt(2 pi)*sigma: convert to dot peaks
    dot_amp = amp * ds / (math.sqrt(2 * math.pi) * sigma_uv)
    w = dot_amp[:, None] * (1.0 - taper * t)
    w[:, [0, -1]] *= 0.5
    return splat(n, p[..., 0], p[..., 1], w, sigma_uv, min_sigma_px, out=out)


def _jittered_points(rng: np.random.Generator, spacing: float, lo=(0.0, 0.0), hi=(1.0, 1.0),
                     aspect: float = 1.0) -> np.ndarray:
    """[K, 2] one random point per cell of a `spacing` (u) by `spacing / aspect` (v) grid over lo..hi."""
    nu = max(1, int(round((hi[0] - lo[0]) / spacing)))
    nv = max(1, int(round((hi[1] - lo[1]) * aspect / spacing)))
    g = np.stack(np.meshgrid(np.arange(nu), np.arange(nv), indexing="xy"), -1).reshape(-1, 2).astype(np.float64)
    g += rng.random(g.shape)
    return np.asarray(lo) + g * [(hi[0] - lo[0]) / nu, (hi[1] - lo[1]) / nv]


def _sample_field(field: torch.Tensor, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of an [H, W] field at UV points [K, 2]."""
    if len(uv) == 0:
        return np.zeros(0)
    g = torch.from_numpy(np.stack([uv[:, 0] * 2 - 1, (1 - uv[:, 1]) * 2 - 1], 1).astype(np.float32))
    return F.grid_sample(field[None, None], g[None, None], mode="bilinear", align_corners=False,
                         padding_mode="border")[0, 0, 0].numpy().astype(np.float64)


# ============================================================================ geometry from landmarks


def _catmull_rom(p: np.ndarray, samples: int = 16, closed: bool = False) -> np.ndarray:
    """Dense centripetal-free (uniform) Catmull-Rom curve through points [K, 2]."""
    p = np.asarray(p, np.float64)
    if closed:
        q = np.concatenate([p[-1:], p, p[:2]])
    else:
        q = np.concatenate([2 * p[:1] - p[1:2], p, 2 * p[-1:] - p[-2:-1]])
    t = np.linspace(0, 1, samples, endpoint=False)[:, None]
    segs = []
    for i in range(1, len(q) - 2):
        p0, p1, p2, p3 = q[i - 1], q[i], q[i + 1], q[i + 2]
        segs.append(0.5 * (2 * p1 + (-p0 + p2) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t ** 2
                           + (-p0 + 3 * p1 - 3 * p2 + p3) * t ** 3))
    out = np.concatenate(segs)
    return np.concatenate([out, out[:1]]) if closed else np.concatenate([out, p[-1:]])


def _polyline_distance(U: torch.Tensor, V: torch.Tensor, poly: np.ndarray, closed: bool = False) -> torch.Tensor:
    """Unsigned distance (UV) from texels to a polyline; signed (negative inside) when closed."""
    P = torch.from_numpy(np.asarray(poly, np.float32))
    a, b = P[:-1], P[1:]
    best = torch.full(U.shape, 1e9, dtype=_TDT)
    for k in range(0, len(a), 32):  # chunks of segments keep memory flat
        aa, bb = a[k:k + 32], b[k:k + 32]
        ab = bb - aa
        px = U[..., None] - aa[:, 0]
        py = V[..., None] - aa[:, 1]
        t = ((px * ab[:, 0] + py * ab[:, 1]) / (ab * ab).sum(1).clamp_min(1e-12)).clamp(0, 1)
        d = torch.hypot(px - t * ab[:, 0], py - t * ab[:, 1]).amin(-1)
        best = torch.minimum(best, d)
    if not closed:
        return best
    # even-odd rule for the sign
    inside = torch.zeros(U.shape, dtype=torch.bool)
    for (x1, y1), (x2, y2) in zip(P[:-1].tolist(), P[1:].tolist()):
        if y1 == y2:
            continue
        cond = (V >= min(y1, y2)) & (V < max(y1, y2))
        xc = x1 + (V - y1) * (x2 - x1) / (y2 - y1)
        inside ^= cond & (U < xc)
    return torch.where(inside, -best, best)


def _smoothstep(e0: float, e1: float, x: torch.Tensor) -> torch.Tensor:
    t = ((x - e0) / (e1 - e0)).clamp(0, 1)
    return t * t * (3 - 2 * t)


def _blob(U, V, c, r, angle: float = 0.0) -> torch.Tensor:
    """Smooth elliptical bump: 1 at the centre c, 0 beyond radii r (UV), rotated by angle (radians)."""
    du, dv = U - float(c[0]), V - float(c[1])
    ca, sa = math.cos(angle), math.sin(angle)
    x = (du * ca + dv * sa) / r[0]
    y = (-du * sa + dv * ca) / r[1]
    q = (x * x + y * y).clamp(max=1.0)
    return (1 - q) ** 2


@dataclass
class _Layout:
    """Landmark-derived curves and points of the template's UV layout (numpy, UV units)."""

    lm: np.ndarray

    def __post_init__(self):
        lm = self.lm
        self.jaw = lm[0:17]
        self.brows = (lm[17:22], lm[22:27][::-1])          # each ordered tail -> head (towards the nose)
        self.eyes = (lm[36:42], lm[42:48])
        self.eye_c = (lm[36:42].mean(0), lm[42:48].mean(0))
        self.outer_corner = (lm[36], lm[45])
        self.nose_tip = lm[30]
        self.alae = (lm[31], lm[35])
        self.mouth_outer = lm[48:60]
        self.mouth_c = 0.5 * (lm[62] + lm[66])
        self.mouth_corners = (lm[48], lm[54])
        self.upper_lip = lm[48:55]                           # outer contour, corner to corner over the top
        self.lower_lip = np.concatenate([lm[54:60], lm[48:49]])
        self.inner_mid = 0.5 * (lm[60:65] + np.concatenate([lm[60:61], lm[67:63:-1]]))
        self.brow_v = float(lm[17:27, 1].mean())
        self.center_u = float(lm[27:31, 0].mean())

    def jaw_v(self, u: np.ndarray) -> np.ndarray:
        """v of the lower face border per u: the jaw from landmark 4 to 12, continued to the tile's sides below
        the ears (the upper jaw landmarks run up in front of the ears, not across the neck)."""
        j = self.jaw[4:13]
        lo = 0.5 * (self.jaw[3, 1] + self.jaw[4, 1]) - 0.05
        pts = np.concatenate([[[0.0, lo - 0.02], [self.jaw[3, 0] - 0.05, lo]], j,
                              [[self.jaw[13, 0] + 0.05, lo], [1.0, lo - 0.02]]])
        return np.interp(u, pts[:, 0], pts[:, 1])


# ============================================================================ the generator


@dataclass
class Subject:
    """A generated subject: its maps, the intermediate fields, and its parameters."""

    maps: Maps
    height: torch.Tensor        # [N, N] UV length units
    melanin: torch.Tensor       # [N, N]
    blood: torch.Tensor         # [N, N]
    params: SubjectParams


def generate_subject(seed: int, resolution: int = 1024, template: Template | None = None) -> Maps:
    """The reflectance maps of procedural subject `seed` at `resolution` (deterministic)."""
    return generate(seed, resolution, template).maps


def height_to_normal(h: torch.Tensor, strength: float = 1.0) -> torch.Tensor:
    """[3, N, N] unit tangent-space normal of a height field [N, N] given in UV length units.

    n = normalize(-k dh/du, -k dh/dv, 1) with central differences; row 0 is the
    top (largest v), so dh/dv is (row above - row below) / (2 / N).
    """
    n = h.shape[-1]
    hp = F.pad(h[None, None], (1, 1, 1, 1), mode="replicate")[0, 0]
    dhdu = (hp[1:-1, 2:] - hp[1:-1, :-2]) * (n / 2.0)
    dhdv = (hp[:-2, 1:-1] - hp[2:, 1:-1]) * (n / 2.0)
    nrm = torch.stack([-strength * dhdu, -strength * dhdv, torch.ones_like(h)])
    return nrm / nrm.norm(dim=0, keepdim=True)


def generate(seed: int, resolution: int = 1024, template: Template | None = None,
             params: SubjectParams | None = None) -> Subject:
    """Generate subject `seed` with its intermediate fields (see module docstring).

    `params` overrides the sampled parameters (e.g. to vary one of them); its
    `.seed` keys the random streams.
    """
    n = int(resolution)
    if n < 16:
        raise SettingsError(f"resolution {resolution}: procedural maps need at least 16 texels. "
                            "Fix: pass 256 or more.")
    template = template or load_template()
    p = params or sample_params(seed)
    L = _Layout(np.asarray(template.landmark_uvs, np.float64))
    return _Generator(n, L, p).run()


def _fixed_count(line: np.ndarray, k: int) -> np.ndarray:
    """A polyline [P, 2] resampled to k points evenly spaced along its length."""
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, cum[-1], k)
    return np.stack([np.interp(t, cum, line[:, 0]), np.interp(t, cum, line[:, 1])], 1)


class _Generator:
    """One subject: the regions and features, then `run` composes the maps."""

    def __init__(self, n: int, layout: _Layout, p: SubjectParams):
        self.n, self.L, self.p, self.seed = n, layout, p, p.seed
        self.ng = min(n, _GEOMETRY_RES)
        uv = uv_grid(self.ng)
        self.Ug, self.Vg = uv[0], uv[1]

    # ---------------------------------------------------------------- helpers
    def rng(self, name: str) -> np.random.Generator:
        return _rng(self.seed, name)

    def up(self, x: torch.Tensor, mode: str = "bilinear") -> torch.Tensor:
        """Geometry-resolution field [ng, ng] -> [n, n]."""
        if x.shape[-1] == self.n:
            return x
        return F.interpolate(x[None, None], size=(self.n, self.n), mode=mode, align_corners=False)[0, 0]

    def noise(self, name, f0, octaves, gain=0.5, aniso=(1.0, 1.0), res=None):
        return fbm(res or self.n, self.seed, name, f0, octaves, gain, aniso=aniso, coarse_res=self.ng)

    def jaw_row(self) -> torch.Tensor:
        """[1, ng] the jaw line's v per geometry column."""
        return torch.from_numpy(self.L.jaw_v(self.Ug[0].numpy().astype(np.float64)).astype(np.float32))[None, :]

    # ---------------------------------------------------------------- regions
    def regions(self) -> dict[str, torch.Tensor]:
        """Soft region masks at the geometry resolution (0..1), from the landmarks."""
        L, U, V = self.L, self.Ug, self.Vg
        r = {}
        # noise-warped coordinates so region borders are irregular, not ellipses
        Uw = U + 0.015 * self.noise("region-warp-u", 5, 3, res=self.ng)
        Vw = V + 0.015 * self.noise("region-warp-v", 5, 3, res=self.ng)
        cu = L.center_u
        brow_top = L.brow_v + 0.03
        r["forehead"] = (_smoothstep(brow_top - 0.01, brow_top + 0.05, Vw) * (1 - _smoothstep(0.93, 1.0, Vw))
                         * torch.exp(-((Uw - cu) / 0.3) ** 4))
        r["forehead_c"] = _blob(Uw, Vw, (cu, brow_top + 0.06), (0.26, 0.10))   # central, oily forehead
        nose = _blob(Uw, Vw, (cu, L.nose_tip[1] - 0.01), (0.085, 0.085))
        bridge = _blob(Uw, Vw, (cu, (L.lm[27, 1] + L.nose_tip[1]) / 2 + 0.02), (0.045, 0.11))
        r["nose"] = torch.maximum(nose, bridge)
        r["nose_tip"] = torch.maximum(_blob(Uw, Vw, (cu, L.nose_tip[1] - 0.03), (0.05, 0.05)),
                                      torch.maximum(_blob(Uw, Vw, L.alae[0] + [-0.005, 0.012], (0.032, 0.032)),
                                                    _blob(Uw, Vw, L.alae[1] + [0.005, 0.012], (0.032, 0.032))))
        cheeks = []
        for side, ec in zip((-1, 1), L.eye_c):
            cheeks.append(_blob(Uw, Vw, (ec[0] + side * 0.015, ec[1] - 0.16), (0.12, 0.12)))
        r["cheeks"] = torch.maximum(*cheeks)
        # cheek flush: broken up by noise, not a painted circle
        r["flush"] = r["cheeks"] * (0.35 + 0.65 * _smoothstep(-0.6, 0.9, self.noise("flush", 9, 3, res=self.ng)))
        ue, lid = [], []
        for ec in L.eye_c:
            ue.append(_blob(Uw, Vw, (ec[0] + 0.005, ec[1] - 0.032), (0.075, 0.03)))
            lid.append(_blob(U, V, (ec[0], ec[1] + 0.03), (0.07, 0.035)))
        r["under_eye"] = torch.maximum(*ue)
        r["eyelid"] = torch.maximum(*lid)
        r["perioral"] = _blob(Uw, Vw, L.mouth_c + [0, 0.01], (0.16, 0.14)) ** 0.7
        r["chin"] = _blob(Uw, Vw, (cu, L.lm[8, 1] + 0.055), (0.12, 0.07))
        r["neck"] = 1 - _smoothstep(-0.07, 0.0, Vw - self.jaw_row())
        r["ears"] = ((1 - _smoothstep(0.04, 0.085, U)) + _smoothstep(0.915, 0.96, U)) * \
            _smoothstep(0.30, 0.36, V) * (1 - _smoothstep(0.66, 0.72, V))
        r["scalp"] = _smoothstep(0.92, 1.0, Vw)
        return r

    def lip_sdf(self) -> torch.Tensor:
        """Signed distance (UV, clamped to 0.04) to the smoothed outer lip contour, at the geometry resolution."""
        contour = _catmull_rom(self.L.mouth_outer, samples=12, closed=True)
        far = 0.04
        out = torch.full((self.ng, self.ng), far, dtype=_TDT)
        lo, hi = contour.min(0) - far, contour.max(0) + far
        cols = np.nonzero((self.Ug[0].numpy() >= lo[0]) & (self.Ug[0].numpy() <= hi[0]))[0]
        rows = np.nonzero((self.Vg[:, 0].numpy() >= lo[1]) & (self.Vg[:, 0].numpy() <= hi[1]))[0]
        if len(cols) and len(rows):
            sl = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
            out[sl] = _polyline_distance(self.Ug[sl], self.Vg[sl], contour, closed=True).clamp(max=far)
        return out

    def beard_mask(self) -> torch.Tensor:
        """Where stubble grows: cheeks below a line from the sideburn to the nose, chin, upper neck."""
        L, U, V = self.L, self.Ug, self.Vg
        side_r, side_l = 0.5 * (L.lm[0] + L.lm[1]), 0.5 * (L.lm[16] + L.lm[15])
        ala_r, ala_l = L.alae
        pts = np.array([[0.0, side_r[1] + 0.06], side_r, L.lm[3] + [0.07, 0.035], ala_r + [-0.04, -0.03],
                        [L.center_u, L.lm[33, 1] - 0.012], ala_l + [0.04, -0.03], L.lm[13] + [-0.07, 0.035],
                        side_l, [1.0, side_l[1] + 0.06]])
        top = torch.from_numpy(np.interp(U[0].numpy(), pts[:, 0], pts[:, 1]).astype(np.float32))[None, :]
        wv = 0.012 * self.noise("beard-warp", 8, 3, res=self.ng)
        m = (1 - _smoothstep(-0.04, 0.01, V + wv - top)) * _smoothstep(-0.15, -0.05, V + wv - self.jaw_row())
        return m * _smoothstep(0.035, 0.10, U) * (1 - _smoothstep(0.90, 0.965, U))

    # ---------------------------------------------------------------- surface relief
    def pores(self, reg, lips_g) -> tuple[torch.Tensor, torch.Tensor]:
        """(depth >= 0, coverage 0..1) of the pores at N: jittered dots, denser and larger on nose and cheeks."""
        n, p = self.n, self.p
        r = self.rng("pores")
        pts = _jittered_points(r, 0.0032, aspect=_ASPECT)
        dens = (0.55 + 0.45 * reg["nose"] + 0.35 * reg["cheeks"] + 0.15 * reg["forehead"] + 0.2 * reg["chin"]
                - 0.35 * reg["eyelid"] - 0.25 * reg["under_eye"] - 0.3 * reg["neck"] - 0.4 * reg["scalp"]
                - 0.3 * reg["ears"]).clamp(0.05, 1.0) * (1 - lips_g)
        big = (reg["nose"] * 0.8 + reg["cheeks"] * 0.55 + reg["chin"] * 0.3 + reg["forehead"] * 0.25).clamp(0, 1)
        keep = r.random(len(pts)) < _sample_field(dens, pts)
        b = _sample_field(big, pts[keep])
        pts = pts[keep]
        depth = r.lognormal(0.0, 0.35, len(pts)) * p.pore_strength
        large = r.random(len(pts)) < b
        h = torch.zeros(n, n, dtype=_TDT)
        for sel, sig, amp in ((~large, 0.0004, 1.5e-4), (large, 0.0006, 2.4e-4)):
            splat(n, pts[sel, 0], pts[sel, 1], depth[sel] * amp, (sig, sig / _ASPECT), out=h)
        return h, ((h / 2e-4).clamp(0, 1.5) / 1.5)

    def furrows(self, reg) -> torch.Tensor:
        """Fine furrow network of the skin surface, <= 0: the straight edges of a Voronoi tiling (the
        polygonal plateaus of skin microrelief) plus the wavier zero-crossings of a noise field.

        Line widths are widened to >= ~0.7 texel with the depth lowered to keep
        the cross-section (band limit). A zero-crossing of unit-variance lattice
        noise of frequency f is about w / (1.67 f) wide in UV.
        """
        n = self.n
        w0 = 0.00012                                   # half-width of a furrow (UV), ~35 um
        w = max(w0, 0.7 / n)
        g = (w0 / w) * torch.exp(-(voronoi_edges(n, 0.0026, self.rng("furrow-cells"), _ASPECT) / w) ** 2)
        f = 300.0
        a = self.noise("furrow-a", f, 1, aniso=(1.0, _ASPECT))
        wa = max(0.2, 1.67 * f * 0.7 / n)
        g += (0.5 * 0.2 / wa) * torch.exp(-(a / wa) ** 2)
        amt = self.up(1.0 - 0.5 * reg["nose"] - 0.4 * reg["scalp"] + 0.3 * reg["under_eye"] + 0.3 * reg["neck"])
        return -g * amt * (5e-5 * (0.7 + 0.8 * self.p.wrinkles))

    def wrinkles(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(height <= 0 at N, crease coverage 0..1): forehead, glabella, crow's feet, under-eye, folds, neck."""
        n, L, p = self.n, self.L, self.p
        r = self.rng("wrinkles")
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
                d = np.array([s * math.cos(ang), math.sin(ang) / _ASPECT])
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
                line = _catmull_rom(lower + [0, -(0.010 + 0.007 * j + r.uniform(0, 0.004))], samples=6)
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
            line = _catmull_rom(pts, samples=8)
            broad.append(line)
            broad_a.append(r.uniform(0.7, 1.2) * (0.35 + w))
            fine.append(line[: int(len(line) * r.uniform(0.4, 0.9))])
            fine_a.append(r.uniform(0.3, 0.7) * (0.1 + w))
        # marionette lines for older subjects, neck rings for all
        if w > 0.3:
            for s, mc in zip((-1, 1), L.mouth_corners):
                broad.append(_catmull_rom(np.array([mc + [s * 0.01, -0.008], mc + [s * 0.016, -0.04],
                                                    mc + [s * 0.012, -0.07]]), samples=6))
                broad_a.append(0.6 * w)
        soft, soft_a = [], []  # wider, softer creases: neck rings
        for i in range(int(r.integers(1, 3) + round(2 * w))):
            v0 = L.jaw_v(np.array([0.5]))[0] - 0.07 - 0.035 * i + r.uniform(-0.01, 0.01)
            soft.append(wobbly(0.3 + r.uniform(-0.05, 0.05), 0.7 + r.uniform(-0.05, 0.05),
                               lambda x, v0=v0: v0 - 0.2 * (x - 0.5) ** 2, amp=0.003))
            soft_a.append(r.uniform(0.3, 0.8) * (0.15 + w))

        fine_l = np.stack([_fixed_count(_catmull_rom(ln, samples=4), 40) for ln in fine])
        fine_a = np.asarray(fine_a)
        narrow = strokes(n, fine_l, fine_a, 0.0006, taper=0.3)
        h = -2.5e-4 * narrow - 2.0e-4 * strokes(n, fine_l, fine_a, 0.0022)
        soft_l = np.stack([_fixed_count(ln, 40) for ln in soft])
        h -= 1.5e-4 * strokes(n, soft_l, np.asarray(soft_a), 0.0015) + 3.0e-4 * strokes(n, soft_l, np.asarray(soft_a), 0.004)
        broad_l = np.stack([_fixed_count(ln, 40) for ln in broad])
        h += self.up(-8e-4 * strokes(self.ng, broad_l, np.asarray(broad_a), 0.006), "bicubic")
        return h, narrow.clamp(0, 1)

    def anatomy(self) -> torch.Tensor:
        """Height at the geometry resolution of the shape the template lacks: the residual folds a scan
        registered to the ICT mesh keeps in its normal map (lid creases, alar groove, mentolabial sulcus,
        philtrum, chin), with per-subject depth."""
        L, r, ng = self.L, self.rng("anatomy"), self.ng
        lines, amp, sig = [], [], []

        def add(line, a, sg):
            lines.append(_fixed_count(line, 24))
            amp.append(a)
            sig.append(sg)

        for eye in L.eyes:
            ring = _catmull_rom(eye, samples=8, closed=True)
            top = ring[ring[:, 1] >= np.median(ring[:, 1])]
            top = top[np.argsort(top[:, 0])]
            c = top.mean(0)
            add(c + (top - c) * [1.15, 1.0] + [0, r.uniform(0.011, 0.017)], r.uniform(0.5, 1.0), 0.0025)  # lid crease
            bot = ring[ring[:, 1] < np.median(ring[:, 1])]
            bot = bot[np.argsort(bot[:, 0])]
            add(c + (bot - c) * [1.3, 1.0] - [0, r.uniform(0.018, 0.026)],             # infraorbital fold
                r.uniform(0.3, 0.8) * (0.5 + self.p.wrinkles), 0.004)
        for s, ala in zip((-1, 1), L.alae):                                            # alar groove
            add(_catmull_rom(np.array([ala + [s * 0.004, 0.035], ala + [s * 0.016, 0.018],
                                       ala + [s * 0.012, -0.002], ala + [0.0, -0.01]]), samples=8),
                r.uniform(0.7, 1.2), 0.003)
        lo = L.lm[57]                                                                   # mentolabial sulcus
        add(_catmull_rom(np.array([lo + [-0.07, 0.0], lo + [0.0, -0.032 - r.uniform(0, 0.01)], lo + [0.07, 0.0]]),
                         samples=8), r.uniform(0.5, 1.0), 0.007)
        h = torch.zeros(ng, ng, dtype=_TDT)
        for sg in sorted(set(sig)):
            k = [i for i, x in enumerate(sig) if x == sg]
            strokes(ng, np.stack([lines[i] for i in k]), np.asarray([amp[i] for i in k]) * -1.0e-3, sg, out=h)
        cols = sum(_blob(self.Ug, self.Vg, (L.center_u + s * 0.017, L.lm[51, 1] + 0.017), (0.010, 0.022))
                   for s in (-1, 1))
        chin = _blob(self.Ug, self.Vg, (L.center_u, L.lm[8, 1] + 0.05), (0.06, 0.045))
        return h + 3.0e-4 * cols + r.uniform(0.5, 1.5) * 1.0e-3 * chin

    # ---------------------------------------------------------------- hair
    def brow_hairs(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(pigmented coverage, grey coverage, blurred hair density at geometry res) of the eyebrows.

        Many thin curved strokes rooted in a band along the brow landmarks,
        thicker at the head; hairs lie towards the tail and converge on the
        band's centre line, and stand up at the head.
        """
        n, p = self.n, self.p
        r = self.rng("brows")
        grey = float(np.clip((p.age - 45) / 30, 0, 0.4)) * r.random()
        lines_all, amp_all, grey_all = [], [], []
        for pts in self.L.brows:
            curve = _catmull_rom(pts, samples=12)                   # tail -> head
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
        dens = strokes(self.ng, lines, amp * 0.08, 0.004)
        return cov, cov_grey, dens

    def stubble(self, beard: torch.Tensor, lips_g: torch.Tensor) -> torch.Tensor:
        """Coverage at N of short beard hairs (dots and dashes pointing down), zeros without stubble."""
        n, p = self.n, self.p
        if not p.has_stubble:
            return torch.zeros(n, n, dtype=_TDT)
        r = self.rng("stubble")
        pts = _jittered_points(r, 0.0042, lo=(0.0, 0.0), hi=(1.0, 0.62), aspect=_ASPECT)
        keep = r.random(len(pts)) < _sample_field(beard * (1 - lips_g), pts) * p.stubble_density
        pts = pts[keep]
        k = len(pts)
        if k == 0:
            return torch.zeros(n, n, dtype=_TDT)
        ang = -np.pi / 2 + r.normal(0, 0.5, k) + (pts[:, 0] - 0.5) * 1.5
        d = np.stack([np.cos(ang), np.sin(ang) / _ASPECT], 1)
        length = r.uniform(0.0008, 0.0028, k)
        t = np.linspace(0, 1, 3)[None, :, None]
        return strokes(n, pts[:, None] + t * (length[:, None, None] * d[:, None]), r.uniform(0.5, 1.0, k), 0.00045)

    def lash_lines(self) -> torch.Tensor:
        """Coverage at N of the dark lash line along the lid margins (upper darker)."""
        lines, amp = [], []
        for eye in self.L.eyes:
            ring = _catmull_rom(eye, samples=8, closed=True)
            mid = np.median(ring[:, 1])
            for sel, dv, a in ((ring[:, 1] >= mid - 1e-4, 0.001, 1.0), (ring[:, 1] < mid, -0.0015, 0.25)):
                part = ring[sel]
                lines.append(_fixed_count(part[np.argsort(part[:, 0])] + [0, dv], 40))
                amp.append(a)
        return strokes(self.n, np.stack(lines), np.asarray(amp), 0.0013).clamp(0, 1)

    # ---------------------------------------------------------------- pigment spots
    def spots(self, reg, lips_g) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(melanin gain, mole height, mole cover, capillary blood) at N: freckles, age spots, moles, red dots."""
        n, p = self.n, self.p
        r = self.rng("spots")
        gain = torch.zeros(n, n, dtype=_TDT)
        face = (1 - reg["scalp"]) * (1 - 0.8 * reg["neck"]) * (1 - lips_g)
        if p.freckles > 0:
            pts = _jittered_points(r, 0.005, aspect=_ASPECT)
            cluster = _smoothstep(-0.8, 0.8, self.noise("freckle-cluster", 12, 3, res=self.ng))
            where = ((0.9 * reg["cheeks"] + 1.0 * reg["nose"] + 0.35 * reg["forehead"] + 0.15) * face
                     * (0.3 + 0.7 * cluster))
            keep = r.random(len(pts)) < _sample_field(where.clamp(0, 1), pts) * p.freckles * 0.7
            pts = pts[keep]
            a = r.lognormal(-0.4, 0.5, len(pts)) * 1.2
            for sig in (0.0009, 0.0013, 0.0018):   # irregular shapes: each freckle is two or three dots
                sel = r.random(len(pts)) < 0.6
                off = r.normal(0, 0.8 * sig, (int(sel.sum()), 2)) * [1, 1 / _ASPECT]
                gain += splat(n, pts[sel, 0] + off[:, 0], pts[sel, 1] + off[:, 1], a[sel], (sig, sig / _ASPECT))
        if p.wrinkles > 0.4:  # age spots (solar lentigines): few, larger, faint
            k = int(r.poisson(12 * p.wrinkles))
            pts = r.uniform([0.2, 0.35], [0.8, 0.95], (k, 2))
            keep = r.random(k) < _sample_field(face * (reg["forehead"] + reg["cheeks"] + 0.3).clamp(0, 1), pts)
            gain += splat(n, pts[keep, 0], pts[keep, 1], r.uniform(0.3, 0.8, int(keep.sum())),
                          (0.005, 0.005 / _ASPECT))
        # moles: rejection-sampled on facial skin, some raised
        mh = torch.zeros(n, n, dtype=_TDT)
        mc = torch.zeros(n, n, dtype=_TDT)
        cand = r.uniform([0.12, 0.18], [0.88, 0.93], (60, 2))
        ok = r.random(60) < _sample_field(face * (1 - 0.9 * reg["eyelid"]), cand)
        for (u, v) in cand[ok][: p.n_moles]:
            sig = r.uniform(0.0012, 0.0028)
            c = splat(n, [u], [v], 1.0, (sig, sig / _ASPECT), min_sigma_px=0.8)
            core = (c * 2.0).clamp(0, 1)
            gain += r.uniform(2.0, 6.0) * core
            mc += core
            mh += r.uniform(0.0, 1.0) ** 2 * 6.0e-4 * sig / 0.002 * c
        # capillaries: small red dots on nose and cheeks
        k = int(r.poisson(150 * (0.3 + p.cheek_redness + p.nose_redness)))
        pts = r.uniform([0.25, 0.45], [0.75, 0.75], (k, 2))
        keep = r.random(k) < _sample_field(reg["nose_tip"] + 0.6 * reg["flush"], pts)
        cap = splat(n, pts[keep, 0], pts[keep, 1], r.uniform(0.3, 1.0, int(keep.sum())), (0.0008, 0.0008 / _ASPECT))
        return gain, mh, mc.clamp(0, 1), cap

    # ---------------------------------------------------------------- lips
    def lip_lines(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(height <= 0, crease coverage) of the vertical lip lines: strokes from the mouth line to the contour."""
        L, r = self.L, self.rng("lip-lines")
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
        crease = strokes(self.n, lines, a, 0.0005)
        return -2.0e-4 * crease - 1.0e-4 * strokes(self.n, lines, a, 0.0015), crease.clamp(0, 1)

    def mouth_line(self) -> torch.Tensor:
        """Coverage at N of the line where the lips meet (the UV mouth slit), for occlusion and wetness."""
        L = self.L
        upper = L.lm[60:65]
        lower = np.concatenate([L.lm[60:61], L.lm[67:63:-1]])
        line = _catmull_rom(0.5 * (upper + lower), samples=10)
        return strokes(self.n, _fixed_count(line, 60)[None], 1.0, 0.004)

    # ---------------------------------------------------------------- assembly
    def run(self) -> Subject:
        n, p, L = self.n, self.p, self.L
        reg = self.regions()
        lip_sdf_g = self.lip_sdf()
        lips_g = 1 - _smoothstep(-0.002, 0.002, lip_sdf_g)
        lip_sdf = self.up(lip_sdf_g)
        # vermilion border: sharp on the upper lip, softer on the lower one
        v_rows = 1.0 - (torch.arange(n, dtype=_TDT)[:, None] + 0.5) / n
        edge = torch.where(v_rows > float(L.mouth_c[1]), 0.0012, 0.003)
        lips = 1 - ((lip_sdf + edge) / (2 * edge)).clamp(0, 1) ** 2 * (3 - 2 * ((lip_sdf + edge) / (2 * edge)).clamp(0, 1))
        lips_core = 1 - _smoothstep(-0.014, 0.0, lip_sdf)

        # ---- regional modulation, combined at the geometry resolution (smooth), then upsampled once
        g = reg
        mel_mod = self.up(1.0 + 0.12 * g["eyelid"] + 0.2 * g["under_eye"] * p.under_eye_darkness
                          + 0.15 * g["perioral"] * p.skin_tone + 0.08 * g["forehead"] + 0.1 * g["nose"]
                          + 0.06 * g["cheeks"] - 0.06 * g["neck"] + 0.05 * g["ears"])
        hb_mod = self.up(1.0 + 2.2 * p.cheek_redness * g["flush"] + 1.8 * p.nose_redness * g["nose_tip"]
                         + 0.4 * g["nose"] + 0.8 * g["ears"] + 0.35 * g["chin"] + 0.2 * g["eyelid"]
                         + 0.3 * g["perioral"] - 0.35 * g["neck"] - 0.2 * g["forehead"] - 0.2 * g["scalp"])
        deoxy = self.up(0.4 * p.under_eye_darkness * g["under_eye"] + 0.1 * g["eyelid"])
        yel_mod = self.up(1 + 0.3 * g["forehead"] - 0.3 * g["cheeks"])
        spec_base = self.up(0.27 + 0.16 * g["forehead_c"] + 0.05 * g["forehead"] + 0.17 * g["nose"]
                            + 0.04 * g["cheeks"] + 0.06 * g["chin"] - 0.05 * g["under_eye"] - 0.04 * g["eyelid"]
                            - 0.06 * g["neck"] - 0.05 * g["ears"] - 0.04 * g["scalp"])

        # ---- chromophores
        mel = p.melanin * mel_mod * torch.exp(0.06 * self.noise("mel-low", 3, 3)
                                              + 0.12 * self.noise("mel-mottle", 16, 6, gain=0.62)
                                              + 0.07 * self.noise("mel-fine", 200, 2, gain=0.6, aniso=(1, _ASPECT)))
        del mel_mod
        hb = 0.22 * p.blood * hb_mod * torch.exp(0.2 * self.noise("hb-blotch", 10, 5, gain=0.6)
                                                  + 0.12 * self.noise("hb-fine", 90, 3, gain=0.6))
        del hb_mod
        yel = p.yellowness * (1 + 0.15 * self.noise("yel", 5, 3)) * yel_mod
        gain, mole_h, mole_c, cap = self.spots(reg, lips_g)
        mel *= 1 + gain
        hb += 0.6 * p.blood * cap
        del gain, cap

        # lips: more blood, their own melanin, paler border and darker corners; lines show slightly
        line_h, line_c = self.lip_lines()
        mouth = self.mouth_line()
        lip_var = (1 + 0.06 * self.noise("lip-var", 25, 4)) * (1 + 0.08 * line_c)
        corners = self.up(torch.maximum(*(_blob(self.Ug, self.Vg, mc, (0.04, 0.035)) for mc in L.mouth_corners)))
        # (the lip's thin epidermis shows its blood through dark skin too: more blood for darker tones)
        lip_hb = (0.25 * p.lip_blood * p.blood * (1 + 0.6 * p.skin_tone) * lip_var * (0.75 + 0.35 * lips_core)
                  * (1 + 0.4 * mouth))
        lip_mel = p.melanin * p.lip_melanin * (1.2 - 0.35 * lips_core + 0.3 * corners) * lip_var
        hb = hb * (1 - lips) + lips * lip_hb
        mel = mel * (1 - lips) + lips * lip_mel
        del lip_hb, lip_mel, lip_var, corners
        diffuse = chromophores_to_albedo(mel, hb, yel, deoxy)
        del yel, deoxy

        # ---- surface relief (its cavities show in the albedo too)
        pore_h, pore_cov = self.pores(reg, lips_g)
        wr_h, wr_cov = self.wrinkles()

        # ---- hair over skin
        hair = torch.tensor(p.hair_color, dtype=_TDT).view(3, 1, 1)
        skin_lum = float(_luminance(diffuse[:, ::8, ::8]).median())
        hair_lum = float(_luminance(hair)[0, 0])
        if hair_lum > 0.55 * skin_lum:  # hair darker than the skin it grows on
            hair = hair * (0.55 * skin_lum / hair_lum)
        # unpigmented hairs: light grey, but kept within 2x the skin's luminance (a scan's albedo of thin
        # translucent hairs over dark skin stays dark)
        white = torch.tensor([0.40, 0.37, 0.32], dtype=_TDT).view(3, 1, 1)
        white = white * min(1.0, 2.0 * skin_lum / float(_luminance(white)[0, 0]))
        brow_cov, brow_grey, brow_dens = self.brow_hairs()
        brow_dens = self.up(brow_dens).clamp(0, 1)
        beard = self.beard_mask()
        stub = self.stubble(beard, lips_g)
        lash = self.lash_lines()
        a_brow = 1 - torch.exp(-1.8 * brow_cov)
        a_grey = 1 - torch.exp(-1.8 * brow_grey)
        a_stub = 1 - torch.exp(-1.2 * stub)
        # pores show as slightly darker dots (on the nose, sebaceous filaments: darker still)
        diffuse *= ((1 - (0.08 + 0.12 * self.up(reg["nose"])) * pore_cov) * (1 - 0.05 * wr_cov) * (1 - 0.25 * mouth)
                    * (1 - 0.2 * brow_dens))
        if p.has_stubble:  # the shaved beard's grey-blue shadow
            shadow = 0.1 * p.stubble_density * self.up(beard)
            diffuse = diffuse * (1 - shadow) + shadow * hair * torch.tensor([0.9, 1.0, 1.15]).view(3, 1, 1)
            del shadow
        for a, col in ((a_stub, hair), (0.9 * a_brow, hair), (0.6 * a_grey, white), (0.8 * lash, hair)):
            diffuse = diffuse * (1 - a) + col * a
        del lash

        # ---- height and normal
        h = self.furrows(reg)
        h -= pore_h
        h += wr_h + mole_h + line_h * lips + 1.0e-4 * (brow_cov + brow_grey) + 6e-5 * stub
        del pore_h, wr_h, line_h, brow_cov, brow_grey
        # vermilion border ridge, lip fullness, philtrum columns, mid-frequency undulation
        h += 2e-4 * torch.exp(-(lip_sdf / 0.0025) ** 2) + 4e-4 * lips_core - 3e-4 * mouth
        h += self.up(self.anatomy(), "bicubic")
        h += 5.0e-4 * self.noise("undulation", 12, 3, gain=0.5)
        normal = height_to_normal(h)

        # ---- specular: T-zone high, lips and brows low, pores and creases dark
        spec = spec_base * p.oiliness * torch.exp(0.07 * self.noise("oil", 20, 5, gain=0.6)
                                                  + 0.05 * self.noise("spec-speck", 300, 2, gain=0.6))
        del spec_base
        spec *= (1 - 0.3 * pore_cov) * (1 - 0.4 * wr_cov) * (1 - 0.5 * a_brow) * (1 - 0.5 * a_grey)
        spec *= (1 - 0.35 * a_stub) * (1 - 0.3 * brow_dens) * (1 - 0.4 * mole_c)
        spec *= 1 - 0.45 * lips * (1 - 0.3 * line_c)
        cav = (h - _gauss_blur(h, 0.002 * n)) / 2e-4               # furrows hold less oil
        spec = (spec * (1 + 0.15 * cav.clamp(-2, 1))).clamp(0.02, 1.0)

        maps = Maps(diffuse.clamp(0, 1).contiguous(), spec[None].contiguous(), normal.contiguous(),
                    torch.full((1, n, n), DEFAULT_ROUGHNESS, dtype=_TDT))
        return Subject(maps=maps, height=h, melanin=mel, blood=hb, params=p)


# ============================================================================ datasets and pictures


def write_dataset(out_dir: str | Path, n: int, resolution: int = 1024, seed: int = 0, force: bool = False,
                  template: Template | None = None, progress: bool = True) -> list[Path]:
    """Write `n` subjects as scan folders `out_dir/subject_000/` .. and `out_dir/dataset.json`; returns the folders.

    Each folder holds the contract's 16-bit PNG maps (diffuse_albedo, specular_albedo,
    normal, roughness) and params.json (the sampled parameters); subject k uses
    seed `seed + k`. A subject is written into a hidden temporary folder and
    renamed when complete, so an interrupted run leaves only whole subjects
    (dataset readers skip dot-folders). Refuses a non-empty `out_dir` unless
    `force`, which replaces the subject_* folders and dataset.json there.
    """
    out = Path(out_dir)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise SettingsError(f"--procedural {n!r}: the number of subjects must be a positive integer. "
                            "Fix: pass N >= 1.")
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) or not 16 <= resolution <= 8192:
        raise SettingsError(f"--resolution {resolution!r}: must be an integer from 16 to 8192. "
                            "Fix: pass e.g. --resolution 1024 (the default).")
    if out.exists() and not out.is_dir():
        raise SettingsError(f"{out}: exists and is not a folder. Fix: choose another output folder.")
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise SettingsError(f"{out}: the folder is not empty. Fix: choose a new or empty folder, "
                                "or pass --force to replace the subjects in it.")
        for old in out.iterdir():  # only what this function writes
            if old.is_dir() and (old.name.startswith("subject_") or old.name.startswith(".subject_")):
                shutil.rmtree(old)
        (out / "dataset.json").unlink(missing_ok=True)
    from tqdm import tqdm

    template = template or load_template()
    out.mkdir(parents=True, exist_ok=True)
    width = max(3, len(str(n - 1)))
    folders = []
    for k in tqdm(range(n), desc="procedural subjects", unit="subject", disable=not progress):
        folder = out / f"subject_{k:0{width}d}"
        tmp = out / f".{folder.name}.tmp"
        if tmp.exists():
            shutil.rmtree(tmp)
        subj = generate(seed + k, resolution, template)
        write_maps(tmp, subj.maps, exr=False)
        write_json(tmp / "params.json", {"generator": __name__, "resolution": resolution, **subj.params.to_json()})
        tmp.rename(folder)
        folders.append(folder)
    write_json(out / "dataset.json", {"generator": __name__, "kind": "procedural", "subjects": n,
                                      "resolution": resolution, "first_seed": seed,
                                      "template": str(template.folder.name)})
    return folders


# `dora eval-prior` calls it by this name
make_dataset = write_dataset


def _preview_tiles(maps: Maps, size: int) -> np.ndarray:
    """[size, 3*size, 3] float: diffuse (sRGB), specular (grey, x1.6), normal ((n+1)/2), side by side."""
    def down(t):
        return F.interpolate(t[None], size=(size, size), mode="area")[0] if t.shape[-1] != size else t
    d = linear_to_srgb(down(maps.diffuse).clamp(0, 1))
    s = (down(maps.specular) * 1.6).clamp(0, 1).expand(3, -1, -1)
    nr = F.normalize(down(maps.normal), dim=0) * 0.5 + 0.5
    return torch.cat([d, s, nr], 2).permute(1, 2, 0).numpy()


def contact_sheet(subjects: list[Maps], path: str | Path, tile: int = 256, columns: int = 2,
                  gap: int = 6) -> Path:
    """Write a grid PNG: one cell per subject with its diffuse (sRGB), specular and normal side by side."""
    if not subjects:
        raise SettingsError("contact_sheet: no subjects given. Fix: pass at least one Maps.")
    cells = [_preview_tiles(m, tile) for m in subjects]
    rows = int(math.ceil(len(cells) / columns))
    h, w = tile, 3 * tile
    sheet = np.ones((rows * (h + gap) + gap, columns * (w + gap) + gap, 3), np.float32)
    for k, c in enumerate(cells):
        i, j = divmod(k, columns)
        y, x = gap + i * (h + gap), gap + j * (w + gap)
        sheet[y:y + h, x:x + w] = c
    write_image_8bit(path, sheet)
    return Path(path)


# close-up windows: (name, landmark index or UV, offset) in UV; windows are square, `size` texels at 1:1
_CLOSEUP_SPOTS = (("forehead", 27, (0.0, 0.16)), ("nose", 30, (0.0, -0.01)), ("lips", 62, (0.0, -0.02)),
                  ("eyebrow", 19, (0.02, -0.01)), ("cheek", 2, (0.14, 0.02)), ("chin", 8, (0.0, 0.07)))


def closeups(subjects: list[Maps], path: str | Path, size: int = 128, template: Template | None = None,
             gap: int = 4) -> Path:
    """Write a PNG of 1:1 crops (diffuse, specular, normal) at forehead, nose, lips, eyebrow, cheek, chin.

    One row per subject and map kind; the columns are the six spots.
    """
    template = template or load_template()
    lm = np.asarray(template.landmark_uvs)
    rows = []
    for m in subjects:
        n = m.resolution
        kinds = [linear_to_srgb(m.diffuse.clamp(0, 1)), (m.specular * 1.6).clamp(0, 1).expand(3, -1, -1),
                 m.normal * 0.5 + 0.5]
        for img in kinds:
            crops = []
            for _name, idx, off in _CLOSEUP_SPOTS:
                u, v = lm[idx] + off
                j = int(np.clip(round(u * n - size / 2), 0, n - size))
                i = int(np.clip(round((1 - v) * n - size / 2), 0, n - size))
                crops.append(img[:, i:i + size, j:j + size].permute(1, 2, 0).numpy())
                crops.append(np.ones((size, gap, 3), np.float32))
            rows.append(np.concatenate(crops[:-1], 1))
            rows.append(np.ones((gap, rows[-1].shape[1], 3), np.float32))
        rows.append(np.ones((2 * gap, rows[-1].shape[1], 3), np.float32))
    write_image_8bit(path, np.concatenate(rows[:-2], 0))
    return Path(path)


def write_doc_images(folder: str | Path, resolution: int = 1024, seeds=range(16),
                     closeup_seeds=None, template: Template | None = None) -> list[Path]:
    """The pictures of docs/procedural_skin.md: a 16-subject contact sheet and 1:1 close-ups.

    `closeup_seeds` defaults to four varied subjects among `seeds` (lightest,
    darkest, one with stubble, the oldest).
    """
    template = template or load_template()
    folder = Path(folder)
    subjects = {s: generate(s, resolution, template) for s in seeds}
    sheet = contact_sheet([v.maps for v in subjects.values()], folder / "procedural_contact_sheet.png",
                          tile=224, columns=2)
    if closeup_seeds is None:
        ps = {s: v.params for s, v in subjects.items()}
        pick = [min(ps, key=lambda s: ps[s].skin_tone), max(ps, key=lambda s: ps[s].skin_tone),
                next((s for s in ps if ps[s].has_stubble), None), max(ps, key=lambda s: ps[s].age)]
        closeup_seeds = list(dict.fromkeys(s for s in pick if s is not None))
    close = closeups([subjects[s].maps if s in subjects else generate(s, resolution, template).maps
                      for s in closeup_seeds], folder / "procedural_closeups.png", size=128, template=template)
    return [sheet, close]


# ============================================================================ CLI


def _cmd_make_dataset(args: argparse.Namespace) -> int:
    if args.procedural is None:
        raise SettingsError("make-dataset: only procedural datasets can be made so far. "
                            "Fix: pass --procedural N (the number of subjects).")
    if args.out is None:
        raise SettingsError("make-dataset: no output folder given. Fix: dora make-dataset --procedural N OUT.")
    if not 16 <= args.resolution <= 8192:
        raise SettingsError(f"--resolution {args.resolution}: must be from 16 to 8192. "
                            "Fix: pass e.g. --resolution 1024 (the default).")
    if args.procedural < 1:
        raise SettingsError(f"--procedural {args.procedural}: the number of subjects must be at least 1. "
                            "Fix: pass N >= 1.")
    if args.contact_sheet is not None and Path(args.contact_sheet).suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise SettingsError(f"--contact-sheet {args.contact_sheet}: the sheet is an image. "
                            "Fix: give a file name ending in .png or .jpg.")
    folders = write_dataset(args.out, args.procedural, resolution=args.resolution, seed=args.seed, force=args.force)
    print(f"wrote {len(folders)} subjects at {args.resolution}x{args.resolution} to {args.out}")
    if args.contact_sheet is not None:
        from ..maps import read_maps

        k = min(16, len(folders))
        contact_sheet([read_maps(f) for f in folders[:k]], args.contact_sheet, columns=2 if k > 1 else 1)
        print(f"contact sheet of {k} subjects: {args.contact_sheet}")
    return 0


def add_commands(sub) -> None:
    """`dora make-dataset --procedural N OUT [--resolution R] [--seed S] [--force] [--contact-sheet PNG]`."""
    p = sub.add_parser("make-dataset", help="write a scan dataset folder (procedural subjects) for train-prior",
                       description="Write N procedural Light-Stage-like subjects as scan folders "
                                   "(diffuse_albedo.png, specular_albedo.png, normal.png, roughness.png, params.json).")
    p.add_argument("out", nargs="?", type=Path, metavar="OUT", help="output folder (new or empty)")
    p.add_argument("--procedural", type=int, metavar="N", help="number of procedural subjects to generate")
    p.add_argument("--resolution", type=int, default=1024, metavar="R", help="map size in texels (default 1024)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the first subject (default 0)")
    p.add_argument("--force", action="store_true", help="overwrite subjects in a non-empty OUT")
    p.add_argument("--contact-sheet", type=Path, metavar="PNG", help="also write a contact sheet of the first 16")
    p.set_defaults(func=_cmd_make_dataset)

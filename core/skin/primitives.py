"""The generator's building blocks, all functions of (u, v): keyed random streams, band-limited lattice noise
and fBm, a Voronoi furrow distance, Gaussian dots and strokes, curves through landmarks, soft shapes."""

from __future__ import annotations

import math
import zlib

import numpy as np
import torch
import torch.nn.functional as F

# Geometry fields (signed distances, region masks) are smooth, so they are built at
# most at this resolution and upsampled; fine detail is always drawn at N.
GEOMETRY_RES = 512
# The ICT layout maps about 25 cm of face to one UV unit along u and about 35 cm along v
# (forehead, nose, mouth, chin): round skin features are this much flatter in v.
ASPECT = 1.4
TDT = torch.float32


def feature_rng(seed: int, name: str) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, zlib.crc32(name.encode())]))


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
    wu, wv = wu.to(TDT), wv.to(TDT)
    if max(ku, kv) <= 64:  # few lattice cells: dense matrices are fastest
        mu = torch.zeros(n, ku, dtype=TDT).scatter_add_(1, iu, wu)
        mv = torch.zeros(n, kv, dtype=TDT).scatter_add_(1, iv, wv)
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
    out = torch.zeros(n, n, dtype=TDT)
    coarse = None
    norm = 0.0
    for k in range(octaves):
        f = base_freq * lacunarity ** k
        a = gain ** k
        norm += a * a
        fmax = f * max(aniso)
        fade = float(np.clip((n - fmax) / (0.5 * n), 0.0, 1.0))
        rng = feature_rng(seed, f"{name}/{k}")
        if fade <= 0:
            continue
        if coarse_res is not None and coarse_res < n and fmax <= coarse_res / 4:
            if coarse is None:
                coarse = torch.zeros(coarse_res, coarse_res, dtype=TDT)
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
    out = torch.empty(n, n, dtype=TDT)
    for r0 in range(0, n, chunk_rows):
        rows = slice(r0, min(r0 + chunk_rows, n))
        f1 = torch.full((rows.stop - r0, n), 1e9, dtype=TDT)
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
    x = torch.arange(-r, r + 1, dtype=TDT)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def gauss_blur(img: torch.Tensor, sigma: float, sigma_rows: float | None = None) -> torch.Tensor:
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
        small = gauss_blur(small, sigma / f, sigma_rows / f)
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
        out = torch.zeros(n, n, dtype=TDT)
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
    out[r0:r1 + 1, c0:c1 + 1] += gauss_blur(box, su_eff, sv_eff)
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
        return torch.zeros(n, n, dtype=TDT) if out is None else out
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


def jittered_points(rng: np.random.Generator, spacing: float, lo=(0.0, 0.0), hi=(1.0, 1.0),
                     aspect: float = 1.0) -> np.ndarray:
    """[K, 2] one random point per cell of a `spacing` (u) by `spacing / aspect` (v) grid over lo..hi."""
    nu = max(1, int(round((hi[0] - lo[0]) / spacing)))
    nv = max(1, int(round((hi[1] - lo[1]) * aspect / spacing)))
    g = np.stack(np.meshgrid(np.arange(nu), np.arange(nv), indexing="xy"), -1).reshape(-1, 2).astype(np.float64)
    g += rng.random(g.shape)
    return np.asarray(lo) + g * [(hi[0] - lo[0]) / nu, (hi[1] - lo[1]) / nv]


def sample_field(field: torch.Tensor, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of an [H, W] field at UV points [K, 2]."""
    if len(uv) == 0:
        return np.zeros(0)
    g = torch.from_numpy(np.stack([uv[:, 0] * 2 - 1, (1 - uv[:, 1]) * 2 - 1], 1).astype(np.float32))
    return F.grid_sample(field[None, None], g[None, None], mode="bilinear", align_corners=False,
                         padding_mode="border")[0, 0, 0].numpy().astype(np.float64)


# ============================================================================ geometry from landmarks


def catmull_rom(p: np.ndarray, samples: int = 16, closed: bool = False) -> np.ndarray:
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


def polyline_distance(U: torch.Tensor, V: torch.Tensor, poly: np.ndarray, closed: bool = False) -> torch.Tensor:
    """Unsigned distance (UV) from texels to a polyline; signed (negative inside) when closed."""
    P = torch.from_numpy(np.asarray(poly, np.float32))
    a, b = P[:-1], P[1:]
    best = torch.full(U.shape, 1e9, dtype=TDT)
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


def smoothstep(e0: float, e1: float, x: torch.Tensor) -> torch.Tensor:
    t = ((x - e0) / (e1 - e0)).clamp(0, 1)
    return t * t * (3 - 2 * t)


def blob(U, V, c, r, angle: float = 0.0) -> torch.Tensor:
    """Smooth elliptical bump: 1 at the centre c, 0 beyond radii r (UV), rotated by angle (radians)."""
    du, dv = U - float(c[0]), V - float(c[1])
    ca, sa = math.cos(angle), math.sin(angle)
    x = (du * ca + dv * sa) / r[0]
    y = (-du * sa + dv * ca) / r[1]
    q = (x * x + y * y).clamp(max=1.0)
    return (1 - q) ** 2


def fixed_count(line: np.ndarray, k: int) -> np.ndarray:
    """A polyline [P, 2] resampled to k points evenly spaced along its length."""
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, cum[-1], k)
    return np.stack([np.interp(t, cum, line[:, 0]), np.interp(t, cum, line[:, 1])], 1)

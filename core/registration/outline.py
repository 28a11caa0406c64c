"""What the refinement fits the outline to (refine.py, "Occluding contours"): the mesh's outline in each view,
matched along its image normal to the frame's edge (a brightness threshold's crossing before a dark
background, the nearest strong bright-to-dark step before a lit one), and the background's brightness that
picks between the two. Also the per-view rasterization and image sampling that photo.py shares.

Arrays: vertices float64 [V, 3] world; images float [H, W] code values, y down, pixel centres at +0.5.
"""

from __future__ import annotations

import numpy as np

from ..raster import rasterize_2d
from .fit import RegistrationError
from .refine_settings import RefineSettings


def _bilinear(img: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """img [H, W] sampled at pixel coordinates xy [..., 2] (centres at +0.5); NaN outside the frame."""
    return _sample(img[None], np.zeros(xy.shape[:-1], np.int64), xy)


def outline_matches(verts: np.ndarray, tris: np.ndarray, edges: np.ndarray, faces: np.ndarray, cam,
                    bright: np.ndarray, st: RefineSettings, raster=None):
    """The mesh's outline in one view, matched to the frame's.

    bright: float [H, W] the frame's brightest channel; raster: `_raster(verts, tris, cam, st)` when the caller
    has it. Returns (edges' vertex pairs int [N, 2], position along
    the edge float [N], outward unit normal in the image [N, 2], matched image point [N, 2])."""
    xy, z = cam.project(verts)
    if (z <= 1e-3).any():
        raise RegistrationError("the mesh reaches behind a camera; the identity fit is not near this view. "
                                "Fix: check the cameras, or run with --no-refine.")
    a, b, c = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    n = np.cross(b - a, c - a)
    facing = ((cam.position - (a + b + c) / 3) * n).sum(1) > 0
    cont = facing[faces[:, 0]] != facing[faces[:, 1]]
    e, fpair = edges[cont], faces[cont]
    if not len(e):
        return np.zeros((0, 2), np.int64), np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2))
    # three points per contour edge (a quarter, the middle, three quarters along it)
    ts = np.array([0.25, 0.5, 0.75])
    e = np.repeat(e, 3, 0)
    fpair = np.repeat(fpair, 3, 0)
    t = np.tile(ts, len(e) // 3)
    p2 = (1 - t)[:, None] * xy[e[:, 0]] + t[:, None] * xy[e[:, 1]]
    d = xy[e[:, 1]] - xy[e[:, 0]]
    nrm = np.stack([d[:, 1], -d[:, 0]], 1)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    front = np.where(facing[fpair[:, 0]], fpair[:, 0], fpair[:, 1])
    inward = xy[tris[front]].mean(1) - p2
    nrm *= np.where((nrm * inward).sum(1) > 0, -1.0, 1.0)[:, None]
    # on the outer silhouette: coverage empty just outside, full just inside
    pix, _, _, H, W, s = raster if raster is not None else _raster(verts, tris, cam, st)
    cov = np.zeros(H * W, np.float64)
    cov[pix] = 1.0
    cov = cov.reshape(H, W)
    out = _bilinear(cov, (p2 + 2.0 / s * nrm) * s)
    inn = _bilinear(cov, (p2 - 2.0 / s * nrm) * s)
    keep = (out < 0.25) & (inn > 0.75)
    e, t, p2, nrm = e[keep], t[keep], p2[keep], nrm[keep]
    # the frame's edge along the normal: the inside-to-outside threshold crossing nearest the mesh's outline
    step = 0.5
    sgrid = np.arange(-st.search_px, st.search_px + step / 2, step)
    w = int(round(2.0 / step))
    raw_all = _bilinear(bright, p2[:, None, :] + sgrid[None, :, None] * nrm[:, None, :])
    if st.edge == "gradient":
        # a lit background (a backdrop, a room): the nearest strong bright-to-dark step, inside minus outside
        # over 2 px each side, at least `edge_contrast` and half of the profile's strongest step
        cs = np.concatenate([np.zeros((len(raw_all), 1)), np.cumsum(np.nan_to_num(raw_all), 1)], 1)
        kk = np.arange(w, len(sgrid) - w - 1)
        inside = (cs[:, kk + 1] - cs[:, kk + 1 - w]) / w
        outside = (cs[:, kk + 1 + w] - cs[:, kk + 1]) / w
        D = np.full((len(raw_all), len(sgrid) - 1), -np.inf)
        D[:, kk] = inside - outside
        peak = (D[:, 1:-1] >= D[:, :-2]) & (D[:, 1:-1] >= D[:, 2:])
        strong = D[:, 1:-1] >= np.maximum(st.edge_contrast, st.edge_peak_fraction * D.max(1, keepdims=True))
        cand = np.zeros_like(D, bool)
        cand[:, 1:-1] = peak & strong
        dist = np.where(cand, np.abs(sgrid[:-1] + step / 2)[None], np.inf)
    else:
        prof = raw_all - st.foreground_threshold
        cross = (prof[:, :-1] >= 0) & (prof[:, 1:] < 0)
        dist = np.where(cross, np.abs(sgrid[:-1] + step / 2)[None], np.inf)
    k = np.argmin(dist, 1)
    found = np.isfinite(dist[np.arange(len(k)), k])
    # a profile that leaves the frame before its crossing is not trusted (the face is cut by the frame there)
    found &= ~np.isnan(raw_all).any(1)
    # the edge itself: where the profile crosses half-way between the brightness 2 px inside and 2 px outside
    # (the threshold only finds it: a fixed threshold sits near the dark side of an edge, up to a pixel out)
    found &= (k >= w) & (k + 1 + w < len(sgrid))
    i = np.nonzero(found)[0]
    k = k[i]
    raw = raw_all[i]
    level = 0.5 * (raw[np.arange(len(k)), k - w] + raw[np.arange(len(k)), k + 1 + w])
    win = k[:, None] + np.arange(-w, w + 1)[None]  # samples k-w .. k+w and their next ones
    a, b = np.take_along_axis(raw, win, 1) - level[:, None], np.take_along_axis(raw, win + 1, 1) - level[:, None]
    c = (a >= 0) & (b < 0)
    j = np.argmin(np.where(c, np.abs(np.arange(-w, w + 1))[None], 99), 1)
    ok = c[np.arange(len(j)), j]
    kk = k + j - w
    f0, f1 = a[np.arange(len(j)), j], b[np.arange(len(j)), j]
    s_star = sgrid[kk] + step * f0 / np.where(f0 - f1 > 0, f0 - f1, 1.0)
    i, s_star = i[ok], s_star[ok]
    target = p2[i] + s_star[:, None] * nrm[i]
    return e[i], t[i], nrm[i], target


def _raster(verts: np.ndarray, tris: np.ndarray, cam, st: RefineSettings):
    """The mesh rasterized in one view at the coverage test's resolution (`raster_width`, or the frame's when
    smaller): (pixel ids, triangle ids, barycentrics, H, W, scale). One per view and round serves the outline's
    coverage test and the plane sweep's visibility."""
    scale = min(1.0, st.raster_width / cam.w)
    xy, z = cam.project(verts)
    H, W = max(int(round(cam.h * scale)), 1), max(int(round(cam.w * scale)), 1)
    pix, t, bary = rasterize_2d(xy * scale, tris, H, W, 1.0 / z)
    return pix, t, bary, H, W, scale


def _depth_image(verts: np.ndarray, tris: np.ndarray, cam, st: RefineSettings, raster=None) -> np.ndarray:
    """float [h, w] depth (-Z) of the nearest surface at the coverage test's resolution; inf where nothing is."""
    pix, t, bary, H, W, _ = raster if raster is not None else _raster(verts, tris, cam, st)
    z = cam.project(verts)[1]
    d = np.full(H * W, np.inf)
    d[pix] = 1.0 / (bary * (1.0 / z[tris[t]])).sum(1)
    return d.reshape(H, W)


def _sample(gray: np.ndarray, view: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear samples of a stack of images gray [F, H, W] at (view [...], xy [..., 2]); NaN outside."""
    F, H, W = gray.shape
    x, y = xy[..., 0] - 0.5, xy[..., 1] - 0.5
    inside = (x >= 0) & (y >= 0) & (x <= W - 1) & (y <= H - 1)
    x0 = np.clip(np.floor(np.nan_to_num(x)).astype(np.int64), 0, W - 2)
    y0 = np.clip(np.floor(np.nan_to_num(y)).astype(np.int64), 0, H - 2)
    ax, ay = np.clip(x - x0, 0, 1), np.clip(y - y0, 0, 1)
    flat = gray.reshape(-1)
    base = view * H * W + y0 * W + x0
    v = ((1 - ax) * (1 - ay) * flat[base] + ax * (1 - ay) * flat[base + 1] + (1 - ax) * ay * flat[base + W]
         + ax * ay * flat[base + W + 1])
    return np.where(inside, v, np.nan)


def background_brightness(verts: np.ndarray, tris: np.ndarray, cams, bright, st) -> float:
    """Median brightness of a ring 4-12 px (at raster resolution) outside the mesh's coverage, over all views:
    about 0 for a face on black, the room's brightness for a backdrop."""
    vals = []
    for cam, b in zip(cams, bright):
        r = _raster(verts, tris, cam, st)
        sc = r[5]
        cov = np.isfinite(_depth_image(verts, tris, cam, st, r))
        near, far = cov.copy(), cov.copy()
        for r in range(1, 13):  # dilation by one pixel per step (4-neighbours)
            grown = far.copy()
            grown[1:] |= far[:-1]
            grown[:-1] |= far[1:]
            grown[:, 1:] |= far[:, :-1]
            grown[:, :-1] |= far[:, 1:]
            far = grown
            if r == 4:
                near = far.copy()
        ys, xs = np.nonzero(far & ~near)
        if len(ys):
            vals.append(b[np.clip(((ys + 0.5) / sc).astype(int), 0, cam.h - 1),
                          np.clip(((xs + 0.5) / sc).astype(int), 0, cam.w - 1)])
    return float(np.median(np.concatenate(vals))) if vals else 0.0

"""What the refinement fits the front of the face to (refine.py, "Photo-consistency"): a plane sweep along each
visible vertex's normal, placed where small patches on its tangent plane agree best between nearby views.

Arrays: vertices and normals float64 [V, 3] world; gray float [F, H, W] the frames' brightness.
"""

from __future__ import annotations

import numpy as np

from .outline import _bilinear, _depth_image, _raster, _sample


def photo_matches(verts: np.ndarray, normals: np.ndarray, tris: np.ndarray, cams, gray: np.ndarray, st, rasters=None):
    """Plane sweep along each visible vertex's normal: where 5x5 patches on its tangent plane, seen by pairs of
    nearby views, agree best (mean normalised cross-correlation). The flash moves with the camera, so the
    shading differs between views; over a patch of a few pixels and views a few degrees apart that is close to
    an affine change of brightness, which NCC ignores. rasters: `_raster` of each view, when the caller has them.

    Returns (vertex ids [N], unit normals [N, 3], target points [N, 3])."""
    F = len(cams)
    pos = np.stack([c.position for c in cams])
    centre = verts.mean(0)
    dirs = pos - centre
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip(dirs @ dirs.T, -1, 1)))
    # each view with its two nearest (2-20 deg apart): small changes of shading, enough baseline for depth
    pairs = set()
    for i in range(F):
        near = [j for j in np.argsort(ang[i]) if j != i and 2.0 <= ang[i, j] <= 20.0][:2]
        pairs.update((min(i, j), max(i, j)) for j in near)
    pairs = sorted(pairs)
    if not pairs:
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
    seen = np.zeros((F, len(verts)), bool)
    for i, c in enumerate(cams):
        r = rasters[i] if rasters is not None else _raster(verts, tris, c, st)
        dimg = _depth_image(verts, tris, c, st, r)
        xy, z = c.project(verts)
        d = _bilinear(np.where(np.isfinite(dimg), dimg, 1e9), xy * r[5])
        v = pos[i] - verts
        facing = (v * normals).sum(1) / np.linalg.norm(v, axis=1)
        seen[i] = (facing > 0.5) & (np.nan_to_num(d, nan=-1) > 0) & (z <= np.nan_to_num(d, nan=-1) + 0.2)
    tv, ti, tj = [], [], []
    every = np.zeros(len(verts), bool)
    every[::st.photo_stride] = True
    for i, j in pairs:
        k = np.nonzero(seen[i] & seen[j] & every)[0]
        tv.append(k)
        ti.append(np.full(len(k), i))
        tj.append(np.full(len(k), j))
    tv, ti, tj = np.concatenate(tv), np.concatenate(ti), np.concatenate(tj)
    if not len(tv):
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
    n = normals[tv]
    a = np.cross(n, np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = np.cross(n, a)
    # one pixel of the first view per patch step
    h = np.linalg.norm(pos[ti] - verts[tv], axis=1) / np.array([c.fl_x for c in cams])[ti]
    g = np.arange(-2, 3, dtype=np.float64)
    ga, gb = np.meshgrid(g, g)
    off = (ga.reshape(-1)[None, :, None] * a[:, None] + gb.reshape(-1)[None, :, None] * b[:, None]) * h[:, None, None]
    deltas = np.linspace(-st.photo_range_cm, st.photo_range_cm, 9)
    w2c = np.stack([c.w2c[:3] for c in cams])
    intr = np.array([[c.fl_x, c.fl_y, c.cx, c.cy] for c in cams])

    def camera_frame(P, view):  # P [T, k, 3] in view [T]'s camera frame: the rotation's columns as multiply-adds
        Rv = w2c[view, None, :, :3]  # [T, 1, 3, 3]
        return P[..., 0:1] * Rv[..., 0] + P[..., 1:2] * Rv[..., 1] + P[..., 2:3] * Rv[..., 2]

    def pixels(pc, view):
        z = -pc[..., 2]
        k = intr[view][:, None]
        return np.stack([k[..., 2] + k[..., 0] * pc[..., 0] / z, k[..., 3] - k[..., 1] * pc[..., 1] / z], -1)

    # a point of the sweep is verts + dlt n + off: in each view's camera frame base + dlt Rn, so the rotation is
    # applied twice per view, not once per step
    P0 = verts[tv][:, None] + off  # [T, 25, 3]
    frames = [(view, camera_frame(P0, view) + w2c[view, None, :, 3], camera_frame(n[:, None], view))
              for view in (ti, tj)]
    score = np.zeros((len(tv), len(deltas)))
    for k, dlt in enumerate(deltas):
        A, B = (_sample(gray, view[:, None], pixels(base + dlt * rn, view)) for view, base, rn in frames)
        A = A - A.mean(1, keepdims=True)
        B = B - B.mean(1, keepdims=True)
        score[:, k] = (A * B).sum(1) / np.sqrt((A * A).sum(1) * (B * B).sum(1) + 1e-12)
    score = np.nan_to_num(score, nan=-1.0)
    # per vertex: the mean over its pairs
    V = len(verts)
    cnt = np.bincount(tv, minlength=V)
    tot = np.zeros((V, len(deltas)))
    np.add.at(tot, tv, score)
    ids = np.nonzero(cnt > 0)[0]
    mean = tot[ids] / cnt[ids, None]
    k = np.argmax(mean, 1)
    best = mean[np.arange(len(ids)), k]
    ok = (best >= st.photo_min_ncc) & (best - mean.mean(1) >= 0.1) & (k > 0) & (k < len(deltas) - 1)
    ids, k, mean = ids[ok], k[ok], mean[ok]
    y0, y1, y2 = mean[np.arange(len(k)), k - 1], mean[np.arange(len(k)), k], mean[np.arange(len(k)), k + 1]
    den = y0 - 2 * y1 + y2
    sub = np.where(den < -1e-9, 0.5 * (y0 - y2) / np.where(den < -1e-9, den, -1.0), 0.0)
    step = deltas[1] - deltas[0]
    dstar = deltas[k] + np.clip(sub, -0.5, 0.5) * step
    return ids, normals[ids], verts[ids] + dstar[:, None] * normals[ids]

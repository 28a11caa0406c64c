"""Refinement of the registered mesh beyond the ICT identity space, against the frames themselves.

The identity fit (fit.py) ends a few millimetres off the true shape with a real detector: MediaPipe's
landmarks slide over the surface and are biased as a whole. Here the fitted mesh is refined against image
evidence from the given cameras:

- **Occluding contours.** A flash-lit face in a dim room stands bright on a dark background, so each frame's
  outline is a threshold of its brightness away. The mesh's own outline in a view is the projection of its
  contour generator: edges between a triangle that faces the camera and one that faces away, kept where the
  projected edge lies on the outer silhouette (the rasterized coverage is empty just outside it and full
  just inside). Each such edge point is matched, along its 2D normal, to the nearest inside-to-outside
  crossing of the frame's brightness threshold (an ICP on the outline: the matches are found again each
  round on the current mesh); its residual is the signed distance in pixels along that normal.
- **Photo-consistency.** Each visible vertex (every `photo_stride`-th) is swept along its normal and placed where
  5x5-pixel patches on its tangent plane agree best (mean NCC) between views and their nearest neighbours; its
  residual is the distance to that place along the normal (`photo_matches`). It sees the front of the face
  between its outlines, which the outline cannot.
- **Landmarks**, as a weak term, with the identity fit's own noise model and weights (they are biased by
  millimetres, so they mostly keep the eyes, nose and mouth where the detector put them).

Unknowns: a rigid increment (rotation, translation; the scale stays the fit's, since an outline fixes only
the product of scale and size), the 100 identity coefficients, and a smooth offset field in the template
frame: 3D offsets on a few hundred control points (farthest-point samples about `offset_spacing_cm` apart),
spread to the vertices by normalised Gaussian weights of the distance along the surface (so an ear does not
move with the head behind it, and the eye and mouth interiors follow their rims). The priors: the identity's
Gaussian prior, a spread of `offset_sigma_cm` along the control point's normal and a much smaller one along
the surface (sliding over the surface is invisible in the images and would only move the texture), an
edge-difference penalty on the vertex offsets (a uniform Laplacian), and each control offset clipped to
`max_offset_cm`. Each round finds the outline matches on the current mesh, re-weights them (Huber) and
takes Levenberg-Marquardt steps on the sum of squares, with a Jacobian assembled from its structure (the
points' residual gradients, three forward-mode passes, times the identity basis and offset weights).

What is assumed: the background behind the face's outline is darker than `foreground_threshold` (code
value of the brightest channel). That holds for the synthetic sweeps (a face on black) and for a flash-lit
dim room in front of a far wall. Where the background around the face is brighter (a lit, textured backdrop,
`dora synth --backdrop`), `edge="auto"` matches each outline point to the nearest strong bright-to-dark step
along its normal instead (inside minus outside over 2 px, at least `edge_contrast` and half the profile's
strongest step); the wall's own texture then gives some false matches, which the Huber weights only partly
absorb (docs/capture.md has the numbers). Hair, and a neck or shoulders beyond the mesh's cut, are not
modelled: the scalp's outline is then the hair's, and the neck's lower cut is never used (contour
points within `border_rings` edges of the mesh's open boundary, the eye openings and the mouth are left out).

Arrays: vertices float64 [V, 3] world units (those of the cameras); images float [H, W, 3] code values in
[0, 1], y down; pixel centres at +0.5 (docs/capture_format.md).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ..errors import check_cancel
from ..raster import rasterize_2d
from .fit import RegistrationError, _rodrigues


@dataclass
class RefineSettings:
    # contour matches found again on the current mesh, then Levenberg-Marquardt steps: each round's matches only
    # reach as far as the mesh has moved, and from the fit (4.5-5.5 mm off on the tuning identities) it takes
    # about 8 to settle: 2 / 5 / 8 / 12 rounds gave 1.54 / 1.19 / 1.16 / 1.16 mm mean on the tuning identities
    # (docs/capture.md; a 1 px spread and a 3x prior, which the spread below replaced), about 2.5 s a round for
    # 20 views 960x720
    rounds: int = 8
    foreground_threshold: float = 0.05  # code value (brightest channel) above which a pixel is the subject
    # how the frame's outline is found: "threshold" (a dark background: the crossing of foreground_threshold),
    # "gradient" (the nearest strong bright-to-dark step: a lit backdrop), "auto" (gradient where the background
    # around the face is brighter than foreground_threshold)
    edge: str = "auto"
    edge_contrast: float = 0.03  # gradient: the least step (code value, inside minus outside) taken as an edge
    edge_peak_fraction: float = 0.5  # gradient: and at least this fraction of the profile's strongest step
    raster_width: int = 480  # the coverage test rasterizes at this width (or the frame's, when smaller): coarser
    # than about 1/2 of a 320 px frame it lets inner contours pass as outline (p90 1.6 px at the truth, 0.6 at 1/1)
    search_px: float = 20.0  # an outline point looks this far (full-resolution pixels) for the frame's edge
    # the spread of an outline point's distance, at the surface: in the image, this times the focal length over the
    # point's depth (1.6 px at 960x720 and 40 cm, 0.7 px at 400x300). A fixed pixel spread weighted the outline by
    # the frame's size squared against the identity prior: 1 px was right at 400x300 (10 views), and a third of
    # that weight was best at 960x720 (20 views: the points lie about a pixel apart and their errors run along the
    # outline). 0.6 mm suits both: 1.15 mm mean on the tuning identities at 960x720 (1 px: 1.35; 0.4 / 0.9 mm:
    # 1.16 / 1.20), 1.51 mm on the test's 400x300 sweep (1 px: 1.49). docs/capture.md
    silhouette_sigma_cm: float = 0.06
    # ... for the steps found in front of a lit backdrop (edge "gradient"), which the wall's own texture makes
    # noisier: on the test's backdrop sweep 0.6 / 0.9 / 1.2 / 1.8 mm gave 3.48 / 2.77 / 2.14 / 2.17 mm mean
    gradient_sigma_cm: float = 0.12
    huber: float = 2.0  # photo-consistency's, in units of its sigma
    huber_px: float = 2.0  # the outline's: points farther than this from the frame's edge are down-weighted
    landmark_weight: float = 0.05  # multiplies the identity fit's landmark terms
    identity_weight: float = 10.0  # the Gaussian prior on the identity coefficients (fit.py's weight)
    # the offset field beyond the identity model: off by default, since against outlines it did not help (3 held-out
    # identities, docs/capture.md: 1.37 mm mean vertex error with it, 1.26 without; the same held-out PSNR)
    offsets: bool = False
    offset_spacing_cm: float = 1.2  # control points of the offset field, about this far apart
    offset_sigma_cm: float = 0.25  # prior spread of a control point's offset
    max_offset_cm: float = 0.6  # offsets beyond this are penalised steeply
    smooth_sigma_cm: float = 0.05  # spread of the offset difference along a mesh edge
    tangent_sigma_cm: float = 0.05  # prior spread of a control offset along the surface (sliding is invisible)
    steps_per_round: int = 2  # Levenberg-Marquardt steps with the matches of a round
    fit_pose: bool = True  # refine the similarity too
    # photo-consistency: each visible vertex is swept along its normal and placed where normalised patches of nearby
    # views agree best (a plane sweep); its residual is the distance to that place, with a spread of photo_sigma_cm.
    # On the tuning identities (seeds 10-13, 960x720, 20 views) it took the mean from 1.15 to 0.97 mm, p95 2.80 to
    # 2.35, the front 0.82 to 0.65 (spread 0.5 / 0.7 / 1.0 / 1.4 / 2.0 mm: 1.11 / 1.06 / 0.97 / 1.04 / 1.10 mm mean),
    # at about 2-3 s a round more (2 threads). Without it the refinement rests on the outline alone
    photo: bool = True
    photo_range_cm: float = 0.24  # the sweep, +- along the normal (9 steps)
    photo_stride: int = 2  # every n-th vertex is swept
    photo_sigma_cm: float = 0.1
    photo_min_ncc: float = 0.6  # the best mean NCC must reach this, and stand out of the sweep's mean by 0.1
    border_rings: int = 3  # contour edges this close (in edges) to an open boundary are not used
    min_points: int = 200  # fewer outline points than this in all views: the images show no usable outline


class BrightBackground(RegistrationError):
    """The face's outline cannot be found in the frames (a bright background with `edge="threshold"`, or too few
    outline points): register.py keeps the identity fit."""


@dataclass
class RefineResult:
    vertices: np.ndarray  # [V, 3] world
    weights: np.ndarray  # [K] identity coefficients
    offsets_cm: np.ndarray  # [V, 3] the offset field in the template frame
    rotation: np.ndarray
    translation: np.ndarray
    scale: float
    silhouette_px: dict = field(default_factory=dict)  # |residual| median / p90 before and after
    points: list = field(default_factory=list)  # outline points matched per round
    timings: dict = field(default_factory=dict)


# ------------------------------------------------------------------------------------------- mesh structure


def _triangles(template) -> np.ndarray:
    return template.mesh.corner_v[template.mesh.triangle_corners]


def interior_edges(tris: np.ndarray, n_vertices: int, border_rings: int) -> tuple[np.ndarray, np.ndarray]:
    """Edges shared by two triangles, away from the open boundary.

    Returns (edges int [E, 2] vertex pairs, faces int [E, 2] the two triangles), leaving out edges with a vertex
    within `border_rings` edges of a boundary vertex (the mesh's cuts, eye openings and mouth)."""
    e = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    f = np.tile(np.arange(len(tris)), 3)
    key = np.sort(e, 1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    key, f = key[order], f[order]
    same = (key[1:] == key[:-1]).all(1)
    boundary = np.ones(len(key), bool)
    boundary[1:][same] = False
    boundary[:-1][same] = False
    near = np.zeros(n_vertices, bool)
    near[key[boundary].reshape(-1)] = True
    und = np.unique(key, axis=0)
    for _ in range(border_rings):
        grow = near[und[:, 0]] | near[und[:, 1]]
        near[und[grow].reshape(-1)] = True
    i = np.nonzero(same)[0]
    edges, faces = key[i], np.stack([f[i], f[i + 1]], 1)
    ok = ~(near[edges[:, 0]] | near[edges[:, 1]])
    return edges[ok], faces[ok]


def surface_distances(vertices: np.ndarray, tris: np.ndarray, sources: np.ndarray, radius: float) -> np.ndarray:
    """float64 [S, V]: shortest path lengths along mesh edges from each source vertex (inf beyond `radius`).

    Along the surface, not through space: the back of an ear is far from the head behind it, and the inside of
    an eye socket is reached over the eyelid. Dijkstra per source, cut at the radius."""
    import heapq

    e = np.unique(np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), 1), axis=0)
    src = np.concatenate([e[:, 0], e[:, 1]])
    dst = np.concatenate([e[:, 1], e[:, 0]])
    order = np.argsort(src, kind="stable")
    src, dst = src[order], dst[order]
    length = np.linalg.norm(vertices[src] - vertices[dst], axis=1)
    starts = np.searchsorted(src, np.arange(len(vertices) + 1))
    nbr, ln, st_ = dst.tolist(), length.tolist(), starts.tolist()
    out = np.full((len(sources), len(vertices)), np.inf)
    for i, s0 in enumerate(np.asarray(sources).tolist()):
        best = {s0: 0.0}
        heap = [(0.0, s0)]
        while heap:
            dv, v = heapq.heappop(heap)
            if dv > best[v]:
                continue
            for j in range(st_[v], st_[v + 1]):
                u, du = nbr[j], dv + ln[j]
                if du <= radius and du < best.get(u, np.inf):
                    best[u] = du
                    heapq.heappush(heap, (du, u))
        out[i, list(best)] = list(best.values())
    return out


def offset_basis(vertices: np.ndarray, tris: np.ndarray, spacing: float) -> np.ndarray:
    """float64 [V, C]: normalised Gaussian weights (of the surface distance) of C farthest-point control points
    about `spacing` apart."""
    chosen = [int(np.argmin(vertices[:, 1]))]
    d = np.linalg.norm(vertices - vertices[chosen[0]], axis=1)
    while d.max() > spacing and len(chosen) < len(vertices):
        k = int(np.argmax(d))
        chosen.append(k)
        d = np.minimum(d, np.linalg.norm(vertices - vertices[k], axis=1))
    g = surface_distances(vertices, tris, np.asarray(chosen), 3 * spacing)
    w = np.exp(-0.5 * (g.T / spacing) ** 2)
    return w / np.maximum(w.sum(1, keepdims=True), 1e-300)


def flipped_faces(tris: np.ndarray, before: np.ndarray, after: np.ndarray) -> int:
    """Triangles whose normal turned by more than 90 degrees between two versions of the mesh."""
    def nrm(v):
        return np.cross(v[tris[:, 1]] - v[tris[:, 0]], v[tris[:, 2]] - v[tris[:, 0]])
    return int(((nrm(before) * nrm(after)).sum(1) < 0).sum())


# ------------------------------------------------------------------------------------------- image evidence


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


# ------------------------------------------------------------------------------------------- the refinement


def _jacobian(f, Pt: torch.Tensor, t: np.ndarray, sR: np.ndarray, verts: np.ndarray, alpha: np.ndarray,
              row_pt: np.ndarray, Dflat: torch.Tensor, Wb: torch.Tensor, nV: int) -> np.ndarray:
    """d residuals / d unknowns, [R, 7 + K + 3C], for residuals f of world points Pt [N, 3].

    A point is sum_j alpha_j X[v_j] with X = s R (V0 + D w + Wb c) + t, so with g = d r / d P (three
    forward-mode passes) the columns are: rotation (P - t) x g, translation g, log scale g . (P - t), identity
    (sparse rows of g s R at the point's vertices) @ D, offsets (alpha-weighted rows of Wb) outer (g s R)."""
    eye = torch.eye(3, dtype=Pt.dtype)
    g = torch.stack([torch.func.jvp(f, (Pt,), (eye[k].expand_as(Pt),))[1] for k in range(3)], 1)  # [R, 3]
    Q = Pt[row_pt] - torch.tensor(t)
    gl = g @ torch.tensor(sR)  # gradients in the template frame
    n_r = len(g)
    rows = torch.tensor(np.repeat(np.arange(n_r), 9))
    cols = torch.tensor((3 * verts[:, :, None] + np.arange(3)[None, None]).reshape(-1))
    vals = (torch.tensor(alpha)[:, :, None] * gl[:, None, :]).reshape(-1)
    J_w = torch.sparse.mm(torch.sparse_coo_tensor(torch.stack([rows, cols]), vals, (n_r, nV * 3), check_invariants=False), Dflat)
    A = torch.sparse_coo_tensor(torch.stack([torch.tensor(np.repeat(np.arange(n_r), 3)), torch.tensor(verts.reshape(-1))]),
                                torch.tensor(alpha.reshape(-1)), (n_r, nV), check_invariants=False)
    J_c = (torch.sparse.mm(A, Wb)[:, :, None] * gl[:, None, :]).reshape(n_r, -1)
    J = torch.cat([torch.linalg.cross(Q, g), g, (g * Q).sum(1, keepdim=True), J_w, J_c], 1)
    return J.numpy()


def _point_residuals(cam_w2c: torch.Tensor, intr: torch.Tensor, sil: dict, lm: dict | None,
                     pc: dict | None = None):
    """The residual function of world points: silhouette points (one signed distance each, over its spread
    sil["sigma"] in pixels), photo-consistency points (one distance to their plane-sweep place), then landmarks
    (two)."""
    def f(P):
        n_s = len(sil["view"])
        n_p = 0 if pc is None else len(pc["y"])

        def proj(X, view):
            pc = torch.einsum("nij,nj->ni", cam_w2c[view, :, :3], X) + cam_w2c[view, :, 3]
            z = -pc[:, 2]
            k = intr[view]
            return torch.stack([k[:, 2] + k[:, 0] * pc[:, 0] / z, k[:, 3] - k[:, 1] * pc[:, 1] / z], 1)

        r = [((proj(P[:n_s], sil["view"]) - sil["y"]) * sil["n"]).sum(1) * sil["w"] / sil["sigma"]]
        if n_p:
            r.append(((P[n_s:n_s + n_p] - pc["y"]) * pc["n"]).sum(1) * pc["w"])
        if lm is not None:
            r.append(((proj(P[n_s + n_p:], lm["view"]) - lm["y"]) * lm["w"][:, None]).reshape(-1))
        return torch.cat(r)
    return f


def refine_mesh(template, cams, images, fit, obs: np.ndarray | None = None, settings: RefineSettings | None = None,
                table=None, progress=None, cancel=None, log=None) -> RefineResult:
    """Refine an identity fit (fit.py's FitResult) against the frames' outlines and, weakly, the landmarks.

    images: per camera float [H, W, 3] code values (or [H, W], the brightest channel); obs float [F, L, 2] the
    landmarks the fit used (with `table`), or None to leave that term out. progress(i, n) after each round;
    cancel: a threading.Event checked between rounds.

    Each round linearises all residuals (Gauss-Newton: the points' residual gradients, sparse over the
    vertices, times the identity basis and the offset weights; see _jacobian) and takes Levenberg-Marquardt
    steps with the matches fixed."""
    st = settings or RefineSettings()
    t_start = time.perf_counter()
    if len(images) != len(cams):
        raise ValueError(f"refine: {len(images)} images for {len(cams)} cameras.")
    bright = [np.asarray(im, dtype=np.float32) if np.ndim(im) == 2 else np.asarray(im, dtype=np.float32).max(-1)
              for im in images]
    for i, (b, c) in enumerate(zip(bright, cams)):
        if b.shape != (c.h, c.w):
            raise ValueError(f"refine: frame {i} is {b.shape[1]}x{b.shape[0]}, its camera {c.w}x{c.h}.")
    tris = _triangles(template)
    V0 = template.mesh.vertices
    nV = len(V0)
    bg = background_brightness(fit.vertices, tris, cams, bright, st)
    if st.edge == "auto":
        st = dataclasses.replace(st, edge="gradient" if bg > st.foreground_threshold else "threshold")
        if st.edge == "gradient" and log is not None:
            log(f"  refine: the background around the face is lit (median brightness {bg:.2f}); its outline is "
                "found as the nearest strong bright-to-dark step")
    if st.edge == "threshold" and bg > st.foreground_threshold:
        raise BrightBackground(f"the background around the face is not dark (median brightness {bg:.2f} just "
                               f"outside the face, above {st.foreground_threshold}): the outline refinement needs a "
                               "face in a dim room. Fix: film with the flash in a dim room, or run with --no-refine.")
    edges, faces = interior_edges(tris, nV, st.border_rings)
    Wb = offset_basis(V0, tris, st.offset_spacing_cm) if st.offsets else np.zeros((nV, 0))  # [V, C]
    C = Wb.shape[1]
    D = template.identities.astype(np.float64)  # [K, V, 3]
    K = len(D)

    # unknowns: pose (3 rotation, 3 translation, 1 log scale), K identity weights, C x 3 control offsets
    R, t, s, w = fit.rotation.copy(), fit.translation.copy(), float(fit.scale), fit.weights.astype(np.float64).copy()
    c = np.zeros((C, 3))
    start_local = V0 + np.tensordot(w, D, axes=1)
    vn = np.zeros_like(start_local)
    vn[template.mesh.corner_v] = template.mesh.with_vertices(start_local).corner_normals
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)
    n_pose = 7
    P = n_pose + K + 3 * C
    free = np.ones(P, bool)
    if not st.fit_pose:
        free[:n_pose] = False
    # the similarity's scale stays the fit's: an outline fixes only the product of scale and size, and with
    # cameras up to scale the metric scale is decided from the fitted identity (register.py)
    free[6] = False

    # the quadratic priors (constant Hessian): identity, control offsets (normal and tangential spread),
    # differences of the vertex offsets along mesh edges
    Hp = np.zeros((P, P))
    Hp[n_pose:n_pose + K, n_pose:n_pose + K] = st.identity_weight * np.eye(K)
    ctrl_n = Wb.T @ vn
    ctrl_n /= np.maximum(np.linalg.norm(ctrl_n, axis=1, keepdims=True), 1e-12)
    blk = (np.einsum("ci,cj->cij", ctrl_n, ctrl_n) / st.offset_sigma_cm ** 2
           + (np.eye(3)[None] - np.einsum("ci,cj->cij", ctrl_n, ctrl_n)) / st.tangent_sigma_cm ** 2)
    und = np.unique(np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), 1), axis=0)
    IW = Wb[und[:, 0]] - Wb[und[:, 1]]
    Hs = IW.T @ IW / st.smooth_sigma_cm ** 2  # [C, C], the same for each coordinate
    oc = n_pose + K
    Hc = np.kron(Hs, np.eye(3))
    for i in range(C):
        Hc[3 * i:3 * i + 3, 3 * i:3 * i + 3] += blk[i]
    Hp[oc:, oc:] = Hc

    def prior_cost(w, c):
        cf = c.reshape(-1)
        return float(st.identity_weight * w @ w + cf @ Hc @ cf)

    def local(w, c):
        return V0 + np.tensordot(w, D, axes=1) + Wb @ c

    Dflat = torch.tensor(D.transpose(1, 2, 0).reshape(nV * 3, K))  # [3V, K]
    Wbt = torch.tensor(Wb)
    w2c = torch.tensor(np.stack([cm.w2c[:3] for cm in cams]), dtype=torch.float64)
    intr = torch.tensor([[cm.fl_x, cm.fl_y, cm.cx, cm.cy] for cm in cams], dtype=torch.float64)

    lm = None
    lm_v, lm_a = np.zeros((0, 3), np.int64), np.zeros((0, 3))
    if obs is not None and table is not None and fit.landmark_ids is not None and st.landmark_weight > 0:
        ids = fit.landmark_ids
        wts = fit.obs_weight * st.landmark_weight
        fv, lv = np.nonzero(wts > 0)
        lm_v, lm_a = table.vertex[ids][lv], table.bary[ids][lv]
        lm = {"view": torch.tensor(fv), "y": torch.tensor(obs[fv, ids[lv]], dtype=torch.float64),
              "w": torch.tensor(np.sqrt(wts[fv, lv]) / fit.obs_sigma_px[fv, lv], dtype=torch.float64)}

    def matches(X, rasters=None):
        out = []
        for i, cam in enumerate(cams):
            e, tt, nrm, target = outline_matches(X, tris, edges, faces, cam, bright[i], st,
                                                 None if rasters is None else rasters[i])
            out.append((np.full(len(e), i), e, tt, nrm, target))
        v, e, tt, nrm, target = (np.concatenate(a) for a in zip(*out))
        verts = np.concatenate([e, e[:, :1]], 1)
        alpha = np.stack([1 - tt, tt, np.zeros_like(tt)], 1)
        depth = np.empty(len(v))
        for i, cam in enumerate(cams):
            sel = v == i
            depth[sel] = cam.project(points(X, verts[sel], alpha[sel]))[1]
        sigma = (st.gradient_sigma_cm if st.edge == "gradient" else st.silhouette_sigma_cm) \
            * intr[torch.tensor(v), 0].numpy() / depth
        return ({"view": torch.tensor(v), "n": torch.tensor(nrm), "y": torch.tensor(target),
                 "sigma": torch.tensor(sigma)}, verts, alpha)

    def points(X, verts, alpha):
        return (alpha[:, :, None] * X[verts]).sum(1)

    timings = {"match_s": 0.0, "solve_s": 0.0}
    photo_n = []
    gray = np.stack([np.asarray(im, np.float32).mean(-1) if np.ndim(im) == 3 else np.asarray(im, np.float32)
                     for im in images]) if st.photo else None
    hist, first, lam = [], None, 1e-3
    for rnd in range(st.rounds):
        check_cancel(cancel)
        tm = time.perf_counter()
        Y = s * local(w, c) @ R.T
        X = Y + t
        rasters = [_raster(X, tris, cam, st) for cam in cams]  # the outline's coverage and the sweep's visibility
        sil, sv, sa = matches(X, rasters)
        n_s = len(sv)
        if n_s < st.min_points:
            raise BrightBackground(f"the frames show only {n_s} points of the face's outline (need {st.min_points}"
                                   f", {st.edge} edges): the outline refinement needs the face to stand out from its "
                                   "background. Fix: film in a dim room with the flash on, or run with --no-refine.")
        pc, pc_v = None, np.zeros((0, 3), np.int64)
        if st.photo:
            nrm = np.zeros_like(X)
            nrm[template.mesh.corner_v] = template.mesh.with_vertices(X).corner_normals
            ids, pn, targets = photo_matches(X, nrm, tris, cams, gray, st, rasters)
            pc = {"n": torch.tensor(pn), "y": torch.tensor(targets),
                  "w": torch.full((len(ids),), 1.0 / st.photo_sigma_cm, dtype=torch.float64)}
            pc_v = np.stack([ids, ids, ids], 1)
            photo_n.append(len(ids))
        timings["match_s"] += time.perf_counter() - tm
        tm = time.perf_counter()
        n_p = len(pc_v)
        pc_a = np.tile([1.0, 0.0, 0.0], (n_p, 1))
        pv, pa = np.concatenate([sv, pc_v, lm_v]), np.concatenate([sa, pc_a, lm_a])
        # Huber weights of the outline residuals for this round (IRLS)
        sil["w"] = torch.ones(n_s, dtype=torch.float64)
        f = _point_residuals(w2c, intr, sil, lm, pc)
        Pt = torch.tensor(points(X, pv, pa))
        with torch.no_grad():
            r_all = f(Pt)
            r_abs = r_all[:n_s].abs()
            r_px = r_abs * sil["sigma"]
            sil["w"] = torch.sqrt(torch.where(r_px <= st.huber_px, torch.ones_like(r_px), st.huber_px / r_px))
            if pc is not None:
                rp = r_all[n_s:n_s + n_p].abs()
                pc["w"] = pc["w"] * torch.sqrt(torch.where(rp <= st.huber, torch.ones_like(rp), st.huber / rp))
        if first is None:
            first = (r_abs * sil["sigma"]).numpy()
        row_pt = np.concatenate([np.arange(n_s + n_p), n_s + n_p + np.repeat(np.arange(len(lm_v)), 2)])

        def cost_at(R_, t_, s_, w_, c_):
            X_ = s_ * local(w_, c_) @ R_.T + t_
            with torch.no_grad():
                r_ = f(torch.tensor(points(X_, pv, pa)))
            return float(r_ @ r_) + prior_cost(w_, c_)

        for _ in range(st.steps_per_round):
            with torch.no_grad():
                r = f(Pt)
            J = _jacobian(f, Pt, t, s * R, pv[row_pt], pa[row_pt], row_pt, Dflat, Wbt, nV)
            rn = r.numpy()
            H = J.T @ J + Hp
            theta = np.concatenate([np.zeros(n_pose), w, c.reshape(-1)])
            grad = J.T @ rn + Hp @ theta
            cost = float(rn @ rn) + prior_cost(w, c)
            Hf, gf = H[np.ix_(free, free)], grad[free]
            accepted = False
            for _ in range(6):
                delta = np.zeros(P)
                delta[free] = np.linalg.solve(Hf + lam * np.diag(np.diag(Hf) + 1e-9), -gf)
                R_n = _rotation(delta[0:3]) @ R
                t_n = t + delta[3:6]
                s_n = s * float(np.exp(delta[6]))
                w_n = w + delta[n_pose:oc]
                c_n = np.clip(c + delta[oc:].reshape(C, 3), -st.max_offset_cm, st.max_offset_cm)
                # the rotation turns the mesh about its own origin (Y = X - t), so t stays as it is
                if cost_at(R_n, t_n, s_n, w_n, c_n) < cost:
                    R, t, s, w, c = R_n, t_n, s_n, w_n, c_n
                    lam = max(lam / 3, 1e-7)
                    accepted = True
                    break
                lam *= 4
            if not accepted:
                break
            Pt = torch.tensor(points(s * local(w, c) @ R.T + t, pv, pa))
        timings["solve_s"] += time.perf_counter() - tm
        med = float(np.median((r_abs * sil["sigma"]).numpy()))
        hist.append({"points": n_s, "median_px": med, "photo_points": n_p})
        if log:
            log(f"  refine round {rnd + 1}/{st.rounds}: {n_s} outline points, median {med:.2f} px")
        if progress is not None:
            progress(rnd + 1, st.rounds)

    X = s * local(w, c) @ R.T + t
    sil, sv, sa = matches(X)
    sil["w"] = torch.ones(len(sv), dtype=torch.float64)
    with torch.no_grad():
        sil["sigma"] = torch.ones(len(sv), dtype=torch.float64)
        last = _point_residuals(w2c, intr, sil, None)(torch.tensor(points(X, sv, sa))).abs().numpy()
    res = RefineResult(vertices=X, weights=w, offsets_cm=Wb @ c, rotation=R, translation=t, scale=s, points=hist,
                       silhouette_px={"before_median": float(np.median(first)),
                                      "before_p90": float(np.percentile(first, 90)),
                                      "after_median": float(np.median(last)), "after_p90": float(np.percentile(last, 90))})
    timings["total_s"] = time.perf_counter() - t_start
    res.timings = timings
    return res


def _rotation(r: np.ndarray) -> np.ndarray:
    return _rodrigues(torch.tensor(r, dtype=torch.float64)).numpy()

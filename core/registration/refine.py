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
- **Landmarks**, as a weak term, with the identity fit's own noise model and weights (they are biased by
  millimetres, so they mostly keep the eyes, nose and mouth where the detector put them).

Unknowns: a similarity increment (rotation, translation; the scale too unless the cameras are metric), the
100 identity coefficients, and a smooth offset field in the template frame: offsets on a few hundred
control points (farthest-point samples of the template, about `offset_spacing_cm` apart), spread to the
vertices by normalised Gaussian weights, so the field is smooth by construction and the eye and mouth
interiors move with their rims. A Gaussian prior on the control offsets, an edge-difference (uniform
Laplacian) penalty on the vertex offsets and a steep penalty beyond `max_offset_cm` keep it small and
smooth. Each round minimises the sum of squared, Huber-weighted residuals by L-BFGS (torch autograd).

What is assumed: the background behind the face's outline is darker than `foreground_threshold` (code
value of the brightest channel). That holds for the synthetic sweeps (a face on black) and for a flash-lit
dim room in front of a far wall. Hair, a neck or shoulders beyond the mesh's cut and a bright background are
not modelled: the scalp's outline is then the hair's, and the neck's lower cut is never used (contour
points within `border_rings` edges of the mesh's open boundary, the eye openings and the mouth are left out).

Arrays: vertices float64 [V, 3] world units (those of the cameras); images float [H, W, 3] code values in
[0, 1], y down; pixel centres at +0.5 (docs/capture_format.md).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ..errors import check_cancel
from ..raster import rasterize_2d
from .fit import RegistrationError, _rodrigues


@dataclass
class RefineSettings:
    rounds: int = 8  # contour matches found again on the current mesh, then L-BFGS
    inner_iterations: int = 25  # L-BFGS iterations per round
    foreground_threshold: float = 0.05  # code value (brightest channel) above which a pixel is the subject
    raster_scale: float = 0.5  # the coverage test rasterizes at this fraction of the frame size
    search_px: float = 20.0  # an outline point looks this far (full-resolution pixels) for the frame's edge
    silhouette_sigma_px: float = 1.0
    huber: float = 2.0  # in units of sigma
    landmark_weight: float = 0.05  # multiplies the identity fit's landmark terms
    identity_weight: float = 1.0  # the Gaussian prior on the identity coefficients
    offset_spacing_cm: float = 1.2  # control points of the offset field, about this far apart
    offset_sigma_cm: float = 0.25  # prior spread of a control point's offset
    max_offset_cm: float = 0.6  # offsets beyond this are penalised steeply
    smooth_sigma_cm: float = 0.05  # spread of the offset difference along a mesh edge
    border_rings: int = 3  # contour edges this close (in edges) to an open boundary are not used
    min_points: int = 200  # fewer outline points than this in all views: the images show no usable outline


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


def offset_basis(vertices: np.ndarray, spacing: float) -> np.ndarray:
    """float32 [V, C]: normalised Gaussian weights of C farthest-point control points about `spacing` apart."""
    V = len(vertices)
    chosen = [int(np.argmin(vertices[:, 1]))]
    d = np.linalg.norm(vertices - vertices[chosen[0]], axis=1)
    while d.max() > spacing and len(chosen) < V:
        k = int(np.argmax(d))
        chosen.append(k)
        d = np.minimum(d, np.linalg.norm(vertices - vertices[k], axis=1))
    C = vertices[chosen]
    d2 = ((vertices[:, None, :] - C[None]) ** 2).sum(-1)
    w = np.exp(-0.5 * d2 / spacing ** 2)
    w[d2 > (3 * spacing) ** 2] = 0.0
    return (w / w.sum(1, keepdims=True)).astype(np.float32)


def flipped_faces(tris: np.ndarray, before: np.ndarray, after: np.ndarray) -> int:
    """Triangles whose normal turned by more than 90 degrees between two versions of the mesh."""
    def nrm(v):
        return np.cross(v[tris[:, 1]] - v[tris[:, 0]], v[tris[:, 2]] - v[tris[:, 0]])
    return int(((nrm(before) * nrm(after)).sum(1) < 0).sum())


# ------------------------------------------------------------------------------------------- image evidence


def _bilinear(img: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """img [H, W] sampled at pixel coordinates xy [..., 2] (centres at +0.5); NaN outside the frame."""
    H, W = img.shape
    x = xy[..., 0] - 0.5
    y = xy[..., 1] - 0.5
    inside = (x >= 0) & (y >= 0) & (x <= W - 1) & (y <= H - 1)
    x0 = np.clip(np.floor(x).astype(np.int64), 0, W - 2)
    y0 = np.clip(np.floor(y).astype(np.int64), 0, H - 2)
    ax, ay = np.clip(x - x0, 0, 1), np.clip(y - y0, 0, 1)
    v = ((1 - ax) * (1 - ay) * img[y0, x0] + ax * (1 - ay) * img[y0, x0 + 1] + (1 - ax) * ay * img[y0 + 1, x0]
         + ax * ay * img[y0 + 1, x0 + 1])
    return np.where(inside, v, np.nan)


def outline_matches(verts: np.ndarray, tris: np.ndarray, edges: np.ndarray, faces: np.ndarray, cam,
                    bright: np.ndarray, st: RefineSettings):
    """The mesh's outline in one view, matched to the frame's.

    bright: float [H, W] the frame's brightest channel. Returns (edges' vertex pairs int [N, 2], position along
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
    s = st.raster_scale
    H, W = max(int(round(cam.h * s)), 1), max(int(round(cam.w * s)), 1)
    pix, _, _ = rasterize_2d(xy * s, tris, H, W, 1.0 / z)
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
    prof = _bilinear(bright, p2[:, None, :] + sgrid[None, :, None] * nrm[:, None, :]) - st.foreground_threshold
    cross = (prof[:, :-1] >= 0) & (prof[:, 1:] < 0)
    dist = np.where(cross, np.abs(sgrid[:-1] + step / 2)[None], np.inf)
    k = np.argmin(dist, 1)
    found = np.isfinite(dist[np.arange(len(k)), k])
    # a profile that leaves the frame before its crossing is not trusted (the face is cut by the frame there)
    found &= ~np.isnan(prof).any(1)
    i = np.nonzero(found)[0]
    k = k[i]
    f0, f1 = prof[i, k], prof[i, k + 1]
    s_star = sgrid[k] + step * f0 / (f0 - f1)
    target = p2[i] + s_star[:, None] * nrm[i]
    return e[i], t[i], nrm[i], target


# ------------------------------------------------------------------------------------------- the refinement


def refine_mesh(template, cams, images, fit, obs: np.ndarray | None = None, settings: RefineSettings | None = None,
                fix_scale: bool = True, table=None, progress=None, cancel=None, log=None) -> RefineResult:
    """Refine an identity fit (fit.py's FitResult) against the frames' outlines and, weakly, the landmarks.

    images: per camera float [H, W, 3] code values (or [H, W], the brightest channel); obs float [F, L, 2] the
    landmarks the fit used (with `table`), or None to leave that term out. progress(i, n) after each round;
    cancel: a threading.Event checked between rounds."""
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
    edges, faces = interior_edges(tris, len(V0), st.border_rings)
    Wb = torch.tensor(offset_basis(V0, st.offset_spacing_cm), dtype=torch.float64)
    und = np.unique(np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), 1), axis=0)
    e_i, e_j = torch.tensor(und[:, 0]), torch.tensor(und[:, 1])

    dt = torch.float64
    D = torch.tensor(template.identities, dtype=torch.float32).reshape(len(template.identities), -1).to(dt)
    V0t = torch.tensor(V0, dtype=dt)
    R0 = torch.tensor(fit.rotation, dtype=dt)
    t0 = torch.tensor(fit.translation, dtype=dt)
    w0 = torch.tensor(fit.weights, dtype=dt)
    s0 = float(fit.scale)
    K, C = D.shape[0], Wb.shape[1]
    x = {"rot": torch.zeros(3, dtype=dt), "trans": torch.zeros(3, dtype=dt), "logs": torch.zeros(1, dtype=dt),
         "w": w0.clone(), "c": torch.zeros(C, 3, dtype=dt)}
    free = [x[k] for k in ("rot", "trans", "w", "c")] + ([] if fix_scale else [x["logs"]])
    for p in free:
        p.requires_grad_(True)

    def local(w, c):
        return V0t + (w @ D).reshape(-1, 3) + Wb @ c

    def world(x):
        R = _rodrigues(x["rot"]) @ R0
        return s0 * torch.exp(x["logs"]) * local(x["w"], x["c"]) @ R.T + t0 + x["trans"]

    w2c = torch.tensor(np.stack([c.w2c[:3] for c in cams]), dtype=dt)
    intr = torch.tensor([[c.fl_x, c.fl_y, c.cx, c.cy] for c in cams], dtype=dt)

    def project(X, view):
        pc = torch.einsum("nij,nj->ni", w2c[view, :, :3], X) + w2c[view, :, 3]
        z = -pc[:, 2]
        k = intr[view]
        return torch.stack([k[:, 2] + k[:, 0] * pc[:, 0] / z, k[:, 3] - k[:, 1] * pc[:, 1] / z], 1)

    lm = None
    if obs is not None and table is not None and fit.landmark_ids is not None and st.landmark_weight > 0:
        ids = fit.landmark_ids
        wts = fit.obs_weight * st.landmark_weight
        fv, lv = np.nonzero(wts > 0)
        lm = {"view": torch.tensor(fv), "vtx": torch.tensor(table.vertex[ids][lv]),
              "bary": torch.tensor(table.bary[ids][lv], dtype=dt), "y": torch.tensor(obs[fv, ids[lv]], dtype=dt),
              "w": torch.tensor(np.sqrt(wts[fv, lv]) / fit.obs_sigma_px[fv, lv], dtype=dt)}

    def round_matches(verts):
        out = []
        for i, cam in enumerate(cams):
            e, t, nrm, target = outline_matches(verts, tris, edges, faces, cam, bright[i], st)
            out.append((np.full(len(e), i), e, t, nrm, target))
        v, e, t, nrm, target = (np.concatenate(a) for a in zip(*out))
        return {"view": torch.tensor(v), "e0": torch.tensor(e[:, 0]), "e1": torch.tensor(e[:, 1]),
                "t": torch.tensor(t, dtype=dt), "n": torch.tensor(nrm, dtype=dt), "y": torch.tensor(target, dtype=dt)}

    def sil_residual(X, m):
        P = (1 - m["t"])[:, None] * X[m["e0"]] + m["t"][:, None] * X[m["e1"]]
        return ((project(P, m["view"]) - m["y"]) * m["n"]).sum(1) / st.silhouette_sigma_px

    def energy(x, m, hub):
        X = world(x)
        r = sil_residual(X, m) * hub
        E = (r * r).sum()
        if lm is not None:
            P = (lm["bary"][:, :, None] * X[lm["vtx"]]).sum(1)
            rl = (project(P, lm["view"]) - lm["y"]) * lm["w"][:, None]
            E = E + (rl * rl).sum()
        E = E + st.identity_weight * (x["w"] * x["w"]).sum()
        d = Wb @ x["c"]
        E = E + ((x["c"] / st.offset_sigma_cm) ** 2).sum()
        E = E + (((d[e_i] - d[e_j]) / st.smooth_sigma_cm) ** 2).sum()
        over = torch.relu(torch.linalg.norm(d, dim=1) - st.max_offset_cm)
        return E + 1e4 * (over * over).sum()

    timings = {"match_s": 0.0, "solve_s": 0.0}
    hist, first = [], None
    for rnd in range(st.rounds):
        check_cancel(cancel)
        t = time.perf_counter()
        with torch.no_grad():
            verts = world(x).numpy()
        m = round_matches(verts)
        timings["match_s"] += time.perf_counter() - t
        n_pts = len(m["t"])
        if n_pts < st.min_points:
            raise RegistrationError(f"the frames show only {n_pts} points of the face's outline (need "
                                    f"{st.min_points}): the refinement needs the face against a dark background. "
                                    "Fix: film in a dim room with the flash on, or run with --no-refine.")
        t = time.perf_counter()
        with torch.no_grad():
            r0 = sil_residual(world(x), m).abs()
            hub = torch.sqrt(torch.where(r0 <= st.huber, torch.ones_like(r0), st.huber / r0.clamp_min(1e-12)))
        if first is None:
            first = r0.numpy() * st.silhouette_sigma_px
        opt = torch.optim.LBFGS(free, lr=1.0, max_iter=st.inner_iterations, history_size=20,
                                line_search_fn="strong_wolfe")

        def closure():
            opt.zero_grad()
            E = energy(x, m, hub)
            E.backward()
            return E

        E = float(opt.step(closure))
        timings["solve_s"] += time.perf_counter() - t
        med = float(np.median(r0.numpy())) * st.silhouette_sigma_px
        hist.append({"points": n_pts, "median_px": med, "energy": E})
        if log:
            log(f"  refine round {rnd + 1}/{st.rounds}: {n_pts} outline points, median {med:.2f} px")
        if progress is not None:
            progress(rnd + 1, st.rounds)

    with torch.no_grad():
        X = world(x)
        m = round_matches(X.numpy())
        last = sil_residual(X, m).abs().numpy() * st.silhouette_sigma_px
        R = (_rodrigues(x["rot"]) @ R0).numpy()
        s = s0 * float(torch.exp(x["logs"]))
        res = RefineResult(vertices=X.numpy().copy(), weights=x["w"].detach().numpy().copy(),
                           offsets_cm=(Wb @ x["c"]).detach().numpy().copy(), rotation=R,
                           translation=(t0 + x["trans"]).detach().numpy().copy(), scale=s, points=hist,
                           silhouette_px={"before_median": float(np.median(first)),
                                          "before_p90": float(np.percentile(first, 90)),
                                          "after_median": float(np.median(last)),
                                          "after_p90": float(np.percentile(last, 90))})
    timings["total_s"] = time.perf_counter() - t_start
    res.timings = timings
    return res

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

Where each part lives, by what it fits: outline.py (the occluding contours, and the background that picks
the edge finder), photo.py (the plane sweep), offset_field.py (the mesh structure and the offset field's
basis), refine_settings.py (RefineSettings, RefineResult, BrightBackground); here, the Levenberg-Marquardt
solve over all of them (`refine_mesh`).

Arrays: vertices float64 [V, 3] world units (those of the cameras); images float [H, W, 3] code values in
[0, 1], y down; pixel centres at +0.5 (docs/capture_format.md).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch

from ..errors import check_cancel
from .fit import _rodrigues
from .offset_field import _triangles, interior_edges, offset_basis
from .outline import _raster, background_brightness, outline_matches
from .photo import photo_matches
from .refine_settings import BrightBackground, RefineResult, RefineSettings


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

"""The robust multi-view fit of the ICT identity model to 2D landmarks, given the cameras.

Model: the mesh is  V(w) = V0 + sum_k w_k D_k  (ICT's 100 identity vectors, w_k ~ N(0, 1) a priori),
placed in the world by a similarity  X = s R V + t.  Landmark l sits at the table's surface point of V(w)
(correspondence.py). Per view and landmark the residual is the reprojection error in pixels, divided by
sigma = sqrt(sigma_px^2 + (f * sigma_l / depth)^2), where sigma_l is how far the detector's landmark
wanders over the surface (the table's spread). The objective is

    sum_views,landmarks  vis * huber(r / sigma)  +  lambda * |w|^2

with `vis` = 0 for landmarks whose surface faces away from the camera (a detector hallucinates those)
and Huber weights by IRLS; it is minimised by Levenberg-Marquardt on (rotation increment, t, log s, w)
with the Jacobian from torch.func.jacfwd. The start is a similarity (Umeyama) from the mean template's
landmarks to landmarks triangulated from the views.

Scale: with `fix_scale` the cameras are taken as metric (centimetres) and s = 1; otherwise s is fitted and
the caller fixes the metric scale (commands.py: from the template, or from a measured IPD).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from ..errors import DoraError


class RegistrationError(DoraError):
    """A registration that cannot work (too few landmarks, a fit that diverged)."""


@dataclass
class FitSettings:
    sigma_px: float = 1.5  # detector noise, pixels
    huber: float = 2.0  # in units of sigma
    # lambda: 1 would be the Gaussian prior if the residuals were independent; MediaPipe's errors are correlated
    # over a face (a biased face, not noise), so a stronger prior is right: on held-out synthetic identities
    # (scripts/bench_registration.py --mode detector) 10 gave 3.1-3.4 mm mean error, 3 gave 3.6-3.9.
    identity_weight: float = 10.0
    min_facing: float = 0.15  # n . v below this: landmark counted as hidden in that view
    iterations: int = 30
    fix_scale: bool = False
    max_sigma_cm: float = 0.8  # landmarks whose table spread exceeds this are not used
    max_residual_px: float = 12.0  # median reprojection error above this: the fit diverged
    angle_scale_deg: float = 45.0  # the detector's error grows as (1 + (angle / this)^4) away from frontal
    max_view_angle: float = 45.0  # views where the face turns further from the camera are not used (the table
    # was built within 35 deg; beyond 45 deg MediaPipe's landmarks slide: 10 px at 50 deg, 30+ px in profile)


@dataclass
class FitResult:
    weights: np.ndarray  # [K] identity coefficients
    rotation: np.ndarray  # [3, 3]
    translation: np.ndarray  # [3]
    scale: float
    vertices: np.ndarray  # [V, 3] the fitted mesh in world coordinates
    residual_px: dict = field(default_factory=dict)  # median / p90 over used observations
    used: int = 0  # observations with weight > 0
    per_view: list = field(default_factory=list)  # used landmarks per view
    history: list = field(default_factory=list)
    # the noise model at the end, for a later fit that keeps the landmarks as one of its terms (refine.py):
    landmark_ids: np.ndarray | None = None  # int [Lu] the landmarks used (indices into the detector's order)
    obs_weight: np.ndarray | None = None  # [F, Lu] visibility x Huber weight of each observation
    obs_sigma_px: np.ndarray | None = None  # [F, Lu] its expected error in pixels


def _rodrigues(w: torch.Tensor) -> torch.Tensor:
    """Rotation matrix of the axis-angle vector w (differentiable at 0)."""
    th2 = (w * w).sum()
    th = torch.sqrt(th2 + 1e-30)
    z = torch.zeros((), dtype=w.dtype)
    k = torch.stack([torch.stack([z, -w[2], w[1]]), torch.stack([w[2], z, -w[0]]), torch.stack([-w[1], w[0], z])])
    return torch.eye(3, dtype=w.dtype) + torch.sin(th) / th * k + (1 - torch.cos(th)) / (th2 + 1e-30) * (k @ k)


def umeyama(src: np.ndarray, dst: np.ndarray, w: np.ndarray | None = None, with_scale: bool = True):
    """Weighted similarity (s, R, t) minimising sum w |s R src + t - dst|^2 (Umeyama 1991)."""
    w = np.ones(len(src)) if w is None else w
    w = w / w.sum()
    ms, md = w @ src, w @ dst
    a, b = src - ms, dst - md
    cov = (b * w[:, None]).T @ a
    U, S, Vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(U @ Vt))
    E = np.diag([1, 1, d])
    R = U @ E @ Vt
    s = float((S * np.diag(E)).sum() / (w @ (a * a).sum(1))) if with_scale else 1.0
    return s, R, md - s * R @ ms


def triangulate(cams, obs: np.ndarray, mask: np.ndarray, iters: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Robust DLT per landmark. obs [F, L, 2] pixels, mask [F, L]. Returns (points [L, 3], ok [L]).

    Iteratively reweighted: rows divided by the point's depth (algebraic -> pixel error) and by the
    reprojection error (an L1-like fit, so a detector's guess for a hidden landmark loses its pull)."""
    F, L = mask.shape
    Ps = []
    for c in cams:
        # our projection: x = cx + fx X/-Z, y = cy - fy Y/-Z  ->  a 3x4 matrix on homogeneous world points
        K = np.array([[c.fl_x, 0, -c.cx], [0, -c.fl_y, -c.cy], [0, 0, -1.0]])
        Ps.append(K @ c.w2c[:3])
    Ps = np.asarray(Ps)
    pts = np.zeros((L, 3))
    ok = np.zeros(L, bool)
    for l in range(L):
        vs = np.nonzero(mask[:, l])[0]
        if len(vs) < 2:
            continue
        P = Ps[vs]
        x, y = obs[vs, l, 0], obs[vs, l, 1]
        A = np.concatenate([x[:, None] * P[:, 2] - P[:, 0], y[:, None] * P[:, 2] - P[:, 1]], 0)
        wts = np.ones(len(vs))
        for _ in range(iters):
            Xh = np.linalg.svd(A * np.concatenate([wts, wts])[:, None])[2][-1]
            if abs(Xh[3]) < 1e-12:
                break
            X = Xh[:3] / Xh[3]
            proj = P @ np.r_[X, 1.0]
            err = np.linalg.norm(proj[:, :2] / proj[:, 2:] - obs[vs, l], axis=1)
            wts = 1.0 / (np.abs(proj[:, 2]) * np.maximum(err, 0.5))
            wts /= wts.max()
            pts[l], ok[l] = X, True
    return pts, ok


def fit_identity(template, table, cams, obs: np.ndarray, mask: np.ndarray, settings: FitSettings | None = None,
                 log=None) -> FitResult:
    """Fit similarity + identity to landmarks. obs float [F, L, 2] pixels, mask bool [F, L] (detected)."""
    st = settings or FitSettings()
    F, L = mask.shape
    use_l = np.zeros(L, bool)  # the 10 iris landmarks (468..477) have no table entry
    n_t = min(L, len(table.valid))
    use_l[:n_t] = table.valid[:n_t] & (table.sigma[:n_t] <= st.max_sigma_cm)
    mask = mask & use_l[None]
    if mask.sum(1).max(initial=0) == 0 or (mask.sum(1) > 0).sum() < 2:
        raise RegistrationError(f"registration needs landmarks in at least 2 frames; found them in "
                                f"{int((mask.sum(1) > 0).sum())}. Fix: check that the face is visible and lit.")
    ids = np.nonzero(use_l)[0]
    V0 = template.mesh.vertices
    D = template.identities.astype(np.float64)  # [K, V, 3]
    K = D.shape[0]
    vtx, bary = table.vertex[ids], table.bary[ids]
    A0 = np.einsum("lj,ljd->ld", bary, V0[vtx])
    B = np.einsum("lj,kljd->ldk", bary, D[:, vtx])  # [Lu, 3, K]

    # start: similarity from the mean template's landmarks to triangulated ones
    Y, ok = triangulate(cams, obs[:, ids], mask[:, ids])
    sel = ok & (table.sigma[ids] < 0.3)
    if sel.sum() < 6:
        sel = ok
    if sel.sum() < 4:
        raise RegistrationError(f"only {int(sel.sum())} landmarks could be triangulated (need 4). Fix: use frames "
                                "from more directions (an ear-to-ear sweep).")
    s0, R0, t0 = umeyama(A0[sel], Y[sel], with_scale=not st.fix_scale)
    for _ in range(3):  # a few robust re-weightings against wrong triangulations
        r = np.linalg.norm(s0 * A0[sel] @ R0.T + t0 - Y[sel], axis=1)
        s0, R0, t0 = umeyama(A0[sel], Y[sel], 1.0 / np.maximum(r, 0.2), with_scale=not st.fix_scale)

    dt = torch.float64
    A0t, Bt = torch.tensor(A0, dtype=dt), torch.tensor(B, dtype=dt)
    w2c = torch.tensor(np.stack([c.w2c[:3] for c in cams]), dtype=dt)  # [F, 3, 4]
    fx = torch.tensor([c.fl_x for c in cams], dtype=dt)[:, None]
    fy = torch.tensor([c.fl_y for c in cams], dtype=dt)[:, None]
    cx = torch.tensor([c.cx for c in cams], dtype=dt)[:, None]
    cy = torch.tensor([c.cy for c in cams], dtype=dt)[:, None]
    cam_pos = torch.tensor(np.stack([c.position for c in cams]), dtype=dt)
    y = torch.tensor(obs[:, ids], dtype=dt)  # [F, Lu, 2]
    m = torch.tensor(mask[:, ids], dtype=dt)
    sig_l = torch.tensor(table.sigma[ids], dtype=dt)
    R0t = torch.tensor(R0, dtype=dt)
    n_fixed = 7

    def world(theta):
        R = _rodrigues(theta[:3]) @ R0t
        s = s0 * torch.exp(theta[6]) if not st.fix_scale else torch.tensor(s0, dtype=dt)
        P = A0t + Bt @ theta[n_fixed:]
        return s * P @ R.T + torch.tensor(t0, dtype=dt) + theta[3:6]

    def project(X):
        pc = torch.einsum("fij,lj->fli", w2c[:, :, :3], X) + w2c[:, None, :, 3]
        z = -pc[..., 2]
        u = cx + fx * pc[..., 0] / z
        v = cy - fy * pc[..., 1] / z
        return torch.stack([u, v], -1), z

    view_gain = torch.ones(F, 1, dtype=dt)

    def residuals(theta, wts):
        X = world(theta)
        uv, z = project(X)
        sig = torch.sqrt(st.sigma_px ** 2 + (fx * sig_l[None] * view_gain / z.clamp_min(1e-6)) ** 2)
        r = (uv - y) / sig[..., None] * torch.sqrt(wts)[..., None]
        return torch.cat([r.reshape(-1), np.sqrt(st.identity_weight) * theta[n_fixed:]])

    # landmark normals for visibility: from the mesh's vertex normals at the landmark's vertices
    def facing(theta):
        with torch.no_grad():
            R = (_rodrigues(theta[:3]) @ R0t).numpy()
            verts = V0 + np.tensordot(theta[n_fixed:].numpy(), D, axes=1)
            nrm = template.mesh.with_vertices(verts).corner_normals
            vn = np.zeros_like(verts)
            vn[template.mesh.corner_v] = nrm
            n_l = np.einsum("lj,ljd->ld", bary, vn[vtx]) @ R.T
            n_l /= np.linalg.norm(n_l, axis=1, keepdims=True)
            X = world(theta).numpy()
            v = cam_pos.numpy()[:, None] - X[None]
            v /= np.linalg.norm(v, axis=2, keepdims=True)
            # the face's angle to each camera: its forward axis (+Z of the template) vs the mean view direction
            fwd = R[:, 2]
            vm = v.mean(1)
            ang = np.degrees(np.arccos(np.clip((vm @ fwd) / np.linalg.norm(vm, axis=1), -1, 1)))
            return (v * n_l[None]).sum(-1), ang

    theta = torch.zeros(n_fixed + K, dtype=dt)
    lam = 1e-3
    hist = []
    wts = m.clone()
    for it in range(st.iterations):
        fac, ang = facing(theta)
        vis = torch.tensor((fac > st.min_facing) & (ang <= st.max_view_angle)[:, None], dtype=dt)
        view_gain = torch.tensor(1 + (ang / st.angle_scale_deg) ** 4, dtype=dt)[:, None]
        with torch.no_grad():
            r_full = residuals(theta, m * vis)[: F * len(ids) * 2].reshape(F, len(ids), 2)
            rn = torch.linalg.norm(r_full, dim=-1)
            hub = torch.where(rn <= st.huber, torch.ones_like(rn), st.huber / rn.clamp_min(1e-12))
        wts = m * vis * hub
        if st.fix_scale:
            f = lambda th: residuals(torch.cat([th[:6], torch.zeros(1, dtype=dt), th[6:]]), wts)  # noqa: E731
            th_free = torch.cat([theta[:6], theta[7:]])
        else:
            f = lambda th: residuals(th, wts)  # noqa: E731
            th_free = theta
        r = f(th_free)
        J = torch.func.jacfwd(f)(th_free)
        H = J.T @ J
        g = J.T @ r
        cost = float(r @ r)
        improved = False
        for _ in range(8):
            step = torch.linalg.solve(H + lam * torch.diag(torch.diagonal(H) + 1e-9), -g)
            cand = th_free + step
            c_new = float((f(cand) ** 2).sum())
            if c_new < cost:
                th_free, lam, improved = cand, max(lam / 3, 1e-7), True
                break
            lam *= 4
        theta = th_free if not st.fix_scale else torch.cat([th_free[:6], torch.zeros(1, dtype=dt), th_free[6:]])
        hist.append(cost)
        if log:
            log(f"  iteration {it + 1}: cost {cost:.1f}")
        if not improved or (len(hist) > 2 and abs(hist[-2] - hist[-1]) < 1e-5 * hist[-1]):
            break

    with torch.no_grad():
        X = world(theta)
        uv, z = project(X)
        err = torch.linalg.norm(uv - y, dim=-1)
        sig_end = torch.sqrt(st.sigma_px ** 2 + (fx * sig_l[None] * view_gain / z.clamp_min(1e-6)) ** 2)
        used = (wts > 0) & (m > 0)
        e = err[used].numpy()
    R = (_rodrigues(theta[:3]) @ R0t).numpy()
    s = float(s0 * np.exp(float(theta[6]))) if not st.fix_scale else float(s0)
    w = theta[n_fixed:].numpy().copy()
    verts = s * (V0 + np.tensordot(w, D, axes=1)) @ R.T + (t0 + theta[3:6].numpy())
    res = FitResult(weights=w, rotation=R, translation=t0 + theta[3:6].numpy(), scale=s, vertices=verts,
                    residual_px={"median": float(np.median(e)) if len(e) else float("nan"),
                                 "p90": float(np.percentile(e, 90)) if len(e) else float("nan")},
                    used=int(used.sum()), per_view=used.sum(1).tolist(), history=hist, landmark_ids=ids,
                    obs_weight=wts.numpy(), obs_sigma_px=sig_end.numpy())
    if not len(e) or res.residual_px["median"] > st.max_residual_px:
        raise RegistrationError(f"the landmark fit diverged: median reprojection error "
                                f"{res.residual_px['median']:.1f} px is above the bound {st.max_residual_px} px. "
                                "Fix: check that the cameras belong to these frames (same order, undistorted).")
    return res

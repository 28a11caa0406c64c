"""`dora cameras calibrate CAPTURE`: cameras from face landmarks, for when SfM registers too few frames.

A bare face gives a feature matcher little to hold on to (on a synthetic face pycolmap registered 2 of
20 frames), but MediaPipe finds its 468 landmarks in every frame, and the correspondence table
(correspondence.py) says where each sits on the ICT surface. So the face itself is the calibration
object: the world is the ICT template's frame (centimetres, the face fixed, +Y up, +Z forward) and

    landmark l of frame i  ~  project(f, R_i, t_i;  A0_l + B_l w)

with one shared pinhole focal length f (principal point at the image centre, square pixels), a pose
(R_i, t_i) per frame and the identity coefficients w of the face. Start: for a grid of focal lengths, a
pose per frame by a calibrated DLT on the mean template's landmarks (refined by a few re-weightings);
the focal length with the lowest robust cost wins. Then one bundle adjustment of all of it by
Levenberg-Marquardt (the Jacobian from torch.func.jacfwd), with fit.py's noise model: residuals in pixels
divided by sigma = sqrt(sigma_px^2 + (f sigma_l gain / depth)^2), gain = 1 + (angle / 45 deg)^4 for the
face's angle to the camera, landmarks facing away from a camera left out in that view, Huber weights
by IRLS and the identity prior lambda |w|^2. Views far from frontal keep their own pose (their residuals
weigh less but are theirs alone) and add little to f and w.

The cameras come out metric (the template's centimetres) up to the identity's size: `dora register
--keep-scale` then fits the mesh in the same frame. Frames without a face, or whose residual stays above
`max_frame_residual_px`, are dropped and named. What this can reach is set by the detector's bias
(docs/capture.md gives the measured errors); a textured backdrop and SfM do better where they work.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..errors import CaptureError, SettingsError, check_cancel
from ..fileio import IMAGE_EXTS, read_image, read_json, write_json
from .fit import FitSettings, RegistrationError, _rodrigues
from .landmarks import N_LANDMARKS

MIN_FRAMES = 3
# landmarks whose table spread exceeds this (cm) are not used for the cameras (the identity fit takes 0.8): the
# face oval and other sliding landmarks bias the perspective; on two synthetic sweeps 0.4 took the focal error
# from -23 / -29 % to -20 / -26 % and the median rotation error from 4.5 / 7.7 to 4.4 / 6.9 deg
MAX_SIGMA_CM = 0.4
CV_TO_GL = np.diag([1.0, -1.0, -1.0])  # OpenCV camera axes (y down, looks along +Z) <-> ours


@dataclass
class CalibrateConfig:
    capture: Path
    landmarks: Path | None = None  # None: detect with MediaPipe (cached in <capture>/landmarks.json)
    focal: float | None = None  # pixels, when known (EXIF, a calibration): kept fixed by the landmark path (SfM
    # fits its own: sfm.py)
    identity_weight: float = FitSettings.identity_weight
    iterations: int = 40
    max_frame_residual_px: float = 20.0  # a frame whose median residual stays above this is dropped
    min_landmarks: int = 30  # visible, used landmarks a frame needs to be posed
    # frames where the face turns further from the camera are dropped (fit.py's bound): MediaPipe's landmarks
    # slide there (on a synthetic sweep, frames at 53-67 deg came out 12-26 deg wrong, residuals 6-7 px)
    max_view_angle: float = FitSettings.max_view_angle
    # frames of one video (frames.json there) are in sweep order: a pose that leaves the path of its neighbours by
    # more than this (deg) is dropped (MediaPipe sometimes snaps a turned face toward frontal; its residual is
    # ordinary, its pose 20-30 deg off)
    max_detour_deg: float = 15.0
    # auto: SfM (sfm.py) when pycolmap is importable and registers at least `min_registered` of the frames,
    # else the landmarks; sfm: SfM or an error; landmarks: the landmarks only
    method: str = "auto"
    min_registered: float = 0.5
    camera_model: str = "SIMPLE_PINHOLE"  # SfM's shared camera; SIMPLE_RADIAL fits k1 and undistorts (sfm.py)
    # SfM's feature extraction threads (SfmSettings.threads; -1: all cores): with 1 a run repeats to the bit
    sfm_threads: int = -1
    force: bool = False  # replace a transforms.json that another tool (or the user) wrote
    ict_dir: Path | None = None


def list_frames(folder: Path) -> list[str]:
    """image/* of a capture folder, sorted, as transforms.json's file_path values."""
    d = Path(folder) / "image"
    names = sorted(p.name for p in d.iterdir() if p.suffix.lower() in IMAGE_EXTS) if d.is_dir() else []
    if not names:
        raise CaptureError(d, "there are no frames (PNG or JPEG) in the image folder.",
                           "extract them first: `dora cameras frames VIDEO CAPTURE`.")
    return [f"image/{n}" for n in names]


# ============================================================================ the model


def _landmark_model(template, table, max_sigma_cm: float):
    """(ids [L], A0 [L, 3], B [L, 3, K], sigma [L], normals of the mean template at the landmarks [L, 3])."""
    ids = np.nonzero(table.valid & (table.sigma <= max_sigma_cm))[0]
    vtx, bary = table.vertex[ids], table.bary[ids]
    V0 = template.mesh.vertices
    D = template.identities.astype(np.float64)
    A0 = np.einsum("lj,ljd->ld", bary, V0[vtx])
    B = np.einsum("lj,kljd->ldk", bary, D[:, vtx])
    vn = np.zeros_like(V0)
    vn[template.mesh.corner_v] = template.mesh.corner_normals
    n = np.einsum("lj,ljd->ld", bary, vn[vtx])
    return ids, A0, B, table.sigma[ids], n / np.linalg.norm(n, axis=1, keepdims=True)


def dlt_pose(X: np.ndarray, uv: np.ndarray, f: float, cx: float, cy: float, w: np.ndarray | None = None):
    """Calibrated DLT: world-to-camera (R, t) in our camera axes from 3D points [N, 3] and pixels [N, 2].

    In OpenCV axes x_n = (u - cx) / f = Xc / Zc; each point gives two rows of a homogeneous system in the
    12 entries of [R | t]; its solution is projected onto a rotation and the sign chosen for det R = +1."""
    a = (uv[:, 0] - cx) / f
    b = (uv[:, 1] - cy) / f
    Xh = np.c_[X, np.ones(len(X))]
    z = np.zeros_like(Xh)
    A = np.concatenate([np.c_[Xh, z, -a[:, None] * Xh], np.c_[z, Xh, -b[:, None] * Xh]], 0)
    if w is not None:
        A = A * np.r_[w, w][:, None]
    M = np.linalg.svd(A)[2][-1].reshape(3, 4)
    if np.linalg.det(M[:, :3]) < 0:
        M = -M
    U, S, Vt = np.linalg.svd(M[:, :3])
    R, t = U @ Vt, M[:, 3] / S.mean()
    return CV_TO_GL @ R, CV_TO_GL @ t


def _project(R, t, f, cx, cy, X):
    """R [F, 3, 3], t [F, 3] world-to-camera (our axes), X [L, 3] -> (uv [F, L, 2], depth [F, L])."""
    pc = torch.einsum("fij,lj->fli", R, X) + t[:, None]
    z = -pc[..., 2]
    return torch.stack([cx + f * pc[..., 0] / z, cy - f * pc[..., 1] / z], -1), z


def _init_poses(A0, sig_l, obs, mask, f, cx, cy):
    """Per frame: DLT on the mean template, re-weighted 4 times against outliers. Returns R, t, costs [F]."""
    F = len(obs)
    Rs, ts, cost = np.tile(np.eye(3), (F, 1, 1)), np.zeros((F, 3)), np.full(F, np.inf)
    good = sig_l < 0.5
    for i in range(F):
        m = mask[i] & good
        if m.sum() < 12:
            continue
        w = np.ones(int(m.sum()))
        for _ in range(4):
            R, t = dlt_pose(A0[m], obs[i, m], f, cx, cy, w)
            pc = A0[m] @ R.T + t
            if (pc[:, 2] >= 0).any():
                break
            uv = np.c_[cx + f * pc[:, 0] / -pc[:, 2], cy - f * pc[:, 1] / -pc[:, 2]]
            e = np.linalg.norm(uv - obs[i, m], axis=1)
            w = 1.0 / np.maximum(e, 1.0) / np.maximum(-pc[:, 2], 1e-6)
            w /= w.max()
            Rs[i], ts[i], cost[i] = R, t, float(np.median(e))
    return Rs, ts, cost


# ============================================================================ bundle adjustment


@dataclass
class Calibration:
    focal: float
    R: np.ndarray  # [F, 3, 3] world-to-camera rotations (our camera axes)
    t: np.ndarray  # [F, 3]
    weights: np.ndarray  # [K] identity coefficients
    residual_px: np.ndarray  # [F] median reprojection error of the used landmarks per frame
    used: np.ndarray  # [F] used landmarks per frame
    view_angle: np.ndarray  # [F] degrees between the face's forward axis and the direction to the camera
    history: list

    def c2w(self, i: int) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.R[i].T
        m[:3, 3] = -self.R[i].T @ self.t[i]
        return m


def bundle_adjust(template, table, obs: np.ndarray, mask: np.ndarray, width: int, height: int,
                  focal: float | None = None, identity_weight: float = FitSettings.identity_weight,
                  iterations: int = 40, cancel=None, progress=None, settings: FitSettings | None = None) -> Calibration:
    """Poses, focal length and identity from landmarks. obs float [F, 478 or 468, 2] pixels, mask bool [F, L].

    settings: the noise model (fit.py's FitSettings; its identity_weight is replaced by the argument)."""
    from dataclasses import replace

    st = replace(settings or FitSettings(max_sigma_cm=MAX_SIGMA_CM), identity_weight=identity_weight)
    ids, A0, B, sig_l, nrm = _landmark_model(template, table, st.max_sigma_cm)
    obs, mask = obs[:, ids], mask[:, ids]
    F, L, K = len(obs), len(ids), B.shape[2]
    cx, cy = width / 2.0, height / 2.0

    # start: the focal length (of a grid, 0.6-2.4 x width) whose DLT poses fit the mean template best
    grid = [focal] if focal else list(width * np.geomspace(0.6, 2.4, 9))
    best = None
    for f0 in grid:
        Rs, ts, cost = _init_poses(A0, sig_l, obs, mask, f0, cx, cy)
        score = float(np.median(cost[np.isfinite(cost)])) if np.isfinite(cost).any() else np.inf
        if best is None or score < best[0]:
            best = (score, f0, Rs, ts, cost)
    _, f0, Rs, ts, cost0 = best
    posed = np.isfinite(cost0)
    if posed.sum() < MIN_FRAMES:
        raise RegistrationError(f"only {int(posed.sum())} frames could be posed from their landmarks "
                                f"(need {MIN_FRAMES}). Fix: film the face larger and lit, from more directions.")

    dt = torch.float64
    y, m = torch.tensor(obs, dtype=dt), torch.tensor(mask & posed[:, None], dtype=dt)
    A0t, Bt, sig_t, nrm_t = (torch.tensor(a, dtype=dt) for a in (A0, B, sig_l, nrm))
    Rk, tk, logf = torch.tensor(Rs, dtype=dt), torch.tensor(ts, dtype=dt), torch.tensor(np.log(f0), dtype=dt)
    w = torch.zeros(K, dtype=dt)
    nf = 0 if focal else 1
    sig = torch.ones(F, L, dtype=dt)  # the expected error per observation, fixed per iteration (below)

    def unpack(th):
        d = th[: 6 * F].reshape(F, 6)
        R = torch.stack([_rodrigues(d[i, :3]) for i in range(F)]) @ Rk
        lf = logf + th[6 * F] if nf else logf
        return R, tk + d[:, 3:], lf, w + th[6 * F + nf:]

    def residuals(th, wts):
        R, t, lf, wi = unpack(th)
        uv, _ = _project(R, t, torch.exp(lf), cx, cy, A0t + Bt @ wi)
        r = (uv - y) / sig[..., None] * torch.sqrt(wts)[..., None]
        return torch.cat([r.reshape(-1), np.sqrt(st.identity_weight) * wi])

    def visibility(R, t):
        """Landmarks facing the camera (n . v > min_facing) and the face's angle to each camera (deg)."""
        pos = -torch.einsum("fji,fj->fi", R, t)  # camera centres
        X = A0t + Bt @ w
        v = pos[:, None] - X[None]
        v = v / torch.linalg.norm(v, dim=-1, keepdim=True)
        vm = v.mean(1)
        ang = torch.rad2deg(torch.arccos((vm[:, 2] / torch.linalg.norm(vm, dim=1)).clamp(-1, 1)))
        return ((v * nrm_t[None]).sum(-1) > st.min_facing), ang

    n_par = 6 * F + nf + K
    lam, hist = 1e-3, []
    for it in range(iterations):
        check_cancel(cancel)
        vis, ang = visibility(Rk, tk)
        # sigma is held fixed while a step is taken: were it a function of the parameters, moving every camera
        # closer (depth down, sigma up) would lower the cost, and the fit would shrink the world (13 % measured)
        with torch.no_grad():
            _, z = _project(Rk, tk, torch.exp(logf), cx, cy, A0t + Bt @ w)
            gain = (1 + (ang / st.angle_scale_deg) ** 4)[:, None]
            sig = torch.sqrt(st.sigma_px ** 2 + (torch.exp(logf) * sig_t[None] * gain / z.clamp_min(1e-6)) ** 2)
        zero = torch.zeros(n_par, dtype=dt)
        with torch.no_grad():
            rn = torch.linalg.norm(residuals(zero, m * vis)[: F * L * 2].reshape(F, L, 2), dim=-1)
            hub = torch.where(rn <= st.huber, torch.ones_like(rn), st.huber / rn.clamp_min(1e-12))
        wts = m * vis * hub
        fn = lambda th: residuals(th, wts)  # noqa: E731
        r = fn(zero)
        J = torch.func.jacfwd(fn)(zero)
        H, g, c = J.T @ J, J.T @ r, float(r @ r)
        improved = False
        for _ in range(8):
            step = torch.linalg.solve(H + lam * torch.diag(torch.diagonal(H) + 1e-9), -g)
            if float((fn(step) ** 2).sum()) < c:
                with torch.no_grad():
                    Rk, tk, logf, w = unpack(step)
                lam, improved = max(lam / 3, 1e-7), True
                break
            lam *= 4
        hist.append(c)
        if not improved or (len(hist) > 2 and abs(hist[-2] - hist[-1]) < 1e-3 * hist[-1]):
            break
        if progress is not None:
            progress(it + 1, iterations)
    if progress is not None:
        progress(iterations, iterations)

    with torch.no_grad():
        vis, ang = visibility(Rk, tk)
        uv, _ = _project(Rk, tk, torch.exp(logf), cx, cy, A0t + Bt @ w)
        err = torch.linalg.norm(uv - y, dim=-1).numpy()
    used = (m * vis).numpy() > 0
    res = np.array([np.median(err[i, used[i]]) if used[i].any() else np.inf for i in range(F)])
    return Calibration(focal=float(torch.exp(logf)), R=Rk.numpy(), t=tk.numpy(), weights=w.numpy(),
                       residual_px=res, used=used.sum(1), view_angle=ang.numpy(), history=hist)


# ============================================================================ the command


def _frame_sizes(folder: Path, names: list[str]) -> tuple[int, int]:
    from ..capture import _image_size

    sizes = {n: _image_size(folder / n) for n in names}
    first = sizes[names[0]]
    for n, s in sizes.items():
        if s != first:
            raise CaptureError(folder / n, f"the frame is {s[0]}x{s[1]} but {names[0]} is {first[0]}x{first[1]}.",
                               "calibration fits one camera for all frames: use frames of one video, same size.")
    return first


def calibrate(cfg: CalibrateConfig, log=print, progress=None, cancel=None) -> dict:
    """Write CAPTURE/transforms.json (and landmarks.json, calibration.json) from the frames in CAPTURE/image/.

    progress(stage, i, n) with stage "landmarks" or "bundle adjustment"; cancel: a threading.Event."""
    from ..mesh import load_template
    from .correspondence import load_table
    from .landmarks import Detector, read_landmarks, write_landmarks

    t_start = time.perf_counter()
    folder = Path(cfg.capture)
    if cfg.method not in ("auto", "landmarks", "sfm"):
        raise SettingsError(f"--method {cfg.method!r}: use auto, landmarks or sfm.")
    if cfg.focal is not None and not cfg.focal > 0:
        raise SettingsError(f"--focal {cfg.focal}: the focal length is a positive number of pixels.")
    names = list_frames(folder)
    width, height = _frame_sizes(folder, names)
    tpath = folder / "transforms.json"
    if tpath.is_file() and not cfg.force and "dora_calibration" not in read_json(tpath):
        raise SettingsError(f"{tpath} already holds cameras (not from `dora cameras calibrate`). Fix: pass --force "
                            "to replace them, or calibrate a copy of the capture.")
    sfm_report = None
    if cfg.method in ("auto", "sfm"):
        from .sfm import SfmSettings, SfmUnavailable, run_sfm

        if cfg.camera_model == "SIMPLE_RADIAL" and (folder / "image_distorted").exists():
            raise SettingsError(f"{folder / 'image_distorted'} exists (frames of an earlier undistortion). Fix: move "
                                "it away, or calibrate with --camera-model SIMPLE_PINHOLE.")
        need = max(MIN_FRAMES, math.ceil(cfg.min_registered * len(names)))
        try:
            # --focal is for the landmark path: SfM fits its own (sfm.py's docstring says why)
            res = run_sfm(folder, names, width, height, SfmSettings(camera_model=cfg.camera_model, min_frames=need,
                                                                  threads=cfg.sfm_threads),
                          progress=progress, cancel=cancel, log=log)
        except SfmUnavailable as e:
            if cfg.method == "sfm":
                raise SettingsError(f"--method sfm: {e}") from None
            sfm = "pycolmap not installed: no SfM tried"
        else:
            k = len(res.registered)
            sfm = f"SfM registered {k} of {len(names)} frames"
            sfm_report = {"registered": k, "frames": len(names), "needed": need, "unregistered": res.unregistered,
                          "models": res.models, "points": res.points, "camera_model": cfg.camera_model,
                          "undistorted": res.undistorted, "distortion": res.distortion, "timings": res.timings}
            if res.frames:
                return _write_sfm(folder, tpath, cfg, res, sfm, sfm_report, t_start, log)
            short = (f"{folder / 'image'}: SfM registered {k} of {len(names)} frames (need {need}: too little "
                     "texture to match, e.g. a bare face on a plain background)")
            if cfg.method == "sfm":
                raise RegistrationError(f"{short}. Fix: film in front of a textured background (books, a patterned "
                                        "cloth), or use --method landmarks.")
            log(f"  {short}: falling back to the face landmarks")
            sfm += f" (need {need}): fell back to the face landmarks"
    else:
        sfm = "not tried (--method landmarks)"
    template = load_template(cfg.ict_dir)
    table = load_table()

    t = time.perf_counter()
    cache = folder / "landmarks.json"
    src = Path(cfg.landmarks) if cfg.landmarks is not None else cache
    lms = read_landmarks(src) if src.is_file() else {}
    if cfg.landmarks is not None:
        absent = [n for n in names if n not in lms]
        if absent:
            raise SettingsError(f"{src}: no landmarks for {absent[0]} ({len(absent)} frames in all). Fix: give "
                                "landmarks for every frame in image/, or leave out --landmarks to detect them.")
    elif not all(n in lms for n in names):
        lms = {}
        with Detector() as det:
            for i, n in enumerate(names):
                check_cancel(cancel)
                lms[n] = det(read_image(folder / n))
                if progress is not None:
                    progress("landmarks", i + 1, len(names))
        write_landmarks(cache, lms)
    t_lm = time.perf_counter() - t

    F = len(names)
    obs = np.zeros((F, N_LANDMARKS, 2))
    mask = np.zeros((F, N_LANDMARKS), bool)
    no_face = []
    for i, n in enumerate(names):
        a = lms.get(n)
        if a is None:
            no_face.append(n)
            continue
        k = min(len(a), N_LANDMARKS)
        obs[i, :k], mask[i, :k] = a[:k], np.isfinite(a[:k]).all(1)
    for n in no_face:
        log(f"  no face found in {folder / n}: frame left out")
    keep = [i for i in range(F) if names[i] not in no_face]
    if len(keep) < MIN_FRAMES:
        raise RegistrationError(f"{folder / 'image'}: a face was found in only {len(keep)} of {F} frames (need "
                                f"{MIN_FRAMES}). Fix: film the face larger and lit, or check the frames.")

    t = time.perf_counter()
    cal = bundle_adjust(template, table, obs[keep], mask[keep][:, : len(table.valid)], width, height,
                        focal=cfg.focal, identity_weight=cfg.identity_weight, iterations=cfg.iterations,
                        cancel=cancel, progress=None if progress is None else
                        (lambda i, n: progress("bundle adjustment", i, n)))
    t_ba = time.perf_counter() - t
    frames, dropped = [], [f"{n}: no face found" for n in no_face]
    for j, i in enumerate(keep):
        r, u, a = cal.residual_px[j], int(cal.used[j]), float(cal.view_angle[j])
        if a > cfg.max_view_angle:
            dropped.append(f"{names[i]}: face turned {a:.0f} deg from the camera")
            log(f"  {folder / names[i]}: the face is turned {a:.0f} deg from the camera (more than "
                f"{cfg.max_view_angle:.0f}: its landmarks are unreliable): frame left out")
            continue
        if u < cfg.min_landmarks or not r <= cfg.max_frame_residual_px:
            dropped.append(f"{names[i]}: {u} landmarks used, median residual {r:.1f} px")
            log(f"  {folder / names[i]}: not posed ({u} landmarks used, median residual {r:.1f} px): frame left out")
            continue
        frames.append({"file_path": names[i], "transform_matrix": cal.c2w(j).tolist()})
    if (folder / "frames.json").is_file():  # frames of one video, in sweep order
        off = sweep_outliers([np.asarray(fr["transform_matrix"]) for fr in frames], cfg.max_detour_deg)
        for k, d in off:
            dropped.append(f"{frames[k]['file_path']}: pose leaves the sweep by {d:.0f} deg")
            log(f"  {folder / frames[k]['file_path']}: its pose leaves the path of the neighbouring frames by {d:.0f} "
                "deg (landmarks snapped to another pose): frame left out")
        frames = [fr for k, fr in enumerate(frames) if k not in {k2 for k2, _ in off}]
    if len(frames) < MIN_FRAMES:
        raise RegistrationError(f"{folder / 'image'}: only {len(frames)} of {F} frames could be posed (need "
                                f"{MIN_FRAMES}). Fix: film the face larger, lit and sharp, in a slow sweep.")
    posed = {fr["file_path"] for fr in frames}
    res = np.array([cal.residual_px[j] for j, i in enumerate(keep) if names[i] in posed])
    report = {"method": "landmarks", "sfm": sfm, "sfm_run": sfm_report, "frames": F, "frames_posed": len(frames),
              "dropped": dropped, "focal_px": cal.focal, "focal_fixed": cfg.focal is not None,
              "residual_px": _residual_summary(frames, res), "identity_weights": cal.weights.round(4).tolist(),
              "iterations": len(cal.history), "landmarks": str(src),
              "timings": {"sfm_s": sum(v for k, v in (sfm_report or {}).get("timings", {}).items() if k.endswith("_s")),
                          "landmarks_s": t_lm, "bundle_adjustment_s": t_ba, "total_s": time.perf_counter() - t_start}}
    cam = {"w": width, "h": height, "fl_x": cal.focal, "fl_y": cal.focal, "cx": width / 2.0, "cy": height / 2.0}
    _write_cameras(folder, tpath, cam, frames, report)
    return report


def _residual_summary(frames: list[dict], res: np.ndarray) -> dict:
    return {"median": float(np.median(res)), "p90": float(np.percentile(res, 90)),
            "per_frame": {fr["file_path"]: round(float(r), 3) for fr, r in zip(frames, res)}}


def _write_cameras(folder: Path, tpath: Path, cam: dict, frames: list[dict], report: dict) -> None:
    """calibration.json, then transforms.json (keeping a synthetic capture's truth block)."""
    old = read_json(tpath) if tpath.is_file() else {}
    extra = {k: v for k, v in old.items() if k.startswith("dora_synthetic")}
    write_json(folder / "calibration.json", report)
    write_json(tpath, cam | extra | {"dora_calibration": {
        "method": report["method"], "frames_posed": len(frames), "residual_px_median": report["residual_px"]["median"],
        "dropped": report["dropped"]}} | {"frames": frames})


def _write_sfm(folder: Path, tpath: Path, cfg: CalibrateConfig, res, sfm: str, sfm_report: dict, t_start: float,
               log) -> dict:
    """transforms.json and calibration.json from an SfM result (sfm.py); its world has a nominal scale only."""
    for n in res.unregistered:
        log(f"  {folder / n}: not registered by SfM: frame left out")
    if cfg.focal is not None:
        log(f"  --focal {cfg.focal:g}: not used by SfM, which fits the focal length itself "
            f"({float(res.camera['fl_x']):.1f} px)")
    frames = res.frames
    r = np.array([res.residual_px.get(f["file_path"], np.nan) for f in frames])
    report = {"method": "sfm", "sfm": sfm, "sfm_run": sfm_report, "frames": sfm_report["frames"],
              "frames_posed": len(frames), "dropped": [f"{n}: not registered by SfM" for n in res.unregistered],
              "focal_px": float(res.camera["fl_x"]), "focal_fixed": False, "focal_given_px": cfg.focal,
              "residual_px": _residual_summary(frames, r), "scale": "nominal (arm's length): `dora register` fixes it",
              "timings": {"sfm_s": sum(v for k, v in res.timings.items() if k.endswith("_s")),
                          "total_s": time.perf_counter() - t_start}}
    _write_cameras(folder, tpath, res.camera, frames, report)
    return report


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2, -1, 1))))


def sweep_outliers(c2w: list[np.ndarray], max_detour_deg: float) -> list[tuple[int, float]]:
    """Frames of an ordered sweep whose rotation leaves the path of their neighbours: (index, detour deg).

    Inside: the detour angle(prev, i) + angle(i, next) - angle(prev, next); at an end: the angle to the rotation
    extrapolated from the two next frames (the same step again). The worst offender goes first, then the test
    is repeated."""
    def extrapolated(a, b):  # the rotation one more step of b -> a beyond a
        return (a[:3, :3] @ b[:3, :3].T) @ a[:3, :3]

    idx, out = list(range(len(c2w))), []
    while len(idx) >= 4:
        R = [c2w[i][:3, :3] for i in idx]
        det = [_angle(R[0], extrapolated(R[1], R[2]))]
        det += [_angle(R[k - 1], R[k]) + _angle(R[k], R[k + 1]) - _angle(R[k - 1], R[k + 1])
                for k in range(1, len(R) - 1)]
        det += [_angle(R[-1], extrapolated(R[-2], R[-3]))]
        k = int(np.argmax(det))
        if det[k] <= max_detour_deg:
            break
        out.append((idx.pop(k), det[k]))
    return out


def camera_errors(est: list[np.ndarray], true: list[np.ndarray]) -> dict:
    """Errors of camera-to-world matrices against the truth after the similarity (Umeyama on the centres)
    that best maps the estimate onto it: rotation (deg) and centre (world units) per camera, the scale, and
    the similarity (s, R, t) itself (x -> s R x + t), to carry a mesh of the estimated world over too."""
    from .fit import umeyama

    ce, ct = np.array([m[:3, 3] for m in est]), np.array([m[:3, 3] for m in true])
    s, R, t = umeyama(ce, ct)
    for _ in range(5):  # re-weighted, so one badly posed camera does not tilt the alignment of all the others
        r = np.linalg.norm(s * ce @ R.T + t - ct, axis=1)
        s, R, t = umeyama(ce, ct, 1.0 / np.maximum(r, 1e-3 * np.linalg.norm(ct - ct.mean(0), axis=1).mean()))
    rot = [np.degrees(np.arccos(np.clip((np.trace(b[:3, :3].T @ R @ a[:3, :3]) - 1) / 2, -1, 1)))
           for a, b in zip(est, true)]
    return {"rotation_deg": np.asarray(rot), "centre": np.linalg.norm(s * ce @ R.T + t - ct, axis=1), "scale": s,
            "similarity": (s, R, t)}

"""`dora register CAPTURE`: landmarks -> robust identity fit -> refinement (refine.py) -> metric scale -> mesh.obj + mask/.

Writes into the capture folder: mesh.obj (ICT topology and UVs), mask/<frame> per frame,
landmarks.json (the detector's output, reused by later runs) and registration.json (settings, residuals,
per-frame landmark counts, the scale applied, timings). When the world is rescaled (SfM cameras are up
to scale), transforms.json is rewritten with the camera positions scaled, so cameras and mesh agree.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..capture import load_capture
from ..errors import CaptureError, SettingsError, check_cancel
from ..fileio import read_image, read_json, write_json
from ..mesh import load_template, write_obj
from .correspondence import load_table
from .fit import FitSettings, RegistrationError, fit_identity
from .landmarks import N_LANDMARKS, detect_capture, read_landmarks

MIN_FRAMES = 3


@dataclass
class RegisterConfig:
    capture: Path
    landmarks: Path | None = None  # None: detect with MediaPipe (cached in <capture>/landmarks.json)
    ipd_mm: float | None = None  # measured inter-pupillary distance; sets the metric scale
    keep_scale: bool = False  # the cameras are metric (centimetres): no scale is fitted
    masks: bool = True
    refine: bool = True  # refine the identity fit against the frames' outlines and photo-consistency (refine.py);
    # --no-refine skips it
    identity_weight: float = FitSettings.identity_weight
    ict_dir: Path | None = None


def eye_centres(template, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centres of the two eye contours (Multi-PIE 68: 36-41 and 42-47): the pupils when the gaze is straight."""
    lm = vertices[template.landmarks]
    return lm[36:42].mean(0), lm[42:48].mean(0)


def _landmark_arrays(capture, lms: dict, source: Path | str) -> tuple[np.ndarray, np.ndarray, list[str]]:
    F = len(capture.frames)
    obs = np.zeros((F, N_LANDMARKS, 2))
    mask = np.zeros((F, N_LANDMARKS), bool)
    missing = []
    for i, fr in enumerate(capture.frames):
        a = lms.get(fr.file_path)
        if a is None:
            missing.append(fr.file_path)
            continue
        n = min(len(a), N_LANDMARKS)
        obs[i, :n] = a[:n]
        mask[i, :n] = np.isfinite(a[:n]).all(1)
    return obs, mask, missing


def register(cfg: RegisterConfig, log=print, progress=None, cancel=None) -> dict:
    """progress(stage, i, n) during the refinement and the masks; cancel: a threading.Event checked between steps."""
    t_start = time.perf_counter()
    timings = {}
    folder = Path(cfg.capture)
    if cfg.ipd_mm is not None and not 40 <= cfg.ipd_mm <= 90:
        raise SettingsError(f"--ipd {cfg.ipd_mm}: an adult's inter-pupillary distance is 50-75 mm. Fix: pass it in "
                            "millimetres.")
    if cfg.ipd_mm is not None and cfg.keep_scale:
        raise SettingsError("--ipd and --keep-scale contradict each other. Fix: pass one of them.")
    cap = load_capture(folder, with_mesh=False)
    template = load_template(cfg.ict_dir)
    table = load_table()

    t = time.perf_counter()
    if cfg.landmarks is not None:
        lms = read_landmarks(cfg.landmarks)
        src = cfg.landmarks
    else:
        lms = detect_capture(cap, progress=lambda i, n: log(f"  landmarks {i}/{n}") if i == n or i % 10 == 0 else None)
        src = folder / "landmarks.json"
    timings["landmarks_s"] = time.perf_counter() - t
    obs, mask, missing = _landmark_arrays(cap, lms, src)
    for m in missing:
        log(f"  no face found in {m}: frame left out of the fit")
    if len(cap.frames) - len(missing) < MIN_FRAMES:
        raise RegistrationError(f"{src}: a face was found in only {len(cap.frames) - len(missing)} of "
                                f"{len(cap.frames)} frames (need {MIN_FRAMES}). Fix: film the face larger and lit, "
                                "or check the frames.")

    t = time.perf_counter()
    st = FitSettings(fix_scale=cfg.keep_scale, identity_weight=cfg.identity_weight)
    res = fit_identity(template, table, [f.camera for f in cap.frames], obs, mask, st)
    timings["fit_s"] = time.perf_counter() - t
    check_cancel(cancel)

    refined, skipped = None, None
    if cfg.refine:
        from .refine import BrightBackground, RefineSettings, refine_mesh

        t = time.perf_counter()
        images = [read_image(f.image_path) for f in cap.frames]
        rst = RefineSettings(identity_weight=cfg.identity_weight)  # the fit's prior on the identity
        try:
            refined = refine_mesh(template, [f.camera for f in cap.frames], images, res, obs, rst, table=table,
                                  cancel=cancel, log=log,
                                  progress=None if progress is None else lambda i, n: progress("refine", i, n))
        except BrightBackground as e:  # a backdrop or a lit room: keep the identity fit
            skipped = str(e).split(": the outline")[0]
            log(f"  refinement skipped: {skipped}")
        del images
        if refined is not None:
            res = dataclasses.replace(res, vertices=refined.vertices, scale=refined.scale, weights=refined.weights,
                                      rotation=refined.rotation, translation=refined.translation)
        timings["refine_s"] = time.perf_counter() - t

    # metric scale: world units become centimetres (the template's)
    if cfg.keep_scale:
        k, how = 1.0, "cameras taken as metric (cm)"
    elif cfg.ipd_mm is not None:
        a, b = eye_centres(template, res.vertices)
        k, how = (cfg.ipd_mm / 10.0) / float(np.linalg.norm(a - b)), f"from the measured IPD {cfg.ipd_mm} mm"
    else:
        k, how = 1.0 / res.scale, "from the template (the fitted identity at ICT's scale)"
    verts = res.vertices * k
    mesh = template.mesh.with_vertices(verts)
    write_obj(mesh, folder / "mesh.obj", header="DoRA Face Capture: ICT template registered by `dora register`")
    if abs(k - 1.0) > 1e-9:
        tpath = folder / "transforms.json"
        top = read_json(tpath)
        for fr in top["frames"]:
            m = np.asarray(fr["transform_matrix"], dtype=np.float64)
            m[:3, 3] *= k
            fr["transform_matrix"] = m.tolist()
        top["dora_registration_scale"] = k * float(top.get("dora_registration_scale", 1.0))
        write_json(tpath, top)
        for fr in cap.frames:
            fr.camera.c2w[:3, 3] *= k

    t = time.perf_counter()
    if cfg.masks:
        from .masks import skin_masks, write_masks

        write_masks(folder, cap.frames, skin_masks(template, mesh, [f.camera for f in cap.frames],
                                                   progress=None if progress is None else
                                                   lambda i, n: (check_cancel(cancel), progress("masks", i, n))))
    timings["masks_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t_start
    a, b = eye_centres(template, verts)
    report = {
        "landmarks": str(src), "frames": len(cap.frames), "frames_without_face": missing,
        "frames_used": int(sum(u > 0 for u in res.per_view)), "observations_used": res.used, "landmarks_used_per_frame": res.per_view,
        "residual_px": res.residual_px, "scale_applied": k, "scale_source": how,
        "eye_distance_mm": float(10 * np.linalg.norm(a - b)), "identity_weights": res.weights.round(4).tolist(),
        "settings": {k2: (str(v) if isinstance(v, Path) else v) for k2, v in asdict(cfg).items()},
        "fit_settings": asdict(st), "timings": timings,
        "refine_skipped": skipped,
        "refine": None if refined is None else {
            "outline_px": refined.silhouette_px, "rounds": refined.points,
            "max_offset_mm": float(10 * np.linalg.norm(refined.offsets_cm, axis=1).max()),
            "settings": asdict(rst)},
    }
    write_json(folder / "registration.json", report)
    return report


def check_capture_frames(folder: Path) -> None:
    if not (Path(folder) / "transforms.json").is_file():
        raise CaptureError(Path(folder) / "transforms.json", "transforms.json is missing.",
                           "make the cameras first: `dora cameras import SRC CAPTURE` (COLMAP, Metashape, nerfstudio).")

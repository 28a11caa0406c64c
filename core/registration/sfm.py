"""Cameras by structure from motion (pycolmap), the first choice of `dora cameras calibrate` (`--method sfm|auto`).

Stages, each a pycolmap call, with a cancellation check between them (and pycolmap's own cancellation token
set from our cancel event while a call runs):

1. SIFT features of CAPTURE/image/* into a throw-away database, one shared camera for all frames (a video);
2. matching: exhaustive for up to `exhaustive_max` frames (every pair; cheap at this count), sequential (each
   frame against its next neighbours, frames in sweep order) beyond;
3. incremental mapping; the model that registered the most frames wins;
4. conversion: the model written as a COLMAP text model and read back by importers.import_colmap (its
   conventions: world-to-camera, OpenCV axes, pixel centres at +0.5), so there is one piece of axis code.

The focal length is always SfM's own: on synthetic sweeps the true one, given to COLMAP (held fixed, or as its
start), gave worse cameras than a free one (320x240: 0.52-0.62 deg and 2.6-3.1 mm against 0.13 deg and 0.5 mm;
640x480: 0.15 deg against 0.05), the free one settling within 0.14 % (320x240) to 0.01 % (640x480) of the
truth. The sweep leaves focal length, distance and rotation weakly apart (the reprojection error was 0.11-0.12
px either way), and COLMAP's own start lands nearer the truth.

The camera: SIMPLE_PINHOLE by default (one focal length, principal point at the image centre): phone video is
distortion-corrected by the phone, and on small frames a free k1 trades against the focal length (320x240, 12
frames: k1 -0.012, focal -1.4 %; at 960x720 it found k1 4e-4 and did as well: 0.06 deg against 0.12). SIMPLE_RADIAL fits
k1 too; when k1 moves a corner pixel by more than `max_distortion_px`, pycolmap's undistorter makes the
contract's pinhole frames, which replace image/ (the originals are moved to image_distorted/, never deleted).

SfM worlds have no scale and no orientation. The world is turned into a nominal one: the point where the
cameras' optical axes meet (the face) at the origin, the cameras' mean up direction +Y, their mean position
on +Z (the template's frame: the face looks along +Z), and the median camera distance to the face
NOMINAL_DISTANCE_CM (arm's length). The true scale is then fixed by `dora register` (from the ICT template, or
--ipd), as for any SfM import; the nominal one only keeps the registration's noise model, which is in
centimetres, near its true size.
"""

from __future__ import annotations

import math
import shutil
import tempfile
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import Cancelled, DoraError, SettingsError, check_cancel

NOMINAL_DISTANCE_CM = 40.0
CAMERA_MODELS = ("SIMPLE_PINHOLE", "SIMPLE_RADIAL")
SFM_INSTALL = "pip install pycolmap==4.2.1 (in the capture extra)"


class SfmUnavailable(DoraError):
    """pycolmap cannot be imported."""


@dataclass
class SfmSettings:
    camera_model: str = "SIMPLE_PINHOLE"
    exhaustive_max: int = 60  # up to this many frames every pair is matched; beyond, sequential matching
    sequential_overlap: int = 10  # sequential: each frame against this many next ones
    max_distortion_px: float = 0.5  # SIMPLE_RADIAL: undistort when k1 moves a corner pixel by more than this
    max_features: int = 8192
    threads: int = -1  # feature extraction; -1: all cores
    # matching (its geometric verification) and mapping (bundle adjustment): with more than one thread COLMAP's
    # results do not repeat, and the same 24 frames came out 0.07 or 0.27 deg (median rotation error) from run to
    # run; with one, 0.068-0.069 deg (extraction's threads still reorder a few features; with threads=1 as well a
    # run repeats to the bit), for 1.2x the matching time and the same mapping time here (2 cores)
    solve_threads: int = 1
    seed: int = 0  # pycolmap's random seed (RANSAC, mapping order): repeatable runs
    min_frames: int = 3  # a largest model with fewer frames is reported, not converted (nor undistorted)


@dataclass
class SfmResult:
    registered: list[str]  # file paths of the frames the largest model registered
    camera: dict  # w, h, fl_x, fl_y, cx, cy of the (undistorted) frames; {} when not converted
    frames: list[dict]  # {"file_path", "transform_matrix"} of the registered frames, in name order; [] when the
    # model has fewer than min_frames
    unregistered: list[str]  # file paths of frames the model does not contain
    residual_px: dict  # file_path -> mean reprojection error of its triangulated features
    points: int
    models: list[int]  # frames registered by each model pycolmap built, largest first
    undistorted: bool
    distortion: dict = field(default_factory=dict)  # {"k1": ..., "corner_px": ...} for SIMPLE_RADIAL
    timings: dict = field(default_factory=dict)


def import_pycolmap():
    """pycolmap, or SfmUnavailable with the install line."""
    try:
        import pycolmap
    except ImportError:  # ModuleNotFoundError, or a broken wheel
        raise SfmUnavailable(f"pycolmap is not installed. Fix: {SFM_INSTALL}, or use --method landmarks (the "
                             "cameras from the face).") from None
    return pycolmap


@contextmanager
def _token(pycolmap, cancel):
    """pycolmap's CancellationToken, cancelled as soon as our cancel event is set (a watcher thread), so a long
    extraction or mapping stops early: pycolmap then raises InterruptedError, which becomes our Cancelled."""
    tok = pycolmap.CancellationToken()
    if cancel is None:
        yield tok
        return
    done = threading.Event()

    def watch():
        while not done.is_set():
            if cancel.wait(0.2):
                tok.cancel()
                return

    th = threading.Thread(target=watch, daemon=True)
    th.start()
    try:
        yield tok
    except InterruptedError:
        if cancel.is_set():
            raise Cancelled() from None
        raise
    finally:
        done.set()
        th.join()


def run_sfm(folder: Path, names: list[str], width: int, height: int, settings: SfmSettings | None = None,
            progress=None, cancel=None, log=print) -> SfmResult:
    """Pose the frames `names` (file paths "image/..." of the capture `folder`, one size) by SfM.

    progress(stage, i, n) with stage "SfM features", "SfM matching", "SfM mapping"; cancel: a threading.Event."""
    st = settings or SfmSettings()
    if st.camera_model not in CAMERA_MODELS:
        raise SettingsError(f"--camera-model {st.camera_model}: use one of {', '.join(CAMERA_MODELS)}.")
    pycolmap = import_pycolmap()
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = int(pycolmap.logging.Level.ERROR)  # COLMAP logs every step (and warns of RAM)
    try:
        return _run(pycolmap, Path(folder), names, width, height, st, progress, cancel, log)
    finally:
        pycolmap.logging.minloglevel = level


def _run(pycolmap, folder: Path, names, width, height, st: SfmSettings, progress, cancel, log) -> SfmResult:
    from .importers import import_colmap

    image_dir = folder / "image"
    files = [n.split("/", 1)[1] for n in names]
    timings = {}

    def report(stage, i, n):
        if progress is not None:
            progress(stage, i, n)

    with tempfile.TemporaryDirectory(prefix="dora_sfm_") as tmp:
        ws = Path(tmp)
        db = ws / "database.db"
        t = time.perf_counter()
        report("SfM features", 0, len(files))
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = st.camera_model
        ext = pycolmap.FeatureExtractionOptions()
        ext.num_threads = st.threads
        ext.sift.max_num_features = st.max_features
        check_cancel(cancel)
        with _token(pycolmap, cancel) as tok:
            pycolmap.extract_features(db, image_dir, image_names=files, camera_mode=pycolmap.CameraMode.SINGLE,
                                      reader_options=reader, extraction_options=ext, device=pycolmap.Device.cpu,
                                      cancellation_token=tok)
        check_cancel(cancel)
        timings["features_s"] = time.perf_counter() - t
        report("SfM features", len(files), len(files))

        t = time.perf_counter()
        report("SfM matching", 0, 1)
        mopt = pycolmap.FeatureMatchingOptions()
        mopt.num_threads = st.solve_threads
        with _token(pycolmap, cancel) as tok:
            if len(files) <= st.exhaustive_max:
                pycolmap.match_exhaustive(db, matching_options=mopt, device=pycolmap.Device.cpu, cancellation_token=tok)
                matching = "exhaustive"
            else:
                pair = pycolmap.SequentialPairingOptions()
                pair.overlap = st.sequential_overlap
                pycolmap.match_sequential(db, matching_options=mopt, pairing_options=pair, device=pycolmap.Device.cpu,
                                          cancellation_token=tok)
                matching = f"sequential (overlap {st.sequential_overlap})"
        check_cancel(cancel)
        timings["matching_s"] = time.perf_counter() - t
        report("SfM matching", 1, 1)

        t = time.perf_counter()
        opts = pycolmap.IncrementalPipelineOptions()
        opts.num_threads = st.solve_threads
        opts.random_seed = st.seed
        opts.mapper.random_seed = st.seed
        opts.extract_colors = False
        if st.camera_model == "SIMPLE_PINHOLE":
            opts.ba_refine_extra_params = False
        (ws / "sparse").mkdir()
        registered = [0]

        def next_image():
            registered[0] += 1
            report("SfM mapping", min(registered[0], len(files)), len(files))

        report("SfM mapping", 0, len(files))
        with _token(pycolmap, cancel) as tok:
            models = pycolmap.incremental_mapping(db, image_dir, ws / "sparse", opts, next_image_callback=next_image,
                                                  cancellation_token=tok)
        check_cancel(cancel)
        timings["mapping_s"] = time.perf_counter() - t
        sizes = sorted((r.num_reg_images() for r in models.values()), reverse=True)
        timings["matching"] = matching
        rec = max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D())) if models else None
        reg = sorted(f"image/{im.name}" for im in rec.images.values() if im.has_pose) if rec is not None else []
        if len(reg) < st.min_frames:
            return SfmResult(registered=reg, camera={}, frames=[], unregistered=[n for n in names if n not in reg],
                             residual_px={}, points=0 if rec is None else rec.num_points3D(), models=sizes,
                             undistorted=False, timings=timings)

        t = time.perf_counter()
        cam = next(iter(rec.cameras.values()))
        distortion, undistorted = {}, False
        if st.camera_model == "SIMPLE_RADIAL":
            k1 = float(cam.params[3])
            r = math.hypot(width / 2, height / 2) / float(cam.params[0])  # the corner, normalised
            corner = float(cam.params[0]) * r * abs(k1) * r * r
            distortion = {"k1": k1, "corner_px": corner}
            undistorted = corner > st.max_distortion_px
        residual = _residuals(rec)
        if undistorted:
            with _token(pycolmap, cancel) as tok:
                pycolmap.undistort_images(ws / "undistorted", _write(rec, ws / "distorted"),
                                          image_dir, cancellation_token=tok)
            check_cancel(cancel)
            imp = import_colmap(ws / "undistorted" / "sparse", ws / "undistorted" / "images")
            _replace_frames(folder, imp, log)
        else:
            if st.camera_model == "SIMPLE_RADIAL":  # k1 negligible: the pinhole part of the camera
                cam.model = pycolmap.CameraModelId.SIMPLE_PINHOLE
                cam.params = [float(cam.params[0]), float(cam.params[1]), float(cam.params[2])]
            model_dir = ws / "model"
            model_dir.mkdir()
            rec.write_text(model_dir)
            imp = import_colmap(model_dir, image_dir)
        timings["conversion_s"] = time.perf_counter() - t
    c2w = _nominal_world([c.c2w for c in imp.cameras])
    frames = [{"file_path": f"image/{Path(n).name}", "transform_matrix": m.tolist()} for n, m in zip(imp.names, c2w)]
    posed = {f["file_path"] for f in frames}
    return SfmResult(registered=reg, camera=imp.cameras[0].to_json(),
                     frames=sorted(frames, key=lambda f: f["file_path"]),
                     unregistered=[n for n in names if n not in posed],
                     residual_px={f"image/{k}": v for k, v in residual.items()}, points=rec.num_points3D(),
                     models=sizes, undistorted=undistorted, distortion=distortion, timings=timings)


def _write(rec, path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    rec.write(path)
    return path


def _residuals(rec) -> dict:
    """Image name -> mean reprojection error (px) of its features that have a 3D point."""
    out = {}
    for im in rec.images.values():
        if not im.has_pose:
            continue
        errs = []
        for p in im.points2D:
            if p.has_point3D():
                uv = im.project_point(rec.points3D[p.point3D_id].xyz)
                if uv is not None:
                    errs.append(float(np.hypot(*(np.asarray(uv) - np.asarray(p.xy)))))
        out[im.name] = float(np.mean(errs)) if errs else float("nan")
    return out


def _replace_frames(folder: Path, imp, log) -> None:
    """Put the undistorted frames into image/, the originals into image_distorted/ (kept, never overwritten: an
    existing image_distorted/ is refused earlier by calibrate). A landmarks.json of the distorted frames is moved
    aside too (landmarks_distorted.json), so no later stage reuses it."""
    src = folder / "image"
    keep = folder / "image_distorted"
    shutil.move(str(src), str(keep))
    src.mkdir()
    for name, path in zip(imp.names, imp.images):
        shutil.copyfile(path, src / Path(name).name)
    if (folder / "landmarks.json").is_file():
        (folder / "landmarks.json").replace(folder / "landmarks_distorted.json")
    log(f"  undistorted the frames into {src} (the originals are in {keep})")


def convergence_point(c2w: list[np.ndarray]) -> np.ndarray:
    """The point nearest, in least squares, to every camera's optical axis (the face the sweep looks at)."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for m in c2w:
        d = -m[:3, 2] / np.linalg.norm(m[:3, 2])  # our cameras look along -Z
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ m[:3, 3]
    return np.linalg.lstsq(A, b, rcond=None)[0]


def _nominal_world(c2w: list[np.ndarray]) -> list[np.ndarray]:
    """The cameras in the nominal world of the module docstring: a similarity applied to every pose."""
    c2w = [np.asarray(m, dtype=np.float64) for m in c2w]
    p = convergence_point(c2w) if len(c2w) >= 2 else c2w[0][:3, 3] - c2w[0][:3, 2]
    pos = np.array([m[:3, 3] for m in c2w]) - p
    s = NOMINAL_DISTANCE_CM / max(float(np.median(np.linalg.norm(pos, axis=1))), 1e-12)
    up = np.mean([m[:3, 1] for m in c2w], 0)
    up /= np.linalg.norm(up)
    fwd = pos.mean(0) - up * (pos.mean(0) @ up)
    if np.linalg.norm(fwd) < 1e-9:  # cameras all round: any direction across up
        fwd = np.cross(up, [1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.cross(up, [0.0, 1.0, 0.0])
    fwd /= np.linalg.norm(fwd)
    R = np.stack([np.cross(up, fwd), up, fwd])  # rows: the new x, y, z axes in the old world
    out = []
    for m in c2w:
        n = np.eye(4)
        n[:3, :3] = R @ m[:3, :3]
        n[:3, 3] = s * R @ (m[:3, 3] - p)
        out.append(n)
    return out

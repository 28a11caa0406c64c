"""`dora capture VIDEO OUT`: a phone video to a capture folder in one go.

Stages: frames (video.py) -> cameras (calibrate.py, `--method auto`: SfM when pycolmap registers at least half
the frames, else from the face landmarks) -> registered mesh and masks (register.py; landmark cameras are in the
template's centimetres, so `--keep-scale`; SfM cameras have a nominal scale only, so the scale comes from the
template, or from --ipd) -> lighting.json. The flash is unknown unless
given (`flash`): lighting.json then holds only the contract's constants, and `dora reconstruct` estimates
the flash and the ambient SH from the frames.

Everything is written into a staging folder next to OUT (`.OUT.dora_staging_<pid>`), renamed to OUT only
when every stage has passed; a failed or cancelled run removes it, so a folder named OUT is always a
whole capture. An existing non-empty OUT is refused unless `force` (then replaced, at the end).
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from ..capture import Lighting, load_capture
from ..errors import DoraError, SettingsError, check_cancel
from ..fileio import read_json, write_json
from ..results import Progress

STAGES = ("frames", "cameras", "register", "lighting")


@dataclass
class CaptureConfig:
    video: Path
    out: Path
    count: int = 24  # frames kept from the video
    force: bool = False  # replace a non-empty OUT
    flash: float | None = None  # known flash intensity (lighting.json's flash_intensity, grey); None: estimated
    focal: float | None = None  # pixels, when known; None: fitted with the poses
    ipd_mm: float | None = None  # measured inter-pupillary distance: sets the metric scale
    ict_dir: Path | None = None


def check_out(out: Path, force: bool) -> None:
    """Refuse, before any work, an OUT that is a file, or a non-empty folder without force."""
    if out.exists() and not out.is_dir():
        raise SettingsError(f"{out} is a file. Fix: give the name of a capture folder to create.")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise SettingsError(f"{out} is not empty. Fix: choose a new folder, or pass --force to replace it "
                            "(its files are deleted).")


def check_dependencies() -> None:
    """PyAV and MediaPipe (the capture extra), before any work: one line that says how to install them."""
    import importlib

    for module, what in (("av", "reading the video needs PyAV"), ("mediapipe", "the face landmarks need MediaPipe "
                                                                                "0.10.14")):
        try:
            importlib.import_module(module)
        except ImportError:
            raise SettingsError(f"dora capture: {what}, which is not installed. Fix: pip install "
                                "'dora-face[capture]' (in Blender: Install Dependencies).") from None


def capture_from_video(cfg: CaptureConfig, progress=None, cancel=None, log=print) -> dict:
    """Run the stages into a staging folder and publish it as cfg.out. progress: called with core.results.Progress
    (stage, step, total, message); it may raise (Cancelled) to stop; cancel: a threading.Event."""
    from .calibrate import CalibrateConfig, calibrate
    from .register import RegisterConfig, register
    from .video import extract_frames

    out = Path(cfg.out)
    if cfg.flash is not None and not cfg.flash > 0:
        raise SettingsError(f"--flash {cfg.flash}: the flash intensity is a positive number (lighting.json's "
                            "flash_intensity, e.g. 2500).")
    check_out(out, cfg.force)
    check_dependencies()
    t_start = time.perf_counter()
    timings: dict[str, float] = {}

    def report(stage: str, i: int, n: int, msg: str = "") -> None:
        k = STAGES.index(stage) + 1
        if progress is not None:
            progress(Progress(stage=stage, step=i, total=n, elapsed=time.perf_counter() - t_start,
                              message=f"{k}/{len(STAGES)} {stage}{': ' + msg if msg else ''}"))
        check_cancel(cancel)

    out.parent.mkdir(parents=True, exist_ok=True)
    stage_dir = out.parent / f".{out.name}.dora_staging_{os.getpid()}"
    shutil.rmtree(stage_dir, ignore_errors=True)
    stage_dir.mkdir()
    inner_log = log

    def log(msg: str) -> None:  # name files as they will be, not in the staging folder
        inner_log(msg.replace(str(stage_dir), str(out)))

    try:
        t = time.perf_counter()
        report("frames", 0, 0, "reading the video")
        ch = extract_frames(cfg.video, stage_dir, cfg.count, progress=lambda i, n: report("frames", i, n))
        timings["frames_s"] = time.perf_counter() - t

        t = time.perf_counter()
        cal = calibrate(CalibrateConfig(capture=stage_dir, focal=cfg.focal, method="auto", ict_dir=cfg.ict_dir),
                        log=log, progress=lambda st, i, n: report("cameras", i, n, st), cancel=cancel)
        timings["cameras_s"] = time.perf_counter() - t

        t = time.perf_counter()
        report("register", 0, 1, "fitting the face")
        metric = cal["method"] == "landmarks"  # SfM's world has a nominal scale: register fixes it
        reg = register(RegisterConfig(capture=stage_dir, ipd_mm=cfg.ipd_mm, keep_scale=metric and cfg.ipd_mm is None,
                                      ict_dir=cfg.ict_dir), log=lambda m: report("register", 0, 1, m.strip()),
                       progress=lambda st, i, n: report("register", i, n, st), cancel=cancel)
        timings["register_s"] = time.perf_counter() - t

        report("lighting", 0, 1)
        lt = Lighting(flash_intensity=None if cfg.flash is None else [cfg.flash] * 3)
        write_json(stage_dir / "lighting.json", lt.to_json())
        load_capture(stage_dir, ict_dir=cfg.ict_dir)  # what `dora reconstruct` will read: it must load
        timings["total_s"] = time.perf_counter() - t_start
        summary = {"video": str(cfg.video), "video_frames": ch.n_frames, "frames_kept": len(ch.kept),
                   "cameras": cal["method"], "frames_posed": cal["frames_posed"],
                   "sfm_registered": (cal.get("sfm_run") or {}).get("registered"),
                   "frames_registered": reg["frames_used"],
                   "focal_px": cal["focal_px"], "calibration_residual_px": cal["residual_px"]["median"],
                   "registration_residual_px": reg["residual_px"]["median"], "sfm": cal["sfm"],
                   "scale": reg["scale_source"],
                   "flash": "given" if cfg.flash is not None else "estimated by dora reconstruct",
                   "timings": timings}
        write_json(stage_dir / "capture.json", summary)
        for name in ("calibration.json", "registration.json", "frames.json"):  # paths as they will be after the rename
            if (stage_dir / name).is_file():
                write_json(stage_dir / name, _renamed(read_json(stage_dir / name), str(stage_dir), str(out)))
        report("lighting", 1, 1, "publishing")
        _publish(stage_dir, out)
    except DoraError as e:
        shutil.rmtree(stage_dir, ignore_errors=True)
        e.args = (str(e).replace(str(stage_dir), str(out)) + f" (nothing was written to {out})",)
        raise
    except BaseException:
        shutil.rmtree(stage_dir, ignore_errors=True)
        raise
    return summary | {"out": str(out)}


def _renamed(data, old: str, new: str):
    """A JSON value with `old` replaced by `new` in every string."""
    if isinstance(data, str):
        return data.replace(old, new)
    if isinstance(data, list):
        return [_renamed(v, old, new) for v in data]
    if isinstance(data, dict):
        return {k: _renamed(v, old, new) for k, v in data.items()}
    return data


def _publish(stage_dir: Path, out: Path) -> None:
    """Rename the staging folder to OUT; an existing OUT (force, or empty) goes aside first, then is removed."""
    old = None
    if out.exists():
        old = out.parent / f".{out.name}.dora_previous_{os.getpid()}"
        shutil.rmtree(old, ignore_errors=True)
        os.replace(out, old)
    try:
        os.replace(stage_dir, out)
    except BaseException:
        if old is not None:
            os.replace(old, out)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)

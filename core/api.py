"""The one job contract: every long entry of the engine, shared by the CLI, the batch script and the Blender side.

    result = reconstruct(ReconstructConfig(capture=..., out=...), progress=fn, cancel=event)
    result = cameras(CalibrateConfig(capture=...), progress=fn, cancel=event)
    ...

Every entry takes its typed settings (a dataclass), `progress` and `cancel`, and returns a typed result or
raises a `errors.DoraError` (a user mistake, with a clear one-line message; `errors.Cancelled` when cancelled):

- `progress` receives a `Progress` (core/results.py): its stage, step / total (`.fraction` in [0, 1]), message
  and, where the job has one, a preview picture; called from the job's thread, so a UI hands it on to its own.
- `cancel` is a threading.Event, checked at least once per step (and at every progress report); when set the
  entry raises `Cancelled`, and a job that writes a folder leaves no partial result behind.

| entry | settings | result | engine |
|---|---|---|---|
| reconstruct | ReconstructConfig | ReconstructResult | core/reconstruct/pipeline.py |
| capture | CaptureConfig | CaptureResult | core/registration/pipeline.py (video -> capture folder) |
| cameras | CalibrateConfig | CamerasResult | core/registration/calibrate.py |
| register | RegisterConfig | RegisterResult | core/registration/register.py |
| import_prior | ImportPriorConfig | ImportPriorResult | core/prior/import_prior.py |
| synth | SynthJobConfig | SynthResult | core/synth.py |
| make_dataset | DatasetConfig | DatasetResult | training/procedural.py (source checkouts only) |

Each entry imports its engine only when called (importing this module stays light: no torch).
"""

from __future__ import annotations

import importlib
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from .errors import DoraError, check_cancel
# The types live below the engine (results.py, settings.py: both torch-free) so that the engine never imports
# this front door; re-exported here for the callers of the one entry.
from .results import Progress, ProgressFn, ReconstructResult  # noqa: F401
from .settings import (DEFAULT_DPS_STEPS, DEFAULT_OPTIMIZE_STEPS, DEFAULT_ROUGHNESS, DEFAULT_ZETA,  # noqa: F401
                       DEMO_PRIOR, OUTPUT_FILES, ReconstructConfig)

if TYPE_CHECKING:
    from .registration.calibrate import CalibrateConfig
    from .registration.pipeline import CaptureConfig
    from .registration.register import RegisterConfig
    from .synth import SynthConfig


def _reporter(progress: ProgressFn | None, cancel: threading.Event | None):
    """report(stage, step, total, message=""): a Progress to the callback, after the cancel check."""
    def report(stage: str, step: int, total: int, message: str = "") -> None:
        check_cancel(cancel)
        if progress is not None:
            progress(Progress(stage=stage, step=step, total=total, message=message))
    return report


# ============================================================================ reconstruct


def reconstruct(config: ReconstructConfig, progress: ProgressFn | None = None,
                cancel: threading.Event | None = None) -> ReconstructResult:
    """Run a reconstruction; see core/reconstruct/pipeline.py. Imports torch on first use."""
    from .reconstruct.pipeline import reconstruct as _run

    return _run(config, progress, cancel)


# ============================================================================ from frames to a capture


@dataclass
class CaptureResult:
    out: Path  # the capture folder
    report: dict = field(default_factory=dict)


@dataclass
class CamerasResult:
    capture: Path
    report: dict = field(default_factory=dict)  # calibration.json's content


@dataclass
class RegisterResult:
    capture: Path
    report: dict = field(default_factory=dict)


def capture(config: CaptureConfig, progress: ProgressFn | None = None, cancel: threading.Event | None = None,
            log=print) -> CaptureResult:
    """A phone video -> a capture folder (frames, cameras, registered mesh, lighting.json), all or nothing."""
    from .registration.pipeline import capture_from_video

    rep = capture_from_video(config, progress=progress, cancel=cancel, log=log)
    return CaptureResult(Path(config.out), rep)


def cameras(config: CalibrateConfig, progress: ProgressFn | None = None, cancel: threading.Event | None = None,
            log=print) -> CamerasResult:
    """The frames of CAPTURE/image/ -> CAPTURE/transforms.json (SfM, or the face landmarks)."""
    from .registration.calibrate import calibrate

    report = _reporter(progress, cancel)
    rep = calibrate(config, log=log, progress=lambda st, i, n: report(st, i, n), cancel=cancel)
    return CamerasResult(Path(config.capture), rep)


def register(config: RegisterConfig, progress: ProgressFn | None = None, cancel: threading.Event | None = None,
             log=print) -> RegisterResult:
    """Landmarks -> the ICT identity fit -> refinement -> mesh.obj and masks in CAPTURE."""
    from .registration.register import register as _register

    report = _reporter(progress, cancel)
    rep = _register(config, log=log, progress=lambda st, i, n: report(st, i, n), cancel=cancel)
    return RegisterResult(Path(config.capture), rep)


# ============================================================================ priors, synthetic data


@dataclass
class ImportPriorConfig:
    src: Path  # a WildCap prior folder (config.json, ckpt.pth)
    out: Path  # the .safetensors to write
    map_resolution: int = 1024
    window: int | None = None
    normal_flip_y: bool = False


@dataclass
class ImportPriorResult:
    path: Path


def import_prior(config: ImportPriorConfig, progress: ProgressFn | None = None,
                 cancel: threading.Event | None = None) -> ImportPriorResult:
    """Convert an external prior (core/prior/import_prior.py); progress in tenths of the work."""
    from .prior.import_prior import import_prior as _import

    report = _reporter(progress, cancel)
    out = _import(config.src, config.out, map_resolution=config.map_resolution, window=config.window,
                  normal_flip_y=config.normal_flip_y, progress=lambda stage, frac: report(
                      "import", round(10 * frac), 10, stage))
    return ImportPriorResult(Path(out))


@dataclass
class SynthJobConfig:
    out: Path
    synth: SynthConfig | None = None  # None: core.synth.SynthConfig()'s defaults
    force: bool = False
    ict_dir: Path | None = None  # the ICT template folder (None: the usual lookup, core/mesh.py ict_dir)


@dataclass
class SynthResult:
    out: Path


def synth(config: SynthJobConfig, progress: ProgressFn | None = None,
          cancel: threading.Event | None = None) -> SynthResult:
    """A synthetic capture folder with its ground truth (core/synth.py)."""
    from .mesh import load_template
    from .synth import make_synthetic_capture

    report = _reporter(progress, cancel)
    out = make_synthetic_capture(config.out, config.synth, load_template(config.ict_dir), force=config.force,
                                 progress=lambda i, n, msg: report("synth", i, n, msg))
    return SynthResult(Path(out))


@dataclass
class DatasetConfig:
    out: Path
    n: int
    resolution: int = 1024
    seed: int = 0
    force: bool = False
    variant: str = "demo"


@dataclass
class DatasetResult:
    subjects: list[Path]


def make_dataset(config: DatasetConfig, progress: ProgressFn | None = None,
                 cancel: threading.Event | None = None) -> DatasetResult:
    """Procedural training subjects (training/procedural.py, outside the extension zip: imported by name, as the
    CLI's training commands are, so that core never imports training/)."""
    root = __package__.rpartition(".")[0]
    try:
        procedural = importlib.import_module(f"{root}.training.procedural")
    except ModuleNotFoundError as e:
        if e.name not in (f"{root}.training", f"{root}.training.procedural"):
            raise
        raise DoraError("make-dataset: the training package is not installed here (the Blender extension ships "
                        "without it). Fix: run it from a source checkout (pip install -e .).") from None
    report = _reporter(progress, cancel)
    folders = procedural.write_dataset(config.out, config.n, resolution=config.resolution, seed=config.seed,
                                       force=config.force, progress=False, variant=config.variant,
                                       on_subject=lambda k, n: report("make-dataset", k, n, f"subject {k + 1}/{n}"))
    if progress is not None:
        progress(Progress(stage="make-dataset", step=config.n, total=config.n, message="done"))
    return DatasetResult(list(folders))

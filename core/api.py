"""The one typed entry into the reconstruction, shared by the CLI, the batch script and the Blender operator.

    result = reconstruct(ReconstructConfig(capture=..., out=...), progress=fn, cancel=event)

`progress` receives a `Progress` after every stage and sampling step (from the
calling thread); `cancel` is a threading.Event, checked at least once per step;
when set, `reconstruct` raises `errors.Cancelled` and leaves no final files
behind. User mistakes raise `errors.DoraError` subclasses with a clear message.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

# The shipped demo prior (trained by `dora train-prior` on procedural skin; see docs/prior.md). Defined here,
# in a module without torch, so the Blender preferences can show it without importing torch.
DEMO_PRIOR = Path(__file__).resolve().parent / "prior" / "weights" / "demo_prior.safetensors"

# zeta', the guidance strength (zeta_t = zeta' / sqrt(L_pho)), for every front end. The paper's 1 goes with its
# 1000 sampling steps; at our 50, the sweep 1 / 3 / 10 / 30 on the demo subject gave held-out PSNR 39.4 / 40.2 /
# 37.1 / 30.8 dB (docs/reconstruction.md), so 3.
DEFAULT_ZETA = 3.0


@dataclass
class ReconstructConfig:
    capture: Path
    out: Path
    prior: Path | None = None  # None: the shipped demo prior
    resolution: int | None = None  # None: the prior's map resolution
    method: str = "dps"  # "dps" | "optimize"
    guidance: str = "dps"  # "dps" (through the denoiser) | "x0" (gradient w.r.t. x0_hat only)
    steps: int | None = None  # None: the method's default
    patch: int | None = None  # p; None: chosen default
    pad: int | None = None  # p_pad; None: chosen default
    zeta: float = DEFAULT_ZETA  # zeta' (step size zeta_t = zeta' / sqrt(L_pho))
    views: int = 20  # V training views, sampled uniformly
    holdout: int = 0  # K frames left out for evaluation
    no_overlap: bool = False
    blend: str = "feather"  # "feather" (weighted overlaps) | "mean" (the paper's binary masks)
    seed: int = 0
    device: str = "cpu"  # "cpu" | "cuda"
    threads: int | None = None  # CPU threads for torch; None: torch's default
    force: bool = False  # overwrite a non-empty output folder
    ict_dir: Path | None = None  # None: $DORA_ICT_DIR or ../shared/ict
    preview_every: int = 5  # steps between live previews (0: none)
    cache_dir: Path | None = None  # G-buffer cache root; None: $DORA_CACHE_DIR or $XDG_CACHE_HOME/dora-face


@dataclass
class Progress:
    stage: str  # "load" | "raster" | "lighting" | "sample" | "write" | "done"
    step: int = 0
    total: int = 0
    message: str = ""
    loss: float | None = None
    elapsed: float = 0.0
    eta: float | None = None
    preview: np.ndarray | None = None  # uint8 [h, w, 3] sRGB preview of the current diffuse estimate


@dataclass
class ReconstructResult:
    out_dir: Path
    files: dict[str, Path] = field(default_factory=dict)  # e.g. "diffuse_albedo.png" -> path
    report: dict = field(default_factory=dict)
    lighting: dict = field(default_factory=dict)


ProgressFn = Callable[[Progress], None]


def reconstruct(config: ReconstructConfig, progress: ProgressFn | None = None,
                cancel: threading.Event | None = None) -> ReconstructResult:
    """Run a reconstruction; see core/reconstruct.py. Imports torch on first use."""
    from .reconstruct import reconstruct as _run

    return _run(config, progress, cancel)

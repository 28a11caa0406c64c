"""What a reconstruction reports while it runs (`Progress`) and what it returns (`ReconstructResult`).

Torch-free and below the engine, so core/reconstruct/ can build them without importing core/api.py (which
imports the engine): no import circle. core.api re-exports both.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable

if TYPE_CHECKING:
    import numpy as np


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

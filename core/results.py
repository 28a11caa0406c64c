"""What a job reports while it runs (`Progress`, for every entry of core/api.py) and what a reconstruction
returns (`ReconstructResult`).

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
    stage: str  # reconstruct: "load" | "raster" | "lighting" | "sample" | "write" | "done"; other jobs: core/api.py
    step: int = 0
    total: int = 0
    message: str = ""
    loss: float | None = None
    elapsed: float = 0.0
    eta: float | None = None
    preview: np.ndarray | None = None  # uint8 [h, w, 3] sRGB preview of the current diffuse estimate

    @property
    def fraction(self) -> float:
        """step / total in [0, 1] (0 while the total is unknown): every job's progress in one number."""
        return min(max(self.step / self.total, 0.0), 1.0) if self.total else 0.0


@dataclass
class ReconstructResult:
    out_dir: Path
    files: dict[str, Path] = field(default_factory=dict)  # e.g. "diffuse_albedo.png" -> path
    report: dict = field(default_factory=dict)
    lighting: dict = field(default_factory=dict)


ProgressFn = Callable[[Progress], None]

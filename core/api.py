"""The one typed entry into the reconstruction, shared by the CLI, the batch script and the Blender operator.

    result = reconstruct(ReconstructConfig(capture=..., out=...), progress=fn, cancel=event)

`progress` receives a `Progress` after every stage and sampling step (from the
calling thread); `cancel` is a threading.Event, checked at least once per step;
when set, `reconstruct` raises `errors.Cancelled` and leaves no final files
behind. User mistakes raise `errors.DoraError` subclasses with a clear message.
"""

from __future__ import annotations

import threading

# The types live below the engine (results.py, settings.py: both torch-free) so that the engine never imports
# this front door; re-exported here for the callers of the one entry.
from .results import Progress, ProgressFn, ReconstructResult  # noqa: F401
from .settings import (DEFAULT_DPS_STEPS, DEFAULT_OPTIMIZE_STEPS, DEFAULT_ROUGHNESS, DEFAULT_ZETA,  # noqa: F401
                       DEMO_PRIOR, OUTPUT_FILES, ReconstructConfig)


def reconstruct(config: ReconstructConfig, progress: ProgressFn | None = None,
                cancel: threading.Event | None = None) -> ReconstructResult:
    """Run a reconstruction; see core/reconstruct/pipeline.py. Imports torch on first use."""
    from .reconstruct.pipeline import reconstruct as _run

    return _run(config, progress, cancel)

"""The reconstruction engine (imports torch). One job per module:

    pipeline.py   reconstruct(): load, rasterize, lighting, sample, write (the engine behind core.api)
    lighting.py   estimate_lighting(): what lighting.json lacks, fitted to the frames
    baseline.py   optimize_maps(): the prior-free baseline
    fit.py        the one Adam + cosine loop both fits use
    preview.py    live previews, re-renders, preview.png
    publish.py    staging folder -> output folder, all or nothing
    command.py    `dora reconstruct` over core.api (not imported here: core/cli.py loads it by name)

The settings (ReconstructConfig, defaults, the output file table) live in core/settings.py.
"""

from ..settings import DEFAULT_DPS_STEPS, DEFAULT_OPTIMIZE_STEPS, OUTPUT_FILES, default_tiling  # noqa: F401
from .baseline import optimize_maps  # noqa: F401
from .lighting import estimate_lighting  # noqa: F401
from .pipeline import _bf16_helps, _load_checked_prior, reconstruct  # noqa: F401
from .preview import render_views, write_preview  # noqa: F401

"""Skin masks from the registered mesh: the pixels where the mesh's visible surface is facial skin.

Per view: rasterize the mesh with depth testing (so occluded surface never counts), look each covered
pixel's UV up in the ICT skin layout (the face's UV region minus the eye openings and the inner mouth,
as `dora synth` makes its true masks) and drop grazing pixels (n . v <= 0.15), where a small error of the
registered surface moves the pixel off the face. Hair, glasses or a hand in front of the face are not
detected (the mesh does not know them): masks are only as good as the registration.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..fileio import write_image_8bit
from ..raster import rasterize_view

SKIN_UV_RESOLUTION = 512
MIN_FACING = 0.15


def skin_masks(template, mesh, cameras, progress=None) -> list[np.ndarray]:
    """bool [H, W] per camera."""
    from ..synth import skin_uv_mask

    skin = skin_uv_mask(template, SKIN_UV_RESOLUTION)
    n = SKIN_UV_RESOLUTION
    out = []
    for i, cam in enumerate(cameras):
        gb = rasterize_view(mesh, cam)
        m = np.zeros(gb.height * gb.width, dtype=bool)
        iu = np.clip((gb.uv[:, 0] * n).astype(int), 0, n - 1)
        iv = np.clip(((1 - gb.uv[:, 1]) * n).astype(int), 0, n - 1)
        m[gb.pix] = skin[iv, iu] & gb.front & ((gb.normal * gb.view).sum(1) > MIN_FACING)
        out.append(m.reshape(gb.height, gb.width))
        if progress is not None:
            progress(i + 1, len(cameras))
    return out


def write_masks(folder: str | Path, frames, masks: list[np.ndarray]) -> None:
    """mask/<frame file name> (docs/capture_format.md: the frame's own name; a JPEG frame gets a JPEG mask, which
    the loader's > 127 threshold reads back exactly for a black/white image)."""
    folder = Path(folder)
    for fr, m in zip(frames, masks):
        write_image_8bit(folder / "mask" / Path(fr.image_path).name, m.astype(np.float32))

"""PNG reading and writing through bpy (row 0 = top; bpy stores the bottom row first), atomically."""

from __future__ import annotations

import os
from pathlib import Path

import bpy
import numpy as np


def umask_mode(path: Path) -> None:
    """atomic_path's temporary file is 0600; give the result the mode a plain open() would."""
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(path, 0o666 & ~mask)


def read_image_pixels(path: str | Path) -> np.ndarray:
    """float32 [H, W, C] of an image file through bpy (row 0 = top); C = 4 (RGBA)."""
    img = bpy.data.images.load(str(path), check_existing=False)
    try:
        w, h = img.size
        a = np.empty(w * h * 4, dtype=np.float32)
        img.pixels.foreach_get(a)
        return a.reshape(h, w, 4)[::-1].copy()
    finally:
        bpy.data.images.remove(img)


def write_png_bpy(path: str | Path, rgb: np.ndarray) -> Path:
    """Save float code values [H, W, 3|4] (row 0 = top) as an 8-bit PNG through bpy, atomically."""
    from ..core.fileio import atomic_path

    path = Path(path)
    h, w = rgb.shape[:2]
    rgba = np.ones((h, w, 4), dtype=np.float32)
    rgba[..., :3] = rgb[..., :3]
    img = bpy.data.images.new("DoRA sheet", width=w, height=h, alpha=False)
    try:
        img.pixels.foreach_set(rgba[::-1].ravel())
        with atomic_path(path) as tmp:
            img.filepath_raw = str(tmp)
            img.file_format = "PNG"
            img.save()
        umask_mode(path)
    finally:
        bpy.data.images.remove(img)
    return path

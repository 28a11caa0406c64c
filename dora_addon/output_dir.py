"""Where the maps go when the panel's Output is empty (the one place that decides it)."""

from __future__ import annotations

import tempfile
from pathlib import Path

import bpy


def default_output_dir(settings) -> Path:
    """The maps folder: the setting, else dora_maps next to the .blend, else inside the capture folder."""
    if settings.output_dir:
        return Path(bpy.path.abspath(settings.output_dir))
    if bpy.data.filepath:
        return Path(bpy.data.filepath).parent / "dora_maps"
    if settings.capture_dir:
        return Path(bpy.path.abspath(settings.capture_dir)) / "dora_maps"
    return Path(tempfile.gettempdir()) / "dora_maps"

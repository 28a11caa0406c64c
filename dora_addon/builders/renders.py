"""Renders: Cycles (CPU) settings, the preview still and the HDRI turntable.

Previews are denoised with OpenImageDenoise when this Blender has it (the
bpy 4.5 module and the official builds do; `denoiser_available()`), else they
take 4x the samples: at 16 samples without a denoiser the skin is speckled.
Measured on the 96x72 test face under "courtyard", RMS error against 1024
samples: 16 plain 0.027 (0.7 s), 16 + OIDN 0.015 (1.1 s), 32 + OIDN 0.012
(1.5 s), 64 plain 0.012 (1.7 s); so 32 + OIDN.
Measurement renders (linear EXR, the consistency tests) are never denoised.
`apply_preview_settings` writes the same settings into the scene itself, so a
saved .blend renders (F12) as the previews do: Cycles, Standard view, not
EEVEE / AgX.
"""

from __future__ import annotations

import contextlib
import math
import shutil
import tempfile
from pathlib import Path

import bpy

from ...core.errors import DoraError
from .. import image_io
from . import cameras, worlds

PREVIEW_SAMPLES = 32  # with OpenImageDenoise (see above)


def denoiser_available() -> bool:
    try:
        import _cycles

        return bool(getattr(_cycles, "with_openimagedenoise", False))
    except ImportError:
        return False


@contextlib.contextmanager
def render_settings(scene, **values):
    """Set render attributes ("render.engine", "cycles.samples", ...) and restore them afterwards."""
    saved = []
    for dotted, value in values.items():
        path = dotted.replace("__", ".").split(".")
        owner = scene
        for p in path[:-1]:
            owner = getattr(owner, p)
        saved.append((owner, path[-1], getattr(owner, path[-1])))
        setattr(owner, path[-1], value)
    try:
        yield
    finally:
        for owner, attr, value in reversed(saved):
            setattr(owner, attr, value)


def look_settings(samples: int = PREVIEW_SAMPLES, denoise: bool = True) -> dict:
    """Engine, sampling and colour management of a preview (what a saved .blend keeps too)."""
    oidn = denoise and denoiser_available()
    d = {
        "render__engine": "CYCLES",
        "cycles__device": "CPU",
        "cycles__samples": int(samples) * (1 if oidn or not denoise else 4),
        "cycles__use_adaptive_sampling": False,
        "cycles__use_denoising": oidn,
        "view_settings__view_transform": "Standard",
        "view_settings__look": "None",
        "view_settings__exposure": 0.0,
        "view_settings__gamma": 1.0,
        "display_settings__display_device": "sRGB",
    }
    if oidn:
        d["cycles__denoiser"] = "OPENIMAGEDENOISE"
    return d


def cycles_settings(samples: int = PREVIEW_SAMPLES, exr: bool = False, max_bounces: int | None = None,
                    denoise: bool | None = None) -> dict:
    """All settings of one still; `denoise` None: a PNG preview is denoised, a linear EXR measurement is not."""
    d = look_settings(samples, denoise=not exr if denoise is None else denoise)
    d.update({
        "render__film_transparent": False,
        "render__image_settings__file_format": "OPEN_EXR" if exr else "PNG",
        "render__image_settings__color_depth": "32" if exr else "8",
        "render__image_settings__color_mode": "RGB",
    })
    if max_bounces is not None:
        d["cycles__max_bounces"] = int(max_bounces)
    return d


def apply_preview_settings(scene, samples: int = PREVIEW_SAMPLES) -> None:
    """Make the scene's own render settings those of the previews (kept in a saved .blend)."""
    for dotted, value in look_settings(samples).items():
        path = dotted.split("__")
        owner = scene
        for p in path[:-1]:
            owner = getattr(owner, p)
        setattr(owner, path[-1], value)


@contextlib.contextmanager
def quiet_stdout(enabled: bool = True):
    """Silence Cycles' per-tile log lines (written to fd 1 by C code) during a headless render."""
    if not enabled or not bpy.app.background:
        yield
        return
    import os
    import sys

    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def _save_render_atomic(path: Path, scene) -> None:
    from ...core.fileio import atomic_path

    with atomic_path(path) as tmp:
        bpy.data.images["Render Result"].save_render(filepath=str(tmp), scene=scene)
    image_io.umask_mode(path)


@contextlib.contextmanager
def _camera_kept(scene):
    r = scene.render
    saved = (scene.camera, r.resolution_x, r.resolution_y, r.resolution_percentage, r.pixel_aspect_x,
             r.pixel_aspect_y)
    try:
        yield
    finally:
        (scene.camera, r.resolution_x, r.resolution_y, r.resolution_percentage, r.pixel_aspect_x,
         r.pixel_aspect_y) = saved


def render_still(scene, camera, path: str | Path, *, percentage: int = 100, samples: int = PREVIEW_SAMPLES,
                 exr: bool = False, max_bounces: int | None = None, denoise: bool | None = None) -> Path:
    """Render `camera`'s view with Cycles on the CPU into `path` (PNG, or a linear float EXR), atomically."""
    path = Path(path)
    with render_settings(scene, **cycles_settings(samples, exr, max_bounces, denoise)), _camera_kept(scene):
        cameras.use_camera(scene, camera, percentage)
        with quiet_stdout():
            bpy.ops.render.render(write_still=False, scene=scene.name)
        _save_render_atomic(path, scene)
    return path


def render_turntable(scene, camera, path: str | Path, *, angles=(0.0, 90.0, 180.0, 270.0), percentage: int = 100,
                     samples: int = PREVIEW_SAMPLES) -> Path:
    """A 2x2 sheet of the face under the HDRI turned by `angles` (degrees) about the capture's up axis."""
    import numpy as np

    world = scene.world
    if world is None or not world.get("dora_world"):
        raise DoraError("Preview under HDRI first: the turntable turns the DoRA HDRI world.")
    base = float(world.get("dora_rotation", 0.0))
    strength = world.node_tree.nodes["DoRA background"].inputs["Strength"].default_value
    tiles = []
    tmpdir = Path(tempfile.mkdtemp(prefix=".dora_turntable_", dir=Path(path).parent))
    try:
        for k, a in enumerate(angles):
            worlds.set_world_values(world, strength, base + math.radians(a))
            f = render_still(scene, camera, tmpdir / f"{k}.png", percentage=percentage, samples=samples)
            tiles.append(image_io.read_image_pixels(f)[..., :3])
    finally:
        worlds.set_world_values(world, strength, base)
        shutil.rmtree(tmpdir, ignore_errors=True)
    rows = [np.concatenate(tiles[i:i + 2], axis=1) for i in range(0, len(tiles), 2)]
    if len(rows) > 1 and rows[-1].shape != rows[0].shape:
        pad = np.zeros_like(rows[0])
        pad[:, :rows[-1].shape[1]] = rows[-1]
        rows[-1] = pad
    return image_io.write_png_bpy(path, np.concatenate(rows, axis=0))

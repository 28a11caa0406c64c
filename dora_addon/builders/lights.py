"""Lights: the phone flash as Blender sees it.

Cycles' point light of power P (W) has the radiant intensity P / (4 pi) (measured in
tests/test_blender_consistency.py: a Lambertian plane under a point light reads P / (4 pi) / d^2 / pi),
and docs/capture_format.md's flash term is L / d^2 * f * cos, so P = 4 pi L.
"""

from __future__ import annotations

import math

import bpy
from mathutils import Matrix

WATTS_PER_FLASH_UNIT = 4.0 * math.pi


def flash_watts(flash_intensity) -> tuple[float, tuple[float, float, float]]:
    """(energy in W, colour) of the point light that equals the contract's RGB flash intensity L."""
    rgb = [max(float(v), 0.0) for v in flash_intensity]
    peak = max(rgb) or 1.0
    return WATTS_PER_FLASH_UNIT * peak, tuple(v / peak for v in rgb)


def setup_flash(scene, camera: bpy.types.Object, flash_intensity) -> bpy.types.Object:
    """A point light of radius 0 at the camera centre (made once, moved)."""
    light = next((o for o in bpy.data.objects if o.get("dora_role") == "flash"), None)
    if light is None:
        data = bpy.data.lights.new("DoRA Flash", "POINT")
        light = bpy.data.objects.new("DoRA Flash", data)
        light["dora_role"] = "flash"
    if light.name not in scene.collection.objects:
        scene.collection.objects.link(light)
    energy, color = flash_watts(flash_intensity)
    data = light.data
    data.energy = energy
    data.color = color
    data.shadow_soft_size = 0.0
    if hasattr(data, "use_soft_falloff"):  # 4.0+: keep the exact inverse-square law
        data.use_soft_falloff = False
    light.matrix_world = Matrix.Translation(camera.matrix_world.translation)
    return light

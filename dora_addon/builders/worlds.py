"""Worlds: the HDRI world (an Environment Texture turned to the capture's up axis) and a black world.

Where the HDRI lives in a saved .blend: Blender saves image paths relative to
the .blend, and a studio HDRI sits in Blender's install folder, so the path
("//../../usr/share/blender/...") broke as soon as the .blend or Blender moved.
A studio HDRI (100-550 KB) is therefore packed into the .blend; an HDRI file
of the user's keeps an absolute path (batch.py restores it after its save).
"""

from __future__ import annotations

from pathlib import Path

import bpy
from mathutils import Euler, Matrix, Vector

from ...core.errors import DoraError

WORLD_NAME = "DoRA HDRI"


def studio_hdri(name: str) -> Path:
    d = bpy.utils.system_resource("DATAFILES", path="studiolights/world")
    p = Path(d) / f"{name}.exr" if d else None
    if p is None or not p.is_file():
        raise DoraError(f"Blender's studio HDRI '{name}' was not found in {d}.")
    return p


def hdri_path_from_settings(settings) -> Path:
    if settings.hdri == "FILE":
        if not settings.hdri_file:
            raise DoraError("HDRI is set to File but no file is chosen. Fix: pick an .exr/.hdr file.")
        p = Path(bpy.path.abspath(settings.hdri_file))
        if not p.is_file():
            raise DoraError(f"{p}: HDRI file not found.")
        return p.resolve()
    return studio_hdri(settings.hdri)


def _is_studio(path: Path) -> bool:
    d = bpy.utils.system_resource("DATAFILES", path="studiolights/world")
    return bool(d) and path.parent == Path(d).resolve()


def load_hdri_image(path: str | Path) -> bpy.types.Image:
    """The HDRI as an image datablock: packed when it is a studio HDRI, else absolute (see the module's note)."""
    path = Path(path).resolve()
    img = bpy.data.images.load(str(path), check_existing=True)
    if _is_studio(path):
        if img.packed_file is None:
            img.pack()
    else:
        img["dora_absolute_path"] = True  # keep_hdri_paths_absolute() restores it after a relative save
    return img


def keep_hdri_paths_absolute() -> int:
    """Turn our HDRI images' paths absolute again (after `save_as_mainfile(relative_remap=True)` or `make_paths_relative`)."""
    n = 0
    for img in bpy.data.images:
        if img.get("dora_absolute_path") and img.filepath.startswith("//"):
            img.filepath = str(Path(bpy.path.abspath(img.filepath)).resolve())
            n += 1
    return n


def env_rotation(up=(0.0, 1.0, 0.0), rotation: float = 0.0) -> Euler:
    """Mapping-node rotation that turns the HDRI's +Z (sky) toward the capture's `up`, then spins it about up."""
    align = Vector(up).normalized().rotation_difference(Vector((0.0, 0.0, 1.0))).to_matrix()
    spin = Matrix.Rotation(rotation, 3, "Z")
    return (spin @ align).to_euler("XYZ")


def setup_world(scene: bpy.types.Scene, hdri: str | Path, strength: float = 1.0, rotation: float = 0.0,
                up=(0.0, 1.0, 0.0)) -> bpy.types.World:
    """Our world: [Texture Coordinate: Generated] -> [Mapping] -> [Environment Texture] -> [Background] -> [World Output]."""
    world = next((w for w in bpy.data.worlds if w.get("dora_world")), None)
    if world is None:
        world = bpy.data.worlds.new(WORLD_NAME)
        world["dora_world"] = True
    world.use_nodes = True
    nt = world.node_tree
    nt.nodes.clear()
    tc = nt.nodes.new("ShaderNodeTexCoord")
    tc.location = (-800, 0)
    mp = nt.nodes.new("ShaderNodeMapping")
    mp.name = "DoRA mapping"
    mp.vector_type = "VECTOR"
    mp.location = (-600, 0)
    env = nt.nodes.new("ShaderNodeTexEnvironment")
    env.name = "DoRA environment"
    env.location = (-350, 0)
    env.image = load_hdri_image(hdri)
    bg = nt.nodes.new("ShaderNodeBackground")
    bg.name = "DoRA background"
    bg.location = (-100, 0)
    out = nt.nodes.new("ShaderNodeOutputWorld")
    out.location = (100, 0)
    nt.links.new(tc.outputs["Generated"], mp.inputs["Vector"])
    nt.links.new(mp.outputs["Vector"], env.inputs["Vector"])
    nt.links.new(env.outputs["Color"], bg.inputs["Color"])
    nt.links.new(bg.outputs["Background"], out.inputs["Surface"])
    # A small importance map: the default one costs seconds per render for a preview.
    world.cycles.sampling_method = "MANUAL"
    world.cycles.sample_map_resolution = 256
    world["dora_up"] = list(up)
    world["dora_rotation"] = float(rotation)
    set_world_values(world, strength, rotation)
    scene.world = world
    return world


def set_world_values(world, strength: float, rotation: float) -> None:
    nt = world.node_tree
    up = tuple(world.get("dora_up", (0.0, 1.0, 0.0)))
    nt.nodes["DoRA background"].inputs["Strength"].default_value = float(strength)
    nt.nodes["DoRA mapping"].inputs["Rotation"].default_value = env_rotation(up, rotation)
    world["dora_rotation"] = float(rotation)


def update_world_settings(scene) -> None:
    """Settings callback: push strength/rotation/HDRI into our world, if the scene uses it."""
    world = scene.world
    if world is None or not world.get("dora_world") or world.node_tree is None:
        return
    s = scene.dora
    try:
        set_world_values(world, s.hdri_strength, s.hdri_rotation)
        env = world.node_tree.nodes.get("DoRA environment")
        p = hdri_path_from_settings(s)
        if env is not None and (env.image is None or Path(bpy.path.abspath(env.image.filepath)).resolve() != p.resolve()):
            env.image = load_hdri_image(p)
    except (DoraError, KeyError):
        pass  # an incomplete setting (no file chosen yet): keep the current world


def set_material_preview(context) -> int:
    """Switch every 3D viewport to Material Preview with the scene world; returns how many."""
    n = 0
    screen = getattr(context, "screen", None)
    if screen is None:
        return 0
    for area in screen.areas:
        if area.type == "VIEW_3D":
            for space in area.spaces:
                if space.type == "VIEW_3D":
                    space.shading.type = "MATERIAL"
                    space.shading.use_scene_world = True
                    n += 1
    return n


def black_world(scene) -> bpy.types.World:
    """A world that emits nothing (the flash-only comparison)."""
    world = next((w for w in bpy.data.worlds if w.get("dora_black")), None)
    if world is None:
        world = bpy.data.worlds.new("DoRA Black")
        world["dora_black"] = True
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.0
    scene.world = world
    return world

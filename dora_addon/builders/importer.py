"""A capture into the scene: its collection, the face object (meshes), one camera per frame (cameras).

Factory defaults: importing into Blender's unsaved startup scene removes its
Cube, Light and Camera, which would otherwise sit inside the face and light
the HDRI preview with 1000 W. The rule: an object is removed only while the
file has never been saved and the object is still exactly as the factory
startup file made it (name, data name, type, transform, and its data: the
8-vertex cube, the 1000 W point light, the 50 mm camera). Anything the user
made or touched, and every object of a saved file, stays.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix, Vector

from . import cameras, meshes, tagged


@dataclass
class ImportResult:
    face: bpy.types.Object
    cameras: list[bpy.types.Object] = field(default_factory=list)
    collection: bpy.types.Collection | None = None
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    removed_defaults: list[str] = field(default_factory=list)


def _collection(scene: bpy.types.Scene, name: str, capture_key: str) -> bpy.types.Collection:
    found = tagged(bpy.data.collections, "dora_capture", capture_key)
    if found:
        coll = found[0]
    else:
        coll = bpy.data.collections.new(name)
        coll["dora_capture"] = capture_key
    if coll.name not in scene.collection.children:
        scene.collection.children.link(coll)
    return coll


def import_capture(context, capture, name: str | None = None) -> ImportResult:
    """Build the face object and one camera per frame of a loaded core.capture.Capture."""
    scene = context.scene
    removed = remove_factory_defaults(scene)
    folder = Path(capture.folder).resolve()
    key = str(folder)
    base = name or folder.name or "capture"
    coll = _collection(scene, f"DoRA {base}", key)

    # The face: reuse our object, swap in a fresh mesh (the old one goes when unused).
    me = meshes.build_mesh(capture.mesh, f"{base} face")
    faces = tagged(coll.objects, "dora_role", "face")
    if faces:
        face = faces[0]
        old = face.data
        face.data = me
        if old is not None and old.users == 0:
            bpy.data.meshes.remove(old)
    else:
        face = bpy.data.objects.new(f"{base} face", me)
        face["dora_role"] = "face"
        coll.objects.link(face)
    face["dora_capture"] = key
    face.matrix_world = Matrix.Identity(4)

    for old in tagged(coll.objects, "dora_role", "camera"):
        cameras.remove_camera(old)
    lo, hi = capture.mesh.vertices.min(0), capture.mesh.vertices.max(0)
    size = float(np.linalg.norm(hi - lo)) or 1.0
    cams = []
    for fr in capture.frames:
        ob = cameras.build_frame_camera(fr, key, base, size)
        coll.objects.link(ob)
        cams.append(ob)
    if cams:
        cameras.use_camera(scene, cams[0])
    up = cameras.capture_up(cams)
    face["dora_up"] = list(up)
    return ImportResult(face=face, cameras=cams, collection=coll, up=up, removed_defaults=removed)


# ============================================================================ the factory startup objects

# name -> (type, data name, location, rotation (XYZ Euler, rad)), as Blender 4.2-4.5's factory startup file has them.
FACTORY_DEFAULTS = {
    "Cube": ("MESH", "Cube", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    "Light": ("LIGHT", "Light", (4.076245, 1.005454, 5.903862), (0.650328, 0.055217, 1.866391)),
    "Camera": ("CAMERA", "Camera", (7.358891, -6.925791, 4.958309), (1.109319, 0.0, 0.814928)),
}


def _close(a, b, tol: float = 1e-3) -> bool:
    return (Vector(a) - Vector(b)).length < tol


def is_factory_default(ob: bpy.types.Object) -> bool:
    """True when `ob` is one of the factory startup objects, untouched."""
    spec = FACTORY_DEFAULTS.get(ob.name)
    if spec is None or ob.get("dora_role") is not None:
        return False
    typ, data_name, loc, rot = spec
    if ob.type != typ or ob.data is None or ob.data.name != data_name or ob.parent is not None or ob.children:
        return False
    if not (_close(ob.location, loc) and _close(ob.rotation_euler, rot) and _close(ob.scale, (1, 1, 1))):
        return False
    if ob.animation_data is not None or len(ob.modifiers):
        return False
    d = ob.data
    if typ == "MESH":
        return len(d.vertices) == 8 and len(d.polygons) == 6 and all(abs(abs(c) - 1.0) < 1e-5
                                                                    for v in d.vertices for c in v.co)
    if typ == "LIGHT":
        return d.type == "POINT" and abs(d.energy - 1000.0) < 1e-3
    return d.type == "PERSP" and abs(d.lens - 50.0) < 1e-4


def remove_factory_defaults(scene: bpy.types.Scene) -> list[str]:
    """Remove the untouched factory Cube / Light / Camera from a never-saved file (see the module's rule)."""
    if bpy.data.filepath:
        return []
    removed = []
    for ob in [o for o in scene.objects if is_factory_default(o)]:
        data, name = ob.data, ob.name
        mats = [m for m in getattr(data, "materials", [])] if data is not None else []
        bpy.data.objects.remove(ob)
        if data is not None and data.users == 0:
            {"MESH": bpy.data.meshes, "LIGHT": bpy.data.lights, "CAMERA": bpy.data.cameras}[FACTORY_DEFAULTS[name][0]] \
                .remove(data)
        for m in mats:  # the factory "Material" the cube carried
            if m is not None and m.users == 0:
                bpy.data.materials.remove(m)
        removed.append(name)
    return removed

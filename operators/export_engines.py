"""Export for Engines: the face as glTF binary (.glb) whose specular survives the trip into a game engine.

Our material drives Principled's Specular IOR Level L with the specular map s
through a Math node (L = k s, k = SPECULAR_LEVEL_PER_S), so Blender's F0 is
0.04 * 2 L * tint = 0.08 k s at IOR 1.5. In glTF (KHR_materials_specular) the
dielectric F0 is 0.04 * specular * specularColor at the default IOR 1.5, with
`specular` = specularFactor * specularTexture.A. Blender 4.5's glTF exporter
(io_scene_gltf2/blender/exp/material/extensions/specular.py and image.py), fed
our material as it is,

- copies the *alpha* of the source image into the texture's alpha when the
  Color output is linked (an opaque PNG: a constant 1), so the importer wires
  a constant, and
- drops the factor 2 between L and glTF's specular when the socket is linked
  and the factor is 1 (it only handles factors != 1).

So the export uses a temporary copy of the material in which the map reaches
Specular IOR Level through a Separate Color node's Red output (the exporter
then writes s into the alpha of the specular texture), and afterwards sets the
factors in the .glb's JSON exactly: no specularFactor (1) and specularColorFactor
[2k, 2k, 2k], so F0 = 0.04 * s * 2k = 0.08 k s, our F0. Blender's importer maps
that back to L = 0.5 * A and tint 2k (the same F0). The user's material is not
changed.
"""

from __future__ import annotations

from pathlib import Path

import bpy

from ..core.errors import DoraError
from ..dora_addon.builders.materials import dora_material, engine_copy
from ._common import core_error
from ._glb import patch_glb_specular


def export_for_engines(context, obj, filepath: str | Path) -> dict:
    """Write obj as .glb with the specular mapped as the module docstring says; returns the specular extension."""
    path = Path(bpy.path.abspath(str(filepath)))
    if path.suffix.lower() != ".glb":
        path = path.with_suffix(".glb")
    mat = dora_material(obj)
    if mat is None:
        raise DoraError(f"{obj.name} has no DoRA material. Fix: Reconstruct Appearance or Build Material first.")
    if not path.parent.is_dir():
        raise DoraError(f"{path.parent}: the folder does not exist. Fix: choose an existing folder.")
    copy, k = engine_copy(mat)
    name = mat.name  # the glTF material keeps the user's name: the copy takes it for the export
    mat.name = name + " (kept)"
    copy.name = name
    slots = [i for i, s in enumerate(obj.material_slots) if s.material == mat]
    selected = [o for o in context.view_layer.objects if o.select_get()]
    active = context.view_layer.objects.active
    try:
        for i in slots:
            obj.material_slots[i].material = copy
        for o in selected:
            o.select_set(False)
        obj.select_set(True)
        context.view_layer.objects.active = obj
        bpy.ops.export_scene.gltf(filepath=str(path), export_format="GLB", use_selection=True,
                                  export_materials="EXPORT", export_image_format="AUTO")
    finally:
        for i in slots:
            obj.material_slots[i].material = mat
        bpy.data.materials.remove(copy)
        mat.name = name
        obj.select_set(False)
        for o in selected:
            if o.name in context.view_layer.objects:
                o.select_set(True)
        context.view_layer.objects.active = active
    return patch_glb_specular(path, name, 2.0 * k)


class DORA_OT_export_engines(bpy.types.Operator):
    """Export the face as glTF (.glb) for game engines, with the specular map in KHR_materials_specular's texture
    alpha and the factor that keeps its F0"""

    bl_idname = "dora.export_engines"
    bl_label = "Export for Engines"

    filepath: bpy.props.StringProperty(subtype="FILE_PATH", options={"SKIP_SAVE"})
    filter_glob: bpy.props.StringProperty(default="*.glb", options={"HIDDEN"})

    @classmethod
    def poll(cls, context):
        s = getattr(context.scene, "dora", None)
        if s is None or s.target is None or s.target.type != "MESH":
            cls.poll_message_set("Import the capture first (the face object is the target)")
            return False
        return True

    def invoke(self, context, event):
        if not self.filepath:
            self.filepath = bpy.path.abspath("//face.glb") if bpy.data.filepath else "face.glb"
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        if not self.filepath:
            self.report({"ERROR"}, "No file. Fix: choose where to write the .glb.")
            return {"CANCELLED"}
        try:
            ext = export_for_engines(context, context.scene.dora.target, self.filepath)
        except DoraError as e:
            self.report({"ERROR"}, core_error(e))
            return {"CANCELLED"}
        self.report({"INFO"}, f"Wrote {self.filepath} (specularColorFactor {ext['specularColorFactor'][0]:g})")
        return {"FINISHED"}


CLASSES = (DORA_OT_export_engines,)

"""Build Material: the Principled BSDF from an existing folder of maps (an earlier run, the CLI, gt/ of a synthetic capture)."""

from __future__ import annotations

import bpy

from ..core.errors import DoraError
from ..dora_addon.builders import materials
from ..dora_addon.output_dir import default_output_dir
from ._common import abspath, core_error


class DORA_OT_build_material(bpy.types.Operator):
    """Build the face material from a folder of reflectance maps"""

    bl_idname = "dora.build_material"
    bl_label = "Build Material"
    bl_options = {"REGISTER", "UNDO"}

    directory: bpy.props.StringProperty(name="Maps Folder", subtype="DIR_PATH", options={"SKIP_SAVE"},
                                        description="Folder with diffuse_albedo.png, specular_albedo.png, normal.png; "
                                                    "empty: the output folder")

    @classmethod
    def poll(cls, context):
        s = getattr(context.scene, "dora", None)
        if s is None or s.target is None or s.target.type != "MESH":
            cls.poll_message_set("Import the capture first (the face object is the target)")
            return False
        return True

    def execute(self, context):
        s = context.scene.dora
        folder = abspath(self.directory) or default_output_dir(s)
        try:
            mat = materials.build_material(s.target, folder)
        except DoraError as e:
            self.report({"ERROR"}, core_error(e))
            return {"CANCELLED"}
        self.report({"INFO"}, f"{mat.name}: maps from {folder}")
        return {"FINISHED"}


CLASSES = (DORA_OT_build_material,)

"""Show Confidence: the face shows the result's confidence map (white = confident) instead of its material, and back.

The map sits in the material beside the BSDF with its own Material Output
(dora_addon/builders/materials.py); this operator only switches which output
is active, so hiding it gives back exactly the material's look.
"""

from __future__ import annotations

import bpy

from ..dora_addon.builders import materials


def face_material(context):
    s = getattr(context.scene, "dora", None)
    return materials.face_material(s.target if s is not None else None)


class DORA_OT_show_confidence(bpy.types.Operator):
    """Show the reconstruction's confidence map on the face (white: confident, black: guessed by the prior), or hide it"""

    bl_idname = "dora.show_confidence"
    bl_label = "Show Confidence"
    bl_options = {"REGISTER", "UNDO"}

    show: bpy.props.BoolProperty(name="Show", default=True, options={"SKIP_SAVE"})

    @classmethod
    def poll(cls, context):
        if not materials.has_confidence(face_material(context)):
            cls.poll_message_set("The face's maps have no confidence.png (a result of a run that writes one)")
            return False
        return True

    def execute(self, context):
        mat = face_material(context)
        materials.show_confidence(mat, self.show)
        self.report({"INFO"}, f"{mat.name}: {'confidence map shown' if self.show else 'material shown'}")
        return {"FINISHED"}


CLASSES = (DORA_OT_show_confidence,)

"""Preview under HDRI: our world with an Environment Texture; Material Preview in the viewport, or headless a Cycles render."""

from __future__ import annotations

from pathlib import Path

import bpy

from ..core.errors import DoraError
from ..dora_addon.builders import cameras, renders, worlds
from ..dora_addon.output_dir import default_output_dir
from ._common import abspath, core_error


class DORA_OT_preview_hdri(bpy.types.Operator):
    """Light the face with an HDRI (a Blender studio HDRI or your file); headless: render a preview and a turntable"""

    bl_idname = "dora.preview_hdri"
    bl_label = "Preview under HDRI"
    bl_options = {"REGISTER", "UNDO"}

    render_path: bpy.props.StringProperty(name="Preview PNG", subtype="FILE_PATH", options={"SKIP_SAVE"},
                                          description="Headless: the preview render; empty: hdri_preview.png in the "
                                                      "output folder")
    turntable_path: bpy.props.StringProperty(name="Turntable PNG", subtype="FILE_PATH", options={"SKIP_SAVE"},
                                             description="Headless: the 2x2 sheet under four HDRI rotations; empty: "
                                                         "hdri_turntable.png in the output folder")
    render: bpy.props.BoolProperty(name="Render", default=True, options={"SKIP_SAVE"},
                                   description="Headless: render the preview PNG and the turntable")
    samples: bpy.props.IntProperty(name="Samples", default=renders.PREVIEW_SAMPLES, min=1,
                                   description="Cycles samples, denoised with OpenImageDenoise where available")
    percentage: bpy.props.IntProperty(name="Resolution %", default=50, min=1, max=100)

    @classmethod
    def poll(cls, context):
        return getattr(context.scene, "dora", None) is not None

    def execute(self, context):
        s = context.scene.dora
        target = s.target
        up = tuple(target.get("dora_up", (0.0, 1.0, 0.0))) if target is not None else (0.0, 1.0, 0.0)
        try:
            hdri = worlds.hdri_path_from_settings(s)
            worlds.setup_world(context.scene, hdri, s.hdri_strength, s.hdri_rotation, up=up)
            # The scene's own F12 settings become the previews' (Cycles, Standard, denoised), as saved.
            renders.apply_preview_settings(context.scene, self.samples)
            if not bpy.app.background:
                n = worlds.set_material_preview(context)
                self.report({"INFO"}, f"HDRI {hdri.name}; {n} viewport(s) in Material Preview")
                return {"FINISHED"}
            if not self.render:
                return {"FINISHED"}
            if target is None:
                raise DoraError("No face object to render. Fix: Import Capture first.")
            cam = cameras.face_camera(target) or context.scene.camera
            if cam is None:
                raise DoraError("No camera to render from. Fix: Import Capture (it makes one per frame).")
            out = default_output_dir(s)
            still = abspath(self.render_path) or out / "hdri_preview.png"
            sheet = abspath(self.turntable_path) or out / "hdri_turntable.png"
            renders.render_still(context.scene, cam, still, percentage=self.percentage, samples=self.samples)
            renders.render_turntable(context.scene, cam, sheet, percentage=self.percentage, samples=self.samples)
        except DoraError as e:
            self.report({"ERROR"}, core_error(e))
            return {"CANCELLED"}
        self.report({"INFO"}, f"Rendered {still} and {sheet} under {hdri.name}")
        return {"FINISHED"}


CLASSES = (DORA_OT_preview_hdri,)

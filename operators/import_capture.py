"""Import Capture: the registered face mesh (with its UVs) and one camera per frame, to check the registration."""

from __future__ import annotations

import bpy

from ..core.errors import DoraError
from ..dora_addon import deps, preferences
from ..dora_addon.builders import importer
from ._common import abspath, core_error, no_job_running


class DORA_OT_import_capture(bpy.types.Operator):
    """Import the capture's face mesh and a camera per frame (with the frame as its background image)"""

    bl_idname = "dora.import_capture"
    bl_label = "Import Capture"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        s = getattr(context.scene, "dora", None)
        if s is None or not s.capture_dir:
            cls.poll_message_set("Choose the capture folder first")
            return False
        return no_job_running(cls, "A reconstruction is running")

    def execute(self, context):
        from ..core.capture import load_capture

        s = context.scene.dora
        folder = abspath(s.capture_dir)
        prefs = preferences.get_prefs(context)
        if not deps.package_status("pillow", "PIL").found:  # the core reads frame sizes with Pillow
            self.report({"ERROR"}, "Missing Python package: pillow. Fix: Edit > Preferences > Add-ons > "
                                   "DoRA Face Capture > Install Dependencies.")
            return {"CANCELLED"}
        try:
            # Importing needs no ICT template: only the prior does. With the prior chosen and the template there,
            # a mesh that is not ICT is refused now rather than at Reconstruct; else any mesh comes in.
            strict = s.method == "dps" and preferences.ict_status(prefs.ict_dir)[0]
            capture = load_capture(folder, require_ict=strict, ict_dir=preferences.resolve_ict_dir(prefs.ict_dir))
            result = importer.import_capture(context, capture)
        except DoraError as e:
            self.report({"ERROR"}, core_error(e))
            return {"CANCELLED"}
        s.target = result.face
        context.view_layer.update()  # the removed factory objects leave the view layer's list
        for ob in context.view_layer.objects:
            if ob is not None:
                ob.select_set(False)
        if result.face.name in context.view_layer.objects:
            result.face.select_set(True)
            context.view_layer.objects.active = result.face
        removed = f"; removed the factory {', '.join(result.removed_defaults)}" if result.removed_defaults else ""
        self.report({"INFO"}, f"Imported {result.face.name} ({len(result.face.data.vertices)} vertices) and "
                              f"{len(result.cameras)} cameras from {folder}{removed}")
        return {"FINISHED"}


CLASSES = (DORA_OT_import_capture,)

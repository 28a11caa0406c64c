"""View3D > Sidebar > DoRA: capture, reconstruction (progress, cancel, live preview), HDRI preview."""

from __future__ import annotations

import bpy

from ..dora_addon import ROOT_PACKAGE, deps, jobs
from ..dora_addon.builders import materials


class _DoraPanel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "DoRA"


class DORA_PT_main(_DoraPanel, bpy.types.Panel):
    bl_label = "DoRA Face Capture"

    def draw(self, context):
        s = context.scene.dora
        col = self.layout.column()
        col.operator("dora.new_capture", icon="FILE_MOVIE")
        col.prop(s, "capture_dir")
        col.operator("dora.import_capture", icon="IMPORT")
        col.operator("dora.register_face", icon="MOD_SHRINKWRAP")
        col.operator("dora.demo_capture", icon="OUTLINER_OB_CAMERA")
        col.prop(s, "target")
        job = jobs.current()
        if job is not None and job.running and job.name == "New Capture":  # next to its button (Reconstruct shows
            st = context.window_manager.dora_job                           # every job's bar too, below)
            col.progress(factor=st.factor, text=st.message or jobs.progress_text(st))
            col.operator("dora.cancel_job", icon="CANCEL")


class DORA_PT_reconstruct(_DoraPanel, bpy.types.Panel):
    bl_label = "Reconstruct"
    bl_parent_id = "DORA_PT_main"

    def draw(self, context):
        layout = self.layout
        s = context.scene.dora
        missing = deps.missing_required()
        if missing:
            box = layout.box()
            box.label(text=f"Missing: {', '.join(missing)}", icon="ERROR")
            op = box.operator("preferences.addon_show", text="Install Dependencies ...", icon="PREFERENCES")
            op.module = ROOT_PACKAGE
        col = layout.column()
        col.prop(s, "output_dir")
        col.prop(s, "prior")
        col.prop(s, "method")
        if s.method == "dps":
            col.prop(s, "guidance")
        grid = col.grid_flow(columns=2, align=True)
        for name in ("resolution", "steps", "patch", "pad", "zeta", "views", "seed"):
            grid.prop(s, name)
        col.prop(s, "overwrite")

        st = context.window_manager.dora_job
        if st.estimate:  # the last Reconstruct's estimate (core/resources.py), made before it started
            col.label(text=st.estimate.removeprefix("estimate: ").capitalize(),
                      icon="ERROR" if st.memory_refused else "MEMORY")
        if st.memory_refused or s.force_memory:
            col.prop(s, "force_memory")
        if jobs.is_running():
            layout.progress(factor=st.factor, text=jobs.progress_text(st))
            layout.operator("dora.cancel_job", icon="CANCEL")
            img = bpy.data.images.get(st.preview_image) if st.preview_image else None
            if img is not None and img.preview is not None:
                layout.template_icon(icon_value=img.preview.icon_id, scale=8.0)
            if st.message:
                layout.label(text=st.message)
        else:
            layout.operator("dora.reconstruct_appearance", icon="SHADING_TEXTURE")
            if st.state != "IDLE":
                icon = {"DONE": "CHECKMARK", "CANCELLED": "CANCEL", "FAILED": "ERROR"}.get(st.state, "INFO")
                layout.label(text=f"{st.state.title()}: {st.message}", icon=icon)
        layout.operator("dora.build_material", icon="MATERIAL")
        mat = materials.face_material(s.target)
        if materials.has_confidence(mat):
            shown = materials.confidence_shown(mat)
            op = layout.operator("dora.show_confidence", text="Hide Confidence" if shown else "Show Confidence",
                                 icon="HIDE_OFF" if shown else "HIDE_ON", depress=shown)
            op.show = not shown


class DORA_PT_preview(_DoraPanel, bpy.types.Panel):
    bl_label = "Preview under HDRI"
    bl_parent_id = "DORA_PT_main"

    def draw(self, context):
        s = context.scene.dora
        col = self.layout.column()
        col.prop(s, "hdri")
        if s.hdri == "FILE":
            col.prop(s, "hdri_file")
        col.prop(s, "hdri_strength")
        col.prop(s, "hdri_rotation")
        col.operator("dora.preview_hdri", icon="WORLD")
        col.operator("dora.export_engines", icon="EXPORT")


CLASSES = (DORA_PT_main, DORA_PT_reconstruct, DORA_PT_preview)

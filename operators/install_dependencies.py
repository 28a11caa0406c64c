"""Install Dependencies: pip in a subprocess on a thread, into the extension's user site-packages."""

from __future__ import annotations

import bpy

from ..dora_addon import deps, preferences


def install_tick() -> float | None:
    """Timer: redraw the preferences while pip runs."""
    job = deps.current_install()
    wm = bpy.context.window_manager
    if wm is not None:
        for win in wm.windows:
            for area in win.screen.areas:
                if area.type == "PREFERENCES":
                    area.tag_redraw()
    if job is not None and job.state == "done":
        deps.probe_cuda(force=True)  # the cached "no torch" answer is stale now
    return None if job is None or job.finished else 0.5


class DORA_OT_install_dependencies(bpy.types.Operator):
    """Install torch and the other Python packages with pip into the extension's user folder (needs online access)"""

    bl_idname = "dora.install_dependencies"
    bl_label = "Install Dependencies"

    @classmethod
    def poll(cls, context):
        job = deps.current_install()
        if job is not None and not job.finished:
            cls.poll_message_set("pip is already running")
            return False
        return True

    def execute(self, context):
        if not bpy.app.online_access:
            self.report({"ERROR"}, "Online access is disabled. Fix: Preferences > System > Network > Allow Online "
                                   "Access (or start Blender with --online-mode), then install again.")
            return {"CANCELLED"}
        prefs = preferences.get_prefs(context)
        try:
            job = deps.start_install(torch_cpu_only=prefs.torch_cpu_only)
        except RuntimeError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        if bpy.app.background:
            job.thread.join()
            level = "INFO" if job.state == "done" else "ERROR"
            self.report({level}, f"pip {job.state}: {job.message}")
            return {"FINISHED"} if job.state == "done" else {"CANCELLED"}
        if not bpy.app.timers.is_registered(install_tick):
            bpy.app.timers.register(install_tick, first_interval=0.5)
        self.report({"INFO"}, "Installing dependencies in the background (see the log in the preferences)")
        return {"FINISHED"}


CLASSES = (DORA_OT_install_dependencies,)
TIMERS = (install_tick,)

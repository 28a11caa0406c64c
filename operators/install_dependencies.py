"""Install Dependencies (online), Install from Folder (offline wheels), Cancel Install, Copy Download Command:
pip in a subprocess on a thread, into the extension's user site-packages."""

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
        return _start(self, dict(torch_build=prefs.torch_build))


def _start(op, kwargs) -> set:
    try:
        job = deps.start_install(**kwargs)
    except RuntimeError as e:
        op.report({"ERROR"}, str(e))
        return {"CANCELLED"}
    if bpy.app.background:
        job.thread.join()
        level = "INFO" if job.state == "done" else ("WARNING" if job.state == "cancelled" else "ERROR")
        op.report({level}, f"pip {job.state}: {job.message}")
        return {"FINISHED"} if job.state == "done" else {"CANCELLED"}
    if not bpy.app.timers.is_registered(install_tick):
        bpy.app.timers.register(install_tick, first_interval=0.5)
    op.report({"INFO"}, "Installing dependencies in the background (see the log in the preferences)")
    return {"FINISHED"}


class DORA_OT_install_from_folder(bpy.types.Operator):
    """Install torch and the other packages offline from a folder of wheels (pip --no-index --find-links)"""

    bl_idname = "dora.install_from_folder"
    bl_label = "Install from Folder"

    directory: bpy.props.StringProperty(name="Folder of Wheels", subtype="DIR_PATH", options={"SKIP_SAVE"},
                                        description="Empty: the preference 'Folder of Wheels'")

    @classmethod
    def poll(cls, context):
        return DORA_OT_install_dependencies.poll(context)

    def execute(self, context):
        folder = self.directory or preferences.get_prefs(context).wheels_dir
        if not folder:
            self.report({"ERROR"}, "No folder of wheels. Fix: set 'Folder of Wheels' in the preferences (fill it with "
                                   "Copy Download Command's pip command on a machine with internet access).")
            return {"CANCELLED"}
        from pathlib import Path

        # Offline: no online-access check (nothing leaves the machine).
        return _start(self, dict(find_links=Path(bpy.path.abspath(folder))))


class DORA_OT_cancel_install(bpy.types.Operator):
    """Stop the running pip install"""

    bl_idname = "dora.cancel_install"
    bl_label = "Cancel Install"

    @classmethod
    def poll(cls, context):
        job = deps.current_install()
        return job is not None and not job.finished

    def execute(self, context):
        job = deps.current_install()
        job.cancel()
        self.report({"WARNING"}, "Cancelling the install (pip is stopped)")
        return {"FINISHED"}


class DORA_OT_copy_download_command(bpy.types.Operator):
    """Copy the pip download command that fills a folder of wheels for this Blender (run it where there is
    internet access, then Install from Folder here)"""

    bl_idname = "dora.copy_download_command"
    bl_label = "Copy Download Command"

    def execute(self, context):
        prefs = preferences.get_prefs(context)
        cmd = deps.offline_download_command(cpu_only=prefs.torch_build != "cuda")
        context.window_manager.clipboard = cmd
        self.report({"INFO"}, f"Copied: {cmd}")
        return {"FINISHED"}


CLASSES = (DORA_OT_install_dependencies, DORA_OT_install_from_folder, DORA_OT_cancel_install,
           DORA_OT_copy_download_command)
TIMERS = (install_tick,)

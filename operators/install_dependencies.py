"""Install Dependencies (online), Install from Folder (offline wheels), Cancel Install, Copy Download Command:
pip in a subprocess as the exclusive dora_addon/jobs.Job "Install Dependencies" (dora_addon/deps.InstallJob), into
the extension's user site-packages. The jobs' timer drains it and redraws the preferences; headless the operator
waits for it."""

from __future__ import annotations

import bpy

from ..core.errors import DoraError
from ..dora_addon import deps, jobs, preferences


class DORA_OT_install_dependencies(bpy.types.Operator):
    """Install torch and the other Python packages with pip into the extension's user folder (needs online access)"""

    bl_idname = "dora.install_dependencies"
    bl_label = "Install Dependencies"

    @classmethod
    def poll(cls, context):
        job = jobs.current()
        if jobs.is_running():
            cls.poll_message_set("pip is already running" if job is deps.current_install()
                                 else f"'{job.name}' is running")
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
    """Start the install job; headless wait for it and report how it ended, in the UI return at once."""
    try:
        job = deps.start_install(**kwargs)
    except (RuntimeError, DoraError) as e:
        op.report({"ERROR"}, str(e))
        return {"CANCELLED"}
    if bpy.app.background:
        state = job.wait()
        level = "INFO" if state == "done" else ("WARNING" if state == "cancelled" else "ERROR")
        op.report({level}, f"pip {state}: {job.message}")
        return {"FINISHED"} if state == "done" else {"CANCELLED"}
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
        return job is not None and job.running

    def execute(self, context):
        job = deps.current_install()
        job.cancel()  # its on_cancel stops pip's process group at once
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
TIMERS = ()  # the install is drained by jobs._tick (which redraws the preferences too)

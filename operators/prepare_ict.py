"""Prepare ICT Template: `dora ict-prepare` from the preferences, as a background job (about 4 s of reading
101 OBJ files), into the folder the extension looks in."""

from __future__ import annotations

from pathlib import Path

import bpy

from ..core.errors import DoraError
from ..dora_addon import jobs, preferences
from ._common import core_error, finish_reporter, job_answer, no_job_running


def prepare_work(src: Path, out: Path):
    """The worker's callable (no bpy): core.ict_prepare with progress as core.api.Progress."""

    def work(progress, cancel):
        from ..core.api import Progress
        from ..core.ict_prepare import prepare

        def show(i, n, msg):
            progress(Progress(stage="ict", step=i, total=n, message=msg))

        return prepare(src, out, force=True, progress=show, cancel=cancel)

    return work


class DORA_OT_prepare_ict(bpy.types.Operator):
    """Build the ICT face template (face.obj, identities.npz, landmarks.json) from the official ICT-FaceKit
    download into the extension's user folder (or the ICT Template Folder, when set)"""

    bl_idname = "dora.prepare_ict"
    bl_label = "Prepare ICT Template"

    directory: bpy.props.StringProperty(name="ICT-FaceKit Folder", subtype="DIR_PATH", options={"SKIP_SAVE"},
                                        description="Empty: the preference 'ICT-FaceKit Download'")
    wait: bpy.props.BoolProperty(default=True, options={"SKIP_SAVE", "HIDDEN"},
                                 description="Headless: block until the job ends")

    @classmethod
    def poll(cls, context):
        return no_job_running(cls)

    def execute(self, context):
        prefs = preferences.get_prefs(context)
        src = self.directory or prefs.facekit_dir
        if not src:
            self.report({"ERROR"}, "No ICT-FaceKit folder. Fix: download ICT-FaceKit "
                                   "(https://github.com/ICT-VGL/ICT-FaceKit, Code > Download ZIP), unpack it and "
                                   "set 'ICT-FaceKit Download' to that folder.")
            return {"CANCELLED"}
        out = (Path(bpy.path.abspath(prefs.ict_dir)).resolve() if prefs.ict_dir
               else preferences.extension_ict_dir(create=True))
        if out is None:
            self.report({"ERROR"}, "Blender has no user folder to write the template to. Fix: set 'ICT Template "
                                   "Folder' to a folder you can write to.")
            return {"CANCELLED"}
        interactive = not bpy.app.background

        def on_done(job, result):
            job.message = f"ICT template written to {result}"

        try:
            job = jobs.start(jobs.Job("Prepare ICT", prepare_work(Path(bpy.path.abspath(src)), out),
                                      on_done=on_done, on_finish=finish_reporter("Prepare ICT Template", interactive)),
                             interactive=interactive)
        except DoraError as e:
            self.report({"ERROR"}, core_error(e))
            return {"CANCELLED"}
        return job_answer(self, "Prepare ICT Template", job, self.wait, f"Preparing the ICT template in {out}")


CLASSES = (DORA_OT_prepare_ict,)

"""Register Face: fit the ICT template to the capture's frames (core.registration) on the worker thread, then
import the capture (the registered face and its cameras) on the main thread."""

from __future__ import annotations

import bpy

from ..core.errors import DoraError
from ..dora_addon import jobs, preferences
from ..dora_addon.builders import importer
from ._common import abspath, core_error, finish_reporter, job_answer, no_job_running


def register_work(capture_dir, ict_dir, ipd_mm: float | None, keep_scale: bool):
    """The worker's callable (off the main thread, no bpy): `dora register` with these settings."""

    def work(progress, cancel):
        from ..core import api
        from ..core.errors import Cancelled
        from ..core.registration.register import RegisterConfig, check_capture_frames

        check_capture_frames(capture_dir)

        from ..core.results import Progress

        def log(msg):
            if cancel.is_set():  # between stages and frames; the fit itself (seconds) is not interrupted
                raise Cancelled("Register Face")

        def show(p):  # the refinement's rounds and the masks' frames
            progress(Progress(stage="register face", step=p.step, total=p.total, message=p.stage))

        return api.register(RegisterConfig(capture=capture_dir, ict_dir=ict_dir, ipd_mm=ipd_mm, keep_scale=keep_scale),
                            show, cancel, log=log).report

    return work


def import_result(capture_dir, ict_dir):
    def on_done(job, report):
        from ..core.capture import load_capture

        result = importer.import_capture(bpy.context, load_capture(capture_dir, ict_dir=ict_dir))
        bpy.context.scene.dora.target = result.face
        job.message = (f"{report['frames_used']} frames used, reprojection error median "
                       f"{report['residual_px']['median']:.1f} px; imported {result.face.name}")

    return on_done


class DORA_OT_register_face(bpy.types.Operator):
    """Fit the ICT face template to the capture's frames (MediaPipe landmarks, identity fit, refinement against the
    frames' outlines, metric scale) and write
    mesh.obj and mask/ into the capture folder, then import it"""

    bl_idname = "dora.register_face"
    bl_label = "Register Face"

    ipd: bpy.props.FloatProperty(name="IPD (mm)", default=0.0, min=0.0, max=90.0,
                                 description="Measured inter-pupillary distance; 0: scale from the template")
    keep_scale: bpy.props.BoolProperty(name="Metric Cameras", default=False,
                                       description="The cameras are in centimetres already: fit no scale")
    wait: bpy.props.BoolProperty(name="Wait", default=True, options={"SKIP_SAVE", "HIDDEN"},
                                 description="Headless: block until the job ends")

    @classmethod
    def poll(cls, context):
        s = getattr(context.scene, "dora", None)
        if s is None or not s.capture_dir:
            cls.poll_message_set("Choose the capture folder first")
            return False
        return no_job_running(cls)

    def execute(self, context):
        folder = abspath(context.scene.dora.capture_dir)
        ict = abspath(preferences.get_prefs(context).ict_dir)
        interactive = not bpy.app.background

        try:
            job = jobs.start(jobs.Job("Register", register_work(folder, ict, self.ipd or None, self.keep_scale),
                                      on_done=import_result(folder, ict),
                                      on_finish=finish_reporter("Register Face", interactive)),
                             interactive=interactive)
        except DoraError as e:
            self.report({"ERROR"}, core_error(e))
            return {"CANCELLED"}
        return job_answer(self, "Register Face", job, self.wait)


CLASSES = (DORA_OT_register_face,)

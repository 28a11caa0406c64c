"""New Capture from Video: `dora capture VIDEO OUT` (frames, cameras, registered face, lighting.json) on the
worker thread, then the new capture becomes the panel's Capture and is imported on the main thread."""

from __future__ import annotations

import bpy

from ..core.errors import DoraError
from ..dora_addon import jobs, preferences
from ..dora_addon.builders import importer
from ._common import abspath, core_error, finish_reporter, job_answer, no_job_running

JOB_NAME = "New Capture"


def capture_work(video, out, ict_dir, count: int, flash: float | None, force: bool):
    """The worker's callable (off the main thread, no bpy): core.api.capture with these settings."""

    def work(progress, cancel):
        from ..core import api
        from ..core.registration.pipeline import CaptureConfig

        cfg = CaptureConfig(video=video, out=out, count=count, flash=flash, force=force, ict_dir=ict_dir)
        # progress: jobs' callback, which raises Cancelled once Cancel is pressed (checked at every frame, landmark
        # detection and bundle-adjustment iteration; the template fit itself, seconds, runs to its end)
        return api.capture(cfg, progress, cancel, log=lambda m: print(f"DoRA: {m}")).report

    return work


def import_result(out, ict_dir):
    def on_done(job, report):
        from ..core.capture import load_capture

        s = bpy.context.scene.dora
        s.capture_dir = str(out)
        result = importer.import_capture(bpy.context, load_capture(out, ict_dir=ict_dir))
        s.target = result.face
        how = "by SfM" if report.get("cameras") == "sfm" else "from the face landmarks"
        job.message = (f"{report['frames_posed']} of {report['frames_kept']} frames posed {how}, focal "
                       f"{report['focal_px']:.0f} px; imported {result.face.name} from {out}")

    return on_done


class DORA_OT_new_capture(bpy.types.Operator):
    """Make a capture folder from a phone video (sharp frames, cameras by SfM or from the face landmarks, the
    registered ICT face and its masks), then import it"""

    bl_idname = "dora.new_capture"
    bl_label = "New Capture from Video"

    video: bpy.props.StringProperty(name="Video", subtype="FILE_PATH",
                                    description="The phone video of the face (mp4, mov, mkv)")
    output_dir: bpy.props.StringProperty(name="Capture Folder", subtype="DIR_PATH",
                                         description="The capture folder to create (new or empty)")
    count: bpy.props.IntProperty(name="Frames", default=24, min=3, max=200, description="Frames to keep")
    flash: bpy.props.FloatProperty(name="Flash", default=0.0, min=0.0,
                                   description="Known flash intensity; 0: estimated by the reconstruction")
    overwrite: bpy.props.BoolProperty(name="Overwrite", default=False,
                                      description="Replace a capture folder that is not empty (its files are "
                                                  "deleted)")
    wait: bpy.props.BoolProperty(name="Wait", default=True, options={"SKIP_SAVE", "HIDDEN"},
                                 description="Headless: block until the job ends")

    @classmethod
    def poll(cls, context):
        return no_job_running(cls)

    def invoke(self, context, event):
        return context.window_manager.invoke_props_dialog(self, width=420)

    def draw(self, context):
        col = self.layout.column()
        for name in ("video", "output_dir", "count", "flash", "overwrite"):
            col.prop(self, name)

    def execute(self, context):
        if not self.video or not self.output_dir:
            self.report({"ERROR"}, "New Capture from Video: choose the Video and the Capture Folder.")
            return {"CANCELLED"}
        video, out = abspath(self.video), abspath(self.output_dir)
        ict = abspath(preferences.get_prefs(context).ict_dir)
        interactive = not bpy.app.background
        try:
            from ..core.registration.pipeline import check_out

            check_out(out, self.overwrite)  # before the job: a refusal is an operator report, not a failed job
        except DoraError as e:
            self.report({"ERROR"}, core_error(e))
            return {"CANCELLED"}

        try:
            job = jobs.start(jobs.Job(JOB_NAME, capture_work(video, out, ict, self.count, self.flash or None,
                                                             self.overwrite),
                                      on_done=import_result(out, ict), on_finish=finish_reporter(JOB_NAME, interactive),
                                      translate=core_error),
                             interactive=interactive)
        except DoraError as e:
            self.report({"ERROR"}, core_error(e))
            return {"CANCELLED"}
        return job_answer(self, JOB_NAME, job, self.wait)


CLASSES = (DORA_OT_new_capture,)

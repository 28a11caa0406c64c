"""Make Demo Capture: the synthetic capture `dora synth` / `dora demo` write (a random ICT identity, procedural
skin maps with their truth in gt/, a phone-flash sweep), written by a background job and then imported, so that
a user with only the zip can try the whole flow. It needs torch (the renderer) and the ICT template."""

from __future__ import annotations

from pathlib import Path

import bpy

from ..core.errors import DoraError
from ..dora_addon import deps, jobs, preferences
from ._common import core_error, finish_reporter, job_answer, no_job_running


def synth_work(out: Path, ict: Path | None, views: int, width: int, height: int, map_resolution: int, seed: int,
               force: bool):
    """The worker's callable (no bpy; torch is first imported here, off the UI thread)."""

    def work(progress, cancel):
        import shutil

        from ..core import api
        from ..core.synth import SynthConfig

        def show(p):  # progress() raises Cancelled after Cancel: the work stops at the next stage
            progress(api.Progress(stage="demo capture", step=p.step, total=p.total, message=p.message))

        cfg = SynthConfig(seed=seed, views=views, width=width, height=height, map_resolution=map_resolution)
        created = not out.exists()
        try:
            return api.synth(api.SynthJobConfig(out, cfg, force=force, ict_dir=ict), show, cancel).out
        except BaseException:
            if created:  # a half-written folder of ours (no transforms.json yet): remove it
                shutil.rmtree(out, ignore_errors=True)
            raise

    return work


class DORA_OT_demo_capture(bpy.types.Operator):
    """Write the synthetic demo capture (what `dora synth` writes, with truth maps in gt/) to a folder, in the
    background, and import it"""

    bl_idname = "dora.demo_capture"
    bl_label = "Make Demo Capture"

    directory: bpy.props.StringProperty(name="Folder", subtype="DIR_PATH", options={"SKIP_SAVE"},
                                        description="Where to write the capture (an empty or new folder)")
    views: bpy.props.IntProperty(name="Frames", default=24, min=1, max=200,
                                 description="Frames (dora demo: 20 to reconstruct from + 4 held out)")
    width: bpy.props.IntProperty(name="Width", default=960, min=16, max=4096)
    height: bpy.props.IntProperty(name="Height", default=720, min=16, max=4096)
    map_resolution: bpy.props.IntProperty(name="Map Resolution", default=1024, min=16, max=4096,
                                          description="Resolution of the truth maps in gt/")
    seed: bpy.props.IntProperty(name="Seed", default=0, min=0)
    overwrite: bpy.props.BoolProperty(name="Overwrite", default=False, description="Replace a non-empty folder")
    wait: bpy.props.BoolProperty(default=True, options={"SKIP_SAVE", "HIDDEN"},
                                 description="Headless: block until the job ends")

    @classmethod
    def poll(cls, context):
        if getattr(context.scene, "dora", None) is None:
            return False
        return no_job_running(cls)

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        if not self.directory:
            self.report({"ERROR"}, "No folder. Fix: choose where to write the demo capture.")
            return {"CANCELLED"}
        if not deps.torch_available():
            self.report({"ERROR"}, "Missing Python package: torch (the demo capture is rendered with it). Fix: "
                                   "Edit > Preferences > Add-ons > DoRA Face Capture > Install Dependencies "
                                   "(or Install from Folder).")
            return {"CANCELLED"}
        prefs = preferences.get_prefs(context)
        ok, text = preferences.ict_status(prefs.ict_dir)
        if not ok:
            self.report({"ERROR"}, f"The demo face is an ICT identity: {text}.")
            return {"CANCELLED"}
        ict = preferences.resolve_ict_dir(prefs.ict_dir)
        out = Path(bpy.path.abspath(self.directory)).resolve()
        interactive = not bpy.app.background

        def on_done(job, result):
            job.message = f"demo capture written to {result}"

        def import_it(job):
            # Imported with Import Capture itself (same scene set-up); after the job, whose run blocks its poll.
            if job.state == "done":
                bpy.context.scene.dora.capture_dir = str(job.result)
                try:
                    bpy.ops.dora.import_capture()
                    job.message += " and imported"
                except RuntimeError as e:  # the operator's error report
                    job.state, job.message = "failed", f"{job.message}, but importing it failed: {e}".strip()

        work = synth_work(out, ict, self.views, self.width, self.height, self.map_resolution, self.seed,
                          self.overwrite)
        try:
            job = jobs.start(jobs.Job("Demo capture", work, on_done=on_done,
                                      on_finish=finish_reporter("Make Demo Capture", interactive, import_it)),
                             interactive=interactive)
        except DoraError as e:
            self.report({"ERROR"}, core_error(e))
            return {"CANCELLED"}
        return job_answer(self, "Make Demo Capture", job, self.wait, f"Writing the demo capture to {out}")


CLASSES = (DORA_OT_demo_capture,)

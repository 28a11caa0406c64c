"""Cancel: stop the running reconstruction at its next step (reported as cancelled, not failed)."""

from __future__ import annotations

import bpy

from ..dora_addon import jobs


class DORA_OT_cancel_job(bpy.types.Operator):
    """Stop the running reconstruction; nothing half-written is left behind"""

    bl_idname = "dora.cancel_job"
    bl_label = "Cancel"

    @classmethod
    def poll(cls, context):
        return jobs.is_running()

    def execute(self, context):
        job = jobs.current()
        jobs.cancel()
        self.report({"INFO"}, f"Cancelling {job.name if job is not None else 'the job'} after the current step")
        return {"FINISHED"}


CLASSES = (DORA_OT_cancel_job,)

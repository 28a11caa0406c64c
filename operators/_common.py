"""Small helpers the operators share (settings lookup, turning a path setting into a Path)."""

from __future__ import annotations

from pathlib import Path

import bpy


def no_job_running(cls, message: str = "A job is running") -> bool:
    """An operator's poll while a background job holds the worker: False, with the reason in the tooltip."""
    from ..dora_addon import jobs

    if jobs.is_running():
        cls.poll_message_set(message)
        return False
    return True


def abspath(p: str) -> Path | None:
    return Path(bpy.path.abspath(p)).resolve() if p else None


def core_error(e: Exception) -> str:
    """A core error as the panel user reads it: the panel's field names instead of CLI flags."""
    from ..dora_addon.messages import for_blender

    return for_blender(str(e))


def finish_reporter(label: str, interactive: bool, then=None):
    """A job's on_finish: `then(job)` first (it may change the job's state and message), then in the UI the
    outcome as a report ("<label> done: ..."); headless, `job_answer` reports it instead."""
    def on_finish(job):
        if then is not None:
            then(job)
        if interactive:
            level = {"done": "INFO", "cancelled": "WARNING"}.get(job.state, "ERROR")
            report_later(level, f"{label} {job.state}: {job.message}")
    return on_finish


def job_answer(op, label: str, job, wait: bool, started: str | None = None) -> set[str]:
    """What an operator returns once its background job has started: in the UI (or headless without `wait`) at
    once, with `started` as an INFO report; headless with `wait`, after the job, reporting how it ended."""
    if not bpy.app.background or not wait:
        if started:
            op.report({"INFO"}, started)
        return {"FINISHED"}
    state = job.wait()
    level = {"done": "INFO", "cancelled": "WARNING"}.get(state, "ERROR")
    op.report({level}, f"{label} {state}: {job.message}")
    return {"FINISHED"} if state == "done" else {"CANCELLED"}


def report_later(level: str, message: str) -> None:
    """A report from a timer (the operator that started the job has returned): via DORA_OT_report."""
    print(f"DoRA {level}: {message}")
    wm = bpy.context.window_manager
    win = wm.windows[0] if wm is not None and wm.windows else None
    if win is None or not hasattr(bpy.ops.dora, "report"):
        return
    try:
        with bpy.context.temp_override(window=win):
            bpy.ops.dora.report(level=level, message=message)
    except Exception:  # no UI to show it in: the console line above stays
        pass


class DORA_OT_report(bpy.types.Operator):
    """Show a message from a background job as an operator report"""

    bl_idname = "dora.report"
    bl_label = "DoRA Report"
    bl_options = {"INTERNAL"}

    level: bpy.props.EnumProperty(items=[(k, k.title(), "") for k in ("INFO", "WARNING", "ERROR")])
    message: bpy.props.StringProperty()

    def execute(self, context):
        self.report({self.level}, self.message)
        return {"FINISHED"}


CLASSES = (DORA_OT_report,)

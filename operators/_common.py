"""Small helpers the operators share (settings lookup, turning a path setting into a Path)."""

from __future__ import annotations

from pathlib import Path

import bpy


def abspath(p: str) -> Path | None:
    return Path(bpy.path.abspath(p)).resolve() if p else None


def core_error(e: Exception) -> str:
    """A core error as the panel user reads it: the panel's field names instead of CLI flags."""
    from ..dora_addon.messages import for_blender

    return for_blender(str(e))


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

"""Add-on preferences: ICT template folder, default prior, device, CPU threads; dependency status and install.

The status rows (`status_rows`) are computed without importing torch: the
versions come from package metadata, CUDA from a probe subprocess on a thread.
The add-on registers and draws all of this with torch missing; only the
reconstruction needs it.
"""

from __future__ import annotations

from pathlib import Path

import bpy
from bpy.props import BoolProperty, EnumProperty, IntProperty, StringProperty

from ..core.settings import DEMO_PRIOR  # torch-free: the preferences stay light
from . import ROOT_PACKAGE, deps


class DORA_AddonPreferences(bpy.types.AddonPreferences):
    bl_idname = ROOT_PACKAGE

    ict_dir: StringProperty(name="ICT Template Folder", subtype="DIR_PATH",
                            description="Folder with face.obj, identities.npz and landmarks.json; "
                                        "empty: $DORA_ICT_DIR, else ../shared/ict next to the extension")
    prior: StringProperty(name="Default Prior", subtype="FILE_PATH",
                          description="Prior checkpoint (.safetensors) used when the scene sets none; "
                                      "empty: the demo prior shipped with the extension")
    device: EnumProperty(name="Device", default="cpu", items=[
        ("cpu", "CPU", "Run torch on the CPU"),
        ("cuda", "CUDA", "Run torch on an NVIDIA GPU (needs a CUDA build of torch that sees a device)"),
    ])
    threads: IntProperty(name="CPU Threads", default=0, min=0, max=256,
                         description="torch CPU threads; 0: torch's default")
    torch_cpu_only: BoolProperty(name="CPU-only torch", default=False,
                                 description="Install torch from the CPU wheel index (about 200 MB instead of several "
                                             "GB of CUDA libraries)")
    show_log: BoolProperty(name="Show Log", default=False)

    def draw(self, context):
        layout = self.layout
        col = layout.column()
        col.prop(self, "ict_dir")
        ok, text = ict_status(self.ict_dir)
        col.label(text=text, icon="CHECKMARK" if ok else "ERROR")
        col.prop(self, "prior")
        row = col.row()
        row.prop(self, "device")
        row.prop(self, "threads")
        state, detail = deps.cuda_state()
        if state == "unknown":
            deps.probe_cuda()
        col.label(text=f"CUDA: {cuda_text(state, detail)}", icon="INFO")

        box = layout.box()
        box.label(text="Dependencies", icon="PACKAGE")
        grid = box.grid_flow(columns=3, even_columns=False, align=True)
        for name, version, ok, required in status_rows():
            grid.label(text=name, icon="CHECKMARK" if ok else ("ERROR" if required else "QUESTION"))
            grid.label(text=version)
            grid.label(text="required" if required else "optional")
        row = box.row()
        row.prop(self, "torch_cpu_only")
        row.operator("dora.install_dependencies", icon="IMPORT")
        if not bpy.app.online_access:
            box.label(text="Online access is off (Preferences > System > Network): installing is disabled",
                      icon="INTERNET_OFFLINE")
        job = deps.current_install()
        if job is not None:
            if job.finished:
                box.label(text=f"pip: {job.state}: {job.message}",
                          icon="CHECKMARK" if job.state == "done" else "ERROR")
            else:
                box.progress(factor=job.progress, text=job.message or "installing")
            box.prop(self, "show_log")
            if self.show_log:
                logbox = box.box().column(align=True)
                for line in list(job.log)[-30:]:
                    logbox.label(text=line[:160])
        sp = deps.site_packages_dir()
        box.label(text=f"Install folder: {sp}" if sp else "Install folder: unavailable")


# ----------------------------------------------------------------------------- helpers (no UI, testable)


class _Defaults:
    ict_dir = ""
    prior = ""
    device = "cpu"
    threads = 0
    torch_cpu_only = False


def get_prefs(context=None):
    """The add-on's preferences, or their defaults when the add-on was registered by hand."""
    context = context or bpy.context
    addon = context.preferences.addons.get(ROOT_PACKAGE)
    return addon.preferences if addon is not None and addon.preferences is not None else _Defaults()


def ict_status(override: str = "") -> tuple[bool, str]:
    from ..core.errors import TemplateError
    from ..core.mesh import ict_dir

    try:
        d = ict_dir(bpy.path.abspath(override) if override else None)
        return True, f"ICT template: {d}"
    except TemplateError:
        return False, "ICT template not found: set the folder (see the README, 'The ICT face template')"


def cuda_text(state: str, detail: str) -> str:
    return {"unknown": "not checked yet", "probing": "checking ...", "yes": f"available ({detail})",
            "no": f"not available ({detail})"}.get(state, state)


def status_rows() -> list[tuple[str, str, bool, bool]]:
    """(name, version text, found, required) per dependency: what draw() shows."""
    return [(s.dist, s.version or "not installed", s.found, s.required) for s in deps.status()]


def shipped_prior() -> Path | None:
    """The demo prior inside the extension, if present."""
    return DEMO_PRIOR if DEMO_PRIOR.is_file() else None


CLASSES = (DORA_AddonPreferences,)

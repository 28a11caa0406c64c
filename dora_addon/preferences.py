"""Add-on preferences: ICT template folder, default prior, device, CPU threads; dependency status and install.

The ICT template ships with the extension (core/data/ict, ICT-FaceKit's face
region, MIT). The preference overrides it: empty, the folder is $DORA_ICT_DIR,
else the extension's user folder `extension_path_user(<package>, path="ict")`
when Prepare ICT Template has filled it (from the official ICT-FaceKit
download; it survives updates), else the core's user folder, else the shipped
copy.

The prior row says which prior is active and its licence note, read from the
file's safetensors header (core.prior.header, no torch); a downloaded WildCap
prior folder can be converted there (core.api.import_prior as a dora_addon/jobs.Job,
the one background runner: cancellable, torch never on the UI thread; a
modal operator's timer makes the result the default prior).

The status rows (`status_rows`) are computed without importing torch: the
versions come from package metadata, CUDA from a probe subprocess on a thread.
The add-on registers and draws all of this with torch missing; only the
reconstruction needs it.
"""

from __future__ import annotations

import os
from pathlib import Path

import bpy
from bpy.props import BoolProperty, EnumProperty, IntProperty, StringProperty

from ..core.errors import DoraError
from ..core.settings import DEMO_PRIOR  # torch-free: the preferences stay light
from . import ROOT_PACKAGE, deps, jobs


class DORA_AddonPreferences(bpy.types.AddonPreferences):
    bl_idname = ROOT_PACKAGE

    ict_dir: StringProperty(name="ICT Template Folder", subtype="DIR_PATH",
                            description="Folder with face.obj, identities.npz and landmarks.json; empty: "
                                        "$DORA_ICT_DIR, else a template Prepare ICT Template made, else the one "
                                        "that ships with the extension")
    facekit_dir: StringProperty(name="ICT-FaceKit Download", subtype="DIR_PATH",
                                description="The unpacked ICT-FaceKit download (github.com/ICT-VGL/ICT-FaceKit, "
                                            "Code > Download ZIP) that Prepare ICT Template reads")
    prior: StringProperty(name="Default Prior", subtype="FILE_PATH",
                          description="Prior checkpoint (.safetensors) used when the scene sets none; "
                                      "empty: the demo prior shipped with the extension")
    device: EnumProperty(name="Device", default="cpu", items=[
        ("cpu", "CPU", "Run torch on the CPU"),
        ("cuda", "CUDA", "Run torch on an NVIDIA GPU (needs a CUDA build of torch that sees a device)"),
    ])
    threads: IntProperty(name="CPU Threads", default=0, min=0, max=256,
                         description="torch CPU threads; 0: torch's default")
    torch_build: EnumProperty(name="torch Build", default="auto", items=[
        ("auto", "Automatic", "The CUDA build when nvidia-smi finds an NVIDIA GPU, else the CPU build"),
        ("cpu", "CPU", "The CPU build from the PyTorch index (about 200 MB instead of several GB)"),
        ("cuda", "CUDA", "The CUDA build (several GB; needs an NVIDIA GPU and driver)"),
    ])
    wheels_dir: StringProperty(name="Folder of Wheels", subtype="DIR_PATH",
                               description="Offline install: a folder with the .whl files of torch and the other "
                                           "packages for this Blender's Python and platform")
    show_log: BoolProperty(name="Show Log", default=False)

    def draw(self, context):
        layout = self.layout
        col = layout.column()
        draw_ict(self, col)
        col.prop(self, "prior")
        ok, summary, licence = prior_info(self.prior)
        col.label(text=f"Active prior: {summary}", icon="CHECKMARK" if ok else "ERROR")
        for line in _wrap(licence, 110):
            col.label(text=line)
        job = _IMPORT["job"]
        if job is not None and not job.finished:
            p = job.last_progress
            row = col.row()
            row.progress(factor=p.fraction if p else 0.0, text=f"converting: {p.message if p else 'starting'}")
            row.operator("dora.cancel_job", text="", icon="CANCEL")
        else:
            if job is not None:
                col.label(text=job.message, icon="CHECKMARK" if job.state == "done" else "ERROR")
            col.operator("dora.import_prior", icon="IMPORT")
        row = col.row()
        row.prop(self, "device")
        row.prop(self, "threads")
        col.label(text=f"CUDA: {cuda_line()}", icon="INFO")

        box = layout.box()
        box.label(text="Dependencies", icon="PACKAGE")
        grid = box.grid_flow(columns=3, even_columns=False, align=True)
        for name, version, ok, required in status_rows():
            grid.label(text=name, icon="CHECKMARK" if ok else ("ERROR" if required else "QUESTION"))
            grid.label(text=version)
            grid.label(text="required" if required else "optional")
        box.label(text="safetensors, pypng and tqdm come with the extension; torch and the rest from here.")
        row = box.row()
        row.prop(self, "torch_build")
        row.operator("dora.install_dependencies", icon="IMPORT")
        if not bpy.app.online_access:
            box.label(text="Online access is off (Preferences > System > Network): use Install from Folder",
                      icon="INTERNET_OFFLINE")
        row = box.row()
        row.prop(self, "wheels_dir")
        row.operator("dora.install_from_folder", icon="FILE_FOLDER")
        box.operator("dora.copy_download_command", icon="COPYDOWN")
        job = deps.current_install()
        if job is not None:
            if not job.finished:
                box.operator("dora.cancel_install", icon="CANCEL")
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
    facekit_dir = ""
    prior = ""
    device = "cpu"
    threads = 0
    torch_build = "auto"
    wheels_dir = ""


def draw_ict(prefs, col) -> None:
    """The ICT template section: folder, status, and Prepare ICT Template from an ICT-FaceKit download."""
    box = col.box()
    box.label(text="ICT Face Template (ships with the extension)", icon="MESH_MONKEY")
    box.prop(prefs, "ict_dir")
    ok, text = ict_status(prefs.ict_dir)
    box.label(text=text, icon="CHECKMARK" if ok else "INFO")
    row = box.row()
    row.prop(prefs, "facekit_dir")
    row.operator("dora.prepare_ict", icon="IMPORT")


def extension_ict_dir(create: bool = False) -> Path | None:
    """The extension's own ICT folder (kept across updates); None when Blender has no user folder."""
    if ROOT_PACKAGE.startswith("bl_ext."):
        p = bpy.utils.extension_path_user(ROOT_PACKAGE, path="ict", create=create)
    else:  # imported from a checkout (development, tests)
        p = bpy.utils.user_resource("EXTENSIONS", path=os.path.join(".user", "_dev", ROOT_PACKAGE, "ict"))
        if p and create:
            os.makedirs(p, exist_ok=True)
    return Path(p) if p else None


def resolve_ict_dir(override: str = "") -> Path | None:
    """The folder the core gets: the preference, else the extension's folder when Prepare ICT Template filled it,
    else None: the core then reads $DORA_ICT_DIR, else its user folder (`dora ict-prepare`), else the copy that
    ships with the extension."""
    if override:
        return Path(bpy.path.abspath(override)).resolve()
    if os.environ.get("DORA_ICT_DIR"):
        return None
    ext = extension_ict_dir()
    if ext is not None and (ext / "face.obj").is_file():
        return ext
    return None


def get_prefs(context=None):
    """The add-on's preferences, or their defaults when the add-on was registered by hand."""
    context = context or bpy.context
    addon = context.preferences.addons.get(ROOT_PACKAGE)
    return addon.preferences if addon is not None and addon.preferences is not None else _Defaults()


def ict_status(override: str = "") -> tuple[bool, str]:
    from ..core.errors import TemplateError
    from ..core.mesh import ict_dir

    folder = resolve_ict_dir(override)
    try:
        d = ict_dir(folder)
        return True, f"ICT template: {d}"
    except TemplateError:
        return False, (f"No ICT template in {folder or os.environ.get('DORA_ICT_DIR') or 'the extension'}: clear the "
                       "folder to use the one that ships, or Prepare ICT Template from ICT-FaceKit")


def cuda_line() -> str:
    """What draw() shows for CUDA; starts the one background probe on first use (no torch on this thread)."""
    if deps.cuda_state()[0] == "unknown":
        deps.probe_cuda()
        if not bpy.app.timers.is_registered(cuda_redraw_tick):
            bpy.app.timers.register(cuda_redraw_tick, first_interval=0.5)
    return cuda_text(*deps.cuda_state())


def cuda_redraw_tick() -> float | None:
    """Timer: redraw the preferences once the probe has its answer (the probe thread must not touch the UI)."""
    if deps.cuda_state()[0] in ("unknown", "probing"):
        return 0.5
    wm = bpy.context.window_manager
    for win in (wm.windows if wm is not None else []):
        for area in win.screen.areas:
            if area.type == "PREFERENCES":
                area.tag_redraw()
    return None


TIMERS = (cuda_redraw_tick,)


def cuda_text(state: str, detail: str) -> str:
    return {"unknown": "checking ...", "probing": "checking ...", "yes": f"available ({detail})",
            "no": f"not available ({detail})"}.get(state, state)


def status_rows() -> list[tuple[str, str, bool, bool]]:
    """(name, version text, found, required) per dependency: what draw() shows."""
    return [(s.dist, s.version or "not installed", s.found, s.required) for s in deps.status()]


def shipped_prior() -> Path | None:
    """The demo prior inside the extension, if present."""
    return DEMO_PRIOR if DEMO_PRIOR.is_file() else None


def prior_info(path: str = "") -> tuple[bool, str, str]:
    """(usable, one-line summary, licence note) of the prior a path names ('' : the shipped demo prior)."""
    from ..core.prior.header import describe_prior

    p = Path(bpy.path.abspath(path)) if path else DEMO_PRIOR
    if not p.is_file():
        return False, f"{p} not found" + ("" if path else " (the demo prior is missing)"), ""
    d = describe_prior(p)
    if not path and d["ok"]:
        d["summary"] = "shipped demo prior (procedural skin), " + d["summary"]
    return d["ok"], d["summary"], d["licence"]


def _wrap(text: str, width: int) -> list[str]:
    lines, cur = [], ""
    for word in text.split():
        if cur and len(cur) + 1 + len(word) > width:
            lines.append(cur)
            cur = word
        else:
            cur = f"{cur} {word}".strip()
    return lines + ([cur] if cur else [])


def import_prior_job(src: Path, out: Path) -> jobs.Job:
    """`dora import-prior SRC --out OUT` (core.api.import_prior) on the one background runner (dora_addon/jobs.py):
    its progress on the job's bar, cancellable like every job; the operator makes the result the default."""
    def work(progress, cancel):
        from ..core import api

        return api.import_prior(api.ImportPriorConfig(src, out), progress, cancel).path

    def done(job, path):
        job.message = f"converted to {path}"

    return jobs.Job("Convert Prior", work, on_done=done)


_IMPORT: dict = {"job": None}


class DORA_OT_import_prior(bpy.types.Operator):
    """Convert a downloaded WildCap prior folder (config.json + ckpt.pth) into FOLDER.safetensors next to it, in
    the background, and make it the default prior"""

    bl_idname = "dora.import_prior"
    bl_label = "Convert WildCap Prior Folder..."
    bl_options = {"REGISTER", "INTERNAL"}

    directory: StringProperty(name="Prior Folder", subtype="DIR_PATH")

    @classmethod
    def poll(cls, context):
        return deps.torch_available() and not jobs.is_running()

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        src = Path(bpy.path.abspath(self.directory)).resolve()
        if not (src / "config.json").is_file() or not (src / "ckpt.pth").is_file():
            self.report({"ERROR"}, f"{src}: needs config.json and ckpt.pth (the folder from WildCap's ENV.md link)")
            return {"CANCELLED"}
        try:
            _IMPORT["job"] = jobs.start(import_prior_job(src, src.parent / f"{src.name}.safetensors"))
        except DoraError as e:  # another job is running
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self._timer = context.window_manager.event_timer_add(0.5, window=context.window)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        job = _IMPORT["job"]
        if event.type != "TIMER" or job is None:
            return {"PASS_THROUGH"}
        for area in context.screen.areas if context.screen else ():
            area.tag_redraw()
        if not job.finished:
            return {"PASS_THROUGH"}
        context.window_manager.event_timer_remove(self._timer)
        if job.state != "done":
            self.report({"ERROR"} if job.state == "failed" else {"INFO"}, job.message)
            return {"CANCELLED"}
        get_prefs(context).prior = str(job.result)
        self.report({"INFO"}, job.message)
        return {"FINISHED"}


CLASSES = (DORA_AddonPreferences, DORA_OT_import_prior)

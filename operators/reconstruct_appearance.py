"""Reconstruct Appearance: run core.api.reconstruct on a worker thread, then build the material from its maps.

Interactively the operator returns at once and a main-thread timer (jobs._tick)
follows the job; headless (no event loop) it drains the job's queue itself
until the worker ends, so `blender -b` and the bpy module get the same result
and the same reports.
"""

from __future__ import annotations

from pathlib import Path

import bpy

from ..core.errors import DoraError, SettingsError
from ..core.settings import DEFAULT_ROUGHNESS
from ..dora_addon import deps, jobs, messages, preferences
from ..dora_addon.builders import materials
from ..dora_addon.output_dir import default_output_dir
from ._common import abspath, core_error, finish_reporter, job_answer


def build_config(settings, prefs):
    """A core.settings.ReconstructConfig from the scene settings and preferences (settings.to_config()); raises
    DoraError on bad input.

    Checks what can be checked without torch: the capture folder, the prior,
    the dependencies, the device. The core validates the rest (the mesh's ICT
    topology, the frames) and reports it from the worker.
    """
    from ..core import api

    missing = deps.missing_required(refresh=True)
    if missing:
        raise DoraError(f"Missing Python packages: {', '.join(missing)}. Fix: Edit > Preferences > Add-ons > "
                        "DoRA Face Capture > Install Dependencies (needs online access).")
    if not hasattr(api, "reconstruct"):
        raise DoraError("This version of the core has no api.reconstruct(). Fix: update the extension.")
    capture = abspath(settings.capture_dir)
    if capture is None:
        raise SettingsError("No capture folder. Fix: choose the folder that holds transforms.json.")
    if not capture.is_dir():
        raise SettingsError(f"{capture}: the capture folder does not exist. Fix: choose the folder that holds "
                            "transforms.json.")
    if not (capture / "transforms.json").is_file():
        raise SettingsError(f"{capture}: no transforms.json. Fix: choose a capture folder (docs/capture_format.md).")
    prior = abspath(settings.prior) or abspath(prefs.prior)  # None: the core loads the shipped demo prior
    if settings.method == "dps":
        if prior is None and preferences.shipped_prior() is None:
            raise SettingsError("No prior checkpoint: the demo prior is missing from this installation "
                                "(core/prior/weights). Fix: choose a prior (.safetensors) in the panel or in the "
                                "preferences, or use the method Optimize.")
        if prior is not None and not prior.is_file():
            raise SettingsError(f"{prior}: prior checkpoint not found. Fix: choose an existing .safetensors file.")
    if prefs.device == "cuda" and deps.cuda_state()[0] == "unknown":
        deps.probe_cuda()  # in the background; until it answers, the core checks the device on the worker
    if prefs.device == "cuda" and deps.cuda_state()[0] == "no":
        raise SettingsError(f"Device CUDA is chosen, but {deps.cuda_state()[1]}. Fix: choose CPU in the preferences.")
    return settings.to_config(capture=capture, out=default_output_dir(settings), prior=prior,
                              device=prefs.device, threads=prefs.threads,
                              ict_dir=preferences.resolve_ict_dir(prefs.ict_dir))


def reconstruct_work(config):
    """The worker's callable: the core entry with the config bound (runs off the main thread, no bpy)."""

    def work(progress, cancel):
        from ..core import api

        return api.reconstruct(config, progress=progress, cancel=cancel)

    return work


def apply_result(target_name: str, roughness_default: float = DEFAULT_ROUGHNESS):
    """on_done: build the material from the maps the core wrote (main thread)."""

    def on_done(job, result):
        obj = bpy.data.objects.get(target_name)
        if obj is None:
            raise DoraError(f"The face object '{target_name}' was deleted during the reconstruction; the maps are in "
                            f"{result.out_dir}. Fix: Build Material from that folder.")
        rough = float((getattr(result, "lighting", None) or {}).get("roughness", roughness_default))
        materials.build_material(obj, result.out_dir, roughness=rough)
        wm = getattr(bpy.context.window_manager, "dora_job", None)
        if wm is not None:
            wm.output_dir = str(result.out_dir)
        job.message = f"maps written to {result.out_dir}"

    return on_done


def check_resources(cfg, state=None):
    """Before the job starts, on the UI thread and without torch (core/resources.py: transforms.json, mesh.obj and
    the prior file's header are read, no frame is decoded): the output folder's writer lock (another run into the
    same folder is refused at once, naming it) and the estimate of peak memory and time, shown in the panel and
    refused where it exceeds the memory available, unless 'Ignore Memory Estimate' is on."""
    from ..core import outdir, resources

    busy = outdir.busy(cfg.out)
    if busy:
        raise outdir.OutputBusy(busy)
    try:
        est = resources.estimate(resources.job_for_config(cfg))
    except DoraError:
        return None  # a bad capture or prior: the core reports it, from the worker, in its own words
    if state is not None:
        state.estimate = est.line()
        state.memory_refused = not est.fits and not cfg.force_memory
    resources.check(est, cfg.force_memory)
    return est


def start_job(context, work=None, wait: bool | None = None) -> jobs.Job:
    """Start a reconstruction for the scene settings (the operator and tests use this)."""
    from ..core import outdir

    s = context.scene.dora
    cfg = build_config(s, preferences.get_prefs(context))
    if s.target is None:
        raise SettingsError("No face object. Fix: Import Capture (or pick the face as Target).")
    est = check_resources(cfg, getattr(context.window_manager, "dora_job", None))
    interactive = not bpy.app.background
    outdir.set_holder_name(f"Blender {bpy.app.version_string}, Reconstruct Appearance"
                           + (f" in {Path(bpy.data.filepath).name}" if bpy.data.filepath else ""))

    job = jobs.Job("Reconstruct", work or reconstruct_work(cfg), on_done=apply_result(s.target.name),
                   on_finish=finish_reporter("Reconstruct Appearance", interactive), translate=messages.for_blender)
    job.config = cfg
    job.estimate = est
    return jobs.start(job, interactive=interactive)


class DORA_OT_reconstruct_appearance(bpy.types.Operator):
    """Reconstruct diffuse, specular and normal maps from the capture and put them in a Principled BSDF"""

    bl_idname = "dora.reconstruct_appearance"
    bl_label = "Reconstruct Appearance"

    wait: bpy.props.BoolProperty(name="Wait", default=True, options={"SKIP_SAVE", "HIDDEN"},
                                 description="Headless: block until the job ends (off: return at once, the caller "
                                             "drains jobs.current())")

    @classmethod
    def poll(cls, context):
        s = getattr(context.scene, "dora", None)
        if s is None:
            return False
        if jobs.is_running():
            cls.poll_message_set("A reconstruction is already running")
            return False
        if s.target is None or s.target.type != "MESH":
            cls.poll_message_set("Import the capture first (the face object is the target)")
            return False
        if not s.capture_dir:
            cls.poll_message_set("Choose the capture folder first")
            return False
        return True

    def execute(self, context):
        try:
            job = start_job(context)
        except DoraError as e:
            self.report({"ERROR"}, core_error(e))
            return {"CANCELLED"}
        if job.estimate is not None:  # before the work: what the run will take (also in the panel)
            self.report({"INFO"}, job.estimate.line())
        return job_answer(self, "Reconstruct Appearance", job, self.wait,
                          f"Reconstruction started; maps go to {job.config.out}")


CLASSES = (DORA_OT_reconstruct_appearance,)

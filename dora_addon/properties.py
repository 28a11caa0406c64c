"""Settings (one PropertyGroup on Scene.dora, saved with the .blend) and job state (WindowManager.dora_job, not saved).

Zero or negative numbers mean "the core's default" where the field says so;
`DORA_PG_settings.to_config()` turns them into None for core.settings.ReconstructConfig. The defaults are
read from core/settings.py (torch-free), the one definition the CLI and batch.py also use.
"""

from __future__ import annotations

import json
from pathlib import Path

import bpy
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty, StringProperty)

from ..core import settings as core_settings  # torch-free

_default = core_settings.default_of

STUDIO_HDRIS = ["forest", "city", "courtyard", "interior", "night", "studio", "sunrise", "sunset"]


def default_views(capture: Path, most: int) -> int:
    """Views = 0 in the panel: all of the capture's frames, at most `most` (the core's default).

    Counted from transforms.json without loading anything; when it cannot be read, `most`, and the
    core then reports what is wrong with the file.
    """
    try:
        frames = json.loads((capture / "transforms.json").read_text()).get("frames")
    except (OSError, ValueError, AttributeError):
        return most
    return max(1, min(most, len(frames))) if isinstance(frames, list) and frames else most


def _mesh_poll(self, obj):
    return obj.type == "MESH"


def _update_world(self, context):
    # Live HDRI strength/rotation: only touches our own world, if it exists.
    from .builders import worlds

    worlds.update_world_settings(context.scene)


class DORA_PG_settings(bpy.types.PropertyGroup):
    capture_dir: StringProperty(name="Capture", subtype="DIR_PATH",
                                description="Capture folder with transforms.json, image/, mesh.obj (docs/capture_format.md)")
    target: PointerProperty(name="Face", type=bpy.types.Object, poll=_mesh_poll,
                            description="The face object that receives the material (set by Import Capture)")
    output_dir: StringProperty(name="Output", subtype="DIR_PATH",
                               description="Folder for the maps; empty: 'dora_maps' next to the .blend "
                                           "(or inside the capture folder when the file is unsaved)")
    prior: StringProperty(name="Prior", subtype="FILE_PATH",
                          description="Prior checkpoint (.safetensors); empty: the preferences' default, "
                                      "else the demo prior that ships with the extension")
    method: EnumProperty(name="Method", default=_default("method"), items=[
        ("dps", "Prior (DPS)", "Patch-level posterior sampling with the reflectance prior"),
        ("optimize", "Optimize", "Plain photometric optimization without the prior"),
    ])
    guidance: EnumProperty(name="Guidance", default=_default("guidance"), items=[
        ("dps", "Through denoiser", "Gradient through the denoiser (DPS)"),
        ("x0", "x0 only", "Gradient with respect to x0_hat only (cheaper)"),
        ("prox", "Proximal", "A proximal data step on x0_hat; the denoiser runs forward only (cheaper)"),
    ])
    resolution: IntProperty(name="Resolution", default=0, min=0, soft_max=2048,
                            description="Map resolution N; 0: the prior's")
    steps: IntProperty(name="Steps", default=0, min=0, soft_max=1000, description="Sampling steps; 0: the method's default")
    patch: IntProperty(name="Patch", default=0, min=0, description="Patch size p; 0: default")
    pad: IntProperty(name="Pad", default=-1, min=-1, description="Patch padding p_pad; -1: default")
    zeta: FloatProperty(name="Zeta'", default=_default("zeta"), min=0.0, soft_max=30.0,
                        description="Guidance step size zeta' (zeta_t = zeta' / sqrt(L_pho))")
    views: IntProperty(name="Views", default=0, min=0,
                       description=f"Training views V, sampled uniformly; 0: all frames, at most {_default('views')}")
    seed: IntProperty(name="Seed", default=_default("seed"), min=0)
    overwrite: BoolProperty(name="Overwrite", default=True,
                            description="Replace earlier maps in the output folder (the images update in place)")
    force_memory: BoolProperty(name="Ignore Memory Estimate", default=_default("force_memory"),
                               description="Run even where the estimated peak memory exceeds the memory "
                                           "available (the system may then stop Blender)")

    hdri: EnumProperty(name="HDRI", default="forest",
                       items=[(n, n.capitalize(), f"Blender's studio HDRI '{n}'") for n in STUDIO_HDRIS]
                       + [("FILE", "File", "An HDRI file of your own")], update=_update_world)
    hdri_file: StringProperty(name="HDRI File", subtype="FILE_PATH", update=_update_world)
    hdri_strength: FloatProperty(name="Strength", default=1.0, min=0.0, soft_max=10.0, update=_update_world)
    hdri_rotation: FloatProperty(name="Rotation", default=0.0, subtype="ANGLE", update=_update_world)

    def to_config(self, *, capture, out, prior=None, device: str = "cpu", threads: int = 0, ict_dir=None):
        """The core's ReconstructConfig for these settings; the operator resolves the paths and preferences.
        (Validation is the config's own: `validate()`, run by the core before any work.)"""
        return core_settings.ReconstructConfig(
            capture=capture, out=out, prior=prior,
            resolution=self.resolution or None,
            method=self.method,
            guidance=self.guidance,
            steps=self.steps or None,
            patch=self.patch or None,
            pad=None if self.pad < 0 else self.pad,
            zeta=self.zeta,
            views=self.views or default_views(Path(capture), _default("views")),
            seed=self.seed,
            device=device,
            threads=threads or None,
            force=self.overwrite,
            force_memory=self.force_memory,
            ict_dir=ict_dir,
        )


class DORA_PG_job(bpy.types.PropertyGroup):
    state: EnumProperty(name="State", default="IDLE", items=[
        ("IDLE", "Idle", ""), ("RUNNING", "Running", ""), ("DONE", "Done", ""),
        ("CANCELLED", "Cancelled", ""), ("FAILED", "Failed", ""),
    ])
    stage: StringProperty(name="Stage")
    step: IntProperty(name="Step")
    total: IntProperty(name="Total")
    factor: FloatProperty(name="Progress", min=0.0, max=1.0, subtype="FACTOR")
    elapsed: FloatProperty(name="Elapsed", subtype="TIME_ABSOLUTE", unit="TIME_ABSOLUTE")
    eta: FloatProperty(name="ETA", default=-1.0)
    loss: FloatProperty(name="Loss", default=-1.0)
    message: StringProperty(name="Message")
    preview_image: StringProperty(name="Preview Image")
    estimate: StringProperty(name="Estimate", description="Peak memory and time of the last Reconstruct, "
                                                          "estimated before it started (core/resources.py)")
    memory_refused: BoolProperty(name="Refused for Memory")
    output_dir: StringProperty(name="Last Output", subtype="DIR_PATH")


CLASSES = (DORA_PG_settings, DORA_PG_job)


def register_props() -> None:
    bpy.types.Scene.dora = PointerProperty(type=DORA_PG_settings)
    bpy.types.WindowManager.dora_job = PointerProperty(type=DORA_PG_job)


def unregister_props() -> None:
    for owner, name in ((bpy.types.Scene, "dora"), (bpy.types.WindowManager, "dora_job")):
        if hasattr(owner, name):
            delattr(owner, name)

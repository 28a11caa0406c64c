"""Child process of benchmarks/subjects.py: render every frame of a capture with Cycles (the bpy module).

    python -m dora_face.benchmarks.cycles_render '{"capture": ..., "maps": ..., "out": ..., "samples": 64,
                                                 "hdri": "interior", "strength": 0.12, "rotation": 1.1}'

The face carries the add-on's material built from the true maps, the flash is the add-on's point light at
each camera (the contract's intensity), and the ambient is one of Blender's studio HDRIs, dimmed. Direct
light only (max_bounces 0), pixel-centre sampling (filter width 0.01) as the core's rasterizer does.
"subsurface" (optional: {"weight", "radius": [r, g, b], "scale"}) makes the Principled BSDF's diffuse
subsurface-scattered (Cycles' random walk; radius x scale is the mean free path per channel in scene units,
the capture's cm), so the frames show translucent skin, which the contract's model is not.
Writes linear EXRs named like the frames and exits with os._exit (bpy can hang at interpreter exit).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path


def render_all(capture: str, maps: str, out: str, samples: int, hdri: str, strength: float, rotation: float,
               subsurface: dict | None = None) -> int:
    import bpy

    from ..core.capture import load_capture
    from ..dora_addon.builders import importer, lights, materials, renders, worlds

    sc = bpy.context.scene
    for ob in list(bpy.data.objects):
        bpy.data.objects.remove(ob)
    cap = load_capture(capture, require_ict=False)
    res = importer.import_capture(bpy.context, cap)
    mat = materials.build_material(res.face, maps, roughness=cap.lighting.roughness)
    if subsurface:
        bsdf = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
        bsdf.subsurface_method = "RANDOM_WALK"
        bsdf.inputs["Subsurface Weight"].default_value = float(subsurface["weight"])
        bsdf.inputs["Subsurface Radius"].default_value = [float(x) for x in subsurface["radius"]]
        bsdf.inputs["Subsurface Scale"].default_value = float(subsurface["scale"])
    worlds.setup_world(sc, worlds.studio_hdri(hdri), strength=strength, rotation=rotation, up=res.up)
    for fr, cam in zip(cap.frames, res.cameras):
        lights.setup_flash(sc, cam, cap.lighting.flash_intensity)
        # the direct clamp removes fireflies of the HDRI on the specular lobe; the flash alone stays below it
        with renders.render_settings(sc, cycles__filter_width=0.01, cycles__sample_clamp_direct=1.5):
            renders.render_still(sc, cam, Path(out) / f"{fr.image_path.stem}.exr", samples=samples, exr=True,
                               max_bounces=0, denoise=False)
    return len(cap.frames)


if __name__ == "__main__":
    code = 0
    try:
        n = render_all(**json.loads(sys.argv[1]))
        print(f"rendered {n} frames")
    except BaseException as e:  # report, then leave without bpy's exit handlers
        import traceback

        traceback.print_exc()
        code = 1
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)

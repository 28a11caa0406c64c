"""The extension as a Blender user meets it (issue 12, section 3), in real bpy 4.5: the factory Cube and Light
go (only those), a saved .blend renders as the previews do and finds its HDRI after a move, previews are
denoised, Views defaults to the capture's frames, the core's messages name panel fields, opening a file
mid-job is reported, batch.py says "done in" once, and a result's confidence map can be shown on the face."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import blender_support as bs  # noqa: E402
from test_blender_scene import make_capture  # noqa: E402

BATCH = bs.REPO / "batch.py"


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return make_capture(tmp_path_factory.mktemp("cap") / "capture")


# ============================================================================ the factory startup objects


def child_factory_defaults(capture: str, saved: str) -> dict:
    import bpy

    import dora_face

    bpy.ops.wm.read_homefile(use_factory_startup=True)
    bpy.data.objects["Camera"].location.x += 1.0  # the user moved the camera: it is theirs now
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=(3, 0, 0))  # a cube the user made ("Cube.001")
    dora_face.register()
    r = {}
    try:
        s = bpy.context.scene.dora
        s.capture_dir = capture
        r["before"] = sorted(o.name for o in bpy.data.objects)
        r["import"] = sorted(bpy.ops.dora.import_capture())
        r["after"] = sorted(o.name for o in bpy.context.scene.objects if o.get("dora_role") is None)
        r["orphans"] = [n for n, coll in (("Cube", bpy.data.meshes), ("Light", bpy.data.lights),
                                          ("Material", bpy.data.materials)) if n in coll]
        # A saved file's objects are the user's, whatever they are called.
        bpy.ops.wm.read_homefile(use_factory_startup=True)
        bpy.ops.wm.save_as_mainfile(filepath=saved)
        s = bpy.context.scene.dora
        s.capture_dir = capture
        bpy.ops.dora.import_capture()
        r["saved_after"] = sorted(o.name for o in bpy.context.scene.objects if o.get("dora_role") is None)
    finally:
        dora_face.unregister()
    return r


def test_import_removes_the_untouched_factory_cube_and_light_only(capture, tmp_path):
    r = bs.run_child(__file__, "child_factory_defaults", tmp_path, capture=str(capture),
                     saved=str(tmp_path / "saved.blend"))
    assert {"Cube", "Light", "Camera", "Cube.001"} <= set(r["before"])
    assert r["import"] == ["FINISHED"]
    assert r["after"] == ["Camera", "Cube.001"], r  # the moved camera and the user's cube stay
    assert r["orphans"] == []  # their mesh, light and material went with them
    assert r["saved_after"] == ["Camera", "Cube", "Light"]


# ============================================================================ batch: .blend, HDRI, "done in"


def run_batch(tmp: Path, *args, timeout: float = 400):
    cmd = [sys.executable, str(BATCH)] + [str(a) for a in args]
    return subprocess.run(cmd, env=bs.child_env(tmp), cwd=str(tmp), capture_output=True, text=True, timeout=timeout)


def child_saved_blend(blend: str) -> dict:
    import bpy

    bpy.ops.wm.open_mainfile(filepath=blend)
    sc = bpy.context.scene
    env = sc.world.node_tree.nodes["DoRA environment"].image
    env.reload()
    return {"engine": sc.render.engine, "view": sc.view_settings.view_transform, "look": sc.view_settings.look,
            "denoise": [sc.cycles.use_denoising, sc.cycles.denoiser], "samples": sc.cycles.samples,
            "device": sc.cycles.device, "hdri_packed": env.packed_file is not None,
            "hdri_path": env.filepath, "hdri_size": list(env.size), "hdri_has_data": bool(env.has_data)}


def test_batch_blend_renders_as_the_previews_keeps_its_hdri_and_says_done_once(capture, tmp_path):
    out = tmp_path / "out"
    r = run_batch(tmp_path, "--capture", capture, "--out", out, "--method", "optimize", "--steps", 2, "--views", 3,
                  "--resolution", 64, "--samples", 8, "--hdri", "city", "--render", out / "render.png")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert len(re.findall(r"\bdone in\b", r.stdout)) == 1, r.stdout  # one "done in", for the whole batch
    moved = tmp_path / "elsewhere" / "deeper"
    moved.mkdir(parents=True)
    shutil.copy(out / "face.blend", moved / "face.blend")  # the .blend alone, somewhere else
    b = bs.run_child(__file__, "child_saved_blend", tmp_path, blend=str(moved / "face.blend"))
    assert b["engine"] == "CYCLES" and b["view"] == "Standard" and b["look"] == "None", b
    assert b["denoise"] == [True, "OPENIMAGEDENOISE"] and b["samples"] == 8 and b["device"] == "CPU", b
    assert b["hdri_packed"] and b["hdri_has_data"] and b["hdri_size"][0] > 0, b  # the studio HDRI travels with it

    # An HDRI file of the user's keeps an absolute path (not one relative to the .blend).
    from dora_face.core.fileio import write_exr

    hdri = tmp_path / "hdris" / "mine.exr"
    hdri.parent.mkdir()
    write_exr(hdri, np.full((8, 16, 3), 0.5, dtype=np.float32))
    out2 = tmp_path / "out2"
    r2 = run_batch(tmp_path, "--capture", capture, "--out", out2, "--maps", capture / "gt", "--method", "optimize",
                   "--hdri", hdri)
    assert r2.returncode == 0, r2.stdout[-3000:] + r2.stderr[-3000:]
    shutil.copy(out2 / "face.blend", moved / "face2.blend")
    b2 = bs.run_child(__file__, "child_saved_blend", tmp_path, blend=str(moved / "face2.blend"))
    assert b2["hdri_path"] == str(hdri.resolve()) and b2["hdri_has_data"], b2


# ============================================================================ denoised previews


def child_preview_noise(capture: str, out: str) -> dict:
    import bpy

    from dora_face.core.capture import load_capture
    from dora_face.dora_addon import image_io
    from dora_face.dora_addon.builders import importer, materials, renders, worlds

    bpy.ops.wm.read_factory_settings(use_empty=True)
    res = importer.import_capture(bpy.context, load_capture(capture))
    materials.build_material(res.face, Path(capture) / "gt")
    sc = bpy.context.scene
    worlds.setup_world(sc, worlds.studio_hdri("courtyard"), up=res.up)
    cam = res.cameras[1]
    mask = None
    imgs = {}
    for name, kw in {"reference": dict(samples=512, denoise=False), "old": dict(samples=16, denoise=False),
                     "preview": dict(samples=renders.PREVIEW_SAMPLES)}.items():
        p = renders.render_still(sc, cam, Path(out) / f"{name}.png", **kw)
        imgs[name] = image_io.read_image_pixels(p)[..., :3]
    ref = imgs["reference"]
    mask = ref.mean(-1) > 0.02  # the face, not the black of nothing
    rmse = {k: float(np.sqrt(((v - ref)[mask] ** 2).mean())) for k, v in imgs.items() if k != "reference"}
    return {"rmse": rmse, "denoiser": renders.denoiser_available(), "pixels": int(mask.sum()),
            "settings": renders.cycles_settings()}


def test_previews_are_denoised_and_closer_to_a_converged_render(capture, tmp_path):
    r = bs.run_child(__file__, "child_preview_noise", tmp_path, capture=str(capture), out=str(tmp_path), timeout=400)
    print("preview RMSE vs 512 samples:", r["rmse"], "pixels:", r["pixels"])
    assert r["denoiser"] and r["settings"]["cycles__use_denoising"] is True
    assert r["pixels"] > 500
    assert r["rmse"]["preview"] < 0.6 * r["rmse"]["old"], r["rmse"]


# ============================================================================ defaults and messages


def child_views_and_messages(capture: str, out: str) -> dict:
    import bpy

    import dora_face
    from dora_face.dora_addon import jobs

    dora_face.register()
    r = {}
    try:
        s = bpy.context.scene.dora
        r["default_views"] = s.views
        s.capture_dir = capture
        bpy.ops.dora.import_capture()
        s.method, s.steps, s.resolution, s.output_dir = "optimize", 2, 64, out
        r["error_default"] = bs.op_error(bpy.ops.dora.reconstruct_appearance)
        r["state"] = jobs.current().state
        r["views_used"] = jobs.current().config.views
        s.views = 9  # more than the capture has: the core refuses
        r["error_views"] = bs.op_error(bpy.ops.dora.reconstruct_appearance)
        r["panel_message"] = bpy.context.window_manager.dora_job.message
        s.views, s.overwrite = 0, False  # a non-empty output without Overwrite
        r["error_force"] = bs.op_error(bpy.ops.dora.reconstruct_appearance)
    finally:
        dora_face.unregister()
    return r


def test_views_default_to_the_frames_and_messages_name_panel_fields(capture, tmp_path):
    r = bs.run_child(__file__, "child_views_and_messages", tmp_path, capture=str(capture), out=str(tmp_path / "m"),
                     timeout=400)
    assert r["error_default"] is None and r["state"] == "done", r  # 3 frames: all 3, not 20
    assert r["default_views"] == 0 and r["views_used"] == 3
    assert "'Views'" in r["error_views"] and "--views" not in r["error_views"], r["error_views"]
    assert "'Views'" in r["panel_message"] and "--" not in r["panel_message"]
    assert "'Overwrite'" in r["error_force"] and "--force" not in r["error_force"], r["error_force"]


def test_every_reconstruct_setting_has_its_blender_name_and_flags_are_replaced():
    import dataclasses

    from dora_face.core import settings as api  # the one home of ReconstructConfig
    from dora_face.dora_addon.messages import FIELD_LABELS, NOT_IN_BLENDER, for_blender

    fields = {f.name for f in dataclasses.fields(api.ReconstructConfig)}
    assert fields - set(FIELD_LABELS) <= NOT_IN_BLENDER, fields - set(FIELD_LABELS) - NOT_IN_BLENDER
    flags = set()
    for path in (bs.REPO / "core").rglob("*.py"):
        flags |= {m.group(1) for m in re.finditer(r"(?<![\w-])--([a-z][a-z-]+)", path.read_text())}
    assert {"views", "force", "pad", "patch", "device", "method", "prior", "out"} <= flags  # the scan sees them
    for flag in sorted(flags):
        if flag.replace("-", "_") in FIELD_LABELS or flag == "ict-dir":
            assert f"--{flag}" not in for_blender(f"use --{flag} 3, or pass --{flag}."), flag
    assert for_blender("use --views 6 or fewer") == "set 'Views' to 6 or fewer"
    assert for_blender("pass --force to replace") == "turn on 'Overwrite' to replace"
    assert for_blender("Use --device cpu") == "Set 'Device' in the add-on preferences to cpu"
    assert for_blender("--holdout 2") == "--holdout 2"  # no such field in Blender: left as it is


# ============================================================================ opening a file mid-job


def child_load_mid_job(capture: str) -> dict:
    import contextlib
    import io
    import time

    import bpy

    import dora_face
    from dora_face.dora_addon import jobs

    dora_face.register()
    r = {}
    try:
        s = bpy.context.scene.dora
        s.capture_dir = capture
        bpy.ops.dora.import_capture()

        def slow(progress, cancel):
            from dora_face.core.api import Progress
            from dora_face.core.errors import Cancelled

            for k in range(600):
                if cancel.is_set():
                    raise Cancelled("cancelled")
                progress(Progress(stage="sample", step=k, total=600))
                time.sleep(0.05)
            return None

        from dora_face.operators import reconstruct_appearance

        s.method = "optimize"
        job = reconstruct_appearance.start_job(bpy.context, work=slow)
        time.sleep(0.3)
        log = io.StringIO()
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(log):
            bpy.ops.wm.read_homefile(use_factory_startup=True)
        r["load_s"] = time.perf_counter() - t0
        r["state"], r["message"] = job.state, job.message
        r["worker_alive"] = job.thread.is_alive()
        r["console"] = log.getvalue()
        st = bpy.context.window_manager.dora_job
        r["panel"] = [st.state, st.message]
        r["running"] = jobs.is_running()
    finally:
        dora_face.unregister()
    return r


def test_opening_another_file_mid_job_cancels_it_and_says_so(capture, tmp_path):
    r = bs.run_child(__file__, "child_load_mid_job", tmp_path, capture=str(capture), clean_exit=True)
    assert r["state"] == "cancelled" and "another .blend file was opened" in r["message"], r
    assert not r["worker_alive"] and not r["running"]
    assert "DoRA WARNING: Reconstruct cancelled: another .blend file was opened" in r["console"], r["console"]
    assert r["panel"][0] == "CANCELLED" and "another .blend file" in r["panel"][1], r["panel"]


# ============================================================================ the confidence map


def child_confidence(capture: str, maps: str) -> dict:
    import bpy

    import dora_face
    from dora_face.core.fileio import read_exr
    from dora_face.dora_addon.builders import cameras, materials, renders, worlds

    dora_face.register()
    r = {}
    try:
        s = bpy.context.scene.dora
        s.capture_dir = capture
        bpy.ops.dora.import_capture()
        face = s.target

        def bsdf_links(mat):
            nt = mat.node_tree
            return sorted((ln.from_node.name, ln.to_socket.name) for ln in nt.links
                          if ln.to_node.name in ("DoRA Principled", "Material Output"))

        mat = materials.build_material(face, Path(capture) / "gt")
        r["plain_links"] = bsdf_links(mat)
        r["poll_without"] = bpy.ops.dora.show_confidence.poll()
        mat = materials.build_material(face, maps)
        nt = mat.node_tree
        node = nt.nodes.get("DoRA confidence")
        r["node"] = node is not None
        r["colorspace"] = node.image.colorspace_settings.name
        r["depth"] = node.image.depth
        r["feeds"] = sorted(ln.to_node.name for ln in node.outputs["Color"].links)
        r["with_links"] = bsdf_links(mat)
        r["active_before"] = [n.name for n in nt.nodes if n.type == "OUTPUT_MATERIAL" and n.is_active_output]
        r["poll_with"] = bpy.ops.dora.show_confidence.poll()
        r["show"] = sorted(bpy.ops.dora.show_confidence(show=True))
        r["active_shown"] = [n.name for n in nt.nodes if n.type == "OUTPUT_MATERIAL" and n.is_active_output]
        cam = cameras.face_camera(face, 1)
        sc = bpy.context.scene
        worlds.black_world(sc)  # nothing lights the scene: what shows is the emission of the confidence view
        p = renders.render_still(sc, cam, Path(maps) / "shown.exr", samples=4, exr=True, max_bounces=0)
        img = read_exr(p)[..., :3]
        lit = img.mean(-1) > 1e-3
        r["shown_values"] = [float(np.median(img[lit][:, 0])), int(lit.sum())]
        bpy.ops.dora.show_confidence(show=False)
        r["active_hidden"] = [n.name for n in nt.nodes if n.type == "OUTPUT_MATERIAL" and n.is_active_output]
        mat = materials.build_material(face, Path(capture) / "gt")  # a result without one: the node goes
        r["after_plain"] = ["DoRA confidence" in mat.node_tree.nodes, bpy.ops.dora.show_confidence.poll()]
    finally:
        dora_face.unregister()
    return r


def test_confidence_map_is_loaded_non_color_and_shown_on_demand_without_changing_the_look(capture, tmp_path):
    from dora_face.core.fileio import write_png

    maps = tmp_path / "maps"
    shutil.copytree(capture / "gt", maps)
    write_png(maps / "confidence.png", np.full((64, 64), 0.25), bits=16)  # 16-bit grey, linear [0, 1]
    r = bs.run_child(__file__, "child_confidence", tmp_path, capture=str(capture), maps=str(maps), timeout=300)
    assert r["poll_without"] is False and r["poll_with"] is True
    assert r["node"] and r["colorspace"] == "Non-Color" and r["depth"] > 8, r  # not cut to 8 bits
    assert r["feeds"] == ["DoRA confidence view"]  # an Emission for the view only, never the BSDF
    assert r["with_links"] == r["plain_links"]  # the material's look is unchanged
    assert r["active_before"] == ["Material Output"] and r["show"] == ["FINISHED"]
    assert r["active_shown"] == ["DoRA confidence output"]
    value, pixels = r["shown_values"]
    assert pixels > 100 and value == pytest.approx(0.25, abs=0.01), r["shown_values"]  # linear, not sRGB-decoded
    assert r["active_hidden"] == ["Material Output"]
    assert r["after_plain"] == [False, False]


# ============================================================================ the scene's own render settings


def child_preview_sets_the_scene(capture: str) -> dict:
    import bpy

    import dora_face
    from dora_face.dora_addon.builders import renders

    dora_face.register()
    try:
        sc = bpy.context.scene
        before = [sc.render.engine, sc.view_settings.view_transform]
        sc.dora.capture_dir = capture
        bpy.ops.dora.import_capture()
        bpy.ops.dora.preview_hdri(render=False)
        want = renders.look_settings(renders.PREVIEW_SAMPLES)
        got = {}
        for dotted in want:
            owner = sc
            *path, attr = dotted.split("__")
            for p in path:
                owner = getattr(owner, p)
            got[dotted] = getattr(owner, attr)
    finally:
        dora_face.unregister()
    return {"before": before, "want": want, "got": got}


def test_preview_under_hdri_gives_the_scene_the_previews_render_settings(capture, tmp_path):
    r = bs.run_child(__file__, "child_preview_sets_the_scene", tmp_path, capture=str(capture))
    assert r["before"] == ["BLENDER_EEVEE_NEXT", "AgX"]  # the factory scene
    assert r["got"] == r["want"] and r["got"]["render__engine"] == "CYCLES", r  # F12 renders as the previews

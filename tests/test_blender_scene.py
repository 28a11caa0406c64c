"""Capture import, cameras, material and HDRI world in real bpy 4.5 (dora_addon.builders), headless."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import blender_support as bs  # noqa: E402



def make_capture(out: Path, views: int = 3, width: int = 96, height: int = 72, res: int = 64, seed: int = 0) -> Path:
    if not (out / "transforms.json").is_file():
        subprocess.run([sys.executable, "-m", "dora_face.core.cli", "synth", str(out), "--views", str(views),
                        "--width", str(width), "--height", str(height), "--map-resolution", str(res),
                        "--seed", str(seed)], check=True, capture_output=True, cwd=bs.REPO)
    return out


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return make_capture(tmp_path_factory.mktemp("cap") / "capture")


# ============================================================================ cameras

INTRINSICS = [  # w, h, fl_x, fl_y, cx, cy
    (96, 72, 110.4, 110.4, 48.0, 36.0),  # landscape, centred
    (60, 80, 70.0, 70.0, 27.5, 44.0),  # portrait (a phone held upright), off-centre
    (80, 64, 90.0, 75.0, 43.0, 30.0),  # non-square pixels, off-centre
]


def child_projection(intrinsics, points, c2w) -> dict:
    import bpy
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Matrix, Vector

    from dora_face.dora_addon.builders import cameras

    out = []
    for (w, h, fx, fy, cx, cy) in intrinsics:
        cd = bpy.data.cameras.new("c")
        ob = bpy.data.objects.new("c", cd)
        bpy.context.scene.collection.objects.link(ob)
        cameras.apply_camera_params(cd, cameras.camera_params(w, h, fx, fy, cx, cy))
        ob.matrix_world = Matrix(c2w)
        ob["dora_intrinsics"] = [w, h, fx, fy, cx, cy]
        cameras.use_camera(bpy.context.scene, ob)
        bpy.context.view_layer.update()
        px = []
        for p in points:
            ndc = world_to_camera_view(bpy.context.scene, ob, Vector(p))
            px.append([ndc.x * w, (1.0 - ndc.y) * h])  # ndc y is up; file rows grow downward
        out.append(px)
    return {"pixels": out}


def contract_projection(w, h, fx, fy, cx, cy, points, c2w):
    """CAPTURE_FORMAT.md: x = cx + fl_x X / -Z, y = cy - fl_y Y / -Z in camera space."""
    w2c = np.linalg.inv(np.asarray(c2w))
    pc = np.asarray(points) @ w2c[:3, :3].T + w2c[:3, 3]
    return np.stack([cx + fx * pc[:, 0] / -pc[:, 2], cy - fy * pc[:, 1] / -pc[:, 2]], 1)


def test_blender_camera_projects_points_to_the_capture_format_pixels(tmp_path):
    rng = np.random.default_rng(3)
    c2w = np.eye(4)
    a = math.radians(20)
    c2w[:3, :3] = [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]
    c2w[:3, 3] = [5.0, 2.0, 40.0]
    # points in front of the camera (camera space z in -30..-50), spread over the frame
    cam_pts = np.stack([rng.uniform(-12, 12, 40), rng.uniform(-9, 9, 40), rng.uniform(-50, -30, 40)], 1)
    world = cam_pts @ c2w[:3, :3].T + c2w[:3, 3]
    r = bs.run_child(__file__, "child_projection", tmp_path, intrinsics=INTRINSICS, points=world.tolist(),
                     c2w=c2w.tolist())
    for intr, got in zip(INTRINSICS, r["pixels"]):
        want = contract_projection(*intr, world, c2w)
        assert np.abs(np.asarray(got) - want).max() < 1e-3, intr


def child_render_markers(intr, points, out_exr) -> dict:
    import bpy
    from mathutils import Matrix

    from dora_face.dora_addon.builders import cameras, renders

    sc = bpy.context.scene
    for ob in list(bpy.data.objects):  # the factory cube would enclose the camera
        bpy.data.objects.remove(ob)
    w, h, fx, fy, cx, cy = intr
    cd = bpy.data.cameras.new("c")
    cam = bpy.data.objects.new("c", cd)
    sc.collection.objects.link(cam)
    cameras.apply_camera_params(cd, cameras.camera_params(w, h, fx, fy, cx, cy))
    cam.matrix_world = Matrix.Identity(4)
    cam["dora_intrinsics"] = list(intr)
    mat = bpy.data.materials.new("glow")
    mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    em = nt.nodes.new("ShaderNodeEmission")
    em.inputs["Strength"].default_value = 1.0
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    nt.links.new(em.outputs[0], out.inputs["Surface"])
    for i, p in enumerate(points):
        bpy.ops.mesh.primitive_uv_sphere_add(radius=0.8, location=p, segments=32, ring_count=16)
        bpy.context.object.data.materials.append(mat)
    world = bpy.data.worlds.new("black")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.0
    sc.world = world
    with renders.render_settings(sc, cycles__filter_width=0.5):
        renders.render_still(sc, cam, out_exr, samples=32, exr=True, max_bounces=0)
    return {"ok": True}


def test_cycles_renders_points_at_the_capture_format_pixels(tmp_path):
    """The real renderer, not only the projection helper: emissive dots land where the contract says."""
    from dora_face.core.fileio import read_exr

    intr = (64, 48, 60.0, 50.0, 30.0, 26.0)  # off-centre principal point, non-square pixels
    pts = np.array([[0.0, 0.0, -20.0], [4.0, 3.0, -25.0], [-5.0, -2.5, -22.0], [6.5, -4.0, -30.0]])
    exr = tmp_path / "markers.exr"
    bs.run_child(__file__, "child_render_markers", tmp_path, intr=list(intr), points=pts.tolist(), out_exr=str(exr))
    img = read_exr(exr)[..., :3].mean(-1)
    want = contract_projection(*intr, pts, np.eye(4))
    yy, xx = np.mgrid[0:img.shape[0], 0:img.shape[1]] + 0.5  # pixel centres at +0.5
    for x0, y0 in want:
        sel = (np.abs(xx - x0) < 4) & (np.abs(yy - y0) < 4)
        wgt = img * sel
        cx, cy = (wgt * xx).sum() / wgt.sum(), (wgt * yy).sum() / wgt.sum()
        assert abs(cx - x0) < 0.2 and abs(cy - y0) < 0.2, (x0, y0, cx, cy)


# ============================================================================ import


def child_import(capture: str) -> dict:
    import bpy

    from dora_face.core.capture import load_capture
    from dora_face.dora_addon.builders import cameras, importer

    cap = load_capture(capture)
    res = importer.import_capture(bpy.context, cap)
    me = res.face.data
    co = np.empty(len(me.vertices) * 3)
    me.vertices.foreach_get("co", co)
    lv = np.empty(len(me.loops), dtype=np.int64)
    me.loops.foreach_get("vertex_index", lv)
    uv = np.empty(len(me.loops) * 2)
    me.uv_layers.active.data.foreach_get("uv", uv)
    smooth = np.empty(len(me.polygons), dtype=bool)
    me.polygons.foreach_get("use_smooth", smooth)
    from bpy_extras.object_utils import world_to_camera_view

    # The face's landmarks through each Blender camera vs the core's projection.
    idx = np.arange(0, len(cap.mesh.vertices), 97)
    proj_err = 0.0
    for ob, fr in zip(res.cameras, cap.frames):
        cameras.use_camera(bpy.context.scene, ob)
        c = fr.camera
        want, _ = c.project(cap.mesh.vertices[idx])
        for k, vi in enumerate(idx):
            ndc = world_to_camera_view(bpy.context.scene, ob, res.face.matrix_world @ me.vertices[int(vi)].co)
            got = np.array([ndc.x * c.w, (1 - ndc.y) * c.h])
            proj_err = max(proj_err, float(np.abs(got - want[k]).max()))
    out = {
        "vert_err": float(np.abs(co.reshape(-1, 3) - cap.mesh.vertices).max()),
        "loops_equal": bool(np.array_equal(lv, cap.mesh.corner_v)),
        "uv_err": float(np.abs(uv.reshape(-1, 2) - cap.mesh.uvs[cap.mesh.corner_uv]).max()),
        "n_polys": len(me.polygons), "smooth": bool(smooth.all()),
        "n_cams": len(res.cameras), "n_frames": len(cap.frames),
        "c2w_err": max(float(np.abs(np.array(ob.matrix_world) - fr.camera.c2w).max())
                       for ob, fr in zip(res.cameras, cap.frames)),
        "bg": [(ob.data.background_images[0].image.filepath, ob.data.show_background_images) for ob in res.cameras],
        "bg_files": [str(fr.image_path) for fr in cap.frames],
        "res": [bpy.context.scene.render.resolution_x, bpy.context.scene.render.resolution_y],
        "proj_err": proj_err, "up": list(res.up),
    }
    face_name = res.face.name
    out["counts1"] = {k: len(getattr(bpy.data, k)) for k in ("objects", "meshes", "cameras", "images", "collections")}
    res2 = importer.import_capture(bpy.context, load_capture(capture))  # again: replaces, no duplicates
    out["counts2"] = {k: len(getattr(bpy.data, k)) for k in ("objects", "meshes", "cameras", "images", "collections")}
    out["same_face"] = res2.face.name == face_name
    return out


def test_import_keeps_vertex_order_uvs_and_cameras_and_reimport_adds_nothing(capture, tmp_path):
    r = bs.run_child(__file__, "child_import", tmp_path, capture=str(capture))
    assert r["vert_err"] < 1e-5 and r["loops_equal"] and r["uv_err"] < 1e-6
    assert r["n_polys"] == 9230 and r["smooth"]
    assert r["n_cams"] == r["n_frames"] == 3 and r["c2w_err"] < 1e-5
    for (path, shown), want in zip(r["bg"], r["bg_files"]):
        assert shown and Path(path).resolve() == Path(want).resolve()
    assert r["res"] == [96, 72]
    assert r["proj_err"] < 1e-3  # the mesh seen through Blender's camera = the core's projection
    assert r["counts1"] == r["counts2"] and r["same_face"]
    assert r["up"][1] > 0.9  # the synthetic sweep films the +Y-up face upright


def child_import_error(capture: str) -> dict:
    import bpy

    import dora_face

    dora_face.register()
    try:
        s = bpy.context.scene.dora
        s.capture_dir = capture
        err = bs.op_error(bpy.ops.dora.import_capture)
        n_objects = len(bpy.data.objects)
        s.capture_dir = ""
        poll = bpy.ops.dora.import_capture.poll()
        return {"error": err, "n_objects": n_objects, "poll_without_folder": poll}
    finally:
        dora_face.unregister()


def test_import_of_a_non_ict_mesh_reports_the_core_message_and_adds_nothing(capture, tmp_path):
    import shutil

    bad = tmp_path / "bad_capture"
    shutil.copytree(capture, bad)
    (bad / "mesh.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n")
    r = bs.run_child(__file__, "child_import_error", tmp_path, capture=str(bad))
    assert "ICT topology" in r["error"] and "mesh.obj" in r["error"]
    assert r["n_objects"] == 3  # the factory scene's cube, camera, light: nothing imported
    assert r["poll_without_folder"] is False


def test_import_of_a_missing_folder_reports_it(tmp_path):
    r = bs.run_child(__file__, "child_import_error", tmp_path, capture=str(tmp_path / "nope"))
    assert "does not exist" in r["error"]


# ============================================================================ material


def child_material(capture: str, second: str) -> dict:
    import bpy

    from dora_face.core.capture import load_capture
    from dora_face.dora_addon.builders import importer, materials

    res = importer.import_capture(bpy.context, load_capture(capture))
    mat = materials.build_material(res.face, Path(capture) / "gt")
    nt = mat.node_tree

    def src(node, socket):
        links = node.inputs[socket].links
        return (links[0].from_node, links[0].from_socket.name) if links else (None, None)

    bsdf = nt.nodes["DoRA Principled"]
    out = {}
    for sock in ("Base Color", "Specular IOR Level", "Roughness", "Normal"):
        n, s = src(bsdf, sock)
        out[sock] = [n.bl_idname if n else None, n.name if n else None, s]
    spec_math = nt.nodes["DoRA specular mapping"]
    n, s = src(spec_math, 0)
    out["specular_source"] = [n.name, s]
    nmap = nt.nodes["DoRA normal map"]
    out["normal_map"] = [nmap.space, nmap.uv_map, src(nmap, "Color")[0].name]
    out["uv_nodes"] = sorted({src(nt.nodes[f"DoRA {r}"], "Vector")[0].uv_map for r in
                              ("diffuse", "specular", "roughness", "normal")})
    out["mesh_uv"] = res.face.data.uv_layers.active.name
    out["colorspaces"] = {r: nt.nodes[f"DoRA {r}"].image.colorspace_settings.name
                          for r in ("diffuse", "specular", "roughness", "normal")}
    out["files"] = {r: nt.nodes[f"DoRA {r}"].image.filepath for r in ("diffuse", "specular", "normal")}
    out["ior"] = bsdf.inputs["IOR"].default_value
    out["level_scale"] = spec_math.inputs[1].default_value
    out["distribution"] = bsdf.distribution
    out["surface"] = nt.nodes["Material Output"].inputs["Surface"].links[0].from_node.name
    out["assigned"] = res.face.data.materials[0].name == mat.name
    px = np.empty(4)
    img = nt.nodes["DoRA diffuse"].image
    before = np.array(img.pixels[:8])
    n_images, n_mats = len(bpy.data.images), len(bpy.data.materials)
    mat2 = materials.build_material(res.face, second)  # a second run: images replaced in place
    img2 = mat2.node_tree.nodes["DoRA diffuse"].image
    out["rerun"] = {
        "same_material": mat2 == mat, "same_image": img2 == img,
        "n_images": [n_images, len(bpy.data.images)], "n_mats": [n_mats, len(bpy.data.materials)],
        "pixels_changed": bool(np.abs(np.array(img2.pixels[:8]) - before).max() > 1e-3),
        "file": img2.filepath,
    }
    del px
    try:
        materials.build_material(res.face, Path(capture) / "image")
        out["missing_error"] = None
    except Exception as e:
        out["missing_error"] = str(e)
    return out


def test_material_graph_links_colour_spaces_and_rerun_in_place(capture, tmp_path):
    from dora_face.core.fileio import read_image, write_png

    second = tmp_path / "maps2"
    second.mkdir()
    for f in ("diffuse_albedo.png", "specular_albedo.png", "normal.png", "roughness.png"):
        a = read_image(capture / "gt" / f)
        write_png(second / f, 1.0 - a if f.startswith("diffuse") else a)
    r = bs.run_child(__file__, "child_material", tmp_path, capture=str(capture), second=str(second))
    assert r["Base Color"] == ["ShaderNodeTexImage", "DoRA diffuse", "Color"]
    assert r["Specular IOR Level"] == ["ShaderNodeMath", "DoRA specular mapping", "Value"]
    assert r["specular_source"] == ["DoRA specular", "Color"]
    assert r["Roughness"] == ["ShaderNodeTexImage", "DoRA roughness", "Color"]
    assert r["Normal"] == ["ShaderNodeNormalMap", "DoRA normal map", "Normal"]
    assert r["normal_map"] == ["TANGENT", r["mesh_uv"], "DoRA normal"]
    assert r["uv_nodes"] == [r["mesh_uv"]]
    assert r["colorspaces"] == {"diffuse": "sRGB", "specular": "Non-Color", "roughness": "Non-Color",
                                "normal": "Non-Color"}
    assert all(Path(p).name.endswith(".png") for p in r["files"].values())
    # F0 = 0.04 * 2 * level at IOR 1.5, so level = 1.0 * s gives the contract's 0.08 s.
    assert r["ior"] == pytest.approx(1.5) and r["level_scale"] == 1.0 and r["distribution"] == "GGX"
    assert r["surface"] == "DoRA Principled" and r["assigned"]
    rr = r["rerun"]
    assert rr["same_material"] and rr["same_image"]
    assert rr["n_images"][0] == rr["n_images"][1] and rr["n_mats"][0] == rr["n_mats"][1]
    assert rr["pixels_changed"] and Path(rr["file"]).parent == second
    assert "diffuse_albedo.png" in r["missing_error"]


# ============================================================================ HDRI world


def child_world_alignment(out_png: str, up: list) -> dict:
    """A diffuse white sphere under an environment that is bright only at its +Z ("sky"): with up = +Y the
    world must be turned so the sphere's +Y side is lit."""
    import bpy
    from mathutils import Matrix

    from dora_face.dora_addon import image_io

    from dora_face.dora_addon.builders import cameras, renders, worlds

    sc = bpy.context.scene
    for ob in list(bpy.data.objects):
        bpy.data.objects.remove(ob)
    # An equirect image: top rows (elevation > 60 deg) white, the rest black.
    w, h = 64, 32
    img = bpy.data.images.new("sky", w, h, float_buffer=True)
    px = np.zeros((h, w, 4), dtype=np.float32)
    px[..., 3] = 1
    px[int(h * 5 / 6):, :, :3] = 5.0  # bpy rows are bottom-first: the last rows are the top (+Z)
    img.pixels.foreach_set(px.ravel())
    path = Path(out_png).with_suffix(".exr")
    img.filepath_raw = str(path)
    img.file_format = "OPEN_EXR"
    img.save()
    bpy.ops.mesh.primitive_uv_sphere_add(radius=1.0, location=(0, 0, 0))
    bpy.ops.object.shade_smooth()
    cd = bpy.data.cameras.new("c")
    cam = bpy.data.objects.new("c", cd)
    sc.collection.objects.link(cam)
    cameras.apply_camera_params(cd, cameras.camera_params(32, 32, 40.0, 40.0, 16.0, 16.0))
    cam.matrix_world = Matrix.Translation((0, 0, 6))  # looking along -Z at the sphere; +Y is up in the image
    cam["dora_intrinsics"] = [32, 32, 40.0, 40.0, 16.0, 16.0]
    world = worlds.setup_world(sc, path, strength=1.0, rotation=0.0, up=tuple(up))
    renders.render_still(sc, cam, out_png, samples=16)
    a = image_io.read_image_pixels(out_png)[..., :3].mean(-1)
    top, bottom = float(a[8:12, 12:20].mean()), float(a[20:24, 12:20].mean())
    again = worlds.setup_world(sc, path, strength=2.0, rotation=0.3, up=(0.0, 1.0, 0.0))
    return {"top": top, "bottom": bottom, "same_world": again == world, "n_worlds": len(bpy.data.worlds),
            "strength": again.node_tree.nodes["DoRA background"].inputs["Strength"].default_value}


@pytest.mark.parametrize("up", [(0.0, 1.0, 0.0), (0.0, -1.0, 0.0)])
def test_hdri_world_turns_the_sky_to_the_capture_up_axis(tmp_path, up):
    r = bs.run_child(__file__, "child_world_alignment", tmp_path, out_png=str(tmp_path / "sphere.png"), up=list(up))
    lit, dark = (r["top"], r["bottom"]) if up[1] > 0 else (r["bottom"], r["top"])
    assert lit > 3 * dark + 0.05, r  # the side of the sphere facing `up` faces the sky
    assert r["same_world"] and r["n_worlds"] == 2 and r["strength"] == 2.0


def test_studio_hdris_are_found(tmp_path):
    r = bs.run_child(__file__, "child_studio_hdris", tmp_path)
    assert set(r["found"]) >= {"forest", "city", "studio"} and r["missing_error"]


def child_studio_hdris() -> dict:
    from dora_face.dora_addon import properties
    from dora_face.dora_addon.builders import worlds

    found = [n for n in properties.STUDIO_HDRIS if worlds.studio_hdri(n).is_file()]
    try:
        worlds.studio_hdri("no-such-hdri")
        err = None
    except Exception as e:
        err = str(e)
    return {"found": found, "missing_error": err}

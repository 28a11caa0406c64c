"""Scene building: capture import (face mesh, cameras), the Principled BSDF material, the HDRI world, preview renders.

Everything here runs on the main thread and is idempotent: running it again
updates the objects, images, material and world it made before (found by
their "dora_*" custom properties) instead of adding ".001" copies, and it never
edits datablocks the user made.

Frames and units. The capture's world frame is kept as it is: objects get the
capture's coordinates unchanged (the ICT template is in centimetres, +Y up),
cameras get transform_matrix as matrix_world. Blender's camera looks along its
-Z with +Y up, the same convention as transforms.json, so no axis flip.

Camera intrinsics (derived in docs/blender.md, tested by projecting points):
with sensor fit HORIZONTAL and sensor width S, Blender maps a camera-space
point to the pixel x = w/2 + lens/S * w * X/-Z - shift_x * w, and in y (up)
with a pixel aspect ycor = aspect_y / aspect_x: y_up = h/2 + lens/S * w / ycor * Y/-Z
- shift_y * w / ycor. Matching docs/capture_format.md's x = cx + fl_x X/-Z and
y_down = cy - fl_y Y/-Z (y_up = h - y_down) gives

    lens = fl_x * S / w,   ycor = fl_x / fl_y,
    shift_x = (w/2 - cx) / w,   shift_y = (cy - h/2) * ycor / w.

Specular mapping (derived in docs/blender.md): Cycles' Principled BSDF takes
F0 = ((ior - 1) / (ior + 1))^2 * 2 * specular_ior_level, which is
0.04 * 2 * level at IOR 1.5. The contract wants F0 = 0.08 * s, so
level = s: the specular map goes straight into "Specular IOR Level" with the
IOR fixed at 1.5 (a Math node would be a multiply by 1.0).
"""

from __future__ import annotations

import contextlib
import math
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import bpy
import numpy as np
from mathutils import Euler, Matrix, Vector

from ..core.errors import DoraError

SENSOR_WIDTH = 36.0  # mm; any value works, only lens / sensor_width matters
SPECULAR_IOR = 1.5
SPECULAR_LEVEL_PER_S = 1.0  # Specular IOR Level = 1.0 * s  <=>  F0 = 0.04 * 2 * s = 0.08 s

# role -> (file stem, colour space); PNGs first (EXR normals hold [-1, 1] vectors, which the
# Normal Map node does not take), a linear EXR diffuse as the fallback.
MAP_ROLES = {
    "diffuse": ("diffuse_albedo", "sRGB"),
    "specular": ("specular_albedo", "Non-Color"),
    "roughness": ("roughness", "Non-Color"),
    "normal": ("normal", "Non-Color"),
}
LINEAR_COLORSPACE = "Linear Rec.709"
WORLD_NAME = "DoRA HDRI"


# ============================================================================ cameras


def camera_params(w: int, h: int, fl_x: float, fl_y: float, cx: float, cy: float,
                  sensor_width: float = SENSOR_WIDTH) -> dict:
    """Blender camera and render settings that reproduce a pinhole camera of docs/capture_format.md."""
    ycor = fl_x / fl_y  # = pixel_aspect_y / pixel_aspect_x
    if ycor >= 1.0:
        aspect_x, aspect_y = 1.0, ycor
    else:
        aspect_x, aspect_y = 1.0 / ycor, 1.0
    return {
        "lens": fl_x * sensor_width / w,
        "sensor_width": sensor_width,
        "sensor_fit": "HORIZONTAL",
        "shift_x": (w / 2.0 - cx) / w,
        "shift_y": (cy - h / 2.0) * ycor / w,
        "resolution_x": int(w),
        "resolution_y": int(h),
        "pixel_aspect_x": aspect_x,
        "pixel_aspect_y": aspect_y,
    }


def apply_camera_params(cam: bpy.types.Camera, p: dict) -> None:
    cam.type = "PERSP"
    cam.sensor_fit = p["sensor_fit"]
    cam.sensor_width = p["sensor_width"]
    cam.lens_unit = "MILLIMETERS"
    cam.lens = p["lens"]
    cam.shift_x = p["shift_x"]
    cam.shift_y = p["shift_y"]


def use_camera(scene: bpy.types.Scene, cam_obj: bpy.types.Object, percentage: int = 100) -> None:
    """Make cam_obj the scene camera and set the render size and pixel aspect its frame needs."""
    intr = cam_obj.get("dora_intrinsics")
    scene.camera = cam_obj
    if intr is None:
        return
    p = camera_params(*[float(v) for v in intr])
    r = scene.render
    r.resolution_x, r.resolution_y = p["resolution_x"], p["resolution_y"]
    r.pixel_aspect_x, r.pixel_aspect_y = p["pixel_aspect_x"], p["pixel_aspect_y"]
    r.resolution_percentage = int(percentage)


# ============================================================================ import


@dataclass
class ImportResult:
    face: bpy.types.Object
    cameras: list[bpy.types.Object] = field(default_factory=list)
    collection: bpy.types.Collection | None = None
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)


def _tagged(collection, key: str, value: str):
    return [d for d in collection if d.get(key) == value]


def _collection(scene: bpy.types.Scene, name: str, capture_key: str) -> bpy.types.Collection:
    found = _tagged(bpy.data.collections, "dora_capture", capture_key)
    if found:
        coll = found[0]
    else:
        coll = bpy.data.collections.new(name)
        coll["dora_capture"] = capture_key
    if coll.name not in scene.collection.children:
        scene.collection.children.link(coll)
    return coll


def build_mesh(core_mesh, name: str) -> bpy.types.Mesh:
    """A bpy mesh with the core mesh's vertex order, polygons, per-corner UVs (and `vn` as custom normals)."""
    verts = np.asarray(core_mesh.vertices, dtype=np.float64)
    starts = np.asarray(core_mesh.poly_start)
    cv = np.asarray(core_mesh.corner_v)
    faces = [cv[starts[k]:starts[k + 1]].tolist() for k in range(len(starts) - 1)]
    me = bpy.data.meshes.new(name)
    me.from_pydata(verts.tolist(), [], faces)
    if len(me.loops) != len(cv):
        bpy.data.meshes.remove(me)
        raise DoraError(f"{core_mesh.source}: Blender merged or dropped polygons (degenerate faces?); "
                        "Fix: clean the mesh without changing its ICT topology.")
    if core_mesh.has_uvs:
        uv = me.uv_layers.new(name="UVMap")
        uv.data.foreach_set("uv", np.asarray(core_mesh.uvs[core_mesh.corner_uv], dtype=np.float32).ravel())
        me.uv_layers.active = uv
    me.shade_smooth()
    if core_mesh.normals is not None and core_mesh.corner_vn is not None:
        # The contract's shading normal: the file's vn where present.
        me.normals_split_custom_set(np.asarray(core_mesh.corner_normals, dtype=np.float32).tolist())
    me.validate(clean_customdata=False)
    me.update()
    return me


def import_capture(context, capture, name: str | None = None) -> ImportResult:
    """Build the face object and one camera per frame of a loaded core.capture.Capture."""
    scene = context.scene
    folder = Path(capture.folder).resolve()
    key = str(folder)
    base = name or folder.name or "capture"
    coll = _collection(scene, f"DoRA {base}", key)

    # The face: reuse our object, swap in a fresh mesh (the old one goes when unused).
    me = build_mesh(capture.mesh, f"{base} face")
    faces = [o for o in _tagged(coll.objects, "dora_role", "face")]
    if faces:
        face = faces[0]
        old = face.data
        face.data = me
        if old is not None and old.users == 0:
            bpy.data.meshes.remove(old)
    else:
        face = bpy.data.objects.new(f"{base} face", me)
        face["dora_role"] = "face"
        coll.objects.link(face)
    face["dora_capture"] = key
    face.matrix_world = Matrix.Identity(4)

    # Cameras: remove the ones we made before, then one per frame.
    for old in _tagged(coll.objects, "dora_role", "camera"):
        data = old.data
        bpy.data.objects.remove(old)
        if data is not None and data.users == 0:
            bpy.data.cameras.remove(data)

    lo, hi = capture.mesh.vertices.min(0), capture.mesh.vertices.max(0)
    size = float(np.linalg.norm(hi - lo)) or 1.0
    cams = []
    for fr in capture.frames:
        c = fr.camera
        cd = bpy.data.cameras.new(f"{base} {fr.name}")
        apply_camera_params(cd, camera_params(c.w, c.h, c.fl_x, c.fl_y, c.cx, c.cy))
        cd.clip_start = size * 1e-3
        cd.clip_end = size * 1e3
        cd.display_size = size * 0.15
        img = bpy.data.images.load(str(fr.image_path), check_existing=True)
        img.colorspace_settings.name = "sRGB"
        cd.show_background_images = True
        bg = cd.background_images.new()
        bg.image = img
        bg.frame_method = "STRETCH"
        bg.alpha = 0.6
        ob = bpy.data.objects.new(f"{base} {fr.name}", cd)
        ob.matrix_world = Matrix([list(map(float, row)) for row in c.c2w])
        ob["dora_role"] = "camera"
        ob["dora_capture"] = key
        ob["dora_frame"] = fr.index
        ob["dora_intrinsics"] = [float(c.w), float(c.h), float(c.fl_x), float(c.fl_y), float(c.cx), float(c.cy)]
        coll.objects.link(ob)
        cams.append(ob)
    if cams:
        use_camera(scene, cams[0])
    up = capture_up(cams)
    face["dora_up"] = list(up)
    return ImportResult(face=face, cameras=cams, collection=coll, up=up)


def capture_up(cams) -> tuple[float, float, float]:
    """The capture's up direction: the mean of the cameras' +Y axes (a face is filmed upright)."""
    if not cams:
        return (0.0, 1.0, 0.0)
    acc = Vector((0.0, 0.0, 0.0))
    for ob in cams:
        acc += ob.matrix_world.to_3x3() @ Vector((0.0, 1.0, 0.0))
    if acc.length < 1e-6:
        return (0.0, 1.0, 0.0)
    acc.normalize()
    return (acc.x, acc.y, acc.z)


# ============================================================================ maps and material


def find_map_files(folder: str | Path) -> dict[str, tuple[Path, str]]:
    """role -> (file, colour space) for the maps present in an output folder."""
    from ..core.outdir import recover

    folder = Path(folder)
    recover(folder)  # a publish cut short by SIGKILL is undone first: never a mix of two runs
    out: dict[str, tuple[Path, str]] = {}
    for role, (stem, cs) in MAP_ROLES.items():
        png = folder / f"{stem}.png"
        if png.is_file():
            out[role] = (png, cs)
        elif role == "diffuse" and (folder / f"{stem}.exr").is_file():
            out[role] = (folder / f"{stem}.exr", LINEAR_COLORSPACE)
    missing = [MAP_ROLES[r][0] + ".png" for r in ("diffuse", "specular", "normal") if r not in out]
    if missing:
        raise DoraError(f"{folder}: no {', '.join(missing)} found. Fix: choose the folder a reconstruction wrote "
                        "(file names as in docs/capture_format.md, 'Reflectance maps').")
    return out


def load_map_image(role: str, path: Path, colorspace: str, owner: str) -> bpy.types.Image:
    """Load (or reload in place) the image of one map role for one material."""
    img = next((i for i in bpy.data.images if i.get("dora_role") == role and i.get("dora_owner") == owner), None)
    path = Path(path).resolve()
    if img is None:
        img = bpy.data.images.load(str(path), check_existing=False)
        img.name = f"{owner} {role}"
        img["dora_role"] = role
        img["dora_owner"] = owner
    else:
        img.filepath = str(path)
        img.reload()
    img.colorspace_settings.name = colorspace
    img.alpha_mode = "NONE"
    return img


def build_material(obj: bpy.types.Object, maps_dir: str | Path, roughness: float = 0.4) -> bpy.types.Material:
    """The face material from a folder of maps; replaces our earlier material and images in place.

    Node graph (all image nodes read the mesh's UV map through one UV Map node):

        [UV Map] -> [diffuse_albedo.png  sRGB     ] -> Base Color ---------------\\
                 -> [specular_albedo.png Non-Color] -> Specular IOR Level (x1.0) -> [Principled BSDF   ] -> [Material Output]
                 -> [roughness.png       Non-Color] -> Roughness                  |  IOR 1.5, GGX,     |
                 -> [normal.png          Non-Color] -> [Normal Map               ]|  Diffuse Rough. 0  |
                                                        Tangent Space, UVMap  -> Normal
    """
    if obj is None or obj.type != "MESH":
        raise DoraError("The target must be a mesh object (the imported face).")
    me = obj.data
    if not me.uv_layers:
        raise DoraError(f"{obj.name}: the mesh has no UV map; the maps need the ICT UVs. "
                        "Fix: import the capture with Import Capture.")
    files = find_map_files(maps_dir)
    uv_name = me.uv_layers.active.name

    mat_name = f"DoRA {obj.name}"
    mat = bpy.data.materials.get(obj.get("dora_material", ""))  # ours from an earlier run (survives renames)
    if mat is None or mat.get("dora_owner") is None:
        mat = next((m for m in bpy.data.materials if m.get("dora_owner") == obj.name), None)
    if mat is None:
        mat = bpy.data.materials.new(mat_name)
        mat["dora_owner"] = obj.name
    mat.use_nodes = True
    owner = mat.name
    images = {role: load_map_image(role, p, cs, owner) for role, (p, cs) in files.items()}

    nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    out.location = (600, 0)
    bsdf = nt.nodes.new("ShaderNodeBsdfPrincipled")
    bsdf.name = bsdf.label = "DoRA Principled"
    bsdf.location = (250, 0)
    bsdf.distribution = "GGX"  # single-scattering GGX, as the contract's f_pbr
    bsdf.inputs["IOR"].default_value = SPECULAR_IOR
    bsdf.inputs["Metallic"].default_value = 0.0
    if "Diffuse Roughness" in bsdf.inputs:  # 4.3+: 0 keeps the diffuse Lambertian
        bsdf.inputs["Diffuse Roughness"].default_value = 0.0
    nt.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    uvn = nt.nodes.new("ShaderNodeUVMap")
    uvn.uv_map = uv_name
    uvn.location = (-750, 0)

    def image_node(role: str, y: float) -> bpy.types.Node:
        n = nt.nodes.new("ShaderNodeTexImage")
        n.name = n.label = f"DoRA {role}"
        n.image = images[role]
        n.interpolation = "Linear"
        n.extension = "EXTEND"
        n.location = (-450, y)
        nt.links.new(uvn.outputs["UV"], n.inputs["Vector"])
        return n

    nt.links.new(image_node("diffuse", 300).outputs["Color"], bsdf.inputs["Base Color"])
    spec = image_node("specular", 0)
    scale = nt.nodes.new("ShaderNodeMath")
    scale.name = "DoRA specular mapping"
    scale.label = "F0 = 0.08 s (IOR 1.5)"
    scale.operation = "MULTIPLY"
    scale.use_clamp = True
    scale.inputs[1].default_value = SPECULAR_LEVEL_PER_S
    scale.location = (-150, 0)
    nt.links.new(spec.outputs["Color"], scale.inputs[0])
    nt.links.new(scale.outputs["Value"], bsdf.inputs["Specular IOR Level"])
    if "roughness" in images:
        nt.links.new(image_node("roughness", -300).outputs["Color"], bsdf.inputs["Roughness"])
    else:
        bsdf.inputs["Roughness"].default_value = float(roughness)
    nrm = image_node("normal", -600)
    nmap = nt.nodes.new("ShaderNodeNormalMap")
    nmap.name = "DoRA normal map"
    nmap.space = "TANGENT"
    nmap.uv_map = uv_name
    nmap.location = (-150, -600)
    nt.links.new(nrm.outputs["Color"], nmap.inputs["Color"])
    nt.links.new(nmap.outputs["Normal"], bsdf.inputs["Normal"])

    # Assign: keep a user's material alive (fake user) if ours replaces it in slot 0.
    if not me.materials:
        me.materials.append(mat)
    elif me.materials[0] is not mat:
        prev = me.materials[0]
        if prev is not None and prev.get("dora_owner") is None:
            prev.use_fake_user = True
        me.materials[0] = mat
    mat["dora_maps"] = str(Path(maps_dir).resolve())
    obj["dora_material"] = mat.name
    return mat


# ============================================================================ HDRI world


def studio_hdri(name: str) -> Path:
    d = bpy.utils.system_resource("DATAFILES", path="studiolights/world")
    p = Path(d) / f"{name}.exr" if d else None
    if p is None or not p.is_file():
        raise DoraError(f"Blender's studio HDRI '{name}' was not found in {d}.")
    return p


def hdri_path_from_settings(settings) -> Path:
    if settings.hdri == "FILE":
        if not settings.hdri_file:
            raise DoraError("HDRI is set to File but no file is chosen. Fix: pick an .exr/.hdr file.")
        p = Path(bpy.path.abspath(settings.hdri_file))
        if not p.is_file():
            raise DoraError(f"{p}: HDRI file not found.")
        return p
    return studio_hdri(settings.hdri)


def env_rotation(up=(0.0, 1.0, 0.0), rotation: float = 0.0) -> Euler:
    """Mapping-node rotation that turns the HDRI's +Z (sky) toward the capture's `up`, then spins it about up."""
    align = Vector(up).normalized().rotation_difference(Vector((0.0, 0.0, 1.0))).to_matrix()
    spin = Matrix.Rotation(rotation, 3, "Z")
    return (spin @ align).to_euler("XYZ")


def setup_world(scene: bpy.types.Scene, hdri: str | Path, strength: float = 1.0, rotation: float = 0.0,
                up=(0.0, 1.0, 0.0)) -> bpy.types.World:
    """Our world: [Texture Coordinate: Generated] -> [Mapping] -> [Environment Texture] -> [Background] -> [World Output]."""
    hdri = Path(hdri).resolve()
    world = next((w for w in bpy.data.worlds if w.get("dora_world")), None)
    if world is None:
        world = bpy.data.worlds.new(WORLD_NAME)
        world["dora_world"] = True
    world.use_nodes = True
    nt = world.node_tree
    nt.nodes.clear()
    tc = nt.nodes.new("ShaderNodeTexCoord")
    tc.location = (-800, 0)
    mp = nt.nodes.new("ShaderNodeMapping")
    mp.name = "DoRA mapping"
    mp.vector_type = "VECTOR"
    mp.location = (-600, 0)
    env = nt.nodes.new("ShaderNodeTexEnvironment")
    env.name = "DoRA environment"
    env.location = (-350, 0)
    env.image = bpy.data.images.load(str(hdri), check_existing=True)
    bg = nt.nodes.new("ShaderNodeBackground")
    bg.name = "DoRA background"
    bg.location = (-100, 0)
    out = nt.nodes.new("ShaderNodeOutputWorld")
    out.location = (100, 0)
    nt.links.new(tc.outputs["Generated"], mp.inputs["Vector"])
    nt.links.new(mp.outputs["Vector"], env.inputs["Vector"])
    nt.links.new(env.outputs["Color"], bg.inputs["Color"])
    nt.links.new(bg.outputs["Background"], out.inputs["Surface"])
    # A small importance map: the default one costs seconds per render for a preview.
    world.cycles.sampling_method = "MANUAL"
    world.cycles.sample_map_resolution = 256
    world["dora_up"] = list(up)
    world["dora_rotation"] = float(rotation)
    _set_world_values(world, strength, rotation)
    scene.world = world
    return world


def _set_world_values(world, strength: float, rotation: float) -> None:
    nt = world.node_tree
    up = tuple(world.get("dora_up", (0.0, 1.0, 0.0)))
    nt.nodes["DoRA background"].inputs["Strength"].default_value = float(strength)
    nt.nodes["DoRA mapping"].inputs["Rotation"].default_value = env_rotation(up, rotation)
    world["dora_rotation"] = float(rotation)


def update_world_settings(scene) -> None:
    """Settings callback: push strength/rotation/HDRI into our world, if the scene uses it."""
    world = scene.world
    if world is None or not world.get("dora_world") or world.node_tree is None:
        return
    s = scene.dora
    try:
        _set_world_values(world, s.hdri_strength, s.hdri_rotation)
        env = world.node_tree.nodes.get("DoRA environment")
        p = hdri_path_from_settings(s)
        if env is not None and (env.image is None or Path(bpy.path.abspath(env.image.filepath)).resolve() != p.resolve()):
            env.image = bpy.data.images.load(str(p), check_existing=True)
    except (DoraError, KeyError):
        pass  # an incomplete setting (no file chosen yet): keep the current world


def set_material_preview(context) -> int:
    """Switch every 3D viewport to Material Preview with the scene world; returns how many."""
    n = 0
    screen = getattr(context, "screen", None)
    if screen is None:
        return 0
    for area in screen.areas:
        if area.type == "VIEW_3D":
            for space in area.spaces:
                if space.type == "VIEW_3D":
                    space.shading.type = "MATERIAL"
                    space.shading.use_scene_world = True
                    n += 1
    return n


# ============================================================================ the capture's flash


# Cycles' point light of power P (W) has the radiant intensity P / (4 pi) (measured in
# tests/test_blender_consistency.py: a Lambertian plane under a point light reads P / (4 pi) / d^2 / pi),
# and docs/capture_format.md's flash term is L / d^2 * f * cos, so P = 4 pi L.
WATTS_PER_FLASH_UNIT = 4.0 * math.pi


def flash_watts(flash_intensity) -> tuple[float, tuple[float, float, float]]:
    """(energy in W, colour) of the point light that equals the contract's RGB flash intensity L."""
    rgb = [max(float(v), 0.0) for v in flash_intensity]
    peak = max(rgb) or 1.0
    return WATTS_PER_FLASH_UNIT * peak, tuple(v / peak for v in rgb)


def setup_flash(scene, camera: bpy.types.Object, flash_intensity) -> bpy.types.Object:
    """The phone flash as Blender sees it: a point light of radius 0 at the camera centre (made once, moved)."""
    light = next((o for o in bpy.data.objects if o.get("dora_role") == "flash"), None)
    if light is None:
        data = bpy.data.lights.new("DoRA Flash", "POINT")
        light = bpy.data.objects.new("DoRA Flash", data)
        light["dora_role"] = "flash"
    if light.name not in scene.collection.objects:
        scene.collection.objects.link(light)
    energy, color = flash_watts(flash_intensity)
    data = light.data
    data.energy = energy
    data.color = color
    data.shadow_soft_size = 0.0
    if hasattr(data, "use_soft_falloff"):  # 4.0+: keep the exact inverse-square law
        data.use_soft_falloff = False
    light.matrix_world = Matrix.Translation(camera.matrix_world.translation)
    return light


def black_world(scene) -> bpy.types.World:
    """A world that emits nothing (the flash-only comparison)."""
    world = next((w for w in bpy.data.worlds if w.get("dora_black")), None)
    if world is None:
        world = bpy.data.worlds.new("DoRA Black")
        world["dora_black"] = True
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.0
    scene.world = world
    return world


# ============================================================================ rendering


@contextlib.contextmanager
def render_settings(scene, **values):
    """Set render attributes ("render.engine", "cycles.samples", ...) and restore them afterwards."""
    saved = []
    for dotted, value in values.items():
        path = dotted.replace("__", ".").split(".")
        owner = scene
        for p in path[:-1]:
            owner = getattr(owner, p)
        saved.append((owner, path[-1], getattr(owner, path[-1])))
        setattr(owner, path[-1], value)
    try:
        yield
    finally:
        for owner, attr, value in reversed(saved):
            setattr(owner, attr, value)


def cycles_settings(samples: int = 16, exr: bool = False, max_bounces: int | None = None) -> dict:
    d = {
        "render__engine": "CYCLES",
        "cycles__device": "CPU",
        "cycles__samples": int(samples),
        "cycles__use_adaptive_sampling": False,
        "cycles__use_denoising": False,
        "render__film_transparent": False,
        "view_settings__view_transform": "Standard",
        "view_settings__look": "None",
        "view_settings__exposure": 0.0,
        "view_settings__gamma": 1.0,
        "display_settings__display_device": "sRGB",
        "render__image_settings__file_format": "OPEN_EXR" if exr else "PNG",
        "render__image_settings__color_depth": "32" if exr else "8",
        "render__image_settings__color_mode": "RGB",
    }
    if max_bounces is not None:
        d["cycles__max_bounces"] = int(max_bounces)
    return d


@contextlib.contextmanager
def quiet_stdout(enabled: bool = True):
    """Silence Cycles' per-tile log lines (written to fd 1 by C code) during a headless render."""
    if not enabled or not bpy.app.background:
        yield
        return
    import os
    import sys

    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def _umask_mode(path: Path) -> None:
    """atomic_path's temporary file is 0600; give the result the mode a plain open() would."""
    import os

    mask = os.umask(0)
    os.umask(mask)
    os.chmod(path, 0o666 & ~mask)


def _save_render_atomic(path: Path, scene) -> None:
    from ..core.fileio import atomic_path

    with atomic_path(path) as tmp:
        bpy.data.images["Render Result"].save_render(filepath=str(tmp), scene=scene)
    _umask_mode(path)


def render_still(scene, camera, path: str | Path, *, percentage: int = 100, samples: int = 16,
                 exr: bool = False, max_bounces: int | None = None) -> Path:
    """Render `camera`'s view with Cycles on the CPU into `path` (PNG, or a linear float EXR), atomically."""
    path = Path(path)
    with render_settings(scene, **cycles_settings(samples, exr, max_bounces)), _camera_kept(scene):
        use_camera(scene, camera, percentage)
        with quiet_stdout():
            bpy.ops.render.render(write_still=False, scene=scene.name)
        _save_render_atomic(path, scene)
    return path


@contextlib.contextmanager
def _camera_kept(scene):
    r = scene.render
    saved = (scene.camera, r.resolution_x, r.resolution_y, r.resolution_percentage, r.pixel_aspect_x,
             r.pixel_aspect_y)
    try:
        yield
    finally:
        (scene.camera, r.resolution_x, r.resolution_y, r.resolution_percentage, r.pixel_aspect_x,
         r.pixel_aspect_y) = saved


def read_image_pixels(path: str | Path) -> np.ndarray:
    """float32 [H, W, C] of an image file through bpy (row 0 = top); C = 4 (RGBA)."""
    img = bpy.data.images.load(str(path), check_existing=False)
    try:
        w, h = img.size
        a = np.empty(w * h * 4, dtype=np.float32)
        img.pixels.foreach_get(a)
        return a.reshape(h, w, 4)[::-1].copy()
    finally:
        bpy.data.images.remove(img)


def write_png_bpy(path: str | Path, rgb: np.ndarray) -> Path:
    """Save float code values [H, W, 3|4] (row 0 = top) as an 8-bit PNG through bpy, atomically."""
    from ..core.fileio import atomic_path

    path = Path(path)
    h, w = rgb.shape[:2]
    rgba = np.ones((h, w, 4), dtype=np.float32)
    rgba[..., :3] = rgb[..., :3]
    img = bpy.data.images.new("DoRA sheet", width=w, height=h, alpha=False)
    try:
        img.pixels.foreach_set(rgba[::-1].ravel())
        with atomic_path(path) as tmp:
            img.filepath_raw = str(tmp)
            img.file_format = "PNG"
            img.save()
        _umask_mode(path)
    finally:
        bpy.data.images.remove(img)
    return path


def render_turntable(scene, camera, path: str | Path, *, angles=(0.0, 90.0, 180.0, 270.0), percentage: int = 100,
                     samples: int = 16) -> Path:
    """A 2x2 sheet of the face under the HDRI turned by `angles` (degrees) about the capture's up axis."""
    world = scene.world
    if world is None or not world.get("dora_world"):
        raise DoraError("Preview under HDRI first: the turntable turns the DoRA HDRI world.")
    base = float(world.get("dora_rotation", 0.0))
    strength = world.node_tree.nodes["DoRA background"].inputs["Strength"].default_value
    tiles = []
    tmpdir = Path(tempfile.mkdtemp(prefix=".dora_turntable_", dir=Path(path).parent))
    try:
        for k, a in enumerate(angles):
            _set_world_values(world, strength, base + math.radians(a))
            f = render_still(scene, camera, tmpdir / f"{k}.png", percentage=percentage, samples=samples)
            tiles.append(read_image_pixels(f)[..., :3])
    finally:
        _set_world_values(world, strength, base)
        shutil.rmtree(tmpdir, ignore_errors=True)
    rows = [np.concatenate(tiles[i:i + 2], axis=1) for i in range(0, len(tiles), 2)]
    if len(rows) > 1 and rows[-1].shape != rows[0].shape:
        pad = np.zeros_like(rows[0])
        pad[:, :rows[-1].shape[1]] = rows[-1]
        rows[-1] = pad
    return write_png_bpy(path, np.concatenate(rows, axis=0))


def face_camera(face: bpy.types.Object, index: int = 0) -> bpy.types.Object | None:
    """The imported camera of frame `index` (or the first) that belongs to the face's capture."""
    key = face.get("dora_capture")
    cams = sorted((o for o in bpy.data.objects if o.get("dora_role") == "camera" and o.get("dora_capture") == key),
                  key=lambda o: o.get("dora_frame", 0))
    if not cams:
        return None
    for c in cams:
        if c.get("dora_frame") == index:
            return c
    return cams[0]


def default_output_dir(settings) -> Path:
    """The maps folder: the setting, else dora_maps next to the .blend, else inside the capture folder."""
    if settings.output_dir:
        return Path(bpy.path.abspath(settings.output_dir))
    if bpy.data.filepath:
        return Path(bpy.data.filepath).parent / "dora_maps"
    if settings.capture_dir:
        return Path(bpy.path.abspath(settings.capture_dir)) / "dora_maps"
    return Path(tempfile.gettempdir()) / "dora_maps"

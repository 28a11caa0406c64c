"""Cameras: a docs/capture_format.md pinhole camera as a Blender camera plus render size and pixel aspect.

With sensor fit HORIZONTAL and sensor width S, Blender maps a camera-space
point to the pixel x = w/2 + lens/S * w * X/-Z - shift_x * w, and in y (up)
with a pixel aspect ycor = aspect_y / aspect_x: y_up = h/2 + lens/S * w / ycor * Y/-Z
- shift_y * w / ycor. Matching docs/capture_format.md's x = cx + fl_x X/-Z and
y_down = cy - fl_y Y/-Z (y_up = h - y_down) gives (derived in docs/blender.md)

    lens = fl_x * S / w,   ycor = fl_x / fl_y,
    shift_x = (w/2 - cx) / w,   shift_y = (cy - h/2) * ycor / w.
"""

from __future__ import annotations

import bpy
from mathutils import Matrix, Vector

SENSOR_WIDTH = 36.0  # mm; any value works, only lens / sensor_width matters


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


def build_frame_camera(frame, key: str, base: str, size: float) -> bpy.types.Object:
    """One capture frame's camera object (not linked), with the frame's photo as its background image."""
    c = frame.camera
    cd = bpy.data.cameras.new(f"{base} {frame.name}")
    apply_camera_params(cd, camera_params(c.w, c.h, c.fl_x, c.fl_y, c.cx, c.cy))
    cd.clip_start = size * 1e-3
    cd.clip_end = size * 1e3
    cd.display_size = size * 0.15
    img = bpy.data.images.load(str(frame.image_path), check_existing=True)
    img.colorspace_settings.name = "sRGB"
    cd.show_background_images = True
    bg = cd.background_images.new()
    bg.image = img
    bg.frame_method = "STRETCH"
    bg.alpha = 0.6
    ob = bpy.data.objects.new(f"{base} {frame.name}", cd)
    ob.matrix_world = Matrix([list(map(float, row)) for row in c.c2w])
    ob["dora_role"] = "camera"
    ob["dora_capture"] = key
    ob["dora_frame"] = frame.index
    ob["dora_intrinsics"] = [float(c.w), float(c.h), float(c.fl_x), float(c.fl_y), float(c.cx), float(c.cy)]
    return ob


def remove_camera(ob: bpy.types.Object) -> None:
    data = ob.data
    bpy.data.objects.remove(ob)
    if data is not None and data.users == 0:
        bpy.data.cameras.remove(data)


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

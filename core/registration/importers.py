"""Camera importers: COLMAP models, Metashape camera XML, nerfstudio / instant-ngp transforms.json.

Every importer returns `ImportedCameras`: per frame the source image path and a
`core.capture.Camera` in our convention (docs/capture_format.md: camera-to-world,
the camera looks along -Z with +Y up, pixel centres at +0.5). `write_capture_cameras`
then copies the images into a capture folder and writes its transforms.json.

Conventions of the sources, and what we do with them:
- COLMAP stores world-to-camera (qvec = QW QX QY QZ, tvec) with the OpenCV
  camera (looks along +Z, +Y down); its pixel centres are at +0.5 as ours.
  We invert and flip the camera's Y and Z axes.
- Metashape stores camera-to-chunk (4x4, OpenCV camera), an optional
  component transform (Metashape 2) and a chunk transform with a scale
  (chunk -> world). The principal point is an offset from the image centre
  and `b1` (affinity) adds to fx. World = chunk @ component @ camera; the
  scale is taken out of the rotation so the pose stays rigid. We do NOT swap
  world axes as nerfstudio's importer does: the registration finds the face's
  orientation, so any world frame works.
- nerfstudio and instant-ngp already use our camera convention; fields may be
  per frame, `camera_angle_x` may stand for fl_x, and their converters can
  write NaN poses for frames they failed to register.
Distorted camera models are refused unless every distortion coefficient is 0:
the contract's images are undistorted, so the user must undistort first.
"""

from __future__ import annotations

import math
import shutil
import struct
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..capture import Camera
from ..errors import CaptureError
from ..fileio import IMAGE_EXTS, read_json, write_json

# Camera axes: OpenCV (x right, y down, looks along +Z) -> ours (x right, y up, looks along -Z).
CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])

# COLMAP camera models: id -> (name, number of parameters). Only the pinhole ones carry no distortion.
COLMAP_MODELS = {
    0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5), 4: ("OPENCV", 8),
    5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5), 8: ("SIMPLE_RADIAL_FISHEYE", 4),
    9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12), 11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16),
}
COLMAP_MODEL_IDS = {name: (mid, n) for mid, (name, n) in COLMAP_MODELS.items()}
UNDISTORT_HELP = ("undistort the images first (COLMAP: `colmap image_undistorter --output_type COLMAP`, which "
                  "writes a PINHOLE model; Metashape: Export > Undistort Photos) and import that model.")


@dataclass
class ImportedCameras:
    source: Path
    format: str
    names: list[str]  # image file names (as the source names them)
    images: list[Path | None]  # resolved source image files (None: not found)
    cameras: list[Camera]
    dropped: list[str] = field(default_factory=list)  # frames left out, with the reason


# ============================================================================ helpers


def qvec_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), as COLMAP writes it, to a rotation matrix."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rotmat_to_qvec(r: np.ndarray) -> np.ndarray:
    """Rotation matrix to a unit quaternion (w, x, y, z) with w >= 0."""
    k = np.array([
        [r[0, 0] - r[1, 1] - r[2, 2], 0, 0, 0],
        [r[0, 1] + r[1, 0], r[1, 1] - r[0, 0] - r[2, 2], 0, 0],
        [r[0, 2] + r[2, 0], r[1, 2] + r[2, 1], r[2, 2] - r[0, 0] - r[1, 1], 0],
        [r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1], r[0, 0] + r[1, 1] + r[2, 2]],
    ]) / 3.0
    vals, vecs = np.linalg.eigh(k)
    q = vecs[[3, 0, 1, 2], np.argmax(vals)]
    return q if q[0] >= 0 else -q


def _pose_from_w2c_cv(r: np.ndarray, t: np.ndarray) -> np.ndarray:
    w2c = np.eye(4)
    w2c[:3, :3], w2c[:3, 3] = r, t
    return np.linalg.inv(w2c) @ CV_TO_GL


def _find_image(name: str, folders: list[Path]) -> Path | None:
    """The image `name` in one of the folders; when the name has no usable extension (Metashape labels),
    any image file with that stem."""
    for d in folders:
        p = d / name
        if p.is_file():
            return p
    stem = Path(name).stem if Path(name).suffix.lower() in IMAGE_EXTS else Path(name).name
    for d in folders:
        for ext in IMAGE_EXTS + tuple(e.upper() for e in IMAGE_EXTS):
            p = d / Path(name).parent / (stem + ext)
            if p.is_file():
                return p
    return None


# ============================================================================ COLMAP


def _colmap_intrinsics(path: Path, cam_id: int, model: str, w: int, h: int, params: list[float]) -> dict:
    label = f"camera {cam_id} ({model})"
    if model == "SIMPLE_PINHOLE":
        f, cx, cy = params
        fx = fy = f
        dist = []
    elif model == "PINHOLE":
        fx, fy, cx, cy = params
        dist = []
    elif model in ("SIMPLE_RADIAL", "RADIAL"):
        f, cx, cy, *dist = params
        fx = fy = f
    elif model in ("OPENCV", "FULL_OPENCV"):
        fx, fy, cx, cy, *dist = params
    elif model in COLMAP_MODEL_IDS:
        raise CaptureError(path, f"{label}: the {model} model is a fisheye/non-pinhole model.", UNDISTORT_HELP)
    else:
        raise CaptureError(path, f"{label}: unknown camera model {model!r}.",
                           f"use one of {', '.join(COLMAP_MODEL_IDS)} (undistorted: PINHOLE).")
    if any(abs(d) > 1e-12 for d in dist):
        raise CaptureError(path, f"{label}: the model has non-zero distortion {[round(d, 6) for d in dist]}.",
                           UNDISTORT_HELP)
    return dict(w=int(w), h=int(h), fl_x=float(fx), fl_y=float(fy), cx=float(cx), cy=float(cy))


def _read_colmap_text(folder: Path) -> tuple[dict, list]:
    cams = {}
    cpath = folder / "cameras.txt"
    for lineno, line in enumerate(cpath.read_text(errors="replace").splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        p = line.split()
        try:
            cid, model, w, h = int(p[0]), p[1], int(p[2]), int(p[3])
            params = [float(v) for v in p[4:]]
        except (ValueError, IndexError):
            raise CaptureError(cpath, f"line {lineno} is not 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]': "
                               f"{line.strip()[:80]!r}.", "re-export the model as text (colmap model_converter).") from None
        if model in COLMAP_MODEL_IDS and len(params) != COLMAP_MODEL_IDS[model][1]:
            raise CaptureError(cpath, f"line {lineno}: {model} needs {COLMAP_MODEL_IDS[model][1]} parameters, "
                               f"found {len(params)}.", "re-export the model.")
        cams[cid] = _colmap_intrinsics(cpath, cid, model, w, h, params)
    ipath = folder / "images.txt"
    images = []
    lines = [ln for ln in ipath.read_text(errors="replace").splitlines() if not ln.lstrip().startswith("#")]
    # Two lines per image: the pose line, then the 2D points (possibly empty).
    k = 0
    while k < len(lines):
        line = lines[k]
        if not line.strip():
            k += 1
            continue
        p = line.split()
        try:
            iid = int(p[0])
            q = [float(v) for v in p[1:5]]
            t = [float(v) for v in p[5:8]]
            cid = int(p[8])
            name = " ".join(p[9:])
            if not name:
                raise ValueError
        except (ValueError, IndexError):
            raise CaptureError(ipath, f"{line.strip()[:80]!r} is not 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME'.",
                               "re-export the model as text (colmap model_converter).") from None
        images.append((iid, np.array(q), np.array(t), cid, name))
        k += 2
    return cams, images


def _read_colmap_binary(folder: Path) -> tuple[dict, list]:
    cams = {}
    cpath = folder / "cameras.bin"
    try:
        data = cpath.read_bytes()
        (n,) = struct.unpack_from("<Q", data, 0)
        off = 8
        for _ in range(n):
            cid, mid, w, h = struct.unpack_from("<iiQQ", data, off)
            off += 24
            if mid not in COLMAP_MODELS:
                raise CaptureError(cpath, f"camera {cid}: unknown camera model id {mid}.",
                                   "re-export the model with a current COLMAP.")
            model, npar = COLMAP_MODELS[mid]
            params = list(struct.unpack_from(f"<{npar}d", data, off))
            off += 8 * npar
            cams[cid] = _colmap_intrinsics(cpath, cid, model, w, h, params)
    except struct.error:
        raise CaptureError(cpath, "the file is truncated or not a COLMAP cameras.bin.", "re-export the model.") from None
    ipath = folder / "images.bin"
    images = []
    try:
        data = ipath.read_bytes()
        (n,) = struct.unpack_from("<Q", data, 0)
        off = 8
        for _ in range(n):
            iid, qw, qx, qy, qz, tx, ty, tz, cid = struct.unpack_from("<i7di", data, off)
            off += 4 + 56 + 4
            end = data.index(b"\x00", off)
            name = data[off:end].decode("utf-8", errors="replace")
            off = end + 1
            (npts,) = struct.unpack_from("<Q", data, off)
            off += 8 + npts * 24  # x, y (double) and point3D_id (int64) per 2D point
            images.append((iid, np.array([qw, qx, qy, qz]), np.array([tx, ty, tz]), cid, name))
        if off > len(data):
            raise struct.error
    except (struct.error, ValueError):
        raise CaptureError(ipath, "the file is truncated or not a COLMAP images.bin.", "re-export the model.") from None
    return cams, images


def import_colmap(folder: str | Path, images_dir: str | Path | None = None) -> ImportedCameras:
    """A COLMAP sparse model folder (cameras.txt + images.txt, or cameras.bin + images.bin)."""
    folder = Path(folder)
    if (folder / "cameras.bin").is_file() and (folder / "images.bin").is_file():
        cams, images = _read_colmap_binary(folder)
        fmt = "colmap-bin"
    elif (folder / "cameras.txt").is_file() and (folder / "images.txt").is_file():
        cams, images = _read_colmap_text(folder)
        fmt = "colmap-text"
    else:
        raise CaptureError(folder, "not a COLMAP model: cameras.txt/images.txt (or .bin) are missing.",
                           "pass the sparse model folder, e.g. sparse/0 (or dense/sparse after undistortion).")
    if not images:
        raise CaptureError(folder, "the COLMAP model has no registered images.", "run the mapper again.")
    search = [Path(images_dir)] if images_dir else [folder.parent.parent / "images", folder.parent / "images",
                                                     folder / "images", folder.parent.parent, folder.parent]
    out = ImportedCameras(source=folder, format=fmt, names=[], images=[], cameras=[])
    for iid, q, t, cid, name in sorted(images, key=lambda r: r[4]):
        if cid not in cams:
            raise CaptureError(folder, f"image {iid} ({name}) uses camera {cid}, which the model lacks.",
                               "re-export the whole model.")
        if not (np.isfinite(q).all() and np.isfinite(t).all()) or np.linalg.norm(q) < 1e-12:
            out.dropped.append(f"{name}: non-finite pose")
            continue
        c2w = _pose_from_w2c_cv(qvec_to_rotmat(q), t)
        out.names.append(name)
        out.images.append(_find_image(name, search))
        out.cameras.append(Camera(c2w=c2w, **cams[cid]))
    return out


# ============================================================================ Metashape


def _xml_float(el, tag: str, path: Path, default: float | None = None) -> float | None:
    node = el.find(tag)
    if node is None or node.text is None:
        return default
    try:
        return float(node.text)
    except ValueError:
        raise CaptureError(path, f"<{tag}> is not a number: {node.text!r}.", "re-export the cameras from Metashape.") from None


def _xml_matrix(text: str | None, n: int, path: Path, what: str) -> np.ndarray:
    try:
        vals = [float(v) for v in (text or "").split()]
    except ValueError:
        vals = []
    if len(vals) != n:
        raise CaptureError(path, f"{what} needs {n} numbers, found {text!r:.60}.", "re-export the cameras from Metashape.")
    return np.asarray(vals)


def _xml_similarity(tr, path: Path, what: str) -> np.ndarray:
    """A Metashape <transform> with <rotation>, <translation>, <scale> (or 16 numbers) as a 4x4 similarity."""
    m = np.eye(4)
    if tr is None:
        return m
    if tr.find("rotation") is None and tr.text and tr.text.strip():
        return _xml_matrix(tr.text, 16, path, what).reshape(4, 4)
    rot = tr.find("rotation")
    if rot is not None:
        m[:3, :3] = _xml_matrix(rot.text, 9, path, f"{what} <rotation>").reshape(3, 3)
    s = _xml_float(tr, "scale", path, 1.0)
    m[:3, :3] *= s
    trn = tr.find("translation")
    if trn is not None:
        m[:3, 3] = _xml_matrix(trn.text, 3, path, f"{what} <translation>")
    return m


def import_metashape(xml_path: str | Path, images_dir: str | Path | None = None) -> ImportedCameras:
    """Metashape's camera export (File > Export > Export Cameras, Agisoft XML)."""
    path = Path(xml_path)
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as e:
        raise CaptureError(path, f"not a readable XML file ({e}).", "export the cameras as Agisoft XML.") from None
    chunk = root.find("chunk") if root.tag == "document" else (root if root.tag == "chunk" else root.find(".//chunk"))
    if chunk is None:
        raise CaptureError(path, "no <chunk> element: not a Metashape camera XML.", "export the cameras as Agisoft XML.")

    sensors = {}
    for s in chunk.iter("sensor"):
        sid = s.get("id")
        label = f"sensor {sid} ({s.get('label', '')})"
        if s.get("type", "frame") != "frame":
            raise CaptureError(path, f"{label} has type {s.get('type')!r}; only frame (pinhole) cameras work.",
                               UNDISTORT_HELP)
        cal = s.find("calibration")
        res = s.find("resolution")
        if cal is not None and cal.find("resolution") is not None:
            res = cal.find("resolution")
        if res is None or cal is None or cal.find("f") is None:
            raise CaptureError(path, f"{label} has no calibration (<calibration> with <f> and <resolution>).",
                               "align the photos (so Metashape estimates the calibration) and export again.")
        w, h = int(res.get("width")), int(res.get("height"))
        f = _xml_float(cal, "f", path)
        dist = {k: _xml_float(cal, k, path, 0.0) for k in ("k1", "k2", "k3", "k4", "p1", "p2", "b2")}
        bad = {k: v for k, v in dist.items() if abs(v) > 1e-12}
        if bad:
            raise CaptureError(path, f"{label} has non-zero distortion/skew {bad}.", UNDISTORT_HELP)
        sensors[sid] = dict(w=w, h=h, fl_x=f + _xml_float(cal, "b1", path, 0.0), fl_y=f,
                            cx=w / 2 + _xml_float(cal, "cx", path, 0.0), cy=h / 2 + _xml_float(cal, "cy", path, 0.0))

    components = {}
    comps = chunk.find("components")
    if comps is not None:
        for c in comps.findall("component"):
            components[c.get("id")] = _xml_similarity(c.find("transform"), path, f"component {c.get('id')} <transform>")
    chunk_tr = _xml_similarity(chunk.find("transform"), path, "the chunk <transform>")

    search = [Path(images_dir)] if images_dir else [path.parent / "images", path.parent]
    out = ImportedCameras(source=path, format="metashape", names=[], images=[], cameras=[])
    cams_el = chunk.find("cameras")
    cam_list = [] if cams_el is None else list(cams_el.iter("camera"))
    for cam in cam_list:
        label = cam.get("label") or cam.get("id")
        tr = cam.find("transform")
        if cam.get("enabled", "true").lower() in ("false", "0"):
            out.dropped.append(f"{label}: disabled in Metashape")
            continue
        if tr is None or not (tr.text or "").strip():
            out.dropped.append(f"{label}: not aligned (no transform)")
            continue
        sid = cam.get("sensor_id")
        if sid not in sensors:
            raise CaptureError(path, f"camera {label!r} uses sensor {sid}, which has no calibration in the file.",
                               "export the cameras with their sensors.")
        m = _xml_matrix(tr.text, 16, path, f"camera {label!r} <transform>").reshape(4, 4)
        if not np.isfinite(m).all():
            out.dropped.append(f"{label}: non-finite pose")
            continue
        comp = cam.get("component_id")
        if comp is not None and comp in components:
            m = components[comp] @ m
        m = chunk_tr @ m
        # Take the chunk's (and component's) scale out of the rotation: the pose stays rigid, the world keeps
        # the chunk's units.
        r = m[:3, :3]
        s = np.cbrt(np.linalg.det(r))
        if not s > 0:
            raise CaptureError(path, f"camera {label!r}: the transform is degenerate or mirrored.",
                               "re-export the cameras.")
        m[:3, :3] = r / s
        c2w = m @ CV_TO_GL
        out.names.append(label)
        out.images.append(_find_image(label, search))
        out.cameras.append(Camera(c2w=c2w, **sensors[sid]))
    if not out.cameras:
        raise CaptureError(path, f"no aligned camera in the file ({len(out.dropped)} dropped: "
                           f"{'; '.join(out.dropped[:3])}).", "align the photos in Metashape, then export the cameras.")
    return out


# ============================================================================ nerfstudio / instant-ngp


def import_nerf(json_path: str | Path, images_dir: str | Path | None = None, drop_invalid: bool = False) -> ImportedCameras:
    """nerfstudio or instant-ngp transforms.json (the OpenGL camera convention, as ours)."""
    path = Path(json_path)
    try:
        top = read_json(path)
    except Exception as e:
        raise CaptureError(path, f"not valid JSON ({e}).", "fix the JSON syntax.") from None
    if not isinstance(top, dict) or not isinstance(top.get("frames"), list) or not top["frames"]:
        raise CaptureError(path, "'frames' is missing or empty.", "pass a nerfstudio / instant-ngp transforms.json.")
    model = str(top.get("camera_model", "OPENCV")).upper()
    if model not in ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE"):
        raise CaptureError(path, f"camera_model is {model!r}; only pinhole cameras work.", UNDISTORT_HELP)
    search = [Path(images_dir)] if images_dir else [path.parent]
    out = ImportedCameras(source=path, format="nerf", names=[], images=[], cameras=[])
    for i, fr in enumerate(top["frames"]):
        label = f"frames[{i}]"
        if not isinstance(fr, dict) or not isinstance(fr.get("file_path"), str):
            raise CaptureError(path, f"{label}: 'file_path' is missing.", "every frame needs file_path and transform_matrix.")
        fp = fr["file_path"]
        name = fp[2:] if fp.startswith("./") else fp
        get = lambda k, d=None: fr.get(k, top.get(k, d))  # noqa: E731 (per-frame overrides top level)
        try:
            m = np.asarray(fr.get("transform_matrix"), dtype=np.float64)
        except (TypeError, ValueError):
            m = np.full((4, 4), np.nan)
        if m.shape == (3, 4):
            m = np.vstack([m, [0, 0, 0, 1]])
        if m.shape != (4, 4) or not np.isfinite(m).all():
            if drop_invalid:
                out.dropped.append(f"{name}: invalid pose (NaN, infinite or not 4x4)")
                continue
            raise CaptureError(path, f"{label} ({name}): 'transform_matrix' is NaN, infinite or not 4x4 (converters "
                               "write NaN for frames they could not register).",
                               "delete that frame, or pass --drop-invalid to leave such frames out.")
        dist = {k: float(get(k, 0.0) or 0.0) for k in ("k1", "k2", "k3", "k4", "p1", "p2")}
        bad = {k: v for k, v in dist.items() if abs(v) > 1e-12}
        if bad:
            raise CaptureError(path, f"{label}: non-zero distortion {bad}.", UNDISTORT_HELP)
        w, h = get("w"), get("h")
        img = _find_image(name if Path(name).suffix else name + ".png", search)
        if (w is None or h is None) and img is not None:
            from ..capture import _image_size

            w, h = _image_size(img)
        if w is None or h is None:
            raise CaptureError(path, f"{label}: 'w'/'h' are missing and the image {name} was not found.",
                               "add \"w\" and \"h\", or pass --images DIR.")
        w, h = int(w), int(h)
        fl_x, fl_y = get("fl_x"), get("fl_y")
        if fl_x is None and get("camera_angle_x") is not None:
            fl_x = 0.5 * w / math.tan(0.5 * float(get("camera_angle_x")))
        if fl_y is None and get("camera_angle_y") is not None:
            fl_y = 0.5 * h / math.tan(0.5 * float(get("camera_angle_y")))
        if fl_x is None and fl_y is None:
            raise CaptureError(path, f"{label}: no focal length ('fl_x' or 'camera_angle_x').",
                               "add fl_x (pixels) or camera_angle_x (radians).")
        fl_x = fl_y if fl_x is None else fl_x
        fl_y = fl_x if fl_y is None else fl_y
        cx, cy = get("cx", w / 2), get("cy", h / 2)
        r = m[:3, :3]
        s = np.cbrt(np.linalg.det(r))
        if not s > 0:
            raise CaptureError(path, f"{label}: 'transform_matrix' is degenerate or mirrored.", "re-export the cameras.")
        m = m.copy()
        m[:3, :3] = r / s  # instant-ngp's converters may leave a uniform scale in the rotation
        out.names.append(name)
        out.images.append(img)
        out.cameras.append(Camera(w=w, h=h, fl_x=float(fl_x), fl_y=float(fl_y), cx=float(cx), cy=float(cy), c2w=m))
    if not out.cameras:
        raise CaptureError(path, "no frame with a valid pose.", "register the frames again.")
    return out


# ============================================================================ detection and output


def import_cameras(src: str | Path, images_dir: str | Path | None = None, drop_invalid: bool = False) -> ImportedCameras:
    """Any supported source, recognised by its files: a COLMAP model folder, a Metashape .xml, a transforms.json."""
    src = Path(src)
    if not src.exists():
        raise CaptureError(src, "does not exist.", "pass a COLMAP model folder, a Metashape .xml or a transforms.json.")
    if src.is_dir():
        if (src / "transforms.json").is_file() and not (src / "cameras.txt").is_file() and not (src / "cameras.bin").is_file():
            return import_nerf(src / "transforms.json", images_dir, drop_invalid)
        for sub in ("", "sparse/0", "sparse", "0"):
            d = src / sub if sub else src
            if ((d / "cameras.txt").is_file() and (d / "images.txt").is_file()) or (d / "cameras.bin").is_file():
                return import_colmap(d, images_dir)
        return import_colmap(src, images_dir)  # raises with the COLMAP message
    if src.suffix.lower() == ".xml":
        return import_metashape(src, images_dir)
    if src.suffix.lower() == ".json":
        return import_nerf(src, images_dir, drop_invalid)
    raise CaptureError(src, "unknown camera file type.", "pass a COLMAP model folder, a Metashape .xml or a transforms.json.")


def write_capture_cameras(imp: ImportedCameras, out: str | Path, scale: float = 1.0, copy_images: bool = True) -> Path:
    """Copy the frames into `out/image/` and write `out/transforms.json` (transforms.json last, atomically).

    scale multiplies the camera positions (e.g. 100 for a metric model in metres -> centimetres)."""
    out = Path(out)
    missing = [n for n, p in zip(imp.names, imp.images) if p is None]
    if copy_images and missing:
        raise CaptureError(imp.source, f"{len(missing)} frame image(s) not found, e.g. {missing[0]!r}.",
                           "pass --images DIR with the folder that holds the (undistorted) frames.")
    if not scale > 0 or not math.isfinite(scale):
        raise CaptureError(imp.source, f"the scale {scale} is not a positive number.", "pass --scale > 0.")
    (out / "image").mkdir(parents=True, exist_ok=True)
    frames = []
    used: set[str] = set()
    c0 = imp.cameras[0].to_json()
    shared = all(c.to_json() == c0 for c in imp.cameras)
    for k, (name, img, cam) in enumerate(zip(imp.names, imp.images, imp.cameras)):
        ext = (img.suffix if img is not None else Path(name).suffix or ".png").lower()
        base = Path(name).stem if Path(name).suffix.lower() in IMAGE_EXTS else Path(name).name
        dest = f"{base}{ext}"
        if dest in used:  # the same file name in two source sub-folders
            dest = f"{k:05d}_{base}{ext}"
        used.add(dest)
        if copy_images:
            shutil.copyfile(img, out / "image" / dest)
        c2w = cam.c2w.copy()
        c2w[:3, 3] *= scale
        fr = {"file_path": f"image/{dest}", "transform_matrix": c2w.tolist()}
        if not shared:
            fr.update(cam.to_json())
        frames.append(fr)
    meta = {"dora_import": {"format": imp.format, "source": str(imp.source), "scale": scale,
                            "dropped": imp.dropped}}
    write_json(out / "transforms.json", (c0 if shared else {}) | meta | {"frames": frames})
    return out

"""Capture folders (docs/capture_format.md): reading, validation and writing.

A capture is frames + per-frame cameras (transforms.json, the NeRF/Blender
convention: camera-to-world, camera looking along -Z, +Y up), a registered
ICT mesh, optional skin masks and optional lighting.

Readings where the contract is silent (documented in docs/capture_format.md):
- `fl_x` may be replaced by NeRF's `camera_angle_x` (fl_x = w / 2 / tan(angle / 2));
  a missing `fl_y` equals `fl_x`; missing `cx`, `cy` are the image centre
  (w / 2, h / 2), as instant-ngp and nerfstudio read them; missing `w`, `h`
  are taken from the image file.
- `file_path` may start with "./" and may lack an extension (then ".png").
- Frames keep the order of transforms.json.

Images are returned as float32 `[H, W, 3]` code values in [0, 1] (the pixel
values of the image formation model, i.e. after the transfer function);
masks as bool `[H, W]`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import FORMAT_DOC, CaptureError, SettingsError, describe, os_error
from .fileio import read_image, read_json, write_json
from .mesh import Mesh, Template, check_ict_topology, load_template, read_obj
from .settings import DEFAULT_ROUGHNESS

DEFAULT_SOFTPLUS_BETA = 10.0
DEFAULT_TRANSFER = "srgb"
LIGHTING_FIELDS = ("flash_intensity", "sh", "softplus_beta", "transfer", "roughness")


@dataclass
class Camera:
    """Pinhole camera: pixel x = cx + fl_x X / -Z, y = cy - fl_y Y / -Z in camera space."""

    w: int
    h: int
    fl_x: float
    fl_y: float
    cx: float
    cy: float
    c2w: np.ndarray  # float64 [4, 4], camera-to-world, rigid

    @property
    def position(self) -> np.ndarray:
        return self.c2w[:3, 3].copy()

    @property
    def w2c(self) -> np.ndarray:
        r = self.c2w[:3, :3]
        out = np.eye(4)
        out[:3, :3] = r.T
        out[:3, 3] = -r.T @ self.c2w[:3, 3]
        return out

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points [P, 3] -> (pixel coordinates [P, 2] (x right, y down), depth -Z [P])."""
        pc = points @ self.w2c[:3, :3].T + self.w2c[:3, 3]
        z = -pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = self.cx + self.fl_x * pc[:, 0] / z
            y = self.cy - self.fl_y * pc[:, 1] / z
        return np.stack([x, y], 1), z

    def to_json(self) -> dict:
        return {"w": self.w, "h": self.h, "fl_x": self.fl_x, "fl_y": self.fl_y, "cx": self.cx, "cy": self.cy}


@dataclass
class Frame:
    index: int
    file_path: str  # as written in transforms.json
    image_path: Path
    mask_path: Path | None
    camera: Camera

    @property
    def name(self) -> str:
        return self.image_path.stem


@dataclass
class Lighting:
    """Lighting and material constants (lighting.json); None means "estimate from the frames"."""

    flash_intensity: np.ndarray | None = None  # float64 [3]
    sh: np.ndarray | None = None  # float64 [9, 3], rows in order k = l^2 + l + m
    softplus_beta: float = DEFAULT_SOFTPLUS_BETA
    transfer: str | float = DEFAULT_TRANSFER  # "srgb" or a display gamma g
    roughness: float = DEFAULT_ROUGHNESS
    # the fields lighting.json gave (the others are estimated or defaults); not written by to_json
    given: tuple[str, ...] = ()

    @property
    def complete(self) -> bool:
        return self.flash_intensity is not None and self.sh is not None

    def to_json(self) -> dict:
        d: dict = {}
        if self.flash_intensity is not None:
            d["flash_intensity"] = [float(v) for v in self.flash_intensity]
        if self.sh is not None:
            d["sh"] = [[float(v) for v in row] for row in self.sh]
        d.update(softplus_beta=float(self.softplus_beta), transfer=self.transfer, roughness=float(self.roughness))
        return d

    @staticmethod
    def from_json(data: dict, path: str | Path = "lighting.json") -> "Lighting":
        if not isinstance(data, dict):
            raise CaptureError(path, "lighting.json must hold a JSON object.", f"see {FORMAT_DOC}, 'lighting.json'.")
        lt = Lighting(given=tuple(k for k in LIGHTING_FIELDS if data.get(k) is not None))
        if data.get("flash_intensity") is not None:
            f = _float_array(data["flash_intensity"], path, "flash_intensity")
            if f.shape == ():
                f = np.repeat(f, 3)
            if f.shape != (3,):
                raise CaptureError(path, f"'flash_intensity' has shape {list(f.shape)}, expected 3 numbers (RGB).",
                                   'write e.g. "flash_intensity": [2500, 2500, 2500].')
            if (f < 0).any():
                raise CaptureError(path, "'flash_intensity' is negative.", "use a non-negative intensity.")
            lt.flash_intensity = f
        if data.get("sh") is not None:
            sh = _float_array(data["sh"], path, "sh")
            if sh.shape != (9, 3):
                raise CaptureError(path, f"'sh' has shape {list(sh.shape)}, expected 9 rows of RGB ([9, 3]).",
                                   "give the 9 degree-2 SH coefficients (order k = l^2 + l + m), each [r, g, b].")
            lt.sh = sh
        if "softplus_beta" in data:
            b = _float_array(data["softplus_beta"], path, "softplus_beta")
            if b.shape != () or not b > 0:
                raise CaptureError(path, "'softplus_beta' must be one positive number.", 'e.g. "softplus_beta": 10.')
            lt.softplus_beta = float(b)
        if "transfer" in data:
            t = data["transfer"]
            if isinstance(t, str):
                if t.lower() != "srgb":
                    raise CaptureError(path, f"'transfer' is {t!r}.", 'use "srgb" or a number (display gamma, e.g. 2.2).')
                lt.transfer = "srgb"
            elif isinstance(t, (int, float)) and not isinstance(t, bool) and t > 0 and math.isfinite(t):
                lt.transfer = float(t)
            else:
                raise CaptureError(path, f"'transfer' is {t!r}.", 'use "srgb" or a positive number (display gamma).')
        if "roughness" in data:
            r = _float_array(data["roughness"], path, "roughness")
            if r.shape != () or not 0 < r <= 1:
                raise CaptureError(path, "'roughness' must be one number in (0, 1].", 'e.g. "roughness": 0.4.')
            lt.roughness = float(r)
        return lt


def _float_array(value, path, field_name) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CaptureError(path, f"'{field_name}' is not numeric: {str(value)[:60]}.",
                           f"see {FORMAT_DOC} for the expected shape.") from None
    if not np.isfinite(a).all():
        raise CaptureError(path, f"'{field_name}' holds a non-finite value.", "write finite numbers.")
    return a


@dataclass
class Capture:
    folder: Path
    frames: list[Frame]
    mesh: Mesh
    lighting: Lighting
    gt_dir: Path | None = None
    ict: bool = True  # the mesh has ICT topology and UVs (the prior can be used)
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.frames)

    def load_image(self, i: int) -> np.ndarray:
        """float32 [H, W, 3] code values of frame i."""
        fr = self.frames[i]
        img = read_image(fr.image_path)
        if img.shape[2] == 1:
            img = np.repeat(img, 3, axis=2)
        return np.ascontiguousarray(img[..., :3])

    def load_mask(self, i: int) -> np.ndarray | None:
        """bool [H, W] skin mask of frame i (white > 127), or None without a mask."""
        fr = self.frames[i]
        if fr.mask_path is None:
            return None
        m = read_image(fr.mask_path)
        if m.shape[:2] != (fr.camera.h, fr.camera.w):
            raise CaptureError(fr.mask_path, f"the mask is {m.shape[1]}x{m.shape[0]} but its frame is "
                               f"{fr.camera.w}x{fr.camera.h}.", "save the mask at the frame's size.")
        return m[..., :3].mean(axis=2) > (127.5 / 255.0)

    def select_views(self, views: int, holdout: int = 0) -> tuple[list[int], list[int]]:
        """Training and held-out frame indices: K held-out frames spread evenly, then V training
        frames sampled uniformly from the rest (the paper's protocol)."""
        n = len(self.frames)
        if views < 1:
            raise SettingsError("views must be at least 1.")
        if holdout < 0:
            raise SettingsError("holdout must be >= 0.")
        if views + holdout > n:
            raise CaptureError(self.folder / "transforms.json",
                               f"{views} views{f' + {holdout} held out' if holdout else ''} requested, but the capture "
                               f"has {n} frames.", f"use --views {max(1, n - holdout)} or fewer, or add frames.")
        all_idx = np.arange(n)
        held = []
        if holdout:
            held = sorted(set(np.round(np.linspace(0, n - 1, holdout + 2)[1:-1]).astype(int).tolist()))
        rest = np.setdiff1d(all_idx, held)
        pick = np.round(np.linspace(0, len(rest) - 1, views)).astype(int)
        train = sorted(set(rest[pick].tolist()))
        return train, held


# ============================================================================ reading


def _intrinsic(d: dict, top: dict, key: str):
    return d.get(key, top.get(key))


def _parse_camera(fr: dict, top: dict, path: Path, label: str, image_size: tuple[int, int] | None) -> Camera:
    w = _intrinsic(fr, top, "w")
    h = _intrinsic(fr, top, "h")
    if w is None or h is None:
        if image_size is None:
            raise CaptureError(path, f"{label}: 'w'/'h' are missing.", "add the image size \"w\" and \"h\".")
        w, h = image_size
    try:
        w, h = int(w), int(h)
    except (TypeError, ValueError):
        raise CaptureError(path, f"{label}: 'w'/'h' are not integers.", "write the image size in pixels.") from None
    if w <= 0 or h <= 0:
        raise CaptureError(path, f"{label}: image size {w}x{h} is not positive.", "write the size in pixels.")
    fl_x = _intrinsic(fr, top, "fl_x")
    if fl_x is None:
        ang = _intrinsic(fr, top, "camera_angle_x")
        if ang is not None:
            fl_x = 0.5 * w / math.tan(0.5 * float(ang))
    if fl_x is None:
        raise CaptureError(path, f"{label}: the focal length 'fl_x' (or 'camera_angle_x') is missing.",
                           'add "fl_x" (and "fl_y") in pixels, at the top level or per frame.')
    fl_y = _intrinsic(fr, top, "fl_y")
    fl_y = fl_x if fl_y is None else fl_y
    cx = _intrinsic(fr, top, "cx")
    cy = _intrinsic(fr, top, "cy")
    cx = w / 2 if cx is None else cx
    cy = h / 2 if cy is None else cy
    vals = {}
    for k, v in (("fl_x", fl_x), ("fl_y", fl_y), ("cx", cx), ("cy", cy)):
        try:
            vals[k] = float(v)
        except (TypeError, ValueError):
            raise CaptureError(path, f"{label}: '{k}' is not a number ({v!r}).", f"write '{k}' in pixels.") from None
        if not math.isfinite(vals[k]):
            raise CaptureError(path, f"{label}: '{k}' is not finite.", f"write a finite '{k}'.")
    if vals["fl_x"] <= 0 or vals["fl_y"] <= 0:
        raise CaptureError(path, f"{label}: the focal length must be positive (fl_x={vals['fl_x']}, fl_y={vals['fl_y']}).",
                           "write the focal length in pixels (> 0).")
    if vals["cx"] < 0 or vals["cy"] < 0:
        raise CaptureError(path, f"{label}: the principal point is negative (cx={vals['cx']}, cy={vals['cy']}).",
                           "write cx, cy in pixels from the top-left corner.")

    m = fr.get("transform_matrix")
    if m is None:
        raise CaptureError(path, f"{label}: 'transform_matrix' is missing.", "add the 4x4 camera-to-world matrix.")
    try:
        c2w = np.asarray(m, dtype=np.float64)
    except (TypeError, ValueError):
        raise CaptureError(path, f"{label}: 'transform_matrix' is not a 4x4 array of numbers.",
                           "write 4 rows of 4 numbers (camera-to-world).") from None
    if c2w.shape == (3, 4):
        c2w = np.vstack([c2w, [0, 0, 0, 1]])
    if c2w.shape != (4, 4):
        raise CaptureError(path, f"{label}: 'transform_matrix' has shape {list(c2w.shape)}, expected 4x4.",
                           "write 4 rows of 4 numbers (camera-to-world).")
    if not np.isfinite(c2w).all():
        raise CaptureError(path, f"{label}: 'transform_matrix' holds NaN or infinity.", "re-export the cameras.")
    r = c2w[:3, :3]
    det = np.linalg.det(r)
    if abs(det) < 1e-8:
        raise CaptureError(path, f"{label}: 'transform_matrix' is degenerate (determinant {det:.3g}).",
                           "re-export the cameras; the rotation part must be orthonormal.")
    if not np.allclose(c2w[3], [0, 0, 0, 1], atol=1e-6) or not np.allclose(r.T @ r, np.eye(3), atol=1e-4) or det < 0:
        raise CaptureError(path, f"{label}: 'transform_matrix' is not a rigid transform (rotation + translation; "
                           f"det {det:.4f}).",
                           "remove scale/shear/mirroring from the cameras (scale the mesh instead) and keep the last "
                           "row 0 0 0 1.")
    return Camera(w=w, h=h, **vals, c2w=c2w)


def _image_size(path: Path) -> tuple[int, int]:
    """(w, h) from the file header, without decoding; raises CaptureError when unreadable."""
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError as e:
        raise os_error(path, e, "image") from None
    try:
        if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
            return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
        if path.suffix.lower() == ".exr":
            a = read_image(path)
            return a.shape[1], a.shape[0]
        try:
            from PIL import Image
        except ModuleNotFoundError:
            raise CaptureError(path, "reading JPEG frames needs the Pillow package, which is not installed.",
                               "install the dependencies (pip install pillow, or the add-on's Install "
                               "Dependencies button), or convert the frames to PNG.") from None
        with Image.open(path) as im:
            return im.size
    except CaptureError:
        raise
    except Exception as e:
        raise CaptureError(path, f"cannot read the image: it is damaged or not an image ({describe(e)}).",
                           "re-export it as 8/16-bit PNG or JPEG.") from None


def _kind(path: Path, what: str) -> str | None:
    """"file", "dir", "other" or None (absent); an unreadable folder on the way is one clear CaptureError."""
    import stat

    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    except NotADirectoryError:
        return None
    except OSError as e:
        # EACCES on a path means a folder above it cannot be searched: the deepest one that can be stat'ed
        parent = next((p for p in path.parents if _searchable(p)), path.parent)
        raise CaptureError(parent, f"cannot open the folder to read the {what} {path.name} ({describe(e)}).",
                           "check the folder's permissions (it must be readable and searchable, e.g. chmod u+rx)."
                           ) from None
    return "dir" if stat.S_ISDIR(st.st_mode) else "file" if stat.S_ISREG(st.st_mode) else "other"


def _searchable(folder: Path) -> bool:
    try:
        folder.stat()
        return True
    except OSError:
        return False


def load_capture(folder: str | Path, template: Template | None = None, require_ict: bool = True,
                 views: int | None = None, ict_dir: str | Path | None = None, with_mesh: bool = True) -> Capture:
    """Read and validate a capture folder.

    require_ict: the mesh must have ICT topology (needed by the prior); with
    False, any mesh is accepted and one without UVs is unwrapped with xatlas
    (renderable and fittable with --method optimize only).
    views: when given, the capture must hold at least that many frames.
    with_mesh: False reads frames and cameras only (mesh is None), for `dora register`, which makes the mesh.
    Raises CaptureError naming the file, the field and the fix.
    """
    folder = Path(folder)
    kind = _kind(folder, "capture folder")
    if kind is None:
        raise CaptureError(folder, "the capture folder does not exist.", "pass the folder that holds transforms.json.")
    if kind != "dir":
        raise CaptureError(folder, "is a file, not a folder.", "pass the capture folder (the one that holds "
                           "transforms.json), not a file in it.")
    tpath = folder / "transforms.json"
    if _kind(tpath, "file") is None:
        raise CaptureError(tpath, "transforms.json is missing.",
                           f"write the cameras and frames as in {FORMAT_DOC} (NeRF/Blender convention).")
    top = read_json(tpath)  # its errors already name the file and the fix
    if not isinstance(top, dict):
        raise CaptureError(tpath, "must hold a JSON object with 'frames'.", f"see {FORMAT_DOC}.")
    frames_json = top.get("frames")
    if not isinstance(frames_json, list) or not frames_json:
        raise CaptureError(tpath, "'frames' is missing or empty.", "list the frames with file_path and transform_matrix.")

    frames: list[Frame] = []
    seen: dict[str, int] = {}
    for i, fr in enumerate(frames_json):
        label = f"frames[{i}]"
        if not isinstance(fr, dict):
            raise CaptureError(tpath, f"{label} is {type(fr).__name__}, not an object.",
                               'write each frame as {"file_path": ..., "transform_matrix": ...}.')
        if fr.get("file_path") in (None, ""):
            raise CaptureError(tpath, f"{label}: 'file_path' is missing.", 'add "file_path": "image/00000.png".')
        if not isinstance(fr["file_path"], str):
            raise CaptureError(tpath, f"{label}: 'file_path' is {fr['file_path']!r}, not a string.",
                               'write the image path as a string, e.g. "file_path": "image/00000.png".')
        fp = fr["file_path"]
        rel = fp[2:] if fp.startswith("./") else fp
        if not Path(rel).suffix:
            rel += ".png"
        img = (folder / rel)
        key = str(img.resolve())
        if key in seen:
            raise CaptureError(tpath, f"{label}: duplicate frame: '{fp}' is also frames[{seen[key]}].",
                               "list every image once.")
        seen[key] = i
        kind = _kind(img, "image")
        if kind is None:
            raise CaptureError(img, f"the frame image of {label} does not exist.",
                               "check 'file_path' (relative to the capture folder).")
        if kind != "file":
            raise CaptureError(img, f"the frame image of {label} is a folder, not a file.",
                               "check 'file_path' (relative to the capture folder).")
        size = _image_size(img)
        cam = _parse_camera(fr, top, tpath, label, size)
        if size != (cam.w, cam.h):
            raise CaptureError(img, f"the image is {size[0]}x{size[1]} but transforms.json says {cam.w}x{cam.h}.",
                               "resize the image or correct 'w'/'h' (and the intrinsics).")
        mpath = folder / "mask" / img.name
        if _kind(mpath, "mask") is None:
            mpath = None
        else:
            msize = _image_size(mpath)
            if msize != size:
                raise CaptureError(mpath, f"the mask is {msize[0]}x{msize[1]} but its frame is {size[0]}x{size[1]}.",
                                   "save the mask at the frame's size (same file name as the frame).")
        frames.append(Frame(index=i, file_path=fp, image_path=img, mask_path=mpath, camera=cam))

    if views is not None and len(frames) < views:
        raise CaptureError(tpath, f"{views} views requested, but the capture has {len(frames)} frames.",
                           f"use --views {len(frames)} or fewer, or add frames.")

    mpath = folder / "mesh.obj"
    mesh = read_obj(mpath) if with_mesh else None
    ict = True
    if not with_mesh:
        pass
    elif require_ict:
        template = template or load_template(ict_dir)
        mesh = check_ict_topology(mesh, template, mpath)
    else:
        try:
            template = template or load_template(ict_dir)
            mesh = check_ict_topology(mesh, template, mpath)
        except (CaptureError, FileNotFoundError):
            ict = False
            if not mesh.has_uvs:
                from .mesh import unwrap_xatlas

                mesh = unwrap_xatlas(mesh)

    lpath = folder / "lighting.json"
    # anything named lighting.json (even a folder) is read, so that a broken one is reported, never ignored
    lighting = Lighting.from_json(read_json(lpath), lpath) if _kind(lpath, "file") is not None else Lighting()
    gt = folder / "gt"
    return Capture(folder=folder, frames=frames, mesh=mesh, lighting=lighting,
                   gt_dir=gt if gt.is_dir() else None, ict=ict,
                   meta={k: v for k, v in top.items() if k != "frames"})


def capture_fingerprint(folder: str | Path) -> str:
    """sha256 of transforms.json and mesh.obj: what a reconstruction depends on besides the images (which the
    cameras name). Lets `dora evaluate` tell a moved or copied capture (same print) from another one."""
    import hashlib

    h = hashlib.sha256()
    for name in ("transforms.json", "mesh.obj"):
        h.update(name.encode() + b"\0")
        try:
            h.update((Path(folder) / name).read_bytes())
        except OSError:
            h.update(b"<unreadable>")
    return h.hexdigest()


# ============================================================================ writing


def write_capture(folder: str | Path, cameras: list[Camera], images: list[np.ndarray], mesh: Mesh,
                  masks: list[np.ndarray] | None = None, lighting: Lighting | None = None,
                  extra: dict | None = None) -> Path:
    """Write a capture folder (atomically, file by file): transforms.json last, so a folder with a
    transforms.json is complete. Images are float code values in [0, 1], written as 8-bit PNG."""
    from .fileio import write_image_8bit
    from .mesh import write_obj

    folder = Path(folder)
    (folder / "image").mkdir(parents=True, exist_ok=True)
    write_obj(mesh, folder / "mesh.obj", header="DoRA Face Capture synthetic subject (ICT topology)")
    frames = []
    c0 = cameras[0]
    shared = all(c.to_json() == c0.to_json() for c in cameras)
    for i, (cam, img) in enumerate(zip(cameras, images)):
        name = f"{i:05d}.png"
        write_image_8bit(folder / "image" / name, img)
        if masks is not None:
            (folder / "mask").mkdir(exist_ok=True)
            write_image_8bit(folder / "mask" / name, masks[i].astype(np.float32))
        fr = {"file_path": f"image/{name}", "transform_matrix": cam.c2w.tolist()}
        if not shared:
            fr.update(cam.to_json())
        frames.append(fr)
    if lighting is not None:
        write_json(folder / "lighting.json", lighting.to_json())
    top = (c0.to_json() if shared else {}) | (extra or {}) | {"frames": frames}
    write_json(folder / "transforms.json", top)
    return folder

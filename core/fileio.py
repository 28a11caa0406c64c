"""Files in and out: images (PNG 8/16-bit, JPEG, EXR, TIFF), JSON, atomic writes.

Array conventions: images are numpy arrays `[H, W, C]` (C = 1 or 3, a grey
image may also be `[H, W]`), row 0 is the top row of the file, values are
float32 in [0, 1] for PNG/JPEG/TIFF (the stored code values, no transfer
function applied) and raw floats for EXR.

Every writer goes through `atomic_path`: the data is written to a temporary
file in the destination folder and renamed over the target only when complete,
so an interrupted job never leaves a half-written file under a final name.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from .errors import CaptureError, DoraError, WriteError, describe, os_error

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".exr", ".tif", ".tiff")


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path next to `path`; rename it to `path` on success.

    Any OSError on the way (a full disk, an I/O error, the folder gone) becomes a WriteError naming `path`
    (still an OSError, with the errno); the temporary file is removed in every case."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix + ".tmp", dir=path.parent)
        os.close(fd)
    except OSError as e:
        raise (e if isinstance(e, WriteError) else WriteError(path, e)) from None
    tmp = Path(tmp)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; final files get the usual permissions
        os.replace(tmp, path)
    except WriteError:
        raise
    except OSError as e:
        raise WriteError(path, e) from None
    finally:
        with contextlib.suppress(OSError):  # an I/O error here must not hide the one above
            if tmp.exists():
                tmp.unlink()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_json(path: str | Path, data: Any) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2, default=_json_default) + "\n")


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "tolist"):  # torch tensors
        return o.tolist()
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


def read_json(path: str | Path) -> Any:
    """Parse a JSON file; every failure is one CaptureError naming the file and the fix."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise CaptureError(path, "is not a UTF-8 text file, so not JSON.", "save it as UTF-8 JSON.") from None
    except OSError as e:
        raise os_error(path, e, "JSON file") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise CaptureError(path, f"not valid JSON ({e.msg} at line {e.lineno}, column {e.colno}).",
                           "fix the JSON syntax there.") from None


# ----------------------------------------------------------------------------- images


_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_EXR_MAGIC = b"\x76\x2f\x31\x01"
_TIFF_MAGIC = (b"II*\x00", b"MM\x00*")


def read_image(path: str | Path) -> np.ndarray:
    """Read an image as float32 `[H, W, C]`, code values in [0, 1] (EXR: raw floats).

    The decoder is chosen by the file's content, not its extension (a JPEG saved as .png reads as the JPEG
    it is). Raises CaptureError naming the file when it is missing, unreadable or damaged.
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(8)
    except OSError as e:
        raise os_error(path, e, "image") from None
    try:
        if head.startswith(_EXR_MAGIC):
            return read_exr(path)
        if head.startswith(_PNG_MAGIC):
            return _read_png(path)
        if head[:4] in _TIFF_MAGIC:
            return _read_tiff(path)
        return _read_pillow(path)
    except DoraError:
        raise
    except OSError as e:
        # the system's errors (permission, EIO from a failing disk) are the disk's, not the file's; decoders
        # raise OSErrors without an errno ("image file is truncated")
        if e.errno is not None or isinstance(e, (PermissionError, IsADirectoryError, FileNotFoundError)):
            raise os_error(path, e, "image") from None
        raise _damaged(path, e) from None
    except Exception as e:  # decoder errors of every kind: one clear message
        raise _damaged(path, e) from None


def _damaged(path: Path, e: BaseException) -> CaptureError:
    return CaptureError(path, f"cannot read the image: it is damaged, truncated or not an image ({describe(e)}).",
                        "re-export it as 8/16-bit PNG, JPEG or EXR.")


def _read_pillow(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        im.load()
        if im.mode in ("I;16", "I;16B", "I;16L", "I"):
            a = np.asarray(im, dtype=np.float32) / 65535.0
            return a[..., None]
        if im.mode == "F":
            return np.asarray(im, dtype=np.float32)[..., None]
        if im.mode not in ("L", "RGB", "RGBA", "LA"):
            im = im.convert("RGB")
        a = np.asarray(im, dtype=np.float32) / 255.0
    if a.ndim == 2:
        a = a[..., None]
    return a


def _read_png(path: Path) -> np.ndarray:
    # Pillow reduces 16-bit RGB PNGs to 8 bits, so PNGs go through pypng.
    import png

    with open(path, "rb") as f:  # pypng leaves a file it opened by name unclosed (a ResourceWarning per frame)
        width, height, rows, info = png.Reader(file=f).asDirect()
        planes = info["planes"]
        depth = info["bitdepth"]
        dtype = np.uint16 if depth > 8 else np.uint8
        a = np.vstack([np.asarray(r, dtype=dtype) for r in rows]).reshape(height, width, planes)
    return a.astype(np.float32) / float(2**depth - 1)


def _read_tiff(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        if im.mode in ("RGB", "RGBA", "L", "I;16", "I;16B", "F", "I"):
            return _read_pillow(path)
    raise DoraError(f"{path}: this TIFF layout ({im.mode}) is not supported. Fix: convert it to 16-bit PNG or EXR.")


def write_png(path: str | Path, image: np.ndarray, bits: int = 16) -> None:
    """Write float code values in [0, 1] (`[H, W]`, `[H, W, 1]` or `[H, W, 3]`) as an 8/16-bit PNG."""
    import png

    a = np.asarray(image, dtype=np.float64)
    if a.ndim == 2:
        a = a[..., None]
    h, w, c = a.shape
    if c not in (1, 3, 4):
        raise ValueError(f"write_png: expected 1, 3 or 4 channels, got {c}")
    scale = 2**bits - 1
    q = np.clip(np.round(np.nan_to_num(a) * scale), 0, scale).astype(np.uint16 if bits == 16 else np.uint8)
    writer = png.Writer(w, h, greyscale=(c == 1), alpha=(c == 4), bitdepth=bits, compression=6)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        writer.write_array(f, q.reshape(-1))


def read_exr(path: str | Path) -> np.ndarray:
    """Read an EXR (RGB, RGBA or Y) as float32 `[H, W, C]`."""
    import OpenEXR

    with OpenEXR.File(str(path)) as f:
        ch = f.channels()
        if "RGB" in ch:
            a = ch["RGB"].pixels
        elif "RGBA" in ch:
            a = ch["RGBA"].pixels[..., :3]
        elif "Y" in ch:
            a = ch["Y"].pixels[..., None]
        elif all(k in ch for k in ("R", "G", "B")):
            a = np.stack([ch[k].pixels for k in ("R", "G", "B")], axis=-1)
        else:
            raise DoraError(f"{path}: EXR without RGB or Y channels (has {sorted(ch)}).")
    a = np.asarray(a, dtype=np.float32)
    if a.ndim == 2:
        a = a[..., None]
    return a


def write_exr(path: str | Path, image: np.ndarray) -> None:
    """Write float32 `[H, W, C]` (C = 1 or 3) as a float EXR (ZIP compression)."""
    import OpenEXR

    a = np.ascontiguousarray(np.asarray(image, dtype=np.float32))
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    name = "Y" if a.ndim == 2 else "RGB"
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path) as tmp:
        with OpenEXR.File(header, {name: a}) as f:
            try:
                _exr_write(f, str(tmp))
            except RuntimeError as e:  # OpenEXR reports a failed write (a full disk) as a RuntimeError
                raise _exr_os_error(e) from None


def _exr_write(f, path: str) -> None:
    f.write(path)


def _exr_os_error(e: RuntimeError) -> OSError:
    """OpenEXR's RuntimeError ('Failed to write ... No space left on device.') as the OSError it stands for."""
    text = str(e)
    for code in (errno.ENOSPC, errno.EDQUOT, errno.EIO, errno.EFBIG, errno.EROFS, errno.EACCES):
        if os.strerror(code) in text:
            return OSError(code, os.strerror(code))
    return OSError(errno.EIO, f"OpenEXR could not write the file: {text}")


def write_image_8bit(path: str | Path, image: np.ndarray, quality: int = 92) -> None:
    """Preview images (contact sheets, previews): 8-bit PNG or JPEG through Pillow."""
    from PIL import Image

    a = np.asarray(image, dtype=np.float64)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    q = np.clip(np.round(np.nan_to_num(a) * 255), 0, 255).astype(np.uint8)
    path = Path(path)
    with atomic_path(path) as tmp:
        fmt = "JPEG" if path.suffix.lower() in (".jpg", ".jpeg") else "PNG"
        Image.fromarray(q).save(tmp, format=fmt, **({"quality": quality} if fmt == "JPEG" else {}))


# ----------------------------------------------------------------------------- colour


def srgb_to_linear(x):
    """IEC 61966-2-1 decoding; works on numpy arrays and torch tensors."""
    lib = _lib(x)
    x = lib.clip(x, 0.0, 1.0) if lib is np else x.clamp(0.0, 1.0)
    return lib.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x):
    """IEC 61966-2-1 encoding of linear values in [0, 1]; numpy or torch."""
    lib = _lib(x)
    x = lib.clip(x, 0.0, 1.0) if lib is np else x.clamp(0.0, 1.0)
    # The clamp inside the power keeps the unused branch finite (and its gradient NaN-free).
    lo = x * 12.92
    hi = 1.055 * (lib.maximum(x, 0.0031308) if lib is np else x.clamp_min(0.0031308)) ** (1 / 2.4) - 0.055
    return lib.where(x <= 0.0031308, lo, hi)


def _lib(x):
    if isinstance(x, np.ndarray) or np.isscalar(x):
        return np
    import torch

    return torch

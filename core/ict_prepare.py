"""`dora ict-prepare ICT_FACEKIT_FOLDER`: the ICT face template files, built from the official ICT-FaceKit download.

The reflectance prior works in the UV space of the ICT-FaceKit face region, and
the core reads three files (core/mesh.py's `load_template`):

- `face.obj`: the generic neutral mesh cut to the face region (vertices
  0..9408, polygons 0..9229, the UVs those polygons use), in centimetres;
- `identities.npz`: `deltas`, float16 [100, 9409, 3], identityNNN.obj minus the
  neutral mesh on those vertices (how ICT-FaceKit's own face_model_io.py
  computes its identity shape modes);
- `landmarks.json`: `multi_pie_68`, FaceXModel/vertex_indices.json's
  `idx_to_landmark_verts`.

The input is the ICT-FaceKit repository as GitHub gives it
(https://github.com/ICT-VGL/ICT-FaceKit, "Code > Download ZIP", unpacked) or its
FaceXModel/ folder. ICT-FaceKit is MIT-licensed; its LICENSE is copied along.
The output is written into a staging folder and renamed into place, so a
folder with face.obj is always complete.

The output is byte-for-byte reproducible (the npz is written with a fixed
timestamp), and `SHA256SUMS` lists the checksum of each file in the format of
`sha256sum -c`. The copy that ships in core/data/ict/ was made this way from
ICT-FaceKit's repository; tests/test_ict_prepare.py checks it against its sums.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import tempfile
import threading
import zipfile
from pathlib import Path
from typing import Callable

import numpy as np

from .errors import Cancelled, TemplateError
from .mesh import ICT_FACE_POLYGONS, ICT_FACE_VERTICES, user_ict_dir

FACEKIT_URL = "https://github.com/ICT-VGL/ICT-FaceKit"
NEUTRAL = "generic_neutral_mesh.obj"
N_IDENTITIES = 100
N_LANDMARKS = 68
OUTPUT_FILES = ("face.obj", "identities.npz", "landmarks.json")
CHECKSUMS = "SHA256SUMS"
_GET = f"Fix: download ICT-FaceKit ({FACEKIT_URL}, Code > Download ZIP), unpack it and pass that folder."


def find_model_folder(src: str | Path) -> Path:
    """The FaceXModel folder: `src` itself or `src/FaceXModel`."""
    src = Path(src).expanduser()
    if not src.is_dir():
        raise TemplateError(f"{src}: not a folder. {_GET}")
    for c in (src / "FaceXModel", src):
        if (c / NEUTRAL).is_file():
            return c
    raise TemplateError(f"{src}: no FaceXModel/{NEUTRAL} in this folder (not an ICT-FaceKit download?). {_GET}")


def _read_lines(path: Path) -> list[str]:
    try:
        return path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as e:
        raise TemplateError(f"{path}: cannot read it ({e.strerror or type(e).__name__}). "
                            "Fix: check the file's permissions, or download ICT-FaceKit again.") from None


def _vertices(path: Path, n: int, lines: list[str] | None = None) -> np.ndarray:
    """The first n `v` lines of an OBJ as float64 [n, 3]."""
    rows = []
    for ln in (lines if lines is not None else _read_lines(path)):
        if ln.startswith("v "):
            rows.append(ln.split()[1:4])
            if len(rows) == n:
                break
    if len(rows) < n:
        raise TemplateError(f"{path}: has {len(rows)} vertices, the ICT face needs {n}. "
                            "Fix: download ICT-FaceKit again (the file is truncated or not ICT-FaceKit's).")
    try:
        return np.asarray(rows, dtype=np.float64)
    except ValueError:
        raise TemplateError(f"{path}: a vertex line is not three numbers. Fix: download ICT-FaceKit again.") from None


def _face_obj_text(path: Path, lines: list[str], verts: np.ndarray) -> str:
    """The face region of the neutral mesh: its vertices, the UVs its polygons use, its polygons."""
    uvs = [ln for ln in lines if ln.startswith("vt ")]
    faces = [ln for ln in lines if ln.startswith("f ")][:ICT_FACE_POLYGONS]
    if len(faces) < ICT_FACE_POLYGONS:
        raise TemplateError(f"{path}: has {len(faces)} polygons, the ICT face region needs {ICT_FACE_POLYGONS}. "
                            "Fix: download ICT-FaceKit again.")
    max_v = max_vt = 0
    for f in faces:
        for corner in f.split()[1:]:
            parts = corner.split("/")
            max_v = max(max_v, int(parts[0]))
            if len(parts) < 2 or not parts[1]:
                raise TemplateError(f"{path}: polygon '{f}' has no UV index. Fix: download ICT-FaceKit again.")
            max_vt = max(max_vt, int(parts[1]))
    if max_v > ICT_FACE_VERTICES or max_vt > len(uvs):
        raise TemplateError(f"{path}: the first {ICT_FACE_POLYGONS} polygons use vertices beyond {ICT_FACE_VERTICES} "
                            "(not ICT-FaceKit's topology). Fix: download ICT-FaceKit again.")
    out = ["# ICT-FaceKit generic neutral mesh, Face region only "
           f"(vertices 0..{ICT_FACE_VERTICES - 1}, polygons 0..{ICT_FACE_POLYGONS - 1}).",
           f"# Source: ICT-FaceKit FaceXModel/{NEUTRAL}. Copyright (c) 2020 USC Institute for Creative "
           "Technologies. MIT License (see LICENSE).",
           "# Units: centimetres. UVs: the face UV tile [0,1]x[0,1]."]
    out += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in verts]
    out += uvs[:max_vt]
    out += faces
    return "\n".join(out) + "\n"


def _landmarks(model: Path) -> list[int]:
    path = model / "vertex_indices.json"
    if not path.is_file():
        raise TemplateError(f"{path}: missing (ICT-FaceKit keeps the landmark indices there). {_GET}")
    try:
        lm = json.loads("\n".join(_read_lines(path)))["idx_to_landmark_verts"]
    except (ValueError, KeyError, TypeError):
        raise TemplateError(f"{path}: no 'idx_to_landmark_verts' list in it. Fix: download ICT-FaceKit again.") from None
    if (not isinstance(lm, list) or len(lm) != N_LANDMARKS
            or not all(isinstance(i, int) and 0 <= i < ICT_FACE_VERTICES for i in lm)):
        raise TemplateError(f"{path}: 'idx_to_landmark_verts' must be {N_LANDMARKS} vertex indices below "
                            f"{ICT_FACE_VERTICES}. Fix: download ICT-FaceKit again.")
    return lm


def write_npz(path: Path, **arrays: np.ndarray) -> None:
    """np.savez_compressed with a fixed timestamp on every member, so the same arrays give the same bytes."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=9) as z:
        for name, a in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(a), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            z.writestr(info, buf.getvalue(), compresslevel=9)


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_checksums(folder: Path) -> dict[str, str]:
    """SHA256SUMS of a prepared folder: {file name: hex digest}."""
    out = {}
    for line in (Path(folder) / CHECKSUMS).read_text().splitlines():
        if line.strip():
            digest, name = line.split(maxsplit=1)
            out[name.lstrip("*")] = digest
    return out


def prepare(src: str | Path, out: str | Path | None = None, force: bool = False,
            progress: Callable[[int, int, str], None] | None = None,
            cancel: threading.Event | None = None) -> Path:
    """Build face.obj, identities.npz and landmarks.json in `out` (default: user_ict_dir()); returns `out`.

    progress(step, total, message) is called per file read; `cancel` stops between files (Cancelled).
    """
    model = find_model_folder(src)
    out = Path(out).expanduser() if out else user_ict_dir()
    if out.exists() and not out.is_dir():
        raise TemplateError(f"{out}: exists and is not a folder. Fix: choose another output folder.")
    if out.is_dir() and any((out / f).exists() for f in OUTPUT_FILES) and not force:
        raise TemplateError(f"{out}: already holds an ICT template. Fix: pass --force to rebuild it, "
                            "or choose another folder.")
    ids = [model / f"identity{k:03d}.obj" for k in range(N_IDENTITIES)]
    missing = [p.name for p in ids if not p.is_file()]
    if missing:
        raise TemplateError(f"{model}: {len(missing)} identity files missing (first: {missing[0]}); the template "
                            f"needs identity000.obj .. identity{N_IDENTITIES - 1:03d}.obj. {_GET}")
    landmarks = _landmarks(model)
    total = N_IDENTITIES + 1

    def step(i: int, msg: str) -> None:
        if cancel is not None and cancel.is_set():
            raise Cancelled("ICT template preparation cancelled")
        if progress is not None:
            progress(i, total, msg)

    step(0, f"reading {NEUTRAL}")
    npath = model / NEUTRAL
    lines = _read_lines(npath)
    neutral = _vertices(npath, ICT_FACE_VERTICES, lines)
    face_text = _face_obj_text(npath, lines, neutral)
    del lines
    deltas = np.empty((N_IDENTITIES, ICT_FACE_VERTICES, 3), dtype=np.float16)
    for k, p in enumerate(ids):
        step(k + 1, f"reading {p.name}")
        deltas[k] = (_vertices(p, ICT_FACE_VERTICES) - neutral).astype(np.float16)

    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.staging.", dir=out.parent))
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(staging, 0o777 & ~umask)  # mkdtemp makes it 0700; the template is an ordinary folder
    except OSError as e:
        raise TemplateError(f"{out}: cannot write there ({e.strerror or type(e).__name__}). "
                            "Fix: choose a folder you can write to.") from None
    try:
        (staging / "face.obj").write_text(face_text)
        write_npz(staging / "identities.npz", deltas=deltas)
        (staging / "landmarks.json").write_text(json.dumps({"multi_pie_68": landmarks}))
        for lic in (model.parent / "LICENSE", model / "LICENSE"):
            if lic.is_file():
                shutil.copyfile(lic, staging / "LICENSE")
                break
        (staging / "README.md").write_text(
            f"# ICT face template\n\nBuilt by `dora ict-prepare` from ICT-FaceKit's {model.name} folder ({FACEKIT_URL}, "
            "MIT License: see LICENSE).\nface.obj: the face region of the generic neutral mesh; identities.npz: "
            "`deltas` float16 [100, 9409, 3]; landmarks.json: `multi_pie_68` vertex indices.\n"
            f"{CHECKSUMS}: the files' SHA-256 (`sha256sum -c {CHECKSUMS}` checks them).\n")
        (staging / CHECKSUMS).write_text("".join(f"{sha256(staging / f)}  {f}\n" for f in OUTPUT_FILES))
        if out.is_dir():  # --force: the old folder goes aside, then away, so `out` is never half-written
            aside = Path(tempfile.mkdtemp(prefix=f".{out.name}.old.", dir=out.parent))
            os.replace(out, aside / "old")
            os.replace(staging, out)
            shutil.rmtree(aside, ignore_errors=True)
        else:
            os.replace(staging, out)
    except OSError as e:
        raise TemplateError(f"{out}: cannot write the template ({e.strerror or type(e).__name__}). "
                            "Fix: choose a folder you can write to, with about 10 MB free.") from None
    finally:
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)
    if progress is not None:
        progress(total, total, f"ICT template written to {out}")
    return out


def _cmd(args) -> int:
    def show(i, n, msg):
        if i in (0, n) or i % 25 == 0:
            print(f"[{i}/{n}] {msg}", flush=True)

    out = prepare(args.facekit, args.out, force=args.force, progress=show)
    print(out)
    return 0


def add_commands(sub) -> None:
    p = sub.add_parser("ict-prepare", help="build the ICT face template from the ICT-FaceKit download",
                       description="Build face.obj, identities.npz and landmarks.json (the ICT face template the "
                                   f"prior needs) from the official ICT-FaceKit download ({FACEKIT_URL}).")
    p.add_argument("facekit", type=Path, metavar="ICT_FACEKIT_FOLDER",
                   help="the unpacked ICT-FaceKit download (or its FaceXModel folder)")
    p.add_argument("--out", type=Path, default=None,
                   help=f"output folder (default: {user_ict_dir()}, where the core looks without $DORA_ICT_DIR)")
    p.add_argument("--force", action="store_true", help="rebuild a folder that already holds a template")
    p.set_defaults(func=_cmd)

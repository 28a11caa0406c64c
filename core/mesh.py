"""Meshes: the OBJ reader, the ICT face template, vertex normals and MikkTSpace tangents.

Conventions
- A `Mesh` keeps polygons as they are in the file (quads and triangles) with
  per-corner vertex, UV and normal indices, so vertex identity survives UV
  seams (trimesh's loader splits vertices there, which breaks ICT topology).
- Rendering triangles split polygon (0, 1, 2, 3, ...) as a fan
  (0, 1, 2), (0, 2, 3), ... which is how Blender tessellates quads.
- Per-corner quantities (normals, tangents, signs) are arrays `[C, ...]` with C
  the number of polygon corners in file order.
- UVs live in the tile [0, 1] x [0, 1]; v = 0 is the bottom row of a map image.
- Units are those of the file (the ICT template is in centimetres, +Y up, the
  face looks toward +Z).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path

import numpy as np

from .errors import CaptureError, TemplateError, os_error

ICT_FACE_VERTICES = 9409
ICT_FACE_POLYGONS = 9230
ICT_TEMPLATE_ID = "ict-facekit-face-v1"

ICT_HELP = (
    "The ICT-FaceKit face template (MIT license) is needed: a folder with face.obj, "
    "identities.npz and landmarks.json. Fix: download ICT-FaceKit (https://github.com/ICT-VGL/ICT-FaceKit, "
    "Code > Download ZIP), unpack it and run `dora ict-prepare ICT_FACEKIT_FOLDER` (in Blender: Preferences > "
    "Add-ons > DoRA Face Capture > Prepare ICT Template), or set $DORA_ICT_DIR (the add-on preference "
    "'ICT Template Folder') to a prepared folder."
)


@dataclass
class Mesh:
    """A polygon mesh with per-corner attributes.

    vertices:  float64 [V, 3]
    poly_start: int64 [P + 1]; polygon k owns corners poly_start[k]:poly_start[k+1]
    corner_v:  int64 [C] vertex index of each corner
    uvs:       float64 [U, 2] or None; corner_uv int64 [C] (or None)
    normals:   float64 [Nn, 3] from `vn` lines or None; corner_vn int64 [C] (or None)
    """

    vertices: np.ndarray
    poly_start: np.ndarray
    corner_v: np.ndarray
    uvs: np.ndarray | None = None
    corner_uv: np.ndarray | None = None
    normals: np.ndarray | None = None
    corner_vn: np.ndarray | None = None
    source: str = ""

    # ------------------------------------------------------------------ structure
    @property
    def n_polygons(self) -> int:
        return len(self.poly_start) - 1

    @property
    def n_corners(self) -> int:
        return len(self.corner_v)

    @property
    def has_uvs(self) -> bool:
        return self.uvs is not None and self.corner_uv is not None

    @cached_property
    def poly_sizes(self) -> np.ndarray:
        return np.diff(self.poly_start)

    @cached_property
    def triangle_corners(self) -> np.ndarray:
        """int64 [F, 3]: corner indices of the fan triangulation (Blender's quad split 0-2)."""
        tris = []
        for n in np.unique(self.poly_sizes):
            polys = np.nonzero(self.poly_sizes == n)[0]
            base = self.poly_start[polys]
            for k in range(1, n - 1):
                tris.append(np.stack([base, base + k, base + k + 1], axis=1))
        tri = np.concatenate(tris, axis=0)
        # keep the triangles ordered by polygon, so the face id is monotone
        order = np.argsort(np.searchsorted(self.poly_start, tri[:, 0], side="right"), kind="stable")
        return tri[order]

    @cached_property
    def triangle_polygon(self) -> np.ndarray:
        """int64 [F]: the polygon each rendering triangle comes from."""
        return np.searchsorted(self.poly_start, self.triangle_corners[:, 0], side="right") - 1

    @property
    def corner_uv_coords(self) -> np.ndarray:
        if not self.has_uvs:
            raise ValueError("mesh has no UVs")
        return self.uvs[self.corner_uv]

    def with_vertices(self, vertices: np.ndarray) -> "Mesh":
        """The same topology and UVs with new vertex positions (file normals dropped)."""
        return replace(self, vertices=np.asarray(vertices, dtype=np.float64), normals=None, corner_vn=None)

    # ------------------------------------------------------------------ ICT region
    def face_region(self) -> "Mesh":
        """Cut a full ICT mesh to its face region (vertices 0..9408, polygons 0..9229)."""
        if self.n_polygons == ICT_FACE_POLYGONS and len(self.vertices) == ICT_FACE_VERTICES:
            return self
        end = self.poly_start[ICT_FACE_POLYGONS]
        cv = self.corner_v[:end]
        if cv.max() >= ICT_FACE_VERTICES:
            raise ValueError("polygons 0..9229 use vertices beyond 9408: not ICT topology")
        return Mesh(
            vertices=self.vertices[:ICT_FACE_VERTICES].copy(),
            poly_start=self.poly_start[: ICT_FACE_POLYGONS + 1].copy(),
            corner_v=cv.copy(),
            uvs=self.uvs,
            corner_uv=None if self.corner_uv is None else self.corner_uv[:end].copy(),
            normals=self.normals,
            corner_vn=None if self.corner_vn is None else self.corner_vn[:end].copy(),
            source=self.source,
        )

    # ------------------------------------------------------------------ normals
    @cached_property
    def polygon_normals(self) -> np.ndarray:
        """float64 [P, 3] unit polygon normals (Newell's method, as Blender)."""
        p = self.vertices[self.corner_v]
        nxt = np.arange(self.n_corners) + 1
        last = self.poly_start[1:] - 1
        nxt[last] = self.poly_start[:-1]
        q = p[nxt]
        cross = np.stack(
            [
                (p[:, 1] - q[:, 1]) * (p[:, 2] + q[:, 2]),
                (p[:, 2] - q[:, 2]) * (p[:, 0] + q[:, 0]),
                (p[:, 0] - q[:, 0]) * (p[:, 1] + q[:, 1]),
            ],
            axis=1,
        )
        n = np.add.reduceat(cross, self.poly_start[:-1], axis=0)
        return _normalize(n)

    @cached_property
    def corner_angles(self) -> np.ndarray:
        """float64 [C]: the interior angle of each polygon corner."""
        p = self.vertices[self.corner_v]
        idx = np.arange(self.n_corners)
        start = np.repeat(self.poly_start[:-1], self.poly_sizes)
        size = np.repeat(self.poly_sizes, self.poly_sizes)
        local = idx - start
        prev = start + (local - 1) % size
        nxt = start + (local + 1) % size
        a = _normalize(p[prev] - p)
        b = _normalize(p[nxt] - p)
        return np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0))

    @cached_property
    def corner_normals(self) -> np.ndarray:
        """float64 [C, 3] unit shading normals per corner (contract: `vn` if present,
        else the corner-angle-weighted mean of the polygon normals, i.e. smooth shading)."""
        if self.normals is not None and self.corner_vn is not None:
            return _normalize(self.normals[self.corner_vn])
        poly_of_corner = np.repeat(np.arange(self.n_polygons), self.poly_sizes)
        w = self.corner_angles[:, None] * self.polygon_normals[poly_of_corner]
        vn = np.zeros_like(self.vertices)
        np.add.at(vn, self.corner_v, w)
        return _normalize(vn)[self.corner_v]

    # ------------------------------------------------------------------ tangents
    @cached_property
    def corner_tangents(self) -> tuple[np.ndarray, np.ndarray]:
        """MikkTSpace tangents: (float64 [C, 3] unit tangents, float64 [C] bitangent signs).

        B = sign * cross(N, T), as Blender's Normal Map node uses it.
        """
        return mikktspace(self)


def _normalize(v: np.ndarray, eps: float = 1e-20) -> np.ndarray:
    n = np.sqrt((v * v).sum(-1, keepdims=True))
    return v / np.maximum(n, eps)


# ============================================================================ MikkTSpace


def mikktspace(mesh: Mesh) -> tuple[np.ndarray, np.ndarray]:
    """Per-corner tangent space following Morten Mikkelsen's MikkTSpace (as in Blender).

    What the reference does, vectorized: quads split along the shorter UV
    diagonal; each triangle's tangent is the direction of increasing u,
    normalized and signed by the triangle's UV orientation; at each corner it
    is projected onto the tangent plane of the corner normal, normalized and
    weighted by the corner angle; corners are merged into groups that share
    position, normal, UV and UV orientation, and each group's tangent is the
    normalized sum. The bitangent sign is +1 for orientation-preserving
    triangles. (The reference also splits groups that are not edge-connected;
    on a manifold fan that never happens, so it is omitted.)
    """
    if not mesh.has_uvs:
        raise ValueError("MikkTSpace needs UVs")
    P = mesh.vertices[mesh.corner_v]
    T = mesh.uvs[mesh.corner_uv]
    N = mesh.corner_normals

    # Mikk's own triangulation for the tangent computation.
    tris = []
    sizes = mesh.poly_sizes
    tri_polys = np.nonzero(sizes == 3)[0]
    if len(tri_polys):
        b = mesh.poly_start[tri_polys]
        tris.append(np.stack([b, b + 1, b + 2], 1))
    quad_polys = np.nonzero(sizes == 4)[0]
    if len(quad_polys):
        b = mesh.poly_start[quad_polys]
        c0, c1, c2, c3 = b, b + 1, b + 2, b + 3
        d02 = ((T[c2] - T[c0]) ** 2).sum(-1)
        d13 = ((T[c3] - T[c1]) ** 2).sum(-1)
        p02 = ((P[c2] - P[c0]) ** 2).sum(-1)
        p13 = ((P[c3] - P[c1]) ** 2).sum(-1)
        diag02 = np.where(d02 < d13, True, np.where(d13 < d02, False, p02 < p13))
        t_a = np.where(diag02[:, None], np.stack([c0, c1, c2], 1), np.stack([c0, c1, c3], 1))
        t_b = np.where(diag02[:, None], np.stack([c0, c2, c3], 1), np.stack([c1, c2, c3], 1))
        tris += [t_a, t_b]
    for n in np.unique(sizes[sizes > 4]):
        polys = np.nonzero(sizes == n)[0]
        b = mesh.poly_start[polys]
        for k in range(1, n - 1):
            tris.append(np.stack([b, b + k, b + k + 1], 1))
    tri = np.concatenate(tris, 0)

    p0, p1, p2 = P[tri[:, 0]], P[tri[:, 1]], P[tri[:, 2]]
    t0, t1, t2 = T[tri[:, 0]], T[tri[:, 1]], T[tri[:, 2]]
    d1, d2 = p1 - p0, p2 - p0
    t21, t31 = t1 - t0, t2 - t0
    signed_area = t21[:, 0] * t31[:, 1] - t21[:, 1] * t31[:, 0]
    v_os = t31[:, 1:2] * d1 - t21[:, 1:2] * d2
    orient = signed_area > 0
    sgn = np.where(orient, 1.0, -1.0)[:, None]
    v_os = sgn * _normalize(v_os)

    # Per triangle corner: project, normalize, weight by the corner angle.
    tri_c = tri.reshape(-1)
    pos = P[tri].reshape(-1, 3, 3)
    e_prev = _normalize(pos[:, [2, 0, 1]] - pos)  # toward the previous corner
    e_next = _normalize(pos[:, [1, 2, 0]] - pos)
    n_c = N[tri]  # [F, 3, 3]
    # Mikk measures the angle between the edges projected onto the normal plane.
    e_prev = _normalize(e_prev - n_c * (n_c * e_prev).sum(-1, keepdims=True))
    e_next = _normalize(e_next - n_c * (n_c * e_next).sum(-1, keepdims=True))
    angle = np.arccos(np.clip((e_prev * e_next).sum(-1), -1.0, 1.0)).reshape(-1)
    vt = np.repeat(v_os, 3, axis=0)
    nn = n_c.reshape(-1, 3)
    vt = _normalize(vt - nn * (nn * vt).sum(-1, keepdims=True))
    contrib = vt * angle[:, None]
    tri_orient = np.repeat(orient, 3)

    # Group key: welded vertex (position, normal, uv) and orientation.
    key = np.concatenate(
        [np.round(P[tri_c], 6), np.round(nn, 5), np.round(T[tri_c], 6), tri_orient[:, None].astype(float)], axis=1
    )
    _, group = np.unique(key, axis=0, return_inverse=True)
    group = group.reshape(-1)
    acc = np.zeros((group.max() + 1, 3))
    np.add.at(acc, group, contrib)
    tangent_of_group = _normalize(acc)

    # Each file corner takes the group of its first triangle corner.
    tang = np.zeros((mesh.n_corners, 3))
    sign = np.zeros(mesh.n_corners)
    tang[tri_c] = tangent_of_group[group]
    sign[tri_c] = np.where(tri_orient, 1.0, -1.0)
    return tang, sign


# ============================================================================ OBJ I/O


def read_obj(path: str | Path) -> Mesh:
    """Read a Wavefront OBJ keeping per-corner v/vt/vn indices (no vertex splitting).

    Raises CaptureError naming the file and line for malformed content.
    """
    path = Path(path)
    if path.is_dir():
        raise CaptureError(path, "is a folder, not a file.", "replace it with the registered ICT mesh (an OBJ file).")
    if not path.is_file():
        raise CaptureError(path, "mesh file not found.", "put the registered ICT mesh there as mesh.obj.")
    try:
        return _parse_obj(path)
    except OSError as e:
        raise os_error(path, e, "mesh file") from None


def _parse_obj(path: Path) -> Mesh:
    verts: list[list[float]] = []
    uvs: list[list[float]] = []
    normals: list[list[float]] = []
    cv: list[int] = []
    cuv: list[int] = []
    cvn: list[int] = []
    starts = [0]
    uv_missing = False
    vn_missing = False
    with open(path, "r", errors="replace") as f:
        for lineno, line in enumerate(f, 1):
            if not line or line[0] == "#":
                continue
            parts = line.split()
            if not parts:
                continue
            tag = parts[0]
            try:
                if tag == "v":
                    verts.append([float(parts[1]), float(parts[2]), float(parts[3])])
                elif tag == "vt":
                    uvs.append([float(parts[1]), float(parts[2])])
                elif tag == "vn":
                    normals.append([float(parts[1]), float(parts[2]), float(parts[3])])
                elif tag == "f":
                    if len(parts) < 4:
                        raise ValueError("a face needs at least 3 corners")
                    for c in parts[1:]:
                        fields = c.split("/")
                        vi = int(fields[0])
                        cv.append(vi - 1 if vi > 0 else len(verts) + vi)
                        if len(fields) > 1 and fields[1]:
                            ti = int(fields[1])
                            cuv.append(ti - 1 if ti > 0 else len(uvs) + ti)
                        else:
                            uv_missing = True
                            cuv.append(-1)
                        if len(fields) > 2 and fields[2]:
                            ni = int(fields[2])
                            cvn.append(ni - 1 if ni > 0 else len(normals) + ni)
                        else:
                            vn_missing = True
                            cvn.append(-1)
                    starts.append(len(cv))
            except (ValueError, IndexError) as e:
                raise CaptureError(path, f"line {lineno} is not valid OBJ ({e}): {line.strip()[:80]!r}.",
                                   "re-export the mesh as OBJ.") from None
    if not verts or len(starts) < 2:
        raise CaptureError(path, "the OBJ has no vertices or no faces.", "export the mesh with its faces.")
    V = np.asarray(verts, dtype=np.float64)
    corner_v = np.asarray(cv, dtype=np.int64)
    if corner_v.min() < 0 or corner_v.max() >= len(V):
        raise CaptureError(path, "a face refers to a vertex that does not exist.", "re-export the mesh.")
    has_uv = bool(uvs) and not uv_missing
    has_vn = bool(normals) and not vn_missing
    mesh = Mesh(
        vertices=V,
        poly_start=np.asarray(starts, dtype=np.int64),
        corner_v=corner_v,
        uvs=np.asarray(uvs, dtype=np.float64) if has_uv else None,
        corner_uv=np.asarray(cuv, dtype=np.int64) if has_uv else None,
        normals=np.asarray(normals, dtype=np.float64) if has_vn else None,
        corner_vn=np.asarray(cvn, dtype=np.int64) if has_vn else None,
        source=str(path),
    )
    if has_uv and (mesh.corner_uv.min() < 0 or mesh.corner_uv.max() >= len(mesh.uvs)):
        raise CaptureError(path, "a face refers to a UV (vt) that does not exist.", "re-export the mesh with UVs.")
    return mesh


def write_obj(mesh: Mesh, path: str | Path, header: str = "") -> None:
    """Write the mesh as OBJ (v, vt, f with v/vt), atomically."""
    from .fileio import atomic_path

    lines = [f"# {h}" for h in header.splitlines()] if header else []
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in mesh.vertices]
    if mesh.has_uvs:
        lines += [f"vt {u:.6f} {v:.6f}" for u, v in mesh.uvs]
    cv = mesh.corner_v + 1
    cuv = mesh.corner_uv + 1 if mesh.has_uvs else None
    for k in range(mesh.n_polygons):
        s, e = mesh.poly_start[k], mesh.poly_start[k + 1]
        if cuv is not None:
            lines.append("f " + " ".join(f"{a}/{b}" for a, b in zip(cv[s:e], cuv[s:e])))
        else:
            lines.append("f " + " ".join(str(a) for a in cv[s:e]))
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")


def unwrap_xatlas(mesh: Mesh) -> Mesh:
    """Give a mesh without UVs (a raw scan) a UV atlas with xatlas.

    The result can be rendered and fitted with `--method optimize`, but the
    reflectance prior only knows the ICT UV layout, so DPS needs an ICT mesh.
    """
    import xatlas

    tri = mesh.triangle_corners
    faces = mesh.corner_v[tri].astype(np.uint32)
    vmapping, indices, uvs = xatlas.parametrize(mesh.vertices.astype(np.float32), faces)
    # xatlas returns a triangle mesh whose vertices are split at chart seams;
    # keep our vertex identity and store the new UVs per corner.
    corner_v = vmapping[indices.reshape(-1)].astype(np.int64)
    return Mesh(
        vertices=mesh.vertices.copy(),
        poly_start=np.arange(0, len(corner_v) + 1, 3, dtype=np.int64),
        corner_v=corner_v,
        uvs=uvs.astype(np.float64),
        corner_uv=indices.reshape(-1).astype(np.int64),
        source=mesh.source,
    )


# ============================================================================ template


def user_ict_dir() -> Path:
    """Where `dora ict-prepare` writes the template by default: the user's data folder."""
    if os.name == "nt":
        base = Path(os.environ.get("LOCALAPPDATA") or Path.home() / "AppData" / "Local")
    else:
        base = Path(os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share")
    return base / "dora_face" / "ict"


def shipped_ict_dir() -> Path:
    """The template that ships with the project (core/data/ict/, made by `dora ict-prepare`, MIT, see its LICENSE)."""
    return Path(__file__).resolve().parent / "data" / "ict"


def ict_dir(override: str | Path | None = None) -> Path:
    """The ICT template folder: `override` (--ict-dir, the add-on preference), else $DORA_ICT_DIR, else
    user_ict_dir() (where `dora ict-prepare` writes), else the shipped copy. An override or $DORA_ICT_DIR is
    taken alone: a folder the user named that lacks the template is an error, not a silent fallback. The error
    lists each folder searched once."""
    candidates: list[Path] = []
    if override:
        candidates.append(Path(override))
    elif os.environ.get("DORA_ICT_DIR"):
        candidates.append(Path(os.environ["DORA_ICT_DIR"]))
    else:
        candidates += [user_ict_dir(), shipped_ict_dir()]
    unique: list[Path] = []
    for c in candidates:
        if all(os.path.realpath(c) != os.path.realpath(u) for u in unique):
            unique.append(c)
    for c in unique:
        if (c / "face.obj").is_file():
            return c
    raise TemplateError(f"ICT template not found (looked in {', '.join(str(c) for c in unique)}). {ICT_HELP}")


@dataclass
class Template:
    """The ICT face template: mesh (face region), identity shape basis, landmarks."""

    mesh: Mesh
    folder: Path
    landmarks: np.ndarray  # int64 [68] vertex indices (Multi-PIE 68)
    _identities: np.ndarray | None = field(default=None, repr=False)

    @property
    def identities(self) -> np.ndarray:
        """float32 [100, V, 3] identity shape vectors (centimetres)."""
        if self._identities is None:
            path = self.folder / "identities.npz"
            if not path.is_file():
                raise TemplateError(f"{path} is missing. {ICT_HELP}")
            self._identities = np.load(path)["deltas"].astype(np.float32)
        return self._identities

    def random_identity(self, rng: np.random.Generator, scale: float = 1.0) -> Mesh:
        """The template with vertices + sum_k w_k deltas[k], w_k ~ N(0, scale^2)."""
        w = rng.standard_normal(self.identities.shape[0]) * scale
        delta = np.tensordot(w, self.identities, axes=1).astype(np.float64)
        return self.mesh.with_vertices(self.mesh.vertices + delta)

    @cached_property
    def landmark_uvs(self) -> np.ndarray:
        """float64 [68, 2] UV of each landmark vertex (its first corner's UV)."""
        first = np.full(len(self.mesh.vertices), -1, dtype=np.int64)
        order = np.arange(self.mesh.n_corners)[::-1]
        first[self.mesh.corner_v[order]] = order  # the smallest corner index wins
        return self.mesh.uvs[self.mesh.corner_uv[first[self.landmarks]]]


_TEMPLATE_CACHE: dict[str, Template] = {}


def load_template(folder: str | Path | None = None) -> Template:
    """Load (and cache) the ICT template; raises TemplateError with instructions when missing."""
    d = ict_dir(folder)
    key = str(d.resolve())
    if key not in _TEMPLATE_CACHE:
        mesh = read_obj(d / "face.obj").face_region()
        lm_path = d / "landmarks.json"
        if not lm_path.is_file():
            raise TemplateError(f"{lm_path} is missing. {ICT_HELP}")
        landmarks = np.asarray(json.loads(lm_path.read_text())["multi_pie_68"], dtype=np.int64)
        _TEMPLATE_CACHE[key] = Template(mesh=mesh, folder=d, landmarks=landmarks)
    return _TEMPLATE_CACHE[key]


def check_ict_topology(mesh: Mesh, template: Template, path: str | Path) -> Mesh:
    """Return the face region of `mesh` if it has ICT topology, else raise CaptureError."""
    n_v, n_p = len(mesh.vertices), mesh.n_polygons
    if n_v < ICT_FACE_VERTICES or n_p < ICT_FACE_POLYGONS:
        raise CaptureError(path, f"the mesh has {n_v} vertices and {n_p} polygons; ICT topology needs at least "
                           f"{ICT_FACE_VERTICES} and {ICT_FACE_POLYGONS}.",
                           "register the ICT template to your scan (e.g. with Wrap) and export that mesh.")
    try:
        face = mesh.face_region()
    except ValueError:
        face = None
    ok = face is not None and np.array_equal(face.poly_sizes, template.mesh.poly_sizes) and np.array_equal(
        face.corner_v, template.mesh.corner_v)
    if not ok:
        raise CaptureError(path, "the mesh's polygons do not match the ICT face topology (vertex order differs).",
                           "export the registered ICT mesh without reordering vertices or faces "
                           "(e.g. Blender's OBJ export with 'Keep Vertex Order').")
    if not face.has_uvs:
        raise CaptureError(path, "the mesh has no UVs (vt).", "export the mesh with UV coordinates.")
    err = np.abs(face.corner_uv_coords - template.mesh.corner_uv_coords).max()
    if err > 1e-3:
        raise CaptureError(path, f"the mesh's UVs differ from the ICT UV layout (by up to {err:.3g}); the prior "
                           "only knows that layout.", "keep the template's UVs when registering (Wrap keeps them), "
                           "or use --method optimize, which works with any UVs.")
    return face

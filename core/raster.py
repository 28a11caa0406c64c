"""One-time rasterization of the fixed mesh into per-view G-buffers (numpy, CPU).

The geometry and cameras never change during a reconstruction, so every view
is rasterized once (the paper's "Efficient Implementation", Sec. 5.2) into a
sparse G-buffer that lists only covered pixels. Rendering then never touches
triangles again: it samples the maps at the stored UVs.

Conventions
- Pixel (x, y) has its centre at (x + 0.5, y + 0.5); y grows downward; pixel
  index = y * W + x.
- Cameras follow transforms.json: camera-to-world, looking along -Z, +Y up.
- A G-buffer stores float32 arrays, one row per covered pixel (see `GBuffer`).
- Depth testing keeps the nearest surface; back faces are not culled (an open
  face mesh shows them, as Blender does); the facing flag is stored instead.
"""

from __future__ import annotations

import hashlib
import io
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from .mesh import Mesh

# ============================================================================ 2D core


def rasterize_2d(
    xy: np.ndarray,
    tris: np.ndarray,
    height: int,
    width: int,
    inv_depth: np.ndarray | None = None,
    max_chunk: int = 1 << 22,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rasterize triangles given in pixel coordinates.

    xy:        float64 [V, 2] vertex positions in pixels (x right, y down; centres at +0.5)
    tris:      int [F, 3] vertex indices
    inv_depth: float64 [V] or None; 1/depth of each vertex (larger = nearer). With it,
               the nearest triangle wins per pixel; without, the last one does.
    Returns (pixel index int64 [K], triangle id int64 [K], screen-space barycentrics
    float64 [K, 3]) for the K covered pixels, sorted by pixel index.
    """
    xy = np.asarray(xy, dtype=np.float64)
    tris = np.asarray(tris, dtype=np.int64)
    tri_xy = xy[tris]  # [F, 3, 2]
    lo = np.ceil(tri_xy.min(1) - 0.5).astype(np.int64)
    hi = np.floor(tri_xy.max(1) - 0.5).astype(np.int64)
    lo = np.maximum(lo, 0)
    hi[:, 0] = np.minimum(hi[:, 0], width - 1)
    hi[:, 1] = np.minimum(hi[:, 1], height - 1)
    ext = hi - lo + 1
    ok = (ext > 0).all(1) & np.isfinite(tri_xy).all((1, 2))
    # Degenerate (zero-area) triangles cover nothing.
    a = tri_xy[:, 1] - tri_xy[:, 0]
    b = tri_xy[:, 2] - tri_xy[:, 0]
    area2 = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    ok &= np.abs(area2) > 1e-12
    ids = np.nonzero(ok)[0]
    if len(ids) == 0:
        e = np.zeros(0, dtype=np.int64)
        return e, e, np.zeros((0, 3))
    ids = ids[np.argsort(ext[ids, 0] * ext[ids, 1], kind="stable")]

    out_pix, out_tri, out_bary, out_key = [], [], [], []
    start = 0
    while start < len(ids):
        # grow the chunk while (count * the largest bbox) stays bounded
        area = ext[ids[start], 0] * ext[ids[start], 1]
        stop = start + max(1, max_chunk // max(area, 1))
        stop = min(stop, len(ids))
        while stop > start + 1:
            amax = ext[ids[stop - 1], 0] * ext[ids[stop - 1], 1]
            if (stop - start) * amax <= max_chunk:
                break
            stop = start + max(1, (stop - start) // 2)
        chunk = ids[start:stop]
        start = stop
        bw = int(ext[chunk, 0].max())
        bh = int(ext[chunk, 1].max())
        dy, dx = np.divmod(np.arange(bw * bh), bw)
        px = lo[chunk, 0:1] + dx[None]
        py = lo[chunk, 1:2] + dy[None]
        valid = (dx[None] < ext[chunk, 0:1]) & (dy[None] < ext[chunk, 1:2])
        ci, cj = np.nonzero(valid)
        t = chunk[ci]
        x = px[ci, cj] + 0.5
        y = py[ci, cj] + 0.5
        p0, p1, p2 = tri_xy[t, 0], tri_xy[t, 1], tri_xy[t, 2]
        inv = 1.0 / area2[t]
        l1 = ((x - p0[:, 0]) * (p2[:, 1] - p0[:, 1]) - (y - p0[:, 1]) * (p2[:, 0] - p0[:, 0])) * inv
        l2 = ((p1[:, 0] - p0[:, 0]) * (y - p0[:, 1]) - (p1[:, 1] - p0[:, 1]) * (x - p0[:, 0])) * inv
        l0 = 1.0 - l1 - l2
        eps = -1e-9
        inside = (l0 >= eps) & (l1 >= eps) & (l2 >= eps)
        if not inside.any():
            continue
        t = t[inside]
        bary = np.stack([l0[inside], l1[inside], l2[inside]], 1)
        pix = (py[ci, cj][inside] * width + px[ci, cj][inside]).astype(np.int64)
        out_pix.append(pix)
        out_tri.append(t)
        out_bary.append(bary)
        if inv_depth is not None:
            out_key.append((bary * inv_depth[tris[t]]).sum(1))
    if not out_pix:
        e = np.zeros(0, dtype=np.int64)
        return e, e, np.zeros((0, 3))
    pix = np.concatenate(out_pix)
    tri = np.concatenate(out_tri)
    bary = np.concatenate(out_bary)
    if inv_depth is not None:
        key = np.concatenate(out_key)
        order = np.lexsort((-key, pix))  # by pixel, nearest (largest 1/z) first
    else:
        order = np.lexsort((-np.arange(len(pix)), pix))  # by pixel, last drawn first
    pix, tri, bary = pix[order], tri[order], bary[order]
    first = np.ones(len(pix), dtype=bool)
    first[1:] = pix[1:] != pix[:-1]
    return pix[first], tri[first], bary[first]


def uv_coverage(mesh: Mesh, resolution: int) -> np.ndarray:
    """bool [N, N]: texels whose centre lies in some UV triangle (row 0 = top = v near 1)."""
    uv = mesh.corner_uv_coords
    xy = np.stack([uv[:, 0] * resolution, (1.0 - uv[:, 1]) * resolution], 1)
    pix, _, _ = rasterize_2d(xy, mesh.triangle_corners, resolution, resolution)
    mask = np.zeros(resolution * resolution, dtype=bool)
    mask[pix] = True
    return mask.reshape(resolution, resolution)


# ============================================================================ camera G-buffers

GBUFFER_VERSION = "gbuffer-v1"


@dataclass
class GBuffer:
    """Per-view rasterization: one row per covered pixel (K rows), float32 unless noted.

    pix     int64 [K]  pixel index y * width + x
    uv      [K, 2]     texture coordinates (u, v), v = 0 at the bottom of a map
    duv_dx  [K, 2]     d(u, v) / dx for one pixel step right (for mipmapping)
    duv_dy  [K, 2]     d(u, v) / dy for one pixel step down
    dist    [K]        |x - o|, distance from the surface point to the camera centre
    view    [K, 3]     unit vector from the surface point to the camera (= l for the flash)
    normal  [K, 3]     interpolated vertex normal N, normalized (world space)
    tangent [K, 3]     interpolated MikkTSpace tangent T, normalized (world space)
    sign    [K]        bitangent sign (B = sign * cross(N, T)), +-1
    face    int64 [K]  polygon index in the mesh file
    front   bool [K]   the polygon faces the camera
    """

    height: int
    width: int
    pix: np.ndarray
    uv: np.ndarray
    duv_dx: np.ndarray
    duv_dy: np.ndarray
    dist: np.ndarray
    view: np.ndarray
    normal: np.ndarray
    tangent: np.ndarray
    sign: np.ndarray
    face: np.ndarray
    front: np.ndarray

    def __len__(self) -> int:
        return len(self.pix)

    def coverage(self) -> np.ndarray:
        m = np.zeros(self.height * self.width, dtype=bool)
        m[self.pix] = True
        return m.reshape(self.height, self.width)

    def to_arrays(self) -> dict[str, np.ndarray]:
        d = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("height", "width")}
        d["size"] = np.array([self.height, self.width])
        return d

    @staticmethod
    def from_arrays(d) -> "GBuffer":
        h, w = (int(v) for v in d["size"])
        kw = {f.name: np.asarray(d[f.name]) for f in fields(GBuffer) if f.name not in ("height", "width")}
        return GBuffer(height=h, width=w, **kw)


def _normalize(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-20)


def _screen_bary(xy_tri: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Screen-space barycentrics [K, 3] of points (x, y) w.r.t. triangles xy_tri [K, 3, 2] (any point, no clipping)."""
    p0, p1, p2 = xy_tri[:, 0], xy_tri[:, 1], xy_tri[:, 2]
    a = p1 - p0
    b = p2 - p0
    inv = 1.0 / (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
    l1 = ((x - p0[:, 0]) * b[:, 1] - (y - p0[:, 1]) * b[:, 0]) * inv
    l2 = (a[:, 0] * (y - p0[:, 1]) - a[:, 1] * (x - p0[:, 0])) * inv
    return np.stack([1 - l1 - l2, l1, l2], 1)


def _perspective(bary: np.ndarray, inv_z: np.ndarray) -> np.ndarray:
    w = bary * inv_z
    return w / w.sum(1, keepdims=True)


def rasterize_view(mesh: Mesh, camera, near: float = 1e-3) -> GBuffer:
    """Rasterize the mesh into one camera (`core.capture.Camera`), with depth testing."""
    tri_c = mesh.triangle_corners  # [F, 3] corner ids
    tri_v = mesh.corner_v[tri_c]
    xy, z = camera.project(mesh.vertices)
    # Triangles touching the near plane (or behind the camera) are dropped.
    bad_v = ~(z > near)
    ok_tri = ~bad_v[tri_v].any(1)
    inv_z = np.where(z > near, 1.0 / np.maximum(z, near), 0.0)
    tris_used = np.nonzero(ok_tri)[0]
    pix, t_local, bary = rasterize_2d(xy, tri_v[tris_used], camera.h, camera.w, inv_depth=inv_z)
    t = tris_used[t_local]
    corners = tri_c[t]  # [K, 3]
    verts = tri_v[t]
    iz = inv_z[verts]
    pb = _perspective(bary, iz)

    def interp(attr_per_corner: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.einsum("kc,kcd->kd", b, attr_per_corner[corners])

    uv_c = mesh.corner_uv_coords
    uv = interp(uv_c, pb)
    # Screen-space UV derivatives from the same triangle's plane, one pixel right / down.
    px = (pix % camera.w).astype(np.float64) + 0.5
    py = (pix // camera.w).astype(np.float64) + 0.5
    xy_tri = xy[verts]
    uv_dx = interp(uv_c, _perspective(_screen_bary(xy_tri, px + 1.0, py), iz)) - uv
    uv_dy = interp(uv_c, _perspective(_screen_bary(xy_tri, px, py + 1.0), iz)) - uv

    pos = np.einsum("kc,kcd->kd", pb, mesh.vertices[verts])
    to_cam = camera.position[None] - pos
    dist = np.linalg.norm(to_cam, axis=1)
    view = to_cam / np.maximum(dist[:, None], 1e-20)
    normal = _normalize(interp(mesh.corner_normals, pb))
    tang, sgn = mesh.corner_tangents
    tangent = _normalize(interp(tang, pb))
    sign = np.where(interp(sgn[:, None], pb)[:, 0] < 0, -1.0, 1.0)
    face = mesh.triangle_polygon[t]
    front = (mesh.polygon_normals[face] * view).sum(1) > 0

    f32 = lambda a: np.ascontiguousarray(a, dtype=np.float32)
    return GBuffer(height=camera.h, width=camera.w, pix=pix.astype(np.int64), uv=f32(uv), duv_dx=f32(uv_dx),
                   duv_dy=f32(uv_dy), dist=f32(dist), view=f32(view), normal=f32(normal), tangent=f32(tangent),
                   sign=f32(sign), face=face.astype(np.int64), front=front)


def _mesh_hash(mesh: Mesh) -> str:
    h = hashlib.sha256(GBUFFER_VERSION.encode())
    for a in (mesh.vertices, mesh.poly_start, mesh.corner_v, mesh.uvs, mesh.corner_uv, mesh.normals, mesh.corner_vn):
        h.update(b"|" if a is None else np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def view_key(mesh_hash: str, camera) -> str:
    h = hashlib.sha256(mesh_hash.encode())
    h.update(np.asarray([camera.w, camera.h, camera.fl_x, camera.fl_y, camera.cx, camera.cy], dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(camera.c2w, dtype=np.float64).tobytes())
    return h.hexdigest()[:24]


def default_cache_dir(capture_folder: Path | None = None, root: str | Path | None = None) -> Path:
    """The G-buffer cache: `<user cache>/gbuffers` (core/cache.py), never inside the capture. `capture_folder`
    is ignored (kept for callers of the old signature); `root` is --cache-dir."""
    from .cache import cache_dir

    return cache_dir("gbuffers", root)


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    # the archive is built in memory, then written at once: a write that fails (a full disk) leaves no half-built
    # zipfile behind whose finalizer would try again at exit
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    with open(path, "wb") as f:
        f.write(buf.getbuffer())


def rasterize_views(mesh: Mesh, cameras: list, cache_dir: Path | None = None,
                    progress=None, max_cache_bytes: int | None = None) -> list[GBuffer]:
    """G-buffers for many views, cached on disk (keyed by a hash of mesh and camera) when cache_dir is set.
    After writing new entries the cache is pruned to max_cache_bytes (default cache.DEFAULT_MAX_BYTES), least
    recently used first, never dropping this call's entries."""
    from . import cache

    mh = _mesh_hash(mesh) if cache_dir is not None else ""
    out = []
    used: set[Path] = set()
    store = cache.Store(Path(cache_dir), used, "gbuffer_*.npz") if cache_dir is not None else None
    wrote = False
    for i, cam in enumerate(cameras):
        gb = None
        path = None
        if cache_dir is not None:
            path = Path(cache_dir) / f"gbuffer_{view_key(mh, cam)}.npz"
            used.add(path)
            if path.is_file():
                try:
                    with np.load(path) as d:
                        gb = GBuffer.from_arrays(d)
                    cache.touch(path)
                except Exception:
                    gb = None  # a damaged (or concurrently pruned) cache file is simply rebuilt
        if gb is None:
            gb = rasterize_view(mesh, cam)
            if path is not None:  # a full or failing cache costs speed, never the job (cache.Store)
                arrays = gb.to_arrays()
                need = sum(a.nbytes for a in arrays.values()) * (len(cameras) - i)  # this job's entries to come
                wrote |= store.save(path, lambda tmp: _save_npz(tmp, arrays), need)
        out.append(gb)
        if progress is not None:
            progress(i + 1, len(cameras))
    if wrote:
        cache.prune(Path(cache_dir), cache.DEFAULT_MAX_BYTES if max_cache_bytes is None else max_cache_bytes, used,
                    pattern="gbuffer_*.npz")
    return out

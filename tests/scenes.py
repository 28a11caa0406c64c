"""Small analytic scenes for renderer and rasterizer tests (importable helpers, not fixtures)."""

from __future__ import annotations

import numpy as np

from dora_face.core.capture import Camera
from dora_face.core.mesh import Mesh


def quad_mesh(size: float = 10.0, z: float = 0.0, uv_scale: float = 1.0, offset=(0.0, 0.0)) -> Mesh:
    """A square in the plane z facing +Z, u along +X and v along +Y, UVs [0, uv_scale]^2."""
    s = size / 2
    ox, oy = offset
    v = np.array([[-s + ox, -s + oy, z], [s + ox, -s + oy, z], [s + ox, s + oy, z], [-s + ox, s + oy, z]], float)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float) * uv_scale
    return Mesh(vertices=v, poly_start=np.array([0, 4]), corner_v=np.arange(4), uvs=uv, corner_uv=np.arange(4))


def frontal_camera(distance: float, w: int = 64, h: int = 48, f: float = 60.0, target=(0.0, 0.0, 0.0)) -> Camera:
    """A camera on +Z looking at the origin (Blender convention: looks along its -Z)."""
    c2w = np.eye(4)
    c2w[:3, 3] = np.asarray(target, float) + [0, 0, distance]
    return Camera(w=w, h=h, fl_x=f, fl_y=f, cx=w / 2, cy=h / 2, c2w=c2w)


def pixel_rays(cam: Camera, pix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-space ray origins and unit directions through pixel centres (CAPTURE_FORMAT.md convention)."""
    x = (pix % cam.w) + 0.5
    y = (pix // cam.w) + 0.5
    d_cam = np.stack([(x - cam.cx) / cam.fl_x, -(y - cam.cy) / cam.fl_y, -np.ones_like(x, dtype=float)], 1)
    d = d_cam @ cam.c2w[:3, :3].T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.repeat(cam.position[None], len(pix), 0), d


def ray_triangle(o: np.ndarray, d: np.ndarray, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Brute-force Moller-Trumbore: for each ray, (nearest hit distance or inf, triangle id or -1)."""
    v0, v1, v2 = tri[:, 0], tri[:, 1], tri[:, 2]
    e1, e2 = v1 - v0, v2 - v0
    best_t = np.full(len(o), np.inf)
    best_id = np.full(len(o), -1)
    for r in range(len(o)):
        p = np.cross(d[r], e2)
        det = (e1 * p).sum(1)
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1 / np.where(ok, det, 1), 0)
        s = o[r] - v0
        u = (s * p).sum(1) * inv
        q = np.cross(s, e1)
        v = (d[r] * q).sum(1) * inv
        t = (e2 * q).sum(1) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-6)
        if hit.any():
            k = np.argmin(np.where(hit, t, np.inf))
            best_t[r], best_id[r] = t[k], k
    return best_t, best_id

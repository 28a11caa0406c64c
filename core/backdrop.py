"""A textured room behind a synthetic face (`dora synth --backdrop [--torso]`), so that SfM has features.

A bare face on black gives a feature matcher almost nothing (pycolmap registered 2 of 20 such frames); a
real capture has a room, clothes and hair. This paints, into the pixels that the face mesh does NOT cover,

- the backdrop: the inside of a vertical cylinder (radius 70 cm, axis through the face centre, unbounded in
  height), so every ray that misses the face hits it;
- optionally a torso: an elliptic cylinder (36 x 20 cm, capped on top) under the neck.

Both carry a procedural, high-frequency albedo (multi-octave value noise in centimetre coordinates on the
surface, 0.7-11 cm cells, coarser for low-resolution captures so the finest spans 3 pixels on the wall; the same
texture in every view) and are lit by the
capture's own light: the co-located flash with its 1/d^2 falloff on a Lambertian surface, plus the SH ambient
through the same softplus (docs/capture_format.md), then the same sensor noise and transfer curve. The face's
pixels, the masks and every piece of ground truth are those of the capture without a backdrop: the backdrop is
drawn only where the mesh is absent, and its noise comes from its own random stream. It never occludes the face
(the torso sits below the neck, out of the sweep's lines of sight to the face).

Arrays: pixel values are float32 code values in [0, 1], [H, W, 3]; world units are centimetres (the template's).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

WALL_RADIUS_CM = 70.0
OCTAVES_CM = (0.7, 1.4, 2.8, 5.6, 11.2)  # value-noise cell sizes of the albedo
MIN_CELL_PX = 3.0  # the finest cell spans at least this many pixels at REF_DISTANCE_CM (little aliasing)
REF_DISTANCE_CM = 100.0  # about where the sweep sees the wall


@dataclass
class Scene:
    """Where the backdrop and torso sit (world centimetres)."""

    centre: np.ndarray  # [3] a point on the wall's vertical axis (the face centre)
    torso_top: float | None  # y of the torso's cap; None: no torso
    torso_centre: np.ndarray  # [3] (x, -, z) of the torso's axis
    torso_axes: tuple[float, float] = (18.0, 10.0)  # semi-axes in x and z
    seed: int = 0
    cell: float = OCTAVES_CM[0]  # the finest octave's cell (cm): finest_cell() of the capture's focal length

    def describe(self) -> dict:
        d = {"wall_radius_cm": WALL_RADIUS_CM, "wall_axis": [float(self.centre[0]), float(self.centre[2])],
             "finest_cell_cm": self.cell}
        if self.torso_top is not None:
            d["torso"] = {"top_y": float(self.torso_top), "semi_axes_cm": list(self.torso_axes),
                          "axis": [float(self.torso_centre[0]), float(self.torso_centre[2])]}
        return d


def scene_for(mesh_vertices: np.ndarray, centre: np.ndarray, torso: bool, seed: int, focal_px: float) -> Scene:
    """The wall around the face centre; the torso 1.5 cm under the mesh's lowest point, under the neck."""
    v = np.asarray(mesh_vertices, dtype=np.float64)
    low = v[:, 1] < v[:, 1].min() + 3.0  # the bottom of the neck
    tc = np.array([float(v[low, 0].mean()), 0.0, float(v[low, 2].mean()) - 4.0])
    return Scene(centre=np.asarray(centre, dtype=np.float64), torso_top=float(v[:, 1].min()) - 1.5 if torso else None,
                 torso_centre=tc, seed=int(seed), cell=finest_cell(focal_px))


# ============================================================================ the texture


def _hash01(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """A uniform [0, 1) value per integer lattice point (murmur3's finaliser of the packed coordinates): no
    period, so the texture never repeats (a repeating one would give SfM false matches)."""
    with np.errstate(over="ignore"):
        h = (ix.astype(np.uint32) * np.uint32(0x8DA6B343)) ^ (iy.astype(np.uint32) * np.uint32(0xD8163841))
        h ^= np.uint32((seed * 0xCB1AB31F) & 0xFFFFFFFF)
        h ^= h >> np.uint32(16)
        h *= np.uint32(0x85EBCA6B)
        h ^= h >> np.uint32(13)
        h *= np.uint32(0xC2B2AE35)
        h ^= h >> np.uint32(16)
    return h.astype(np.float32) * np.float32(1.0 / 4294967296.0)


def value_noise(p: np.ndarray, cell: float, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1] at surface points p [N, 2] (cm), lattice spacing `cell` cm."""
    q = p / cell
    i = np.floor(q)
    f = (q - i).astype(np.float32)
    s = f * f * (3 - 2 * f)
    ix, iy = i[:, 0].astype(np.int64), i[:, 1].astype(np.int64)
    a, b = _hash01(ix, iy, seed), _hash01(ix + 1, iy, seed)
    c, d = _hash01(ix, iy + 1, seed), _hash01(ix + 1, iy + 1, seed)
    return (a + (b - a) * s[:, 0]) * (1 - s[:, 1]) + (c + (d - c) * s[:, 0]) * s[:, 1]


def finest_cell(focal_px: float) -> float:
    """The finest octave's cell (cm) for a capture's focal length: OCTAVES_CM[0], or coarser where that would span
    fewer than MIN_CELL_PX pixels at REF_DISTANCE_CM. One value per capture, so every view sees the same texture
    (a per-pixel level of detail moved the features between views and cost SfM accuracy)."""
    return max(OCTAVES_CM[0], MIN_CELL_PX * REF_DISTANCE_CM / focal_px)


def albedo(p: np.ndarray, cell0: float, seed: int) -> np.ndarray:
    """Linear RGB albedo [N, 3] in about [0.04, 0.85] at surface points p [N, 2] (cm); octaves of value noise from
    cell0 cm up, doubling."""
    lum = np.zeros(len(p), np.float32)
    for k in range(len(OCTAVES_CM)):
        lum += value_noise(p, cell0 * 2 ** k, seed * 16 + k) - 0.5
    lum /= np.float32(0.29 * math.sqrt(len(OCTAVES_CM)))  # about unit variance
    grey = 0.42 + 0.4 * np.tanh(2.0 * lum)
    tint = np.stack([0.75 + 0.5 * value_noise(p, 17.0, seed * 16 + 8 + c) for c in range(3)], 1)
    return np.clip(grey[:, None] * tint, 0.04, 0.85).astype(np.float64)


# ============================================================================ rays and surfaces


def _rays(cam) -> tuple[np.ndarray, np.ndarray]:
    """Unit world directions [H*W, 3] through the pixel centres (row-major, y down) and the origin [3]."""
    x, y = np.meshgrid(np.arange(cam.w) + 0.5, np.arange(cam.h) + 0.5)
    d = np.stack([(x - cam.cx) / cam.fl_x, -(y - cam.cy) / cam.fl_y, -np.ones_like(x)], -1).reshape(-1, 3)
    d = d @ cam.c2w[:3, :3].T
    return d / np.linalg.norm(d, axis=1, keepdims=True), cam.c2w[:3, 3].copy()


def _hit_cylinder(o, d, cx, cz, ax, az, inside: bool):
    """Ray parameter t [N] of the hit with ((x - cx) / ax)^2 + ((z - cz) / az)^2 = 1 (np.inf for none): the far
    root from inside, the near positive one from outside."""
    ox, oz = (o[0] - cx) / ax, (o[2] - cz) / az
    dx, dz = d[:, 0] / ax, d[:, 2] / az
    a = dx * dx + dz * dz
    b = 2 * (ox * dx + oz * dz)
    c = ox * ox + oz * oz - 1
    disc = b * b - 4 * a * c
    ok = (disc >= 0) & (a > 1e-12)
    sq = np.sqrt(np.where(ok, disc, 0.0))
    t_far = (-b + sq) / np.maximum(2 * a, 1e-12)
    t_near = (-b - sq) / np.maximum(2 * a, 1e-12)
    t = t_far if inside else np.where(t_near > 0, t_near, t_far)
    return np.where(ok & (t > 0), t, np.inf)


def _surfaces(scene: Scene, o: np.ndarray, d: np.ndarray, wall: bool = True):
    """For rays (o, d [N, 3]): hit distance t [N] (np.inf: none), surface coordinates [N, 2] (cm), unit normals
    facing the ray [N, 3] and a surface id [N] (0 wall, 1 torso side, 2 torso cap) of the nearest surface."""
    c = scene.centre
    t = (_hit_cylinder(o, d, c[0], c[2], WALL_RADIUS_CM, WALL_RADIUS_CM, inside=True) if wall
         else np.full(len(d), np.inf))
    sid = np.zeros(len(d), np.int64)
    if scene.torso_top is not None:
        A, B = scene.torso_axes
        tc = scene.torso_centre
        ts = _hit_cylinder(o, d, tc[0], tc[2], A, B, inside=False)
        ys = o[1] + ts * d[:, 1]
        ts = np.where(np.isfinite(ts) & (ys <= scene.torso_top), ts, np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            tp = (scene.torso_top - o[1]) / d[:, 1]
        xp, zp = o[0] + tp * d[:, 0], o[2] + tp * d[:, 2]
        tp = np.where((tp > 0) & (((xp - tc[0]) / A) ** 2 + ((zp - tc[2]) / B) ** 2 <= 1), tp, np.inf)
        for k, tk in ((1, ts), (2, tp)):
            closer = tk < t
            t, sid = np.where(closer, tk, t), np.where(closer, k, sid)
    x = o + np.where(np.isfinite(t), t, 0.0)[:, None] * d
    n = np.zeros_like(x)
    uv = np.zeros((len(d), 2))
    w = (sid == 0) & np.isfinite(t)
    rel = x - c
    n[w] = -np.c_[rel[w, 0], np.zeros(w.sum()), rel[w, 2]] / WALL_RADIUS_CM
    uv[w] = np.c_[WALL_RADIUS_CM * np.arctan2(rel[w, 0], rel[w, 2]), x[w, 1]]
    if scene.torso_top is not None:
        A, B = scene.torso_axes
        tc = scene.torso_centre
        s = sid == 1
        ex, ez = x[s, 0] - tc[0], x[s, 2] - tc[2]
        ns = np.c_[ex / A ** 2, np.zeros(s.sum()), ez / B ** 2]
        n[s] = ns / np.linalg.norm(ns, axis=1, keepdims=True)
        uv[s] = np.c_[0.5 * (A + B) * np.arctan2(ex / A, ez / B), x[s, 1]]
        p = sid == 2
        n[p] = [0.0, 1.0, 0.0]
        uv[p] = np.c_[x[p, 0] - tc[0] + 1000.0, x[p, 2] - tc[2]]  # offset: the cap's texture is not the side's
    flip = (n * d).sum(1) > 0  # make the normal face the camera (the inside of an uncapped surface)
    n[flip] *= -1
    return t, uv, n, sid


def render_backdrop(scene: Scene, cam, lighting, covered: np.ndarray, rng: np.random.Generator | None,
                    noise: float, noise_model: str, wall: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Code values [K, 3] of the pixels NOT covered by the face (covered: bool [H*W]) that a backdrop surface
    covers, and their flat indices [K]. wall=False: the torso alone (the rest stays black).

    Lit as docs/capture_format.md lights skin, with a Lambertian BRDF: L / d^2 * c / pi * (n . l) + c *
    softplus_beta(K . Y(n)); then the capture's sensor noise and transfer curve."""
    from .render import decode, encode, sh_basis, softplus_beta

    idx = np.nonzero(~covered)[0]
    d_all, o = _rays(cam)
    t, uv, n, sid = _surfaces(scene, o, d_all[idx], wall)
    hit = np.isfinite(t)
    idx, t, uv, n, sid = idx[hit], t[hit], uv[hit], n[hit], sid[hit]
    d = d_all[idx]
    cos = np.clip(-(n * d).sum(1), 0.0, 1.0)
    c = np.zeros((len(idx), 3))
    for k in np.unique(sid):  # a texture of its own per surface
        s = sid == k
        c[s] = albedo(uv[s], scene.cell, scene.seed * 4 + int(k))
    flash = np.asarray(lighting.flash_intensity, dtype=np.float64)
    lin = flash[None] / (t * t)[:, None] * c / math.pi * cos[:, None]
    nt = torch.as_tensor(n, dtype=torch.float64)
    amb = softplus_beta(sh_basis(nt) @ torch.as_tensor(np.asarray(lighting.sh), dtype=torch.float64),
                        float(lighting.softplus_beta)).numpy()
    lin = torch.as_tensor(lin + c * amb)
    if rng is not None and noise > 0 and noise_model == "gaussian":
        v = encode(lin.clamp(0, 1), lighting.transfer)
        v = (v + noise * torch.as_tensor(rng.standard_normal(tuple(v.shape)))).clamp(0, 1)
    else:
        if rng is not None and noise > 0:
            std = noise * torch.sqrt(lin.clamp_min(0) + 0.02)
            lin = lin + std * torch.as_tensor(rng.standard_normal(tuple(lin.shape)))
        v = encode(lin.clamp(0, 1), lighting.transfer)
    return v.float().numpy(), idx

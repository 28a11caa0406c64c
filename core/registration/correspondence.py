"""The table from MediaPipe's face landmarks to ICT surface points, and how it is built.

Each MediaPipe landmark l (0..467; the 10 iris points 468..477 fall into the ICT face's eye openings and
are left out) maps to a point on the ICT face: three vertex ids and barycentric weights, so that on any
mesh in ICT topology the landmark sits at  sum_j bary[l, j] * V[vertex[l, j]].  `sigma[l]` (cm) is how
much the detector's landmark wanders over the surface between views and identities (the face-oval
landmarks follow the silhouette, so they wander most); the fit down-weights landmarks by it.

Building (`build_table`, run by scripts/build_landmark_table.py; needs the `capture` extra):
1. render random ICT identities (core/synth.py: procedural skin, flash + ambient) from a phone sweep of
   known cameras;
2. run the detector on every frame;
3. for each detected landmark, cast the pixel's ray into the known mesh (the rasterizer's G-buffer gives
   the visible surface point and polygon) and express the hit as barycentric coordinates of an ICT
   triangle, which identifies the same surface point on the mean template;
4. use only views within 35 deg of frontal (the detector drifts beyond); per landmark, drop grazing hits (n . v < 0.3, where self-occluded landmarks land) and take a robust
   mean over views and identities (median, then the mean of the hits within 3 MADs);
5. snap that mean to the nearest point of the mean template's surface.
The shipped table is data/mediapipe_to_ict.json (its header records the settings it was built with).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import TemplateError

TABLE_PATH = Path(__file__).resolve().parent / "data" / "mediapipe_to_ict.json"
N_TABLE = 468


@dataclass
class Table:
    vertex: np.ndarray  # int64 [L, 3] ICT vertex ids
    bary: np.ndarray  # float64 [L, 3]
    sigma: np.ndarray  # float64 [L] cm; how far the detector's landmark wanders over the surface
    valid: np.ndarray  # bool [L]: landmark has a surface point
    meta: dict

    def points(self, vertices: np.ndarray) -> np.ndarray:
        """float64 [L, 3] landmark positions on a mesh in ICT topology (vertices [V, 3])."""
        return np.einsum("lj,ljd->ld", self.bary, np.asarray(vertices)[self.vertex])

    def to_json(self) -> dict:
        return {**self.meta,
                "landmarks": [None if not v else {"vertex": [int(a) for a in vi], "bary": [round(float(b), 6) for b in bi],
                                                  "sigma_cm": round(float(s), 4)}
                              for v, vi, bi, s in zip(self.valid, self.vertex, self.bary, self.sigma)]}

    @staticmethod
    def from_json(d: dict) -> "Table":
        rows = d["landmarks"]
        L = len(rows)
        vertex = np.zeros((L, 3), np.int64)
        bary = np.zeros((L, 3))
        sigma = np.full(L, np.inf)
        valid = np.zeros(L, bool)
        for k, r in enumerate(rows):
            if r is None:
                continue
            vertex[k], bary[k], sigma[k], valid[k] = r["vertex"], r["bary"], r["sigma_cm"], True
        return Table(vertex, bary, sigma, valid, {k: v for k, v in d.items() if k != "landmarks"})


def load_table(path: str | Path | None = None) -> Table:
    path = Path(path) if path else TABLE_PATH
    if not path.is_file():
        raise TemplateError(f"{path}: the landmark correspondence table is missing. Fix: rebuild it with "
                            "`python scripts/build_landmark_table.py` (needs the capture extra).")
    return Table.from_json(json.loads(path.read_text()))


# ============================================================================ geometry


def closest_points_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray):
    """Closest point to p on triangles (a, b, c) (all [N, 3]); returns (point [N, 3], barycentrics [N, 3]).

    Ericson, Real-Time Collision Detection, 5.1.5, vectorized over N."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(1), (ac * ap).sum(1)
    bp = p - b
    d3, d4 = (ab * bp).sum(1), (ac * bp).sum(1)
    cp = p - c
    d5, d6 = (ab * cp).sum(1), (ac * cp).sum(1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v = vb / denom
        w = vc / denom
        bary = np.stack([1 - v - w, v, w], 1)  # inside the face
        # edges and vertices (checked in reverse order of precedence, so the earlier ones win)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        m = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
        bary[m] = np.stack([np.zeros(m.sum()), 1 - t_bc[m], t_bc[m]], 1)
        t_ac = d2 / (d2 - d6)
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        bary[m] = np.stack([1 - t_ac[m], np.zeros(m.sum()), t_ac[m]], 1)
        t_ab = d1 / (d1 - d3)
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        bary[m] = np.stack([1 - t_ab[m], t_ab[m], np.zeros(m.sum())], 1)
    for m, row in (((d6 >= 0) & (d5 <= d6), [0, 0, 1]), ((d3 >= 0) & (d4 <= d3), [0, 1, 0]),
                   ((d1 <= 0) & (d2 <= 0), [1, 0, 0])):
        bary[m] = row
    bary = np.nan_to_num(bary, nan=1 / 3)
    q = bary[:, :1] * a + bary[:, 1:2] * b + bary[:, 2:] * c
    return q, bary


def closest_surface_points(points: np.ndarray, vertices: np.ndarray, tris: np.ndarray, radius: float = 3.0):
    """For each point [P, 3], the nearest point on the triangle mesh: (triangle id [P], barycentrics [P, 3],
    distance [P]). Candidates: triangles with a vertex within `radius` (else all)."""
    centroids = vertices[tris].mean(1)
    out_t = np.zeros(len(points), np.int64)
    out_b = np.zeros((len(points), 3))
    out_d = np.zeros(len(points))
    for i, p in enumerate(points):
        cand = np.nonzero(((centroids - p) ** 2).sum(1) < radius ** 2)[0]
        if len(cand) == 0:
            cand = np.arange(len(tris))
        tv = vertices[tris[cand]]
        q, b = closest_points_on_triangles(np.broadcast_to(p, (len(cand), 3)), tv[:, 0], tv[:, 1], tv[:, 2])
        d = np.linalg.norm(q - p, axis=1)
        k = int(np.argmin(d))
        out_t[i], out_b[i], out_d[i] = cand[k], b[k], d[k]
    return out_t, out_b, out_d


# ============================================================================ building


def observe(mesh, template_vertices: np.ndarray, camera, gbuffer, landmarks: np.ndarray, tris: np.ndarray,
            tri_of_poly: list[np.ndarray]):
    """Hits of the landmark pixels on the visible surface of `mesh` in one view, as points of the mean template.

    Returns (landmark ids [K], template points [K, 3], n . v [K])."""
    w, h = camera.w, camera.h
    lut = np.full(w * h, -1, np.int64)
    lut[gbuffer.pix] = np.arange(len(gbuffer.pix))
    ids, pts, nv = [], [], []
    for l, (x, y) in enumerate(landmarks[:N_TABLE]):
        xi, yi = int(np.floor(x)), int(np.floor(y))
        if not (0 <= xi < w and 0 <= yi < h):
            continue
        r = lut[yi * w + xi]
        if r < 0:
            continue
        pos = camera.position - gbuffer.view[r].astype(np.float64) * float(gbuffer.dist[r])
        cand = tri_of_poly[int(gbuffer.face[r])]
        tv = mesh.vertices[tris[cand]]
        _, b = closest_points_on_triangles(np.broadcast_to(pos, (len(cand), 3)), tv[:, 0], tv[:, 1], tv[:, 2])
        q = b[:, :1] * tv[:, 0] + b[:, 1:2] * tv[:, 1] + b[:, 2:] * tv[:, 2]
        k = int(np.argmin(np.linalg.norm(q - pos, axis=1)))
        ids.append(l)
        pts.append(np.einsum("j,jd->d", b[k], template_vertices[tris[cand[k]]]))
        nv.append(float((gbuffer.normal[r] * gbuffer.view[r]).sum()))
    return np.asarray(ids, np.int64), np.asarray(pts).reshape(-1, 3), np.asarray(nv)


def view_angle(direction: np.ndarray) -> float:
    """Degrees between a direction from the face and the template's forward axis (+Z)."""
    d = np.asarray(direction, dtype=np.float64)
    return float(np.degrees(np.arccos(np.clip(d[2] / np.linalg.norm(d), -1, 1))))


def robust_mean(p: np.ndarray, floor: float = 0.1) -> tuple[np.ndarray, float, int]:
    """(mean of the inliers [3], RMS distance of the inliers, inlier count): median, then mean within 3 MADs."""
    med = np.median(p, 0)
    d = np.linalg.norm(p - med, axis=1)
    keep = d <= max(3 * 1.4826 * np.median(d), floor)
    m = p[keep].mean(0)
    return m, float(np.sqrt(((p[keep] - m) ** 2).sum(1).mean())), int(keep.sum())


def build_table(template, identities: int = 10, views: int = 20, width: int = 960, height: int = 720,
                seed: int = 1000, map_resolution: int = 256, min_nv: float = 0.3, max_view_angle: float = 35.0,
                log=print) -> Table:
    """Build the table from renders of random identities with known cameras (see the module docstring)."""
    from ..synth import face_centre, ground_truth_maps, phone_sweep, random_lighting, render_capture_images
    from .landmarks import DETECTOR_ID, Detector

    mesh0 = template.mesh
    tris = mesh0.corner_v[mesh0.triangle_corners]
    tri_of_poly = [[] for _ in range(mesh0.n_polygons)]
    for t, p in enumerate(mesh0.triangle_polygon):
        tri_of_poly[p].append(t)
    tri_of_poly = [np.asarray(t, np.int64) for t in tri_of_poly]
    obs = [[] for _ in range(N_TABLE)]
    frames = detected = 0
    t0 = time.perf_counter()
    with Detector() as det:
        for i in range(identities):
            rng = np.random.default_rng(seed + i)
            mesh = template.random_identity(rng)
            maps = ground_truth_maps(template, map_resolution, seed + i)
            cams = phone_sweep(views, face_centre(template, mesh), rng, width, height)
            images, gbs = render_capture_images(mesh, cams, maps, random_lighting(rng))
            for cam, img, gb in zip(cams, images, gbs):
                if view_angle(cam.position - face_centre(template, mesh)) > max_view_angle:
                    continue  # the detector drifts at large yaw (10 px at 50 deg, 30+ px in profile at 640 px)
                frames += 1
                lm = det(img)
                if lm is None:
                    continue
                detected += 1
                ids, pts, nv = observe(mesh, mesh0.vertices, cam, gb, lm, tris, tri_of_poly)
                for l, p, n in zip(ids, pts, nv):
                    if n >= min_nv:
                        obs[l].append(p)
            log(f"identity {i + 1}/{identities}: {detected}/{frames} frames with a face ({time.perf_counter() - t0:.0f} s)")
    L = N_TABLE
    vertex = np.zeros((L, 3), np.int64)
    bary = np.zeros((L, 3))
    sigma = np.full(L, np.inf)
    valid = np.zeros(L, bool)
    means = []
    for l in range(L):
        if len(obs[l]) < 3:
            continue
        m, s, _ = robust_mean(np.asarray(obs[l]))
        means.append((l, m, s))
    t_ids, b, _ = closest_surface_points(np.array([m for _, m, _ in means]), mesh0.vertices, tris)
    for (l, _, s), t, bb in zip(means, t_ids, b):
        vertex[l], bary[l], sigma[l], valid[l] = tris[t], bb, s, True
    meta = {"format": "dora-landmark-table-1", "detector": DETECTOR_ID, "template": "ict-facekit-face-v1",
            "built_with": {"identities": identities, "views": views, "width": width, "height": height, "seed": seed,
                           "map_resolution": map_resolution, "min_nv": min_nv,
                           "max_view_angle": max_view_angle, "frames": frames,
                           "frames_with_face": detected},
            "rebuild": "python scripts/build_landmark_table.py (needs the capture extra); see "
                       "core/registration/correspondence.py"}
    return Table(vertex, bary, sigma, valid, meta)

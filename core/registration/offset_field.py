"""The refinement's mesh structure and its offset field (refine.py): the interior edges that can be on an
outline, distances along the surface, the offset field's basis (normalised Gaussian weights of farthest-point
control points), and the check for flipped triangles.

Arrays: vertices float64 [V, 3]; tris int [T, 3] vertex ids.
"""

from __future__ import annotations

import numpy as np


def _triangles(template) -> np.ndarray:
    return template.mesh.corner_v[template.mesh.triangle_corners]


def interior_edges(tris: np.ndarray, n_vertices: int, border_rings: int) -> tuple[np.ndarray, np.ndarray]:
    """Edges shared by two triangles, away from the open boundary.

    Returns (edges int [E, 2] vertex pairs, faces int [E, 2] the two triangles), leaving out edges with a vertex
    within `border_rings` edges of a boundary vertex (the mesh's cuts, eye openings and mouth)."""
    e = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    f = np.tile(np.arange(len(tris)), 3)
    key = np.sort(e, 1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    key, f = key[order], f[order]
    same = (key[1:] == key[:-1]).all(1)
    boundary = np.ones(len(key), bool)
    boundary[1:][same] = False
    boundary[:-1][same] = False
    near = np.zeros(n_vertices, bool)
    near[key[boundary].reshape(-1)] = True
    und = np.unique(key, axis=0)
    for _ in range(border_rings):
        grow = near[und[:, 0]] | near[und[:, 1]]
        near[und[grow].reshape(-1)] = True
    i = np.nonzero(same)[0]
    edges, faces = key[i], np.stack([f[i], f[i + 1]], 1)
    ok = ~(near[edges[:, 0]] | near[edges[:, 1]])
    return edges[ok], faces[ok]


def surface_distances(vertices: np.ndarray, tris: np.ndarray, sources: np.ndarray, radius: float) -> np.ndarray:
    """float64 [S, V]: shortest path lengths along mesh edges from each source vertex (inf beyond `radius`).

    Along the surface, not through space: the back of an ear is far from the head behind it, and the inside of
    an eye socket is reached over the eyelid. Dijkstra per source, cut at the radius."""
    import heapq

    e = np.unique(np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), 1), axis=0)
    src = np.concatenate([e[:, 0], e[:, 1]])
    dst = np.concatenate([e[:, 1], e[:, 0]])
    order = np.argsort(src, kind="stable")
    src, dst = src[order], dst[order]
    length = np.linalg.norm(vertices[src] - vertices[dst], axis=1)
    starts = np.searchsorted(src, np.arange(len(vertices) + 1))
    nbr, ln, st_ = dst.tolist(), length.tolist(), starts.tolist()
    out = np.full((len(sources), len(vertices)), np.inf)
    for i, s0 in enumerate(np.asarray(sources).tolist()):
        best = {s0: 0.0}
        heap = [(0.0, s0)]
        while heap:
            dv, v = heapq.heappop(heap)
            if dv > best[v]:
                continue
            for j in range(st_[v], st_[v + 1]):
                u, du = nbr[j], dv + ln[j]
                if du <= radius and du < best.get(u, np.inf):
                    best[u] = du
                    heapq.heappush(heap, (du, u))
        out[i, list(best)] = list(best.values())
    return out


def offset_basis(vertices: np.ndarray, tris: np.ndarray, spacing: float) -> np.ndarray:
    """float64 [V, C]: normalised Gaussian weights (of the surface distance) of C farthest-point control points
    about `spacing` apart."""
    chosen = [int(np.argmin(vertices[:, 1]))]
    d = np.linalg.norm(vertices - vertices[chosen[0]], axis=1)
    while d.max() > spacing and len(chosen) < len(vertices):
        k = int(np.argmax(d))
        chosen.append(k)
        d = np.minimum(d, np.linalg.norm(vertices - vertices[k], axis=1))
    g = surface_distances(vertices, tris, np.asarray(chosen), 3 * spacing)
    w = np.exp(-0.5 * (g.T / spacing) ** 2)
    return w / np.maximum(w.sum(1, keepdims=True), 1e-300)


def flipped_faces(tris: np.ndarray, before: np.ndarray, after: np.ndarray) -> int:
    """Triangles whose normal turned by more than 90 degrees between two versions of the mesh."""
    def nrm(v):
        return np.cross(v[tris[:, 1]] - v[tris[:, 0]], v[tris[:, 2]] - v[tris[:, 0]])
    return int(((nrm(before) * nrm(after)).sum(1) < 0).sum())

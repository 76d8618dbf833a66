"""Mesh utilities of the bake: open boundaries, hole filling, closest points, PLY export.

Numpy in, numpy out (trimesh meshes where a mesh is the natural argument); millimetres.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Ordered vertex loops of the mesh's open boundary, longest first."""
    faces = np.asarray(faces, np.int64)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = np.sort(e, axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    directed = e[counts[inv.ravel()] == 1]  # boundary edges keep the triangle's direction
    nxt = dict(zip(directed[:, 0].tolist(), directed[:, 1].tolist()))
    loops, seen = [], set()
    for start in nxt:
        if start in seen:
            continue
        loop, v = [], start
        while v not in seen and v in nxt:
            seen.add(v)
            loop.append(v)
            v = nxt[v]
        if len(loop) >= 3:
            loops.append(np.array(loop, np.int64))
    return sorted(loops, key=len, reverse=True)


def fill_holes(vertices: np.ndarray, faces: np.ndarray, loops: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Close each loop with a fan around its centroid (e.g. the SFM's open mouth).

    Returns the extended vertices and faces; new triangles keep the mesh's orientation.
    """
    V, F = [np.asarray(vertices, np.float64)], [np.asarray(faces, np.int64)]
    n = len(vertices)
    for loop in loops:
        V.append(np.asarray(vertices)[loop].mean(0, keepdims=True))
        # boundary edges run a->b in the mesh's winding, the cap must run b->a
        F.append(np.stack([np.roll(loop, -1), loop, np.full(len(loop), n)], 1))
        n += 1
    return np.vstack(V), np.vstack(F)


def closest_points(mesh: trimesh.Trimesh, points: np.ndarray, k: int = 24) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest point of `mesh` to each point (exact among the `k` triangles nearest by centroid).

    Returns: float64 (P, 3) closest points, float64 (P,) distances, int64 (P,) triangle index.
    """
    pts = np.asarray(points, np.float64)
    tri = mesh.triangles
    tree = getattr(mesh, "_facesynth_ctree", None)
    if tree is None:
        tree = cKDTree(tri.mean(1))
        mesh._facesynth_ctree = tree  # cache on the (unchanging) mesh object
    k = min(k, len(tri))
    _, cand = tree.query(pts, k=k)
    cand = cand.reshape(len(pts), k)
    best = _closest_on_triangles(np.repeat(pts, k, 0), tri[cand.ravel()]).reshape(len(pts), k, 3)
    d = np.linalg.norm(best - pts[:, None], axis=2)
    j = np.argmin(d, axis=1)
    r = np.arange(len(pts))
    return best[r, j], d[r, j], cand[r, j]


def _closest_on_triangles(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Closest point on triangle tri[i] (M, 3, 3) to p[i] (M, 3), vectorized (Ericson 5.1.5)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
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
        out = a + ab * v[:, None] + ac * w[:, None]  # interior
        # edges (order matters: vertices override edges below)
        t_ab = d1 / (d1 - d3)
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        out[m] = a[m] + ab[m] * t_ab[m, None]
        t_ac = d2 / (d2 - d6)
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        out[m] = a[m] + ac[m] * t_ac[m, None]
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        m = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        out[m] = b[m] + (c[m] - b[m]) * t_bc[m, None]
    m = (d1 <= 0) & (d2 <= 0)
    out[m] = a[m]
    m = (d3 >= 0) & (d4 <= d3)
    out[m] = b[m]
    m = (d6 >= 0) & (d5 <= d6)
    out[m] = c[m]
    bad = ~np.isfinite(out).all(1)  # degenerate triangles: nearest vertex
    if bad.any():
        cands = tri[bad]
        j = np.argmin(np.linalg.norm(cands - p[bad, None], axis=2), axis=1)
        out[bad] = cands[np.arange(len(j)), j]
    return out


def densify(points: np.ndarray, step: float = 1.0) -> np.ndarray:
    """Points along the closed polyline `points` every ~`step` mm."""
    a, b = points, np.roll(points, -1, axis=0)
    n = np.maximum(1, np.ceil(np.linalg.norm(b - a, axis=1) / step).astype(int))
    t = np.concatenate([np.arange(k) / k for k in n])
    i = np.repeat(np.arange(len(a)), n)
    return a[i] + (b[i] - a[i]) * t[:, None]


def smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3 - 2 * u)


REGION_COLORS = {  # RGB, for PLY export and previews
    0: (0, 0, 0), 1: (230, 180, 150), 2: (120, 150, 210), 3: (160, 160, 160), 4: (130, 190, 130)}


def write_ply(path: str | os.PathLike, mesh: trimesh.Trimesh, tri_region: np.ndarray) -> Path:
    """Binary PLY with per-face colours by region, written atomically."""
    from ..io import atomic_write_bytes

    colors = np.array([REGION_COLORS[int(r)] + (255,) for r in range(5)], np.uint8)[tri_region]
    m = trimesh.Trimesh(mesh.vertices, mesh.faces, face_colors=colors, process=False)
    return atomic_write_bytes(Path(path), m.export(file_type="ply"))

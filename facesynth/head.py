"""Generic 3D head around a face, stitched with soft boundary blending (paper Sec. IV-C).

The morphable face covers only the face. Here each face gets the project's own generic head:
a lofted cranium + neck surface sized from the face's outer boundary (optionally with two ears),
is bent so that it passes through that boundary, and the face is merged onto it with the
paper's soft blending over an overlap belt of radius r (2 cm):

    w = 1/2 - 1/2 cos(pi d / r),   X' = w X + (1 - w) P_X

where d is a face vertex's distance to the face boundary and P_X the closest point of the
head. Head triangles covered by the face are removed. Two background planes are added: one
just behind the head, and one perpendicular to it on the head's +x side (the far side of a
view with positive yaw), which is the background of near-profile views.

All coordinates: millimetres, model frame (y up, face towards +z).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from .tables import REGION_BACK_PLANE, REGION_FACE, REGION_HEAD, REGION_SIDE_PLANE

BELT_RADIUS = 20.0  # mm, the paper's r = 2 cm
PLANE_EXTENT = 1500.0  # mm; large enough to fill the frame of every default view
BACK_GAP = 15.0  # mm between the back of the head and the back plane
SIDE_GAP = 60.0  # mm between the widest point of the head (ears) and the side plane


@dataclass
class Assembly:
    """A face merged into a head, with background planes.

    Attributes:
        mesh: trimesh.Trimesh of all parts (unmerged vertices; counter-clockwise outwards).
        tri_region: uint8 (F,) REGION_* of each triangle.
        face_vertices: float64 (N, 3) the face's vertices after blending (same order as the
            input face; the face's triangles are the first ones of `mesh`).
        boundary: int64 (B,) the face's outer boundary loop (vertex indices, ordered).
        belt_weight: float64 (N,) blending weight w per face vertex (1 outside the belt).
        head: trimesh.Trimesh the full head before its facial part was cut out (or None).
    """

    mesh: trimesh.Trimesh
    tri_region: np.ndarray
    face_vertices: np.ndarray
    boundary: np.ndarray
    belt_weight: np.ndarray
    head: trimesh.Trimesh | None


# --------------------------------------------------------------------------- mesh utilities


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


def _densify(points: np.ndarray, step: float = 1.0) -> np.ndarray:
    """Points along the closed polyline `points` every ~`step` mm."""
    a, b = points, np.roll(points, -1, axis=0)
    n = np.maximum(1, np.ceil(np.linalg.norm(b - a, axis=1) / step).astype(int))
    t = np.concatenate([np.arange(k) / k for k in n])
    i = np.repeat(np.arange(len(a)), n)
    return a[i] + (b[i] - a[i]) * t[:, None]


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3 - 2 * u)


# --------------------------------------------------------------------------- head


@dataclass(frozen=True)
class HeadSize:
    """Measurements of the generic head (mm), derived from the face boundary by `head_size`."""

    x_mid: float  # the head's mid-sagittal plane
    axis_z: float  # z of the head's vertical axis
    width: float  # half-width of the cranium
    front: float  # cranium radius towards +z (forehead)
    back: float  # cranium radius towards -z (occiput)
    y_widest: float  # height of the widest section
    y_top: float  # top of the skull
    y_neck: float  # where the neck section is reached (below the chin)
    y_bottom: float  # bottom of the neck
    neck_width: float
    neck_front: float
    neck_back: float


def head_size(face_vertices: np.ndarray, boundary: np.ndarray) -> HeadSize:
    """Size a head to a face from its outer boundary loop (see `HeadSize`)."""
    B = np.asarray(face_vertices, np.float64)[boundary]
    x_mid = 0.5 * (B[:, 0].max() + B[:, 0].min())
    half = 0.5 * (B[:, 0].max() - B[:, 0].min())
    y_chin, y_fore = B[:, 1].min(), B[:, 1].max()
    face_h = y_fore - y_chin
    side = np.abs(B[:, 0] - x_mid) > 0.9 * half  # boundary beside the ears
    axis_z = float(B[side, 2].mean() - 0.07 * half)
    y_widest = float(B[side, 1].mean())
    width = half + 2.0
    y_top = y_fore + 0.25 * face_h
    # forehead: the boundary's top middle point lies on the cranium ellipsoid
    mid = B[np.argmin(np.abs(B[:, 0] - x_mid) + 10.0 * (B[:, 1] < y_fore - 0.1 * face_h))]
    s = np.sqrt(max(1e-3, 1.0 - ((mid[1] - y_widest) / (y_top - y_widest)) ** 2))
    front = float(np.clip((mid[2] - axis_z) / s, 0.9 * width, 1.6 * width))
    return HeadSize(x_mid=float(x_mid), axis_z=axis_z, width=float(width), front=front, back=1.38 * width,
                    y_widest=y_widest, y_top=float(y_top), y_neck=float(y_chin - 0.1 * face_h),
                    y_bottom=float(y_chin - 1.1 * face_h), neck_width=0.74 * width,
                    # the throat is ~5 cm behind the chin, the nape ~5 cm behind the ears
                    neck_front=0.42 * width, neck_back=0.98 * width)


def _section_radius(a: np.ndarray, bf: np.ndarray, bb: np.ndarray, theta: np.ndarray, n: float = 2.4) -> np.ndarray:
    """Radius of the superellipse |x/a|^n + |z/b|^n = 1 along angle theta (b = bf in front)."""
    b = np.where(np.sin(theta) > 0, bf, bb)
    return (np.abs(np.cos(theta) / a) ** n + np.abs(np.sin(theta) / b) ** n) ** (-1.0 / n)


def build_head(size: HeadSize, step: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Lofted cranium + neck: horizontal superelliptic sections around a vertical axis.

    Returns vertices float64 (N, 3), faces int64 (F, 3) of a closed surface (top pole, capped
    neck), ordered as a grid of levels x angles plus the two cap centres.
    """
    n_ang = int(np.ceil(2 * np.pi * size.width / step / 4)) * 4
    theta = np.arange(n_ang) * (2 * np.pi / n_ang)
    # neck and jaw: uniform steps in y; cranium dome: uniform steps in latitude
    y_low = np.arange(size.y_bottom, size.y_widest, step)
    h = size.y_top - size.y_widest
    n_lat = int(np.ceil(0.5 * np.pi * h / step))
    lat = np.linspace(0, 0.5 * np.pi, n_lat + 1)[:-1]
    u = _smoothstep((size.y_widest - y_low) / (size.y_widest - size.y_neck))
    a = np.concatenate([size.width + (size.neck_width - size.width) * u, size.width * np.cos(lat)])
    bf = np.concatenate([size.front + (size.neck_front - size.front) * u, size.front * np.cos(lat)])
    bb = np.concatenate([size.back + (size.neck_back - size.back) * u, size.back * np.cos(lat)])
    ys = np.concatenate([y_low, size.y_widest + h * np.sin(lat)])
    r = _section_radius(a[:, None], bf[:, None], bb[:, None], theta[None, :])
    X = size.x_mid + r * np.cos(theta)
    Z = size.axis_z + r * np.sin(theta)
    Y = np.broadcast_to(ys[:, None], r.shape)
    grid = np.stack([X, Y, Z], -1).reshape(-1, 3)
    n_lev = len(ys)
    top = n_lev * n_ang
    bottom = top + 1
    V = np.vstack([grid, [[size.x_mid, size.y_top, size.axis_z]], [[size.x_mid, size.y_bottom, size.axis_z]]])
    i, j = np.meshgrid(np.arange(n_lev - 1), np.arange(n_ang), indexing="ij")
    i, j = i.ravel(), j.ravel()
    v00, v01 = i * n_ang + j, i * n_ang + (j + 1) % n_ang
    v10, v11 = v00 + n_ang, v01 + n_ang
    # theta grows from +x towards +z, y grows upwards: (v00, v10, v01) faces outwards
    quads = np.concatenate([np.stack([v00, v10, v01], 1), np.stack([v01, v10, v11], 1)])
    jj = np.arange(n_ang)
    last = (n_lev - 1) * n_ang
    cap_top = np.stack([last + jj, np.full(n_ang, top), last + (jj + 1) % n_ang], 1)
    cap_bot = np.stack([jj, (jj + 1) % n_ang, np.full(n_ang, bottom)], 1)
    F = np.vstack([quads, cap_top, cap_bot]).astype(np.int64)
    return V, F


def fit_head_to_boundary(head_v: np.ndarray, size: HeadSize, boundary_pts: np.ndarray,
                         sigma: float = 6.0, falloff: float = 50.0) -> np.ndarray:
    """Bend the head radially (about its axis) so that it passes through the face boundary.

    Head vertices and boundary points are compared in the head's cylindrical parameters
    (height, arc length around the axis), so a boundary point pulls the head vertex "under" it
    however far apart they are radially. Each head vertex moves by a Gaussian-weighted average
    (`sigma`, mm) of the nearby boundary points' radial mismatch, fading out smoothly within
    `falloff` mm of the boundary; the rest of the head keeps its shape, and the pole stays put.
    """
    V = head_v.copy()

    def cyl(P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rel = P[:, [0, 2]] - [size.x_mid, size.axis_z]
        # angles in [-pi/2, 3pi/2): the seam of the parametrisation is at the back of the head
        th = np.mod(np.arctan2(rel[:, 1], rel[:, 0]) + 0.5 * np.pi, 2 * np.pi) - 0.5 * np.pi
        return rel, np.linalg.norm(rel, axis=1), np.column_stack([P[:, 1], th * size.width])

    rel, r, q = cyl(V)
    _, br, bq = cyl(boundary_pts)
    tree_h = cKDTree(q)
    _, nearest = tree_h.query(bq, k=3)
    mismatch = br - r[nearest].mean(1)  # boundary radius minus the head's radius there
    k = min(12, len(boundary_pts))
    d, idx = cKDTree(bq).query(q, k=k)
    wts = np.exp(-(d ** 2 - d[:, :1] ** 2) / (2 * sigma ** 2))
    fade = np.clip(1.0 - (d[:, 0] / falloff) ** 2, 0.0, 1.0) ** 2
    delta = (wts * mismatch[idx]).sum(1) / wts.sum(1) * fade * np.clip(r / 20.0, 0.0, 1.0)
    scale = np.where(r > 1e-6, (r + delta) / np.maximum(r, 1e-6), 1.0)
    V[:, 0] = size.x_mid + rel[:, 0] * scale
    V[:, 2] = size.axis_z + rel[:, 1] * scale
    return V


def build_ears(size: HeadSize, y_eyes: float, step: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Two flattened ellipsoid ears on the sides of the head, at the height of eyes and nose."""
    n_u, n_v = 24, 12
    u = np.linspace(0, 2 * np.pi, n_u, endpoint=False)
    v = np.linspace(-0.5 * np.pi, 0.5 * np.pi, n_v + 1)[1:-1]
    uu, vv = np.meshgrid(u, v, indexing="ij")
    unit = np.stack([np.cos(vv) * np.cos(uu), np.sin(vv), np.cos(vv) * np.sin(uu)], -1).reshape(-1, 3)
    unit = np.vstack([unit, [[0, -1, 0], [0, 1, 0]]])
    # faces of a UV sphere (outwards), poles last
    i, j = np.meshgrid(np.arange(n_u), np.arange(n_v - 2), indexing="ij")
    i, j = i.ravel(), j.ravel()
    a, b = i * (n_v - 1) + j, ((i + 1) % n_u) * (n_v - 1) + j
    F = np.concatenate([np.stack([a, a + 1, b], 1), np.stack([b, a + 1, b + 1], 1)])
    south, north = n_u * (n_v - 1), n_u * (n_v - 1) + 1
    ii = np.arange(n_u)
    F = np.vstack([F, np.stack([ii * (n_v - 1), ((ii + 1) % n_u) * (n_v - 1), np.full(n_u, south)], 1),
                   np.stack([ii * (n_v - 1) + n_v - 2, np.full(n_u, north),
                             ((ii + 1) % n_u) * (n_v - 1) + n_v - 2], 1)])
    semi = np.array([0.11, 0.42, 0.24]) * size.width  # thickness, height, width of an ear
    tilt = np.radians(15.0)  # ears lean back
    rot = np.array([[1, 0, 0], [0, np.cos(tilt), np.sin(tilt)], [0, -np.sin(tilt), np.cos(tilt)]])
    Vs, Fs = [], []
    for k, sign in enumerate((-1.0, 1.0)):
        c = np.array([size.x_mid + sign * (size.width * 0.97), y_eyes - 0.28 * size.width,
                      size.axis_z - 0.16 * size.width])
        Vs.append((unit * semi) @ rot.T + c)  # scaled + rotated: the winding stays outwards
        Fs.append(F + k * len(unit))
    return np.vstack(Vs), np.vstack(Fs).astype(np.int64)


def blend_onto_head(face_v: np.ndarray, boundary: np.ndarray, head: trimesh.Trimesh,
                    radius: float = BELT_RADIUS) -> tuple[np.ndarray, np.ndarray]:
    """Soft boundary blending of the face's overlap belt onto the head (paper Eq. 3-4).

    Args:
        face_v: float64 (N, 3) face vertices. boundary: the outer boundary loop.
        head: the full head surface. radius: belt radius r (mm).
    Returns:
        blended vertices float64 (N, 3) and the weights w float64 (N,) (1 outside the belt).
    """
    V = np.asarray(face_v, np.float64)
    d, _ = cKDTree(_densify(V[boundary], step=0.5)).query(V)
    d[boundary] = 0.0
    w = np.ones(len(V))
    belt = d < radius
    w[belt] = 0.5 - 0.5 * np.cos(np.pi * d[belt] / radius)
    P, _, _ = closest_points(head, V[belt])
    out = V.copy()
    out[belt] = w[belt, None] * V[belt] + (1 - w[belt, None]) * P
    return out, w


def cut_face_region(head: trimesh.Trimesh, face: trimesh.Trimesh, boundary: np.ndarray,
                    reach: float = 40.0) -> np.ndarray:
    """bool (F_head,) head triangles to keep: those not entirely covered by the face.

    A head vertex is covered when its closest point on the face lies inside the face (not on
    its boundary) within `reach` mm. Triangles with any uncovered vertex stay, so the head
    overlaps the (blended, coincident) face belt by at most one triangle and leaves no gap.
    """
    Vh = head.vertices
    near = cKDTree(face.vertices).query(Vh, distance_upper_bound=reach)[0] < reach
    covered = np.zeros(len(Vh), bool)
    if near.any():
        P, _, _ = closest_points(face, Vh[near], k=8)
        line = _densify(face.vertices[boundary], step=0.25)
        db, _ = cKDTree(line).query(P)
        covered[near] = db > 0.5
    return ~covered[head.faces].all(1)


def background_planes(bounds: np.ndarray, extent: float = PLANE_EXTENT, back_gap: float = BACK_GAP,
                      side_gap: float = SIDE_GAP, side: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The back plane (z = const, facing +z) and the side plane (x = const, facing the head).

    Args:
        bounds: float (2, 3) min/max corner of the head (with ears).
        side: +1 puts the side plane on the +x side of the head (background of views with
            positive yaw), -1 on the -x side.
    Returns vertices (8, 3), faces (4, 3), regions (4,) uint8: two triangles per plane. The
    planes meet at a corner behind the head, like two walls of a room.
    """
    lo, hi = np.asarray(bounds, np.float64)
    zb = lo[2] - back_gap
    xs = hi[0] + side_gap if side > 0 else lo[0] - side_gap
    xfar = xs - side * extent
    y0, y1 = lo[1] - extent, hi[1] + extent
    zf = zb + extent
    V = np.array([[xfar, y0, zb], [xs, y0, zb], [xs, y1, zb], [xfar, y1, zb],   # back
                  [xs, y0, zb], [xs, y0, zf], [xs, y1, zf], [xs, y1, zb]])     # side
    # back plane faces +z; the side plane faces the head (-x when it is on the +x side)
    if side > 0:
        F = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    else:
        F = np.array([[0, 2, 1], [0, 3, 2], [4, 6, 5], [4, 7, 6]])
    return V, F, np.array([REGION_BACK_PLANE] * 2 + [REGION_SIDE_PLANE] * 2, np.uint8)


def assemble(face_v: np.ndarray, face_f: np.ndarray, context: str = "head+background", ears: bool = True,
             landmark_vertices: np.ndarray | None = None, side: float = 1.0,
             belt_radius: float = BELT_RADIUS) -> Assembly:
    """Merge a face into a generic head with background planes (or the face alone).

    Args:
        face_v, face_f: the face mesh (open surface; inner holes such as an open mouth are
            filled). A closed mesh (no boundary) is used as a whole head as is.
        context: ``face`` (face only, empty background) or ``head+background``.
        ears: add ears to the head.
        landmark_vertices: int (68,) landmark vertices (-1 = none), used to place the ears.
        side: which side the side plane goes (+1: +x, for yaw >= 0).
    """
    if context not in ("face", "head+background"):
        raise ValueError(f"context must be 'face' or 'head+background', got {context!r}")
    loops = boundary_loops(face_f)
    outer = loops[0] if loops else np.zeros(0, np.int64)
    V, F = fill_holes(face_v, face_f, loops[1:])
    n_face_v = len(face_v)
    if context == "face" or len(outer) == 0:
        w = np.ones(n_face_v)
        parts_v, parts_f = [V], [F]
        regions = [np.full(len(F), REGION_FACE if len(outer) else REGION_HEAD, np.uint8)]
        head_full = None
        head_bounds = np.array([V.min(0), V.max(0)])
    else:
        size = head_size(V, outer)
        Hv, Hf = build_head(size)
        Hv = fit_head_to_boundary(Hv, size, _densify(V[outer], step=2.0))
        head_full = trimesh.Trimesh(Hv, Hf, process=False)
        Vb, w_face = blend_onto_head(V[:n_face_v], outer, head_full, belt_radius)
        V = V.copy()
        V[:n_face_v] = Vb
        # the filled-hole centres follow their loop
        for k, loop in enumerate(loops[1:]):
            V[n_face_v + k] = V[loop].mean(0)
        w = w_face
        face_mesh = trimesh.Trimesh(V, F, process=False)
        keep = cut_face_region(head_full, face_mesh, outer)
        parts_v, parts_f = [V, Hv], [F, Hf[keep] + len(V)]
        regions = [np.full(len(F), REGION_FACE, np.uint8), np.full(int(keep.sum()), REGION_HEAD, np.uint8)]
        if ears:
            if landmark_vertices is not None and (np.asarray(landmark_vertices)[36:48] >= 0).any():
                lv = np.asarray(landmark_vertices)[36:48]
                y_eyes = float(V[lv[lv >= 0], 1].mean())
            else:
                y_eyes = size.y_widest
            Ev, Ef = build_ears(size, y_eyes)
            parts_v.append(Ev)
            parts_f.append(Ef + sum(len(p) for p in parts_v[:-1]))
            regions.append(np.full(len(Ef), REGION_HEAD, np.uint8))
        allv = np.vstack(parts_v)
        head_bounds = np.array([allv.min(0), allv.max(0)])
    if context == "head+background":
        Pv, Pf, Pr = background_planes(head_bounds, side=side)
        parts_f.append(Pf + sum(len(p) for p in parts_v))
        parts_v.append(Pv)
        regions.append(Pr)
    mesh = trimesh.Trimesh(np.vstack(parts_v), np.vstack(parts_f), process=False)
    return Assembly(mesh=mesh, tri_region=np.concatenate(regions), face_vertices=V[:n_face_v],
                    boundary=outer, belt_weight=w, head=head_full)


REGION_COLORS = {  # RGB, for PLY export and previews
    0: (0, 0, 0), 1: (230, 180, 150), 2: (120, 150, 210), 3: (160, 160, 160), 4: (130, 190, 130)}


def write_ply(path: str | os.PathLike, mesh: trimesh.Trimesh, tri_region: np.ndarray) -> Path:
    """Binary PLY with per-face colours by region, written atomically."""
    from .io import atomic_write_bytes

    colors = np.array([REGION_COLORS[int(r)] + (255,) for r in range(5)], np.uint8)[tri_region]
    m = trimesh.Trimesh(mesh.vertices, mesh.faces, face_colors=colors, process=False)
    return atomic_write_bytes(Path(path), m.export(file_type="ply"))

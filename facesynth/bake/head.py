"""Generic 3D head around a face, stitched with soft boundary blending (paper Sec. IV-C).

The morphable face covers only the face. Here each face gets the project's own generic head:
a lofted cranium + neck surface sized from the face's outer boundary (optionally with ears),
is bent so that it passes through that boundary, and the face is merged onto it with the
paper's soft blending over an overlap belt of radius r (2 cm):

    w = 1/2 - 1/2 cos(pi d / r),   X' = w X + (1 - w) P_X

where d is a face vertex's distance to the face boundary and P_X the closest point of the
head. Head triangles covered by the face are removed. The head carries a hair volume (`HAIR`)
so that its outline is the average outline of a head with hair in a photo: the photo's hair
lands on the head, not on the background. The background (`background.Background`) is added
per view.

All coordinates: millimetres, model frame (y up, face towards +z).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ..tables import REGION_FACE, REGION_HEAD
from .background import BACK_GAP, Background

DOME_TOP_BEHIND = 15.0  # mm the top of the head lies behind the back plane
DOME = 3.0  # superellipse exponent of the dome's outline: a full, round head, not a pointed cap

from .mesh import boundary_loops, closest_points, densify, fill_holes, smoothstep

BELT_RADIUS = 20.0  # mm, the paper's r = 2 cm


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
        background: the `Background` of the views (None for the ``face`` context); `mesh`
            holds its frontal planes.
    """

    mesh: trimesh.Trimesh
    tri_region: np.ndarray
    face_vertices: np.ndarray
    boundary: np.ndarray
    belt_weight: np.ndarray
    head: trimesh.Trimesh | None
    background: "Background | None" = None


@dataclass(frozen=True)
class HeadSize:
    """Measurements of the generic head (mm), derived from the face by `head_size`."""

    x_mid: float  # the head's mid-sagittal plane
    axis_z: float  # z of the head's vertical axis (its widest horizontal section)
    width: float  # half-width of the head at its widest, hair included
    front: float  # cranium radius towards +z (forehead)
    back: float  # cranium radius towards -z (occiput)
    y_widest: float  # height of the widest section (the eyes)
    y_top: float  # top of the head, hair included
    y_neck: float  # where the neck section is reached (below the chin)
    y_bottom: float  # bottom of the neck
    neck_width: float
    neck_front: float
    neck_back: float
    dome: float = 2.0  # superellipse exponent of the dome's vertical outline (2: an ellipse)
    dome_back: float = 0.0  # mm the dome's sections move back from the axis up to its top


# mm of hair volume around the skull. The mean of 300 aligned LFW photos has a head outline
# (hair included) ~1.9 outer-eye-corner distances d wide at the eyes and its top ~1.27 d above
# them (the paper's tables: 1.90 d and 1.27 d); with 16 mm the SFM heads' frontal outline is
# 1.85 d wide at the eyes and 1.25 d high. Real hair beyond the outline lands on the back plane
# right beside the head, where it still looks like hair.
HAIR = 16.0


def head_size(face_vertices: np.ndarray, boundary: np.ndarray, y_eyes: float | None = None,
              hair: float = HAIR) -> HeadSize:
    """Size a head to a face from its outer boundary loop (see `HeadSize`).

    The skull passes just outside the face's outline; `hair` mm of hair volume are added
    around it (sides and top), so that the photo's hair lands on the head and not on the
    background. `y_eyes`: height of the eyes (default: the boundary beside the ears).
    """
    B = np.asarray(face_vertices, np.float64)[boundary]
    x_mid = 0.5 * (B[:, 0].max() + B[:, 0].min())
    half = 0.5 * (B[:, 0].max() - B[:, 0].min())
    y_chin, y_fore = B[:, 1].min(), B[:, 1].max()
    face_h = y_fore - y_chin
    side = np.abs(B[:, 0] - x_mid) > 0.9 * half  # boundary beside the ears
    axis_z = float(B[side, 2].mean() - 0.07 * half)  # the skull's axis, at the ears
    # the dome's top lies behind the back plane: seen from a little below, the head in front of
    # the plane must not reach above the plane's own cut of it (that would hide part of the plane)
    z_plane = float(np.asarray(face_vertices)[:, 2].min()) - BACK_GAP
    dome_back = max(0.0, axis_z - z_plane + DOME_TOP_BEHIND)
    y_widest = float(B[side, 1].mean()) if y_eyes is None else float(y_eyes)
    skull = half + 2.0
    width = skull + hair
    y_top = y_fore + 0.25 * face_h + 0.6 * hair
    dome = DOME
    # forehead: the boundary's top middle point lies on the cranium
    mid = B[np.argmin(np.abs(B[:, 0] - x_mid) + 10.0 * (B[:, 1] < y_fore - 0.1 * face_h))]
    u = np.clip((mid[1] - y_widest) / (y_top - y_widest), 0.0, 0.999)
    s = (1.0 - u ** dome) ** (1.0 / dome)
    front = float(np.clip((mid[2] - axis_z) / s, 0.9 * skull, 1.6 * skull))
    return HeadSize(x_mid=float(x_mid), axis_z=axis_z, width=float(width), front=front, back=1.38 * skull,
                    y_widest=y_widest, y_top=float(y_top), y_neck=float(y_chin - 0.1 * face_h),
                    y_bottom=float(y_chin - 1.1 * face_h), neck_width=0.74 * skull,
                    # the throat is ~5 cm behind the chin, the nape ~5 cm behind the ears
                    neck_front=0.42 * skull, neck_back=0.98 * skull, dome=dome, dome_back=dome_back)


def _section_radius(a: np.ndarray, bf: np.ndarray, bb: np.ndarray, theta: np.ndarray, n: float = 2.4) -> np.ndarray:
    """Radius of the superellipse |x/a|^n + |z/b|^n = 1 along angle theta (b = bf in front)."""
    b = np.where(np.sin(theta) > 0, bf, bb)
    return (np.abs(np.cos(theta) / a) ** n + np.abs(np.sin(theta) / b) ** n) ** (-1.0 / n)


def build_head(size: HeadSize, step: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Lofted cranium + neck: horizontal superelliptic sections around a vertical axis.

    The dome above the widest section has a superelliptic vertical outline (`size.dome`): a
    round, full head outline rather than a pointed cap. Returns vertices float64 (N, 3), faces
    int64 (F, 3) of a closed surface (top pole, capped neck), ordered as a grid of levels x
    angles plus the two cap centres.
    """
    n_ang = int(np.ceil(2 * np.pi * size.width / step / 4)) * 4
    theta = np.arange(n_ang) * (2 * np.pi / n_ang)
    # neck and jaw: uniform steps in y; dome: uniform steps along its outline's parameter
    y_low = np.arange(size.y_bottom, size.y_widest, step)
    h = size.y_top - size.y_widest
    n_lat = int(np.ceil(0.5 * np.pi * h / step))
    lat = np.linspace(0, 0.5 * np.pi, n_lat + 1)[:-1]
    e = 2.0 / size.dome  # superellipse (cos^e, sin^e) parametrisation
    cw, sw = np.cos(lat) ** e, np.sin(lat) ** e
    u = smoothstep((size.y_widest - y_low) / (size.y_widest - size.y_neck))
    a = np.concatenate([size.width + (size.neck_width - size.width) * u, size.width * cw])
    bf = np.concatenate([size.front + (size.neck_front - size.front) * u,
                         size.front * cw + size.dome_back * (sw - sw * sw)])
    bb = np.concatenate([size.back + (size.neck_back - size.back) * u, size.back * cw])
    ys = np.concatenate([y_low, size.y_widest + h * sw])
    # the dome's sections move back with height (their front a little, mostly near the top), so
    # that its top and upper sides lie behind the back plane
    zc = size.axis_z - size.dome_back * np.concatenate([np.zeros(len(y_low)), sw])
    r = _section_radius(a[:, None], bf[:, None], bb[:, None], theta[None, :])
    X = size.x_mid + r * np.cos(theta)
    Z = zc[:, None] + r * np.sin(theta)
    Y = np.broadcast_to(ys[:, None], r.shape)
    grid = np.stack([X, Y, Z], -1).reshape(-1, 3)
    n_lev = len(ys)
    top = n_lev * n_ang
    bottom = top + 1
    V = np.vstack([grid, [[size.x_mid, size.y_top, size.axis_z - size.dome_back]], [[size.x_mid, size.y_bottom, size.axis_z]]])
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
                         sigma: float = 6.0, falloff: float = 25.0, falloff_chin: float = 50.0) -> np.ndarray:
    """Bend the head radially (about its axis) so that it passes through the face boundary.

    Head vertices and boundary points are compared in the head's cylindrical parameters
    (height, arc length around the axis), so a boundary point pulls the head vertex "under" it
    however far apart they are radially. Each head vertex moves by a Gaussian-weighted average
    (`sigma`, mm) of the nearby boundary points' radial mismatch, fading out smoothly within
    `falloff` mm of the boundary (soon enough that the hair volume is back beside the eyes),
    `falloff_chin` mm towards the chin (where the face's underside meets the neck steeply);
    the rest of the head keeps its shape, and the pole stays put.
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
    reach = falloff + (falloff_chin - falloff) * smoothstep((size.y_widest - V[:, 1]) / (size.y_widest - size.y_neck))
    fade = np.clip(1.0 - (d[:, 0] / reach) ** 2, 0.0, 1.0) ** 2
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
    d, _ = cKDTree(densify(V[boundary], step=0.5)).query(V)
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
        line = densify(face.vertices[boundary], step=0.25)
        db, _ = cKDTree(line).query(P)
        covered[near] = db > 0.5
    return ~covered[head.faces].all(1)


def assemble(face_v: np.ndarray, face_f: np.ndarray, context: str = "head+background", ears: bool = False,
             landmark_vertices: np.ndarray | None = None, belt_radius: float = BELT_RADIUS,
             hair: float = HAIR) -> Assembly:
    """Merge a face into a generic head with a background (or the face alone).

    Args:
        face_v, face_f: the face mesh (open surface; inner holes such as an open mouth are
            filled). A closed mesh (no boundary) is used as a whole head as is.
        context: ``face`` (face only, empty background) or ``head+background``.
        ears: add ears to the head.
        landmark_vertices: int (68,) landmark vertices (-1 = none): the eyes' height sizes the
            head and places the ears.
        belt_radius: the soft blending belt (mm).
        hair: mm of hair volume around the skull.
    Returns an Assembly whose mesh holds the frontal view's background (`Assembly.background`
    makes the background of any other view).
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
        z_back = float(V[:, 2].min() - BACK_GAP)
    else:
        y_eyes = None
        if landmark_vertices is not None and (np.asarray(landmark_vertices)[36:48] >= 0).any():
            lv = np.asarray(landmark_vertices)[36:48]
            y_eyes = float(V[lv[lv >= 0], 1].mean())
        size = head_size(V, outer, y_eyes=y_eyes, hair=hair)
        Hv, Hf = build_head(size)
        Hv = fit_head_to_boundary(Hv, size, densify(V[outer], step=2.0))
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
            Ev, Ef = build_ears(size, size.y_widest if y_eyes is None else y_eyes)
            parts_v.append(Ev)
            parts_f.append(Ef + sum(len(p) for p in parts_v[:-1]))
            regions.append(np.full(len(Ef), REGION_HEAD, np.uint8))
        allv = np.vstack(parts_v)
        head_bounds = np.array([allv.min(0), allv.max(0)])
        z_back = float(V[:n_face_v, 2].min() - BACK_GAP)
    background = None
    if context == "head+background":
        background = Background(z=z_back, bounds=head_bounds)
        Pv, Pf, Pr = background.planes(0.0)
        parts_f.append(Pf + sum(len(p) for p in parts_v))
        parts_v.append(Pv)
        regions.append(Pr)
    mesh = trimesh.Trimesh(np.vstack(parts_v), np.vstack(parts_f), process=False)
    return Assembly(mesh=mesh, tri_region=np.concatenate(regions), face_vertices=V[:n_face_v],
                    boundary=outer, belt_weight=w, head=head_full, background=background)

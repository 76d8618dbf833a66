"""Ray casting a generic head into one target view's lookup table (paper Sec. IV-A).

A `Scene` is one generic shape assembled with its head and background (`head.assemble`);
`bake_view` casts one ray per output pixel of a target view (`views`) and stores what it hits.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import trimesh

from .. import __version__
from ..tables import CROWN_FIELDS, REGION_BACK_PLANE, REGION_FACE, REGION_HEAD, REGION_SIDE_PLANE, LookupTable
from .borrow import CROWN_FRACTIONS, PROBE_FRACTIONS, borrow_from_frontal
from .head import BELT_RADIUS, HAIR, Assembly, assemble
from .views import ViewSpec, pixel_rays, target_camera

RIGHT_EYE, LEFT_EYE = np.arange(36, 42), np.arange(42, 48)  # 0-based iBUG indices
VISIBILITY_TOLERANCE = 1.5  # mm: a landmark is seen if the first hit is no nearer than this


@dataclass
class Scene:
    """Geometry of one generic shape ready for ray casting.

    Attributes:
        mesh: trimesh.Trimesh (model frame, mm), outward-facing triangles.
        tri_region: uint8 (F,) `tables.REGION_*` of each triangle.
        landmarks3d: float32 (68, 3) iBUG landmarks (mm); NaN rows for points with no fixed
            vertex (jaw contour, inner mouth corners).
        eye_centers: float64 (2, 3) centres of the subject's right and left eye regions.
        eye_radii: float64 (2, 3) semi-axes of the ellipsoids that delimit the eye regions
            (a face pixel whose 3D point lies inside one is in ``eye_mask``).
        shape_index: which generic shape (table names, index.json).
        meta: provenance copied into each table's meta (e.g. ``model_sha256``, ``context``).
        background: the `background.Background` that makes each view's planes (`for_yaw`;
            `mesh` holds the frontal view's), or None when `mesh`'s planes serve every view.
        head_side: 0..1, weight of the frontal view's side band (borrowed) on the side of
            the head behind a turned face (`borrow.even_head_side`; 0: the true points), on
            views turned at least `head_side_from` degrees, laid on as `head_side_texture`
            (``mirror`` or ``stretch``).
    """

    mesh: trimesh.Trimesh
    tri_region: np.ndarray
    landmarks3d: np.ndarray
    eye_centers: np.ndarray
    eye_radii: np.ndarray
    shape_index: int = 0
    meta: dict = field(default_factory=dict)
    background: object = None
    head_side: float = 0.0
    head_side_from: float = 0.0
    head_side_texture: str = "temple"
    _views: dict = field(default_factory=dict, init=False, repr=False)
    _base: "Scene | None" = field(default=None, init=False, repr=False)  # the scene a view's copy came from

    def intersector(self):
        """Embree ray intersector of `mesh` (built once per mesh)."""
        it = getattr(self.mesh, "_facesynth_embree", None)
        if it is None:
            from trimesh.ray.ray_pyembree import RayMeshIntersector

            it = RayMeshIntersector(self.mesh)
            self.mesh._facesynth_embree = it
        return it

    def for_yaw(self, yaw: float) -> "Scene":
        """This scene with the background of a view of this yaw (`background.Background`: the
        side plane, when the view needs one, on the far side); the scene itself when its planes
        serve the view (no `background`, or a view that needs no side plane)."""
        if self._base is not None:
            return self._base.for_yaw(yaw)
        bg = self.background
        if bg is None:
            return self
        key = round(float(yaw), 3) if abs(yaw) >= bg.side_from else 0.0
        if key == 0.0:
            return self
        if key not in self._views:
            body = ~np.isin(self.tri_region, (REGION_BACK_PLANE, REGION_SIDE_PLANE))
            Pv, Pf, Pr = bg.planes(key)
            V = np.vstack([self.mesh.vertices, Pv])
            F = np.vstack([self.mesh.faces[body], Pf + len(self.mesh.vertices)])
            view = replace(self, mesh=trimesh.Trimesh(V, F, process=False),
                           tri_region=np.concatenate([self.tri_region[body], Pr]))
            view._base = self
            self._views[key] = view
        return self._views[key]


def eye_regions(landmarks3d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eye ellipsoids (centres (2, 3), semi-axes (2, 3)) from the 6 landmarks of each eye."""
    centers, radii = np.zeros((2, 3)), np.zeros((2, 3))
    for k, idx in enumerate((RIGHT_EYE, LEFT_EYE)):
        P = np.asarray(landmarks3d, np.float64)[idx]
        P = P[np.isfinite(P).all(1)]
        if len(P) < 2:
            continue
        width = float(np.ptp(P[:, 0]))
        centers[k] = P.mean(0)
        radii[k] = (0.8 * width, 0.45 * width, 0.5 * width)  # eye + lids, a little margin
    return centers, radii


def scene_from_shape(shape, context: str = "head+background", ears: bool = False,
                     belt_radius: float = BELT_RADIUS, hair: float = HAIR,
                     head_side: float = 0.0, head_side_from: float = 0.0,
                     head_side_texture: str = "temple") -> tuple[Scene, Assembly]:
    """Assemble a `model.FaceShape` into a Scene (face stitched into a head with a background,
    or the face alone). Returns (scene, head.Assembly)."""
    asm = assemble(shape.vertices, shape.faces, context=context, ears=ears,
                   landmark_vertices=shape.landmark_vertices, belt_radius=belt_radius, hair=hair)
    lm = np.full((68, 3), np.nan, np.float32)
    ok = shape.landmark_vertices >= 0
    lm[ok] = asm.face_vertices[shape.landmark_vertices[ok]]
    centers, radii = eye_regions(lm)
    meta = {"model_sha256": shape.source, "shape_name": shape.name, "context": context, "ears": bool(ears)}
    return Scene(mesh=asm.mesh, tri_region=asm.tri_region, landmarks3d=lm, eye_centers=centers,
                 eye_radii=radii, shape_index=shape.index, meta=meta, background=asm.background,
                 head_side=float(head_side), head_side_from=float(head_side_from),
                 head_side_texture=head_side_texture), asm


def first_hits(scene: Scene, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(triangle index or -1, distance along the ray or inf) of each ray's first hit.

    Embree finds the triangle; the distance is re-solved in float64 on its plane so that a
    hit lies exactly on its pixel's ray.
    """
    origins = np.broadcast_to(origin, dirs.shape)
    tri = np.asarray(scene.intersector().intersects_first(origins, dirs), np.int64)
    dist = np.full(len(dirs), np.inf)
    hit = np.flatnonzero(tri >= 0)
    if len(hit):
        n = scene.mesh.face_normals[tri[hit]]
        p0 = scene.mesh.triangles[tri[hit], 0]
        denom = (n * dirs[hit]).sum(1)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = ((p0 - origin) * n).sum(1) / denom
        good = np.isfinite(s) & (np.abs(denom) > 1e-12) & (s > 0)
        dist[hit[good]] = s[good]
        tri[hit[~good]] = -1
    return tri, dist


FACE_TIDY = 5  # px: the face/head label of a head pixel is the majority of this square around it


def tidy_face_region(region: np.ndarray, size: int = FACE_TIDY) -> np.ndarray:
    """uint8 (H, W): `region` with each face or head pixel labelled face or head by the
    majority of the face and head pixels in the `size` x `size` square around it. Where the face lies on the head (the
    blending belt's outer edge, seen at a grazing angle) the rays hit either surface, so the
    labels fight: a jagged, speckled face/head boundary. The points are the same either way."""
    if size <= 1:
        return region
    import cv2

    body = (region == REGION_FACE) | (region == REGION_HEAD)
    near = cv2.boxFilter(body.astype(np.float32), -1, (size, size), normalize=False, borderType=cv2.BORDER_CONSTANT)
    near_face = cv2.boxFilter((region == REGION_FACE).astype(np.float32), -1, (size, size), normalize=False,
                              borderType=cv2.BORDER_CONSTANT)
    face = 2.0 * near_face > near  # the majority of the face and head pixels around it (background does not vote)
    out = region.copy()
    out[body & face] = REGION_FACE
    out[body & ~face] = REGION_HEAD
    return out


def landmark_visibility(scene: Scene, K: np.ndarray, R: np.ndarray, t: np.ndarray,
                        size: tuple[int, int], tol: float = VISIBILITY_TOLERANCE) -> np.ndarray:
    """bool (68,): the landmark has a fixed point, projects inside the image and the ray from
    the camera to it hits nothing nearer than `tol` mm in front of it."""
    L = np.asarray(scene.landmarks3d, np.float64)
    vis = np.isfinite(L).all(1)
    idx = np.flatnonzero(vis)
    if not len(idx):
        return vis
    C = -R.T @ t
    rel = L[idx] - C
    d_lm = np.linalg.norm(rel, axis=1)
    dirs = rel / d_lm[:, None]
    _, d_hit = first_hits(scene, C, dirs)
    q = (L[idx] @ R.T + t) @ K.T
    xy = q[:, :2] / q[:, 2:3]
    h, w = size
    inside = (q[:, 2] > 0) & (xy[:, 0] > -0.5) & (xy[:, 0] < w - 0.5) & (xy[:, 1] > -0.5) & (xy[:, 1] < h - 0.5)
    vis[idx] = inside & (d_hit >= d_lm - tol)
    return vis


def bake_view(scene: Scene, yaw: float, pitch: float = 0.0, roll: float = 0.0,
              view: ViewSpec = ViewSpec()) -> LookupTable:
    """Ray-cast one target view of a scene: one ray per output pixel through its centre.

    Returns a `tables.LookupTable` whose U, projected with K[R|t], gives back each pixel's
    own (x, y); region 0 / NaN U and normal where the ray hits nothing.
    """
    scene_v = scene.for_yaw(yaw)
    K, R, t = target_camera(yaw, pitch, roll, view)
    h, w = view.size
    C, dirs = pixel_rays(K, R, t, view.size)
    tri, dist = first_hits(scene_v, C, dirs)
    hit = tri >= 0
    U = np.full((h * w, 3), np.nan)
    U[hit] = C + dirs[hit] * dist[hit, None]
    region = np.zeros(h * w, np.uint8)
    region[hit] = scene_v.tri_region[tri[hit]]
    normal = np.full((h * w, 3), np.nan)
    if hit.any():
        # smooth (vertex-interpolated) normals; the planes are flat so theirs are exact
        tris = scene_v.mesh.triangles[tri[hit]]
        bary = trimesh.triangles.points_to_barycentric(tris, U[hit])
        vn = scene_v.mesh.vertex_normals[scene_v.mesh.faces[tri[hit]]]
        n = (vn * bary[:, :, None]).sum(1)
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        flat = scene_v.mesh.face_normals[tri[hit]]
        n = np.where(norm > 1e-6, n / np.maximum(norm, 1e-12), flat)
        normal[hit] = n
    region = tidy_face_region(region.reshape(h, w)).ravel()
    side = borrow_from_frontal(scene, yaw, pitch, roll, view, U.reshape(h, w, 3), region.reshape(h, w))  # views: in place
    eye = np.zeros(h * w, bool)
    face = np.flatnonzero(region == REGION_FACE)
    for c, r in zip(scene.eye_centers, scene.eye_radii):
        if np.all(r > 0):
            eye[face] |= (((U[face] - c) / r) ** 2).sum(1) <= 1.0
    vis = landmark_visibility(scene_v, K, R, t, view.size)
    meta = dict(scene.meta)
    meta.setdefault("model_sha256", "")
    meta.setdefault("config_hash", "")
    meta["facesynth_version"] = __version__
    meta["view"] = {"size": list(view.size), "focal": view.focal, "principal_point": [float(K[0, 2]), float(K[1, 2])],
                    "distance": view.distance, "center": list(view.center)}
    return LookupTable(U=U.reshape(h, w, 3).astype(np.float32), region=region.reshape(h, w),
                       normal=normal.reshape(h, w, 3).astype(np.float32), eye_mask=eye.reshape(h, w),
                       landmarks3d=scene.landmarks3d.astype(np.float32), landmarks_visible=vis,
                       K=K, R=R, t=t, yaw=float(yaw), pitch=float(pitch), roll=float(roll),
                       shape_index=int(scene.shape_index), meta=meta,
                       side_index=None if side is None else side.index,
                       side_points=None if side is None else side.true_points.astype(np.float32),
                       side_role=None if side is None else side.role,
                       side_skin_points=None if side is None or side.skin_points is None
                       else side.skin_points.astype(np.float32),
                       side_skin_weight=None if side is None else side.skin_weight,
                       side_reach_extent=None if side is None else side.reach_extent,
                       side_reach_points=None if side is None or side.reach_points is None
                       else side.reach_points.astype(np.float32),
                       side_reach_row=None if side is None else side.reach_row,
                       side_probe=None if side is None else side.probe,
                       side_probe_fractions=None if side is None or side.probe is None
                       else PROBE_FRACTIONS.astype(np.float32),
                       **crown_arrays(None if side is None else side.crown),
                       crown_probe_fractions=None if side is None or side.crown is None
                       else CROWN_FRACTIONS.astype(np.float32))


def crown_arrays(crown: dict | None) -> dict:
    """`borrow.crown_reach`'s arrays as `LookupTable`'s ``crown_*`` fields (all None without)."""
    keys = [k[len("crown_"):] for k in CROWN_FIELDS if k != "crown_probe_fractions"]
    if crown is None:
        return {f"crown_{k}": None for k in keys}
    return {f"crown_{k}": crown[k] if k == "index" else np.asarray(crown[k], np.float32) for k in keys}

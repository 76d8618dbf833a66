"""``facesynth bake``: ray-cast generic 3D heads from fixed target views into lookup tables
(paper Sec. IV-A, IV-C).

Conventions
-----------
Model frame: millimetres, y up, face looking towards +z, the subject's right at -x.
Camera: OpenCV pinhole (x right, y down, z forward), pixel centres at integer coordinates,
so pixel (row i, column j) is the point (x=j, y=i); ``K[R|t]`` maps a model point X to the
camera point ``R X + t``.

Angles (degrees), identical to `facesynth.camera.rotation_from_angles` so that a PnP fit of
an input photo and a baked table speak the same language::

    R = diag(1, -1, -1) @ Rz(roll) @ Rx(pitch) @ Ry(yaw)

* yaw > 0: the head turns about its vertical axis so that the nose points towards the image's
  right — the subject turns to their own left and shows their RIGHT cheek (iBUG jaw points
  1-8, right eye 37-42 stay visible; the left eye 43-48 is the far side). The default poses
  are yaw 0, 22, 40, 55, 75 at pitch 0: one side only; render mirrors inputs to that side.
* pitch > 0: the nose points down in the image (the face looks down).
* roll > 0: the head turns counter-clockwise in the image.
Tables are named by these angles (`tables.table_name`): ``shape03_yaw40_pitch00``.

Framing: every view orbits the same model point ``ViewSpec.center`` (the centroid of the SFM
mean's inner-face landmarks, near the bridge of the nose) at the same ``distance``; the
optical axis passes through it and it projects to the principal point. So the face is centred
and has the same scale (focal / distance pixels per mm at that depth) in every view of every
shape; only the pose changes.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import trimesh

from . import __version__
from .config import Field, config_hash
from .errors import ConfigError
from .head import REGION_COLORS, Assembly, assemble, write_ply
from .tables import (REGION_BACK_PLANE, REGION_FACE, REGION_SIDE_PLANE, LookupTable, table_name)

# The orbit centre: centroid of the inner-face landmarks (iBUG 18-68) of the SFM mean shape.
DEFAULT_CENTER = (0.0, 6.0, -22.0)
DEFAULT_POSES = [[0, 0, 0], [22, 0, 0], [40, 0, 0], [55, 0, 0], [75, 0, 0]]
RIGHT_EYE, LEFT_EYE = np.arange(36, 42), np.arange(42, 48)  # 0-based iBUG indices
VISIBILITY_TOLERANCE = 1.5  # mm: a landmark is seen if the first hit is no nearer than this

_R_FRONT = np.diag([1.0, -1.0, -1.0])  # frontal view: model axes -> OpenCV camera axes


@dataclass(frozen=True)
class ViewSpec:
    """Target image and camera framing shared by all views of a bake.

    Attributes:
        size: (height, width) in pixels.
        focal: focal length in pixels (fx = fy).
        principal_point: (cx, cy) in pixels; None = image centre ((W-1)/2, (H-1)/2).
        distance: mm from the camera centre to `center`.
        center: model point (mm) the camera orbits and looks at.
    """

    size: tuple[int, int] = (224, 224)
    focal: float = 750.0
    principal_point: tuple[float, float] | None = None
    distance: float = 1000.0
    center: tuple[float, float, float] = DEFAULT_CENTER

    @property
    def K(self) -> np.ndarray:
        """float64 (3, 3) intrinsics."""
        h, w = self.size
        cx, cy = self.principal_point if self.principal_point is not None else ((w - 1) / 2.0, (h - 1) / 2.0)
        return np.array([[self.focal, 0.0, cx], [0.0, self.focal, cy], [0.0, 0.0, 1.0]])


def pose_rotation(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """float64 (3, 3) model -> camera rotation of a pose in degrees (see module docstring)."""
    y, p, r = np.radians([yaw, pitch, roll])
    cy, sy, cp, sp, cr, sr = np.cos(y), np.sin(y), np.cos(p), np.sin(p), np.cos(r), np.sin(r)
    Ry = np.array([[cy, 0, sy], [0, 1.0, 0], [-sy, 0, cy]])
    Rx = np.array([[1.0, 0, 0], [0, cp, -sp], [0, sp, cp]])
    Rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1.0]])
    return _R_FRONT @ Rz @ Rx @ Ry


def target_camera(yaw: float, pitch: float, roll: float,
                  view: ViewSpec = ViewSpec()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K, R, t) of a target view: float64 (3, 3), (3, 3), (3,).

    The camera looks at ``view.center`` from ``view.distance`` mm: ``R @ center + t = (0, 0,
    distance)``, so the centre projects to the principal point.
    """
    R = pose_rotation(yaw, pitch, roll)
    t = np.array([0.0, 0.0, float(view.distance)]) - R @ np.asarray(view.center, np.float64)
    return view.K, R, t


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
    """

    mesh: trimesh.Trimesh
    tri_region: np.ndarray
    landmarks3d: np.ndarray
    eye_centers: np.ndarray
    eye_radii: np.ndarray
    shape_index: int = 0
    meta: dict = field(default_factory=dict)
    _mirror: "Scene | None" = field(default=None, init=False, repr=False)

    def intersector(self):
        """Embree ray intersector of `mesh` (built once per mesh)."""
        it = getattr(self.mesh, "_facesynth_embree", None)
        if it is None:
            from trimesh.ray.ray_pyembree import RayMeshIntersector

            it = RayMeshIntersector(self.mesh)
            self.mesh._facesynth_embree = it
        return it

    def for_yaw(self, yaw: float) -> "Scene":
        """This scene, with the side plane moved to the far side of a view of this yaw.

        The side plane is built on the +x side (far side for yaw >= 0); a view with negative
        yaw would see it from behind, so its planes are mirrored to x < 0.
        """
        if yaw >= 0 or not (self.tri_region == REGION_SIDE_PLANE).any():
            return self
        if self._mirror is None:
            planes = np.isin(self.tri_region, (REGION_BACK_PLANE, REGION_SIDE_PLANE))
            V = self.mesh.vertices.copy()
            pv = np.unique(self.mesh.faces[planes])
            head = self.mesh.vertices[np.unique(self.mesh.faces[~planes])]
            x_mid = 0.5 * (head[:, 0].min() + head[:, 0].max())
            V[pv, 0] = 2 * x_mid - V[pv, 0]
            F = self.mesh.faces.copy()
            F[planes] = F[planes][:, ::-1]  # a reflection flips the winding; restore it
            self._mirror = replace(self, mesh=trimesh.Trimesh(V, F, process=False))
        return self._mirror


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


def scene_from_shape(shape, context: str = "head+background", ears: bool = True,
                     belt_radius: float = 20.0) -> tuple[Scene, Assembly]:
    """Assemble a `model.FaceShape` into a Scene (face stitched into a head with planes, or
    the face alone). Returns (scene, head.Assembly)."""
    asm = assemble(shape.vertices, shape.faces, context=context, ears=ears,
                   landmark_vertices=shape.landmark_vertices, belt_radius=belt_radius)
    lm = np.full((68, 3), np.nan, np.float32)
    ok = shape.landmark_vertices >= 0
    lm[ok] = asm.face_vertices[shape.landmark_vertices[ok]]
    centers, radii = eye_regions(lm)
    meta = {"model_sha256": shape.source, "shape_name": shape.name, "context": context, "ears": bool(ears)}
    return Scene(mesh=asm.mesh, tri_region=asm.tri_region, landmarks3d=lm, eye_centers=centers,
                 eye_radii=radii, shape_index=shape.index, meta=meta), asm


def _pixel_rays(K: np.ndarray, R: np.ndarray, t: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre (3,) and unit ray directions (H*W, 3) in the model frame, row-major."""
    h, w = size
    jj, ii = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pix = np.stack([jj.ravel(), ii.ravel(), np.ones(h * w)], 1)
    d_cam = pix @ np.linalg.inv(K).T
    d = d_cam @ R  # R^T d_cam, row-wise
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return -R.T @ t, d


def _first_hits(scene: Scene, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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
    _, d_hit = _first_hits(scene, C, dirs)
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
    C, dirs = _pixel_rays(K, R, t, view.size)
    tri, dist = _first_hits(scene_v, C, dirs)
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
                       shape_index=int(scene.shape_index), meta=meta)


# --------------------------------------------------------------------------- previews



def preview_image(table: LookupTable) -> np.ndarray:
    """uint8 BGR (H, W, 3): regions coloured, shaded by surface angle and depth, eye regions
    tinted, visible landmarks as red dots (for a person checking the bake)."""
    h, w = table.size
    R, t = np.asarray(table.R), np.asarray(table.t)
    U = table.U.reshape(-1, 3).astype(np.float64)
    hit = np.isfinite(U).all(1)
    img = np.zeros((h * w, 3))
    if hit.any():
        C = -R.T @ t
        view = C - U[hit]
        view /= np.linalg.norm(view, axis=1, keepdims=True)
        lam = np.clip((table.normal.reshape(-1, 3)[hit] * view).sum(1), 0, 1)
        depth = (U[hit] @ R.T + t)[:, 2]
        near, far = np.percentile(depth, [1, 99])
        fade = 1.0 - 0.55 * np.clip((depth - near) / max(far - near, 1e-6), 0, 1)
        bgr = np.array([REGION_COLORS[r][::-1] for r in range(len(REGION_COLORS))], np.float64)
        col = bgr[table.region.reshape(-1)[hit]]
        img[hit] = col * (0.3 + 0.7 * lam[:, None]) * fade[:, None]
    eye = table.eye_mask.reshape(-1)
    img[eye] = 0.5 * img[eye] + 0.5 * np.array([255.0, 255.0, 0.0])
    img = np.clip(img, 0, 255).astype(np.uint8).reshape(h, w, 3)
    L = np.asarray(table.landmarks3d, np.float64)
    vis = np.asarray(table.landmarks_visible, bool) & np.isfinite(L).all(1)
    if vis.any():
        q = (L[vis] @ R.T + t) @ np.asarray(table.K).T
        for x, y in q[:, :2] / q[:, 2:3]:
            cv2.circle(img, (int(round(x)), int(round(y))), 1, (0, 0, 255), -1, cv2.LINE_AA)
    return img


def contact_sheet(images: dict[tuple[int, int], np.ndarray], labels: dict[tuple[int, int], str],
                  tile: int = 160) -> np.ndarray:
    """uint8 BGR grid of previews: one row per shape, one column per pose (keys (row, col))."""
    rows = 1 + max(r for r, _ in images)
    cols = 1 + max(c for _, c in images)
    pad = 18
    sheet = np.full((rows * (tile + pad), cols * tile, 3), 255, np.uint8)
    for (r, c), im in images.items():
        s = tile / max(im.shape[:2])
        small = cv2.resize(im, (int(round(im.shape[1] * s)), int(round(im.shape[0] * s))), interpolation=cv2.INTER_AREA)
        y0, x0 = r * (tile + pad) + pad, c * tile
        sheet[y0:y0 + small.shape[0], x0:x0 + small.shape[1]] = small
        cv2.putText(sheet, labels.get((r, c), ""), (x0 + 3, y0 - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1,
                    cv2.LINE_AA)
    return sheet


# --------------------------------------------------------------------------- command


def _check_size(v) -> str | None:
    ints = isinstance(v, list) and all(isinstance(x, int) and not isinstance(x, bool) for x in v)
    if not (ints and len(v) == 2 and all(8 <= x <= 4096 for x in v)):
        return "expected [height, width], two integers in 8..4096"
    return None


def _check_point(n: int, what: str):
    def check(v) -> str | None:
        if v is None:
            return None
        numbers = isinstance(v, list) and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
        if not (numbers and len(v) == n):
            return f"expected {what}"
        return None
    return check


def parse_poses(poses) -> list[tuple[float, float, float]]:
    """Target poses from config: each ``[yaw, pitch, roll]`` (pitch, roll optional), a bare
    yaw number, or a mapping ``{yaw:, pitch:, roll:}``; degrees. Raises ConfigError."""
    if not isinstance(poses, list) or not poses:
        raise ConfigError("bake.poses: expected a non-empty list of [yaw, pitch, roll]")
    out = []
    for p in poses:
        if isinstance(p, dict):
            unknown = set(p) - {"yaw", "pitch", "roll"}
            if unknown:
                raise ConfigError(f"bake.poses: unknown key(s) {sorted(unknown)} in {p!r}")
            vals = [p.get("yaw", 0), p.get("pitch", 0), p.get("roll", 0)]
        elif isinstance(p, (int, float)) and not isinstance(p, bool):
            vals = [p, 0, 0]
        elif isinstance(p, list) and 1 <= len(p) <= 3:
            vals = list(p) + [0] * (3 - len(p))
        else:
            raise ConfigError(f"bake.poses: {p!r} is not [yaw, pitch, roll]")
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
            raise ConfigError(f"bake.poses: angles must be numbers, got {p!r}")
        if not (-90 <= vals[0] <= 90 and -60 <= vals[1] <= 60 and -90 <= vals[2] <= 90):
            raise ConfigError(f"bake.poses: {p!r} outside yaw [-90, 90], pitch [-60, 60], roll [-90, 90]")
        out.append(tuple(float(v) for v in vals))
    names = [table_name(0, *v) for v in out]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise ConfigError(f"bake.poses: duplicate pose(s) {sorted(dup)}")
    return out


def _check_poses(v) -> str | None:
    try:
        parse_poses(v)
    except ConfigError as e:
        return str(e).split(": ", 1)[-1]
    return None


SCHEMA = {
    "io": {
        "out": Field(None, str, "output folder for the tables, previews, index.json and contact sheet", required=True),
    },
    "bake": {
        "shapes": Field(10, int, "number of generic SFM shapes: the mean + shapes-1 deterministic samples",
                        check=lambda v: None if 1 <= v <= 200 else "expected 1..200"),
        "spread": Field(1.0, float, "spread of the sampled shapes, in standard deviations of each PCA component",
                        check=lambda v: None if 0 <= v <= 3 else "expected 0..3"),
        "components": Field(10, int, "PCA components varied when sampling shapes (the SFM has 63)",
                            check=lambda v: None if 1 <= v <= 63 else "expected 1..63"),
        "seed": Field(0, int, "random seed of the shape samples (same seed = same shapes everywhere)"),
        "context": Field("head+background", str, "'head+background': face stitched into a generic head with "
                         "back and side planes; 'face': the face alone on an empty background",
                         choices=("head+background", "face")),
        "ears": Field(True, bool, "give the generic head ears"),
        "belt": Field(20.0, float, "radius r (mm) of the soft blending belt between face and head (paper: 2 cm)",
                      check=lambda v: None if 1 <= v <= 60 else "expected 1..60 mm"),
        "size": Field([224, 224], list, "output image size [height, width] in pixels", check=_check_size),
        "focal": Field(750.0, float, "target focal length in pixels",
                       check=lambda v: None if v > 0 else "must be positive"),
        "principal_point": Field(None, list, "target principal point [cx, cy] in pixels; null = image centre",
                                 nullable=True, check=_check_point(2, "[cx, cy]")),
        "distance": Field(1000.0, float, "camera distance (mm) from the orbit centre; the face scale is "
                          "focal/distance pixels per mm", check=lambda v: None if v > 300 else "must exceed 300 mm"),
        "center": Field(list(DEFAULT_CENTER), list, "model point [x, y, z] (mm) every view orbits and centres "
                        "(default: centroid of the SFM mean's inner-face landmarks)",
                        check=_check_point(3, "[x, y, z]")),
        "poses": Field(DEFAULT_POSES, list, "target poses [yaw, pitch, roll] in degrees (yaw > 0: the face turns "
                       "towards the image's right)", check=_check_poses),
        "mesh": Field(None, str, "a generic shape of your own instead of the SFM: PLY/OBJ face (or head) mesh in "
                      "the model frame (mm, y up, face towards +z)", nullable=True),
        "landmarks": Field(None, str, "landmark index file of bake.mesh: eos TOML mapping or 68 vertex indices "
                           "(-1 = none)", nullable=True),
        "previews": Field(True, bool, "write previews/<table>.png and contact_sheet.png"),
        "meshes_dir": Field(None, str, "where the assembled meshes go as PLY; null = "
                            "$FACESYNTH_CACHE/heads/<config hash>", nullable=True),
    },
}

# keys that change outputs other than the tables: they do not invalidate baked tables
_NOT_HASHED = ("previews", "meshes_dir")


def bake_config_hash(bake_cfg: dict) -> str:
    """Hash of everything that determines the tables' content."""
    return config_hash({k: v for k, v in bake_cfg.items() if k not in _NOT_HASHED})


def _existing_meta(path: Path) -> dict | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            return json.loads(str(z["meta"]))
    except Exception:  # missing, truncated or foreign file: bake it again
        return None


def _generic_shapes(bc: dict) -> list:
    from . import model

    if bc["mesh"]:
        if not bc["landmarks"]:
            raise ConfigError("bake.landmarks is required with bake.mesh (68 landmark vertex indices)")
        return [model.load_mesh_shape(bc["mesh"], bc["landmarks"], index=0)]
    if bc["landmarks"]:
        raise ConfigError("bake.landmarks is only used with bake.mesh")
    return model.sfm_shapes(bc["shapes"], bc["spread"], bc["components"], bc["seed"])


def view_from_config(bc: dict) -> ViewSpec:
    """ViewSpec of a bake config section."""
    pp = bc.get("principal_point")
    return ViewSpec(size=(int(bc["size"][0]), int(bc["size"][1])), focal=float(bc["focal"]),
                    principal_point=None if pp is None else (float(pp[0]), float(pp[1])),
                    distance=float(bc["distance"]), center=tuple(float(x) for x in bc["center"]))


def run(cfg: dict, progress: bool = True) -> dict:
    """Bake every (shape, pose) of the config into ``cfg["io"]["out"]``.

    Writes ``<table>.npz`` (see `tables.LookupTable`), ``index.json``, ``previews/<table>.png``
    and ``contact_sheet.png``; the assembled meshes go to ``bake.meshes_dir`` as PLY. A table
    whose file already holds the same config hash, model sha256 and facesynth version is kept.

    Returns a summary: tables, baked, skipped, seconds, out, index, contact_sheet, meshes.
    """
    from tqdm import tqdm

    from .io import atomic_write_bytes, atomic_write_text
    from .model import cache_dir

    t0 = time.perf_counter()
    bc = cfg["bake"]
    out = Path(cfg["io"]["out"])
    poses = parse_poses(bc["poses"])
    view = view_from_config(bc)
    chash = bake_config_hash(bc)
    shapes = _generic_shapes(bc)
    meshes_dir = Path(bc["meshes_dir"]) if bc.get("meshes_dir") else cache_dir() / "heads" / chash
    out.mkdir(parents=True, exist_ok=True)

    entries, previews, labels = [], {}, {}
    baked = skipped = 0
    bar = tqdm(total=len(shapes) * len(poses), desc="bake", unit="view", disable=not progress)
    for row, shape in enumerate(shapes):
        names = [table_name(shape.index, *p) for p in poses]
        paths = [out / f"{n}.npz" for n in names]
        metas = [_existing_meta(p) for p in paths]
        same = [m is not None and m.get("config_hash") == chash and m.get("model_sha256") == shape.source
                and m.get("facesynth_version") == __version__ for m in metas]
        scene = None
        ply = meshes_dir / f"shape{shape.index:02d}.ply"
        if not all(same) or not ply.exists():
            scene, asm = scene_from_shape(shape, context=bc["context"], ears=bc["ears"], belt_radius=bc["belt"])
            scene.meta.update(config_hash=chash, shape_coefficients=shape.extra.get("coefficients"))
            write_ply(ply, asm.mesh, asm.tri_region)
        for col, (pose, name, path, ok) in enumerate(zip(poses, names, paths, same)):
            png = out / "previews" / f"{name}.png"
            if ok:
                skipped += 1
                table = LookupTable.load(path) if bc["previews"] else None
            else:
                table = bake_view(scene, *pose, view=view)
                table.save(path)
                baked += 1
            if bc["previews"]:
                img = preview_image(table)
                if not ok or not png.exists():
                    atomic_write_bytes(png, cv2.imencode(".png", img)[1].tobytes())
                previews[(row, col)] = img
                labels[(row, col)] = name
            entries.append({"file": path.name, "shape_index": shape.index, "yaw": pose[0], "pitch": pose[1],
                            "roll": pose[2], "preview": f"previews/{name}.png" if bc["previews"] else None})
            bar.update(1)
    bar.close()
    sheet = None
    if bc["previews"] and previews:
        sheet = atomic_write_bytes(out / "contact_sheet.png",
                                   cv2.imencode(".png", contact_sheet(previews, labels))[1].tobytes())
    index = {"tables": entries, "config_hash": chash, "model_sha256": sorted({s.source for s in shapes}),
             "facesynth_version": __version__, "size": list(view.size), "context": bc["context"],
             "poses": [list(p) for p in poses], "shapes": [{"index": s.index, "name": s.name} for s in shapes],
             "meshes": str(meshes_dir), "conventions": "see facesynth/bake.py: yaw > 0 turns the face towards the "
             "image's right; R = diag(1,-1,-1) Rz(roll) Rx(pitch) Ry(yaw)"}
    atomic_write_text(out / "index.json", json.dumps(index, indent=1))
    return {"tables": len(entries), "baked": baked, "skipped": skipped,
            "seconds": round(time.perf_counter() - t0, 2), "out": str(out), "index": str(out / "index.json"),
            "contact_sheet": str(sheet) if sheet else None, "meshes": str(meshes_dir)}

"""Per-face head pose for the landmarks stage, in the pose convention of the tables
(`facesynth.render.camera.pose_angles`: yaw > 0 shows the subject's right cheek, degrees).

- `mesh_pose`: rotation of FaceMesh's 3D iBUG points onto the 3D reference (weighted
  Procrustes; the points' depth is FaceMesh's own);
- `points_pose`: PnP of 68 2D points (dlib's, a file's) against the same reference, with the
  fixed intrinsics `render` uses (jaw contour left out: it slides with the pose);
- `visible_landmarks`: which of the 68 points a face at that pose shows (normal test on the
  reference; jaw contour points are silhouette points, always "visible" but never fitted);
- `fitted_points`: the reference's 68 points projected with a pose fitted to the visible points
  only — the layout written for faces turned beyond dlib's range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..render import camera as cam_mod
from .. import ibug
from .facemesh import ibug_mapping

VISIBLE_COS = 0.05  # a point is visible when its normal makes cos > this with the direction to the camera
INNER = np.arange(17, 68)


@dataclass
class Pose:
    """Pose estimate of one face.

    Attributes:
        yaw, pitch, roll: degrees (tables' convention). confidence: 0..1 (NaN: no pose model).
        source: what gave it (``facemesh``, ``prior``, ``points``).
    """

    yaw: float
    pitch: float
    roll: float
    confidence: float = math.nan
    source: str = "points"

    @property
    def angles(self) -> tuple[float, float, float]:
        return self.yaw, self.pitch, self.roll


def reference() -> np.ndarray:
    """float64 (68, 3) the 3D reference of the 68 points (mm, model frame, symmetric)."""
    return ibug_mapping()[2]


def normals() -> np.ndarray:
    """float64 (68, 3) unit outward surface normals at the reference points (model frame)."""
    from .facemesh import DATA

    with np.load(DATA, allow_pickle=False) as z:
        return z["normal"].astype(np.float64)


def umeyama(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None):
    """(scale, R, t) with dst ~ scale R src + t for (N, 3) point sets, least squares (weighted)."""
    w = np.ones(len(src)) if weights is None else np.asarray(weights, np.float64)
    w = w / w.sum()
    ms, md = w @ src, w @ dst
    a, b = src - ms, dst - md
    U, S, Vt = np.linalg.svd((b * w[:, None]).T @ a)
    D = np.ones(3)
    D[2] = np.sign(np.linalg.det(U @ Vt)) or 1.0
    R = (U * D) @ Vt
    scale = float((S * D).sum() / max((w * (a * a).sum(1)).sum(), 1e-12))
    return scale, R, md - scale * R @ ms


def mesh_pose(points3d: np.ndarray) -> tuple[Pose, float]:
    """Pose of FaceMesh's (68, 3) iBUG points (x, y pixels, z depth) and the fit's RMS residual
    as a fraction of the face's size (reference mapped onto the points)."""
    ref = reference()
    s, R, t = umeyama(ref[INNER], points3d[INNER])
    res = points3d[INNER] - (s * ref[INNER] @ R.T + t)
    size = s * float(np.sqrt(((ref[INNER] - ref[INNER].mean(0)) ** 2).sum(1).mean()))
    yaw, pitch, roll = cam_mod.pose_angles(R)
    return Pose(yaw, pitch, roll, source="facemesh"), float(np.sqrt((res ** 2).sum(1).mean()) / max(size, 1e-9))


def points_pose(points2d: np.ndarray, image_size: tuple[int, int]) -> cam_mod.Camera:
    """Camera fitted by PnP to (68, 2) points against the reference (jaw contour dropped);
    error as `facesynth.render.camera.estimate_camera` reports it. Raises ItemError bad_pose_fit."""
    L3 = reference().copy()
    L3[ibug.JAW] = np.nan
    K = cam_mod.intrinsics(int(image_size[0]), int(image_size[1]))
    return cam_mod.estimate_camera(np.asarray(points2d, np.float64), L3, K)


def visible_landmarks(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """bool (68,): the points a face at this pose shows (jaw contour: always True).

    Hidden: points facing away (normal test) and far-side points that project inside the
    outline of the near side and the midline (behind the nose, say). Agrees with the baked
    tables' ray-cast visibility on 94-100 % of the points at 22-75 degrees of yaw."""
    import cv2

    R = cam_mod.rotation_from_angles(yaw, pitch, roll)
    to_camera = -R[2]  # the camera looks along +z of its frame: direction to it in the model frame
    vis = normals() @ to_camera > VISIBLE_COS
    ref = reference()
    side = math.copysign(1.0, yaw)
    near = side * ref[:, 0] <= 2.0  # the side the camera turns to, and the midline (mm)
    near[ibug.JAW] = False
    far = ~near
    far[ibug.JAW] = False
    if abs(yaw) > 1.0 and near.sum() >= 3:
        proj = (ref @ R.T)[:, :2].astype(np.float32)
        hull = cv2.convexHull(proj[near])
        for i in np.flatnonzero(far):
            if cv2.pointPolygonTest(hull, (float(proj[i, 0]), float(proj[i, 1])), False) > 0:
                vis[i] = False
    vis[ibug.JAW] = True
    return vis


def fitted_points(points2d: np.ndarray, visible: np.ndarray, pose: Pose,
                  image_size: tuple[int, int]) -> tuple[np.ndarray, float]:
    """The reference's 68 points seen at `pose` (rotation fixed), placed by a scale and shift
    fitted to the `visible` inner points of `points2d` (N, 2); jaw contour points move to the
    projected head's silhouette on the far side. Returns float32 (68, 2) and the fit's RMS
    residual / the face's size."""
    ref = reference()
    R = cam_mod.rotation_from_angles(*pose.angles)
    proj = ref @ R.T  # orthographic: camera x, y (pixels after scale), z depth
    use = np.zeros(68, bool)
    use[INNER] = True
    use &= np.asarray(visible, bool)
    a, b = proj[use, :2], np.asarray(points2d, np.float64)[use]
    am, bm = a.mean(0), b.mean(0)
    s = float(((a - am) * (b - bm)).sum() / max(((a - am) ** 2).sum(), 1e-12))
    out = (proj[:, :2] - am) * s + bm
    far = far_jaw(pose)
    out[far] = to_silhouette(out, far, side=1.0 if pose.yaw > 0 else -1.0)
    res = b - ((a - am) * s + bm)
    size = abs(s) * float(np.sqrt(((ref - ref.mean(0)) ** 2).sum(1).mean()))
    return out.astype(np.float32), float(np.sqrt((res ** 2).sum(1).mean()) / max(size, 1e-9))


def far_jaw(pose: Pose) -> np.ndarray:
    """Indices of the jaw contour points on the far side of a face at `pose` (hidden behind it)."""
    to_camera = -cam_mod.rotation_from_angles(*pose.angles)[2]
    return ibug.JAW[normals()[ibug.JAW] @ to_camera <= VISIBLE_COS]


def points_pose_or_none(points: np.ndarray, image_size: tuple[int, int]) -> Pose | None:
    """The pose of given 68 points by PnP (`points_pose`), or None when they admit none."""
    from ..errors import ItemError

    if not np.isfinite(points[17:]).all() or min(image_size) <= 0:
        return None
    try:
        cam = points_pose(points, image_size)
    except ItemError:
        return None
    return Pose(cam.yaw, cam.pitch, cam.roll, source="points")


def to_silhouette(points: np.ndarray, which: np.ndarray, side: float) -> np.ndarray:
    """Points `which` of (N, 2) `points` moved along image x onto the outline (convex hull) of
    all points, on the `side` (+1: right, -1: left) — the 2D convention for contour points
    hidden behind the face. Returns (len(which), 2)."""
    import cv2

    hull = cv2.convexHull(np.asarray(points, np.float32)).reshape(-1, 2).astype(np.float64)
    out = np.array(points[which], np.float64)
    edges = list(zip(hull, np.roll(hull, -1, axis=0)))
    for i, (x, y) in enumerate(out):
        xs = [p[0] + (y - p[1]) * (q[0] - p[0]) / (q[1] - p[1]) for p, q in edges
              if (p[1] - y) * (q[1] - y) <= 0 and q[1] != p[1]]
        if xs:
            out[i, 0] = max(xs) if side > 0 else min(xs)
    return out


def yaw_distance(a: float, b: float) -> float:
    """|a - b| in degrees, wrapped to [0, 180]."""
    d = abs(float(a) - float(b)) % 360.0
    return min(d, 360.0 - d)

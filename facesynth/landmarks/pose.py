"""Per-face head pose for the landmarks stage, in the pose convention of the tables
(`facesynth.render.camera.pose_angles`: yaw > 0 shows the subject's right cheek, degrees).

- `mesh_pose`: rotation of FaceMesh's 3D iBUG points onto the 3D reference (weighted
  Procrustes; the points' depth is FaceMesh's own);
- `points_pose`: PnP of 68 2D points (dlib's, a file's) against the same reference, with the
  fixed intrinsics `render` uses (jaw contour left out: it slides with the pose);
- `visible_landmarks`: which of the 68 points a face at that pose shows (normal test on the
  reference; jaw contour points are silhouette points, always "visible" but never fitted);
- `keypoint_pose`: the pose of BlazeFace's 6 keypoints (eyes, nose tip, mouth, ear tragions;
  `facesynth.landmarks.blazeface`) against their 3D reference, far ear left out — the image
  cue that still reads real profiles, where FaceMesh under-turns and finds no face;
- `fitted_points`, `keypoint_points`: the reference's 68 points projected with a given pose,
  placed by FaceMesh's visible points or BlazeFace's keypoints — the layout written for faces
  turned beyond dlib's range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..render import camera as cam_mod
from .. import ibug
from .facemesh import ibug_mapping

MIDLINE_MM = 2.0  # reference points this close to the symmetry plane are on the midline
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
    # the midline is the outline of a face seen from the side: shown up to full profile (the
    # normal test would hide the nose and lips of a face turned 88-90 degrees)
    vis[(np.abs(ref[:, 0]) <= MIDLINE_MM) & (to_camera[2] >= 0.0)] = True
    side = math.copysign(1.0, yaw)
    near = side * ref[:, 0] <= MIDLINE_MM  # the side the camera turns to, and the midline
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
    R = cam_mod.rotation_from_angles(*pose.angles)
    proj = reference() @ R.T  # orthographic: camera x, y (pixels after scale), z depth
    use = np.zeros(68, bool)
    use[INNER] = True
    use &= np.asarray(visible, bool)
    return _placed(proj, proj[use, :2], np.asarray(points2d, np.float64)[use], pose)


def _placed(proj: np.ndarray, a: np.ndarray, b: np.ndarray, pose: Pose) -> tuple[np.ndarray, float]:
    """The (68, 3) projected reference `proj` moved by the scale and shift that best map its
    anchor points `a` (N, 2) onto the image points `b` (N, 2); far jaw on the silhouette."""
    am, bm = a.mean(0), b.mean(0)
    s = float(((a - am) * (b - bm)).sum() / max(((a - am) ** 2).sum(), 1e-12))
    out = (proj[:, :2] - am) * s + bm
    far = far_jaw(pose)
    out[far] = to_silhouette(out, far, side=1.0 if pose.yaw > 0 else -1.0)
    res = b - ((a - am) * s + bm)
    ref = reference()
    size = abs(s) * float(np.sqrt(((ref - ref.mean(0)) ** 2).sum(1).mean()))
    return out.astype(np.float32), float(np.sqrt((res ** 2).sum(1).mean()) / max(size, 1e-9))


def far_jaw(pose: Pose) -> np.ndarray:
    """Indices of the jaw contour points on the far side of a face at `pose` (hidden behind it)."""
    to_camera = -cam_mod.rotation_from_angles(*pose.angles)[2]
    return ibug.JAW[normals()[ibug.JAW] @ to_camera <= VISIBLE_COS]


# Ear tragion of the reference head (mm, model frame; x > 0: the subject's left): it is not one of
# the 68 points. Anthropometric values for adults (Farkas): tragion-tragion width ~148 mm, the
# tragion ~20 mm below the eye centres (on the Frankfort plane) and ~100 mm behind the nose tip.
TRAGION = (74.0, 12.0, -95.0)
KEYPOINT_YAWS = np.arange(-90.0, 90.5, 1.0)   # grid of `keypoint_pose` (degrees)
KEYPOINT_PITCHES = np.arange(-30.0, 30.5, 5.0)
FAR_EAR = {True: 5, False: 4}  # keypoint index of the far ear for yaw > 0 (True) and < 0


def keypoints_reference() -> np.ndarray:
    """float64 (6, 3) BlazeFace's keypoints on the reference (mm, model frame): right eye, left
    eye (centres of the 68 points' eyes), nose tip, mouth centre, right and left ear tragion."""
    ref = reference()
    t = np.array(TRAGION)
    return np.stack([ref[36:42].mean(0), ref[42:48].mean(0), ref[30], 0.5 * (ref[62] + ref[66]),
                     t * [-1.0, 1.0, 1.0], t])


@lru_cache(maxsize=4)
def _keypoint_grid(far_ear: int | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The keypoints' reference seen at every grid pose (orthographic, roll 0), without the far
    ear `far_ear` (None: all six), as (weights (6,), conj(a) w (Y*P, 6) complex, sum w |a|^2
    (Y*P,)) with a the weighted-centred views as complex x + iy."""
    R = np.array([[cam_mod.rotation_from_angles(y, p, 0.0) for p in KEYPOINT_PITCHES] for y in KEYPOINT_YAWS])
    views = np.einsum("ypij,kj->ypki", R, keypoints_reference())[..., :2].reshape(-1, 6, 2)
    w = np.ones(6)
    if far_ear is not None:
        w[far_ear] = 0.0
    w /= w.sum()
    a = views - np.einsum("k,nkc->nc", w, views)[:, None]
    ac = a[..., 0] + 1j * a[..., 1]
    return w, np.conj(ac) * w, (np.abs(ac) ** 2 * w).sum(-1)


def _keypoint_fit(keypoints: np.ndarray, far_ear: int | None) -> tuple[float, float, complex, float]:
    """(yaw, pitch, z, rms) of the grid pose whose view, moved by the best 2D similarity z
    (complex: scale and turn; no mirroring), fits the (6, 2) keypoints best (weighted, the far
    ear `far_ear` left out); rms in reference millimetres."""
    w, acw, den = _keypoint_grid(far_ear)
    b = keypoints - w @ keypoints
    bc = b[:, 0] + 1j * b[:, 1]
    num = acw @ bc                       # sum w conj(a) b per grid pose
    z = num / np.maximum(den, 1e-12)
    res = np.maximum(float(w @ np.abs(bc) ** 2) - np.abs(num) ** 2 / np.maximum(den, 1e-12), 0.0)
    res = res / np.maximum(np.abs(z) ** 2, 1e-12)  # in the reference's millimetres
    i = int(np.argmin(res))
    yi, pi = divmod(i, len(KEYPOINT_PITCHES))
    return float(KEYPOINT_YAWS[yi]), float(KEYPOINT_PITCHES[pi]), complex(z[i]), float(math.sqrt(res[i]))


def keypoint_weights(yaw: float) -> np.ndarray:
    """float64 (6,): the keypoints a face at this yaw shows — all but the far ear (BlazeFace
    puts a hidden ear where the head would hide it at ~60 degrees, under-turned)."""
    w = np.ones(6)
    w[FAR_EAR[yaw > 0]] = 0.0
    return w


def keypoint_pose(keypoints: np.ndarray) -> tuple[Pose, float]:
    """Pose of BlazeFace's (6, 2) keypoints (pixels) and the fit's RMS residual / face size.

    Orthographic fit over a grid (yaw 1 degree, pitch 5), scale, turn and shift in closed form:
    first with all six keypoints for the side, then without the far ear. Measured (by-eye
    reference, ../shared UMIST): images at 75-90 degrees read >= 60 for 124 of 146 (FaceMesh's
    own pose: 5); renders of known yaw fed back: median error 5 / 4 / 8 deg at 40 / 55 / 75."""
    kp = np.asarray(keypoints, np.float64)
    first = _keypoint_fit(kp, None)[0]
    yaw, pitch, z, rms = _keypoint_fit(kp, FAR_EAR[first > 0])
    roll = -math.degrees(math.atan2(z.imag, z.real))
    size = float(np.sqrt(((reference()[INNER] - reference()[INNER].mean(0)) ** 2).sum(1).mean()))
    return Pose(yaw, pitch, roll, source="keypoints"), rms / size


def keypoint_points(keypoints: np.ndarray, pose: Pose) -> tuple[np.ndarray, float]:
    """The reference's 68 points seen at `pose`, placed by a scale and shift fitted to the
    BlazeFace keypoints that pose shows (`keypoint_weights`); far-side jaw contour points on the
    silhouette. Returns float32 (68, 2) and the fit's RMS residual / the face's size."""
    R = cam_mod.rotation_from_angles(*pose.angles)
    use = keypoint_weights(pose.yaw) > 0
    return _placed(reference() @ R.T, (keypoints_reference() @ R.T)[use, :2],
                   np.asarray(keypoints, np.float64)[use], pose)


# The keypoints' yaw reading against the face's: (median reading, true |yaw|) knots of facesynth's
# own renders of 300 LFW View 1 DevTrain photos at 22 / 40 / 55 / 75 degrees and their mirrors
# (exact yaw; `scripts/fit_yaw_calibration.py`): they under-turn faces beyond ~55 degrees (75 reads
# 67), as on UMIST's profiles (by eye). `calibrated_yaw` maps a reading through them, odd in yaw;
# beyond 75 (no renders there) straight on to 90 -> 90, the end of the keypoint fit's grid.
# FaceMesh is not calibrated: it under-reads those renders at 22-40 degrees too (by 4), but not
# UMIST's real faces there (a render keeps the photo's frontal shading). Fitted on neither the
# DevTest renders nor UMIST, where it is measured.
KEYPOINT_YAW_KNOTS = ((0.0, 0.0), (18.0, 22.0), (41.0, 40.0), (54.0, 55.0), (67.0, 75.0), (90.0, 90.0))
# How far each yaw reading is from the face's, at the knots' |yaw| (same renders): the root of
# bias^2 + spread^2 (spread: 1.4826 x the median absolute deviation; the keypoints' calibrated
# bias is 0 there, FaceMesh's under-turn grows to 20 degrees at 75): the weights of `blend_yaw`.
YAW_ERROR_AT = (22.0, 40.0, 55.0, 75.0)
YAW_ERROR = {"keypoints": (5.9, 5.9, 5.9, 5.9), "facemesh": (5.8, 6.6, 8.6, 21.0)}


def calibrated_yaw(yaw: float, knots=KEYPOINT_YAW_KNOTS) -> float:
    """The face's yaw (degrees) for a keypoint yaw reading of `yaw` degrees (`KEYPOINT_YAW_KNOTS`)."""
    k = np.asarray(knots, np.float64)
    return math.copysign(float(np.interp(abs(float(yaw)), k[:, 0], k[:, 1])), yaw)


def blend_yaw(mesh_yaw: float, keypoint_yaw: float) -> tuple[float, float]:
    """(yaw, FaceMesh's weight 0..1): FaceMesh's and the (calibrated) keypoint yaw averaged by the
    inverse square of their error (`YAW_ERROR`) at the keypoints' |yaw| (FaceMesh's own |yaw|
    says little where it saturates)."""
    a = abs(keypoint_yaw)
    wm = 1.0 / float(np.interp(a, YAW_ERROR_AT, YAW_ERROR["facemesh"])) ** 2
    wk = 1.0 / float(np.interp(a, YAW_ERROR_AT, YAW_ERROR["keypoints"])) ** 2
    share = wm / (wm + wk)
    return share * mesh_yaw + (1.0 - share) * keypoint_yaw, share


def points_pose_or_none(points: np.ndarray, image_size: tuple[int, int]) -> Pose | None:
    """The pose at which the camera of a PnP of given 68 points (`points_pose`) sees the head
    (`Camera.viewing_angles`), or None when they admit none."""
    from ..errors import ItemError

    if not np.isfinite(points[17:]).all() or min(image_size) <= 0:
        return None
    try:
        cam = points_pose(points, image_size)
    except ItemError:
        return None
    # as the camera sees the head (off-centre faces: R's yaw plus the off-axis angle), like the
    # orthographic readings of FaceMesh and the keypoints it is compared with
    return Pose(*cam.viewing_angles(), source="points")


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

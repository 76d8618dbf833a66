"""Which 68 points to write for a face, with what pose and confidence — or an
``unreliable_landmarks`` failure with the reason (`decide`).

Pose (`fused_pose`): FaceMesh's (`pose.mesh_pose`) while it is in its range (below `MESH_RANGE`
degrees of yaw, where it reads renders of known pose to within a few degrees); beyond, FaceMesh
under-turns (it reads 75-degree views as ~45) and on real profiles finds no face at all, so the
yaw comes from the image cue (``landmarks.yaw_cue``): the pose of BlazeFace's keypoints
(`pose.keypoint_pose`, source ``keypoints``) or the HOG yaw prior (`prior`, source ``prior``;
also the fallback where BlazeFace finds no face). dlib's points' own pose is the third reading:
where two of the three agree against the third, the two win. The keypoints' yaw is calibrated
(`pose.calibrated_yaw`); from `BLEND_MIN_YAW` on, where FaceMesh (its more turned reading of the
photo and its mirror image) and the keypoints agree, the yaw is their average weighted by their
error on renders of known yaw (`pose.blend_yaw`); where FaceMesh reads the face far less turned,
it saturates (as beyond its range) and the keypoints' yaw stands.

Points (``predictor: auto``): dlib's below ``landmarks.frontal_max_yaw``; beyond (or where dlib's
layout reads the face far less turned than the pose model), FaceMesh's points when the pose is
FaceMesh's own, else the reference face seen at the fused pose placed by FaceMesh's visible
points (`pose.fitted_points`), or where FaceMesh finds no face by BlazeFace's keypoints
(`pose.keypoint_points`, predictor ``blazeface``). Far-side jaw contour points lie on the
silhouette (the 2D iBUG convention).

Fails as ``unreliable_landmarks`` when: ``predictor: dlib`` and the pose model reads the face
turned further than dlib's frontal-shaped layout by more than ``landmarks.max_pose_disagreement``
(`under_turn`); neither FaceMesh (score below `MESH_MIN_SCORE`) nor BlazeFace finds a face
layout on a face that needs one; the large-pose layout fits neither; or the confidence is below
``landmarks.min_confidence``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import ItemError
from . import pose as P
from .facemesh import MeshFit
from .schema import LandmarksSettings

MESH_MIN_SCORE = 0.5    # FaceMesh's face-presence probability below which its layout is not on a face
MESH_RANGE = 45.0       # |yaw| below which FaceMesh's own pose is used (it reads 55-degree views as ~46)
CUE_MARGIN = {"prior": 15.0, "keypoints": 10.0}  # ... unless the image cue reads the face beyond MESH_RANGE + this
POINTS_RANGE = 60.0     # |yaw| of dlib's points' own pose beyond which it is no reading (the layout under-turns)
AGREEMENT = 15.0        # degrees: two yaw readings this close agree
BLEND_MIN_YAW = 30.0    # |keypoint yaw| from which FaceMesh's and the keypoints' yaw are averaged where they agree
TURNED_MIN_YAW = 30.0   # |yaw| from which the pose model reading a face turned further than dlib's points wins
SIDE_MIN_YAW = 25.0     # |yaw| from which the pose model's side of the face wins over dlib's points'
MAX_FIT_RESIDUAL = 0.12  # large-pose layout vs FaceMesh's visible points, RMS / face size
MAX_KEYPOINT_RESIDUAL = 0.12  # the same vs BlazeFace's keypoints
# |yaw| at least, of a face the detector found on which neither FaceMesh nor BlazeFace finds a face
# layout: a full profile. BlazeFace finds every UMIST face to 75 deg by eye and 63 of 66 at 90 (the
# 3 it misses are 90 by eye, turned a little away), and every one of 4,992 LFW faces; the HOG prior
# (trained on renders to 90) read those 3 as 37-51 deg. The face still fails (no layout to write);
# its reading says why.
BEYOND_CUES_YAW = 90.0


@dataclass
class Evidence:
    """What is known of one face: dlib's points, FaceMesh's fit, the HOG prior's yaw and
    BlazeFace's keypoints with their pose (None where not run or not found), the image size
    (width, height) and the detector's label."""

    dlib_points: np.ndarray
    image_size: tuple[int, int]
    detector: str = ""
    mesh: MeshFit | None = None
    prior_yaw: float | None = None
    mirror_mesh: MeshFit | None = None  # FaceMesh on the mirrored photo (turned faces): its pose is averaged in
    keypoints: np.ndarray | None = None  # float (6, 2) BlazeFace's keypoints (`blazeface.KEYPOINTS`)
    keypoint_pose: P.Pose | None = None  # their pose (`pose.keypoint_pose`), confidence set
    cue_missed: bool = False  # BlazeFace was run around the face and found none


@dataclass
class Decision:
    """What `decide` writes for a face."""

    points: np.ndarray          # float32 (68, 2)
    pose: P.Pose | None
    predictor: str              # dlib | facemesh | blazeface
    visible: np.ndarray         # bool (68,)


class UnreliableLandmarks(ItemError):
    """``unreliable_landmarks``; `pose` is the pose model's estimate (or None), for benches."""

    def __init__(self, message: str, pose: P.Pose | None = None):
        super().__init__("unreliable_landmarks", message)
        self.pose = pose

    def __reduce__(self):
        return type(self), (self.message, self.pose)


def unreliable(message: str, pose: P.Pose | None = None) -> UnreliableLandmarks:
    return UnreliableLandmarks(message, pose)


def mesh_pose(mesh: MeshFit, mesh68: np.ndarray, mirror: MeshFit | None = None, more_turned: bool = False) -> P.Pose:
    """FaceMesh's pose of the face, averaged with the (un-mirrored) pose of its mirror image when
    given: FaceMesh reads left- and right-turned faces a few degrees differently. `more_turned`:
    the more turned of the two yaw readings instead of their mean (FaceMesh only under-turns
    faces it reads turned: on renders of known yaw at 40 / 55 degrees the more turned reading is
    off by 3-4 / 6 degrees, the mean by 5 / 9); pitch and roll averaged either way."""
    pose, _ = P.mesh_pose(mesh68)
    if mirror is not None:
        m, _ = P.mesh_pose(mirror.ibug())
        yaw = 0.5 * (pose.yaw - m.yaw)
        if more_turned:
            yaw = pose.yaw if abs(pose.yaw) >= abs(m.yaw) else -m.yaw
        pose = P.Pose(yaw, 0.5 * (pose.pitch + m.pitch), 0.5 * (pose.roll - m.roll), source="facemesh")
    return pose


def fused_pose(mesh: MeshFit, mesh68: np.ndarray, prior_yaw: float | None, points: P.Pose | None = None,
               mirror: MeshFit | None = None, cue: P.Pose | None = None, cue_missed: bool = False) -> P.Pose:
    """The face's pose from FaceMesh, the image cue and dlib's points (`points`: their PnP pose),
    with its confidence (0..1, FaceMesh's face score — or the cue's own where FaceMesh finds no
    face — times how well the estimates agree). The image cue is `cue` (BlazeFace's keypoints'
    pose, its confidence set) when given, else the HOG prior's `prior_yaw`.

    Three yaw readings, each with its failure: FaceMesh under-turns beyond ~45 degrees, the image
    cue is the noisier one near frontal (the prior also under-reads some real faces at 40-50
    degrees), dlib's points under-turn beyond its range (`POINTS_RANGE`). In FaceMesh's range the
    pose is FaceMesh's — unless dlib's points and the cue agree on a near-frontal face that
    FaceMesh alone reads apart (then dlib's): two of three win. Beyond, the yaw is the cue's when
    it reads the face turned at least as far as FaceMesh; when FaceMesh reads it further,
    FaceMesh's where dlib's points agree with it, else the cue's with the confidence lowered as
    the two are apart (never dlib's there: dlib's frontal-shaped layout under-reads profiles).
    With the keypoint cue, from `BLEND_MIN_YAW` degrees of the (calibrated) keypoint yaw on, a
    FaceMesh reading (the more turned of photo and mirror) that agrees with it (`AGREEMENT`) is
    averaged with it instead
    (`pose.blend_yaw`; named ``facemesh`` where FaceMesh weighs more, else ``keypoints``).
    Where neither FaceMesh nor BlazeFace (`cue_missed`: run, and found no face) finds a face, the
    yaw is a full profile's, `BEYOND_CUES_YAW` on the prior's side (source ``beyond_cues``)."""
    mpose = mesh_pose(mesh, mesh68, mirror)
    if cue is not None and cue.source == "keypoints":
        cue = P.Pose(P.calibrated_yaw(cue.yaw), cue.pitch, cue.roll, cue.confidence, cue.source)
    image_yaw, label = (cue.yaw, cue.source) if cue is not None else (prior_yaw, "prior")
    if image_yaw is None:
        mpose.confidence = mesh.score
        return mpose
    if mesh.score < MESH_MIN_SCORE:  # FaceMesh's layout is not on a face: its pose means nothing
        if cue is not None:
            return P.Pose(cue.yaw, cue.pitch, cue.roll, cue.confidence, label)
        if cue_missed and abs(prior_yaw) < BEYOND_CUES_YAW:
            return P.Pose(math.copysign(BEYOND_CUES_YAW, prior_yaw), 0.0, 0.0, mesh.score, "beyond_cues")
        return P.Pose(prior_yaw, 0.0, 0.0, mesh.score, "prior")
    d = points.yaw if points is not None and abs(points.yaw) < POINTS_RANGE else None

    def near(a, b):
        return b is not None and P.yaw_distance(a, b) <= AGREEMENT

    def points_pose() -> P.Pose:
        return P.Pose(points.yaw, points.pitch, points.roll, mesh.score * _agreement(P.yaw_distance(d, image_yaw)),
                      "points")

    dlib_and_cue = d is not None and abs(d) < MESH_RANGE and near(d, image_yaw)
    in_range = abs(mpose.yaw) < MESH_RANGE and abs(image_yaw) < MESH_RANGE + CUE_MARGIN[label]
    if in_range and dlib_and_cue and not near(mpose.yaw, d):
        return points_pose()
    same_side = mpose.yaw * image_yaw > 0 or abs(mpose.yaw) < 10
    if in_range:
        gap = P.yaw_distance(mpose.yaw, image_yaw)
        if d is not None:
            gap = min(gap, P.yaw_distance(mpose.yaw, d))
    else:
        gap = max(0.0, abs(mpose.yaw) - abs(image_yaw)) if same_side else abs(mpose.yaw) + abs(image_yaw)
    turned = mesh_pose(mesh, mesh68, mirror, more_turned=True).yaw
    if label == "keypoints" and same_side and abs(image_yaw) >= BLEND_MIN_YAW and \
            P.yaw_distance(turned, image_yaw) <= AGREEMENT:
        yaw, share = P.blend_yaw(turned, image_yaw)
        # named by the reading that weighs more (FaceMesh's: its points are written beyond dlib's range)
        pitch, roll, source = (mpose.pitch, mpose.roll, "facemesh") if share >= 0.5 else (cue.pitch, cue.roll, label)
        return P.Pose(yaw, pitch, roll, mesh.score * _agreement(gap), source)
    if in_range:
        mpose.confidence = mesh.score * _agreement(gap)
        return mpose
    if same_side and abs(mpose.yaw) > abs(image_yaw):
        if near(mpose.yaw, d):
            mpose.confidence = mesh.score * _agreement(P.yaw_distance(mpose.yaw, d))
            return mpose
    # the keypoints' pitch and roll too: FaceMesh's come from the same under-turned layout
    pitch, roll = (cue.pitch, cue.roll) if cue is not None else (mpose.pitch, mpose.roll)
    return P.Pose(image_yaw, pitch, roll, mesh.score * _agreement(gap), label)


def under_turn(points_yaw: float, model_yaw: float) -> float:
    """Degrees the pose model reads a face turned further than its points do (0 if not): dlib's
    predictor lays a frontal-shaped layout over turned faces, it never over-turns them, so only
    this direction of disagreement means the points are not on the face — and only for a face
    the model reads turned at least `TURNED_MIN_YAW` (below, dlib's layout fits the face well
    enough to render whatever the two read). Points turned the other way than a face the model
    reads turned at least `SIDE_MIN_YAW` count the whole distance (on UMIST's 60-70 degree faces
    FaceMesh reads 28-33 and dlib's layout 10-20 degrees to the wrong side)."""
    if abs(model_yaw) >= SIDE_MIN_YAW and points_yaw * model_yaw < 0:
        return float(abs(model_yaw - points_yaw))
    if abs(model_yaw) < TURNED_MIN_YAW:
        return 0.0
    return float(max(0.0, abs(model_yaw) - abs(points_yaw)))


def _agreement(gap: float, scale: float = 30.0) -> float:
    return float(max(0.0, 1.0 - gap / scale) ** 0.5)


def decide(ev: Evidence, rules: LandmarksSettings) -> Decision:
    """The points, pose and visibility to write for one face (see the module docstring).
    Raises ItemError ``unreliable_landmarks``."""
    dlib_pose = P.points_pose_or_none(ev.dlib_points, ev.image_size)
    if rules.pose_model == "none" or ev.mesh is None:
        vis = P.visible_landmarks(*dlib_pose.angles) if dlib_pose else np.ones(68, bool)
        return Decision(ev.dlib_points, dlib_pose, "dlib", vis)
    mesh68 = ev.mesh.ibug()
    pose = fused_pose(ev.mesh, mesh68, ev.prior_yaw, dlib_pose, ev.mirror_mesh, ev.keypoint_pose, ev.cue_missed)
    where = f"pose model: yaw {pose.yaw:.0f} deg ({pose.source}), confidence {pose.confidence:.2f}; detector {ev.detector}"
    dlib_yaw = dlib_pose.yaw if dlib_pose else math.nan
    use_dlib = rules.predictor == "dlib" or (rules.predictor == "auto" and abs(pose.yaw) < rules.frontal_max_yaw)
    if use_dlib:
        gap = under_turn(dlib_yaw, pose.yaw) if dlib_pose else math.inf
        if gap <= rules.max_pose_disagreement:
            _check_confidence(pose, rules, where)
            return Decision(ev.dlib_points, pose, "dlib", P.visible_landmarks(*pose.angles))
        if rules.predictor == "dlib":
            raise unreliable(f"dlib's frontal-shaped 68 points read yaw {dlib_yaw:.0f} deg, the pose model {gap:.0f} "
                             f"deg further turned (more than landmarks.max_pose_disagreement = "
                             f"{rules.max_pose_disagreement:g}; {where}); landmarks.predictor=auto writes the "
                             "large-pose points (FaceMesh's or BlazeFace's) instead", pose)
        # auto: dlib's layout is not on this face; the large-pose points instead
    decision = _large_pose_points(ev, mesh68, pose, where)
    _check_confidence(pose, rules, where)
    return decision


def _large_pose_points(ev: Evidence, mesh68: np.ndarray, pose: P.Pose, where: str) -> Decision:
    """The 68 points of a face turned beyond dlib's range: FaceMesh's own when the pose is
    FaceMesh's, else the reference at the pose placed by FaceMesh's visible points, else by
    BlazeFace's keypoints. Raises `UnreliableLandmarks` when none of them holds."""
    vis = P.visible_landmarks(*pose.angles)
    mesh_ok = ev.mesh.score >= MESH_MIN_SCORE
    if mesh_ok and pose.source == "facemesh":
        points = mesh68[:, :2].astype(np.float32)
        far = P.far_jaw(pose)
        points[far] = P.to_silhouette(points, far, side=1.0 if pose.yaw > 0 else -1.0)
        return Decision(points, pose, "facemesh", vis)
    why = [f"FaceMesh finds no face layout here (score {ev.mesh.score:.2f})"] if not mesh_ok else []
    if mesh_ok:
        points, residual = P.fitted_points(mesh68[:, :2], vis, pose, ev.image_size)
        if residual <= MAX_FIT_RESIDUAL:
            return Decision(points, pose, "facemesh", vis)
        why.append(f"FaceMesh's visible points do not fit a face at yaw {pose.yaw:.0f} deg (residual {residual:.2f} "
                   "x face size)")
    if ev.keypoints is not None:
        points, residual = P.keypoint_points(ev.keypoints, pose)
        if ev.keypoint_pose is not None:  # whether they are a face: their fit at their own pose (uncalibrated)
            residual = min(residual, P.keypoint_points(ev.keypoints, ev.keypoint_pose)[1])
        if residual <= MAX_KEYPOINT_RESIDUAL:
            return Decision(points, pose, "blazeface", vis)
        why.append(f"BlazeFace's keypoints do not fit it either (residual {residual:.2f})")
    elif not ev.cue_missed:
        why.append("no BlazeFace keypoints (landmarks.yaw_cue: hog)")
    elif pose.source == "beyond_cues":
        why.append(f"BlazeFace finds no face here (read as a full profile, {BEYOND_CUES_YAW:g} deg)")
    else:
        why.append("BlazeFace finds no face here")
    raise unreliable("; ".join(why) + f", so no 68 points can be placed for a face turned this far ({where})", pose)


def _check_confidence(pose: P.Pose, rules: LandmarksSettings, where: str) -> None:
    if pose.confidence < rules.min_confidence:
        raise unreliable(f"pose confidence {pose.confidence:.2f} is below landmarks.min_confidence = "
                         f"{rules.min_confidence} ({where})", pose)

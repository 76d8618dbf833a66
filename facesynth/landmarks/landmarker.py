"""`FaceLandmarker`: the detector chain, then per face the 68 points, pose and confidence.

Per face found (see `gate.decide` for the rules):
1. dlib's 68-point predictor (fast, accurate on near-frontal faces);
2. with ``pose_model: facemesh``: MediaPipe FaceMesh's 468 points with depth (`facemesh`) and
   their pose (`pose.mesh_pose`), plus an image cue that still reads profiles FaceMesh cannot
   (it under-turns beyond ~45 degrees and finds no face on most real profiles): with
   ``yaw_cue: blazeface`` the pose of BlazeFace's 6 keypoints (`blazeface`,
   `pose.keypoint_pose`), the HOG yaw prior (`prior`) where BlazeFace finds no face; with
   ``yaw_cue: hog`` the prior alone;
3. `gate.decide` keeps dlib's points for near-frontal faces and writes FaceMesh's points fitted
   to the pose beyond, or fails the face as ``unreliable_landmarks`` with the reason.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np

from .. import pts
from ..errors import ConfigError, ItemError
from . import gate, pose as pose_mod, upright
from .detectors import DetectorSpec, Face, box_of_points, detect_faces, parse_chain, select_faces
from .models import Models, predict_landmarks
from .schema import N_POINTS, SELECT, LandmarksSettings

MIRROR_MIN_YAW = 20.0  # FaceMesh (BlazeFace) also runs on the mirrored photo of faces it reads turned this far
KEYPOINT_FIT_SCALE = 0.25  # keypoint pose confidence: BlazeFace's score x sqrt(1 - fit residual / this)


@dataclass
class FaceLandmarks:
    """Landmarks of one face.

    Attributes:
        points: float32 (68, 2), 0-based (x, y) pixels.
        box: float32 (4,) x, y, w, h the predictor started from (file: the points' extent).
        score: detector score or NaN.
        detector: label of the chain step that found the face.
        face_index: rank by box area among the faces that step found (0 = largest).
        n_faces: how many usable faces that step found.
        pose: `pose.Pose` (yaw, pitch, roll degrees, confidence, source) or None.
        predictor: which points were written: ``dlib``, ``facemesh`` (FaceMesh's points, or the
            reference at the pose placed by them), ``blazeface`` (the reference at the pose placed
            by BlazeFace's keypoints), ``file``.
        visible: bool (68,) the points that side of the face shows (jaw contour: always).
    """

    points: np.ndarray
    box: np.ndarray
    score: float
    detector: str
    face_index: int = 0
    n_faces: int = 1
    pose: pose_mod.Pose | None = None
    predictor: str = "dlib"
    visible: np.ndarray = field(default_factory=lambda: np.ones(N_POINTS, bool))


class FaceLandmarker:
    """The detector chain + face selection + predictors + pose for single images.

    Args:
        chain: detector steps tried in order until one finds a usable face.
        select: ``largest`` | ``center`` | ``all``.
        min_face_size: boxes narrower than this (pixels) are ignored.
        min_image_size: images with a shorter side below this fail as ``too_small``.
        box_scale, center_box_size: see `detect_faces`.
        file_format, file_base: how ``file`` reads per-item landmark files (`facesynth.pts`).
        models: shared `Models` (default: a new lazy set).
        rules: the ``landmarks`` settings the gate reads (predictor, pose model, thresholds;
            default: the schema's).
    """

    def __init__(self, chain: list[DetectorSpec], select: str = "largest", min_face_size: int = 20,
                 min_image_size: int = 32, box_scale: float = 1.0, center_box_size: float = 0.4,
                 file_format: str = "auto", file_base: int | str = "auto", models: Models | None = None,
                 rules: LandmarksSettings | None = None):
        if select not in SELECT:
            raise ConfigError(f"landmarks.select: {select!r} is not one of {', '.join(SELECT)}")
        self.chain = chain
        self.select = select
        self.min_face_size = min_face_size
        self.min_image_size = min_image_size
        self.box_scale = box_scale
        self.center_box_size = center_box_size
        self.file_format = file_format
        self.file_base = file_base
        self.models = models or Models()
        self.rules = rules or LandmarksSettings()

    @classmethod
    def from_config(cls, section, models: Models | None = None) -> FaceLandmarker:
        """From a ``landmarks`` section: `LandmarksSettings` or a mapping (missing keys take the
        schema's defaults, unknown keys are refused)."""
        s = section if isinstance(section, LandmarksSettings) else LandmarksSettings.from_config(section)
        return cls(parse_chain(s), s.select, s.min_face_size, s.min_image_size, s.box_scale,
                   s.center_box_size, s.file_format, s.file_base, models, s)

    @property
    def needs_pixels(self) -> bool:
        """False when the chain is only ``file`` (image size from the header suffices)."""
        return any(s.name != "file" for s in self.chain)

    def load_models(self) -> None:
        """Load every model the chain and rules use now (a worker does this before its first item)."""
        if any(s.name != "file" for s in self.chain):
            self.models.predictor
            if self.rules.pose_model == "facemesh":
                self.models.facemesh
            if uses_blazeface(self.chain, self.rules):
                self.models.blazeface

    def find(self, rgb: np.ndarray | None, image_size: tuple[int, int] | None = None,
             box: tuple[float, float, float, float] | None = None,
             landmarks_file: str | os.PathLike | None = None) -> list[FaceLandmarks]:
        """Run the chain on one image.

        Args:
            rgb: uint8 RGB (H, W, 3) (or gray (H, W)); may be None when only ``file`` runs.
            image_size: (width, height) when `rgb` is None.
            box: the manifest face box (x, y, w, h), for ``boxes``.
            landmarks_file: the manifest landmark file, for ``file``.
        Returns:
            One entry (largest/center) or one per face (all).
        Raises:
            ItemError ``too_small``, ``no_face`` (detectors found nothing), ``no_landmarks``
            (``file`` only, and the item has no landmark file), ``missing_file`` /
            ``bad_landmarks`` (the landmark file is missing or malformed),
            ``unreliable_landmarks`` (`gate.decide`; with select=all only when every face is).
        """
        if rgb is not None:
            image_size = (rgb.shape[1], rgb.shape[0])
        if image_size is None:
            raise ValueError("find: give rgb or image_size")
        if min(image_size) < self.min_image_size:
            raise ItemError("too_small", f"image is {image_size[0]}x{image_size[1]} pixels, below "
                            f"landmarks.min_image_size = {self.min_image_size}")
        tried, small = [], 0
        for spec in self.chain:
            tried.append(spec.label)
            if spec.name == "file":
                if landmarks_file is None:
                    continue
                p = pts.read_points(landmarks_file, base=self.file_base, fmt=self.file_format, n_points=N_POINTS)
                return [self._from_file(p, image_size, spec.label)]
            if rgb is None:
                raise ValueError(f"find: detector {spec.name} needs the image pixels")
            faces = detect_faces(rgb, spec, self.models, box, self.box_scale, self.center_box_size)
            usable = [f for f in faces if f.box[2] >= self.min_face_size]
            small += len(faces) - len(usable)
            out, errors = self._read_faces(rgb, usable)
            if out:
                return out
            if errors:
                raise errors[0]
        if self.rules.upright and self.rules.pose_model == "facemesh" and rgb is not None:
            turned = self._find_turned(rgb)
            if turned:
                return turned
        if small:
            raise ItemError("too_small", f"only faces narrower than landmarks.min_face_size = "
                            f"{self.min_face_size} px found (detectors tried: {', '.join(tried)})")
        if all(s.name == "file" for s in self.chain):
            raise ItemError("no_landmarks", "the manifest has no landmarks file for this item")
        raise ItemError("no_face", f"no face found (detectors tried: {', '.join(tried)})")

    def _read_faces(self, rgb: np.ndarray, usable: list, refind: bool = True) -> tuple[list[FaceLandmarks], list]:
        """The faces `select` keeps of one step's `usable` faces, each read (`_landmarks`), and
        the ItemErrors of those that failed."""
        size = (rgb.shape[1], rgb.shape[0])
        chosen = select_faces(usable, size, self.select)
        ranked = select_faces(usable, size, "all") if chosen else []
        out, errors = [], []
        for f in chosen:
            try:
                out.append(self._landmarks(rgb, f, next(i for i, g in enumerate(ranked) if g is f), len(usable),
                                           refind))
            except ItemError as e:
                errors.append(e)
        return out, errors

    def _landmarks(self, rgb: np.ndarray, face, face_index: int, n_faces: int, refind: bool = True) -> FaceLandmarks:
        ev = self.evidence(rgb, face)
        try:
            d, refused = gate.decide(ev, self.rules), None
        except gate.UnreliableLandmarks as e:
            d, refused = None, e
        mesh68 = ev.mesh.ibug() if ev.mesh is not None else None
        if self.rules.upright and mesh68 is not None and \
                upright.suspect(ev.dlib_points, mesh68, ev.mesh.score, d is None or d.predictor == "dlib"):
            turned = self._read_upright(rgb, face, ev.dlib_points, mesh68)
            if turned is None and refind and upright.rolled(ev.dlib_points, mesh68, d.pose if d else None):
                turned = self._refound_turned(rgb, face)  # the detector's box may sit off a turned face
            if turned is not None:
                d, refused = turned, None
            elif d is not None and d.predictor == "dlib":
                roll = upright.roll_read(ev.dlib_points, mesh68, d.pose)
                if roll >= upright.ROLL_REFUSE:
                    raise gate.unreliable(
                        f"the face reads rolled {roll:.0f} deg in the image and no upright reading of it "
                        f"agrees; dlib's 68 points do not hold from about {upright.ROLL_REFUSE:g} deg of roll "
                        f"(detector {face.detector})", d.pose)
        if refused is not None:
            raise refused
        return FaceLandmarks(d.points, face.box, face.score, face.detector, face_index, n_faces, d.pose,
                             d.predictor, d.visible)

    def _read_upright(self, rgb: np.ndarray, face, dlib_points: np.ndarray, mesh68: np.ndarray
                      ) -> gate.Decision | None:
        """The face read on the photo turned upright (`upright.turn_upright`), its points and
        roll in the photo's frame; None when no turn makes dlib's and FaceMesh's layouts agree.
        Raises `gate.UnreliableLandmarks` when the gate refuses the upright face."""
        def layouts(image, box):
            mesh = self.models.facemesh.fit(image, box)
            start = upright.predictor_box(mesh.ibug())
            return predict_landmarks(image, start, self.models.predictor), mesh, start

        found = upright.turn_upright(rgb, face.box, layouts, dlib_points, mesh68)
        if found is None:
            return None
        turn, box, _ = found
        d = gate.decide(self.evidence(turn.image, Face(box, face.score, face.detector)), self.rules)
        return gate.Decision(turn.back(d.points), _pose_back(d.pose, turn), d.predictor, d.visible)

    def _refound_turned(self, rgb: np.ndarray, face) -> gate.Decision | None:
        """The face in `face.box`, found again by HOG (which finds near-upright faces, mostly) on
        the photo turned by a quarter turn (its centre inside the box), as a decision in the
        photo's frame; None when no turn finds it."""
        x, y, w, h = (float(v) for v in face.box)
        for got in self._find_turned(rgb, inside=(x, y, x + w, y + h), detectors=("dlib-hog",)):
            return gate.Decision(got.points, got.pose, got.predictor, got.visible)
        return None

    def _find_turned(self, rgb: np.ndarray, inside: tuple | None = None,
                     detectors: tuple = ("dlib-hog", "blazeface")) -> list[FaceLandmarks]:
        """Faces found on the photo turned by a quarter turn (`upright.QUARTER_TURNS`, the fast
        steps of the chain: dlib-hog and blazeface), in the photo's frame; [] when none is.
        `inside`: (x0, y0, x1, y1) of the photo the found face's centre must lie in; `detectors`:
        the chain's steps tried."""
        steps = [s for s in self.chain if s.name in detectors]
        turns = [upright.turn_image(rgb, degrees) for degrees in upright.QUARTER_TURNS]
        for spec in steps:  # every turn with HOG first: it finds near-upright faces, BlazeFace any
            for turn in turns:
                usable = [f for f in detect_faces(turn.image, spec, self.models) if f.box[2] >= self.min_face_size]
                if inside is not None:
                    usable = [f for f in usable if _centre_in(turn.box_back(f.box), inside)]
                got, _ = self._read_faces(turn.image, usable, refind=False)
                if got:
                    return [FaceLandmarks(turn.back(g.points), turn.box_back(g.box), g.score,
                                          f"{g.detector}@turn{turn.degrees:+.0f}", g.face_index, g.n_faces,
                                          _pose_back(g.pose, turn), g.predictor, g.visible) for g in got]
        return []

    def evidence(self, rgb: np.ndarray, face) -> gate.Evidence:
        """What the gate reads of one face a detector step found (`detectors.detect_faces`):
        dlib's points, and with the pose model FaceMesh's fit (and its mirror image's), the
        keypoints' pose or the HOG prior. For a turned face the keypoints' yaw is the mean of the
        photo's and its mirror image's readings (BlazeFace reads the two a little differently;
        on DevTrain renders at 75 degrees the mean's spread is 4.2 against 4.9 degrees)."""
        dlib_points = predict_landmarks(rgb, face.box, self.models.predictor)
        evidence = gate.Evidence(dlib_points=dlib_points, image_size=(rgb.shape[1], rgb.shape[0]),
                                 detector=face.detector)
        if self.rules.pose_model != "facemesh":
            return evidence
        evidence.mesh = self.models.facemesh.fit(rgb, face.box)
        x, y, w, h = (float(v) for v in face.box)
        mirrored_box = np.array([rgb.shape[1] - x - w, y, w, h], np.float32)
        mirrored = None
        if self.rules.yaw_cue == "blazeface":
            if face.keypoints is not None:  # the blazeface detector found it: its keypoints
                keypoints, score = face.keypoints, face.score
            else:
                det = self.models.blazeface.around(rgb, face.box)
                keypoints, score = (det.keypoints, det.score) if det is not None else (None, 0.0)
            if keypoints is not None:
                kp_pose, residual = pose_mod.keypoint_pose(keypoints)
                kp_pose.confidence = score * max(0.0, 1.0 - residual / KEYPOINT_FIT_SCALE) ** 0.5
                if abs(kp_pose.yaw) >= MIRROR_MIN_YAW:  # averaged with the mirror image's (un-mirrored)
                    mirrored = np.ascontiguousarray(rgb[:, ::-1])
                    other = self.models.blazeface.around(mirrored, mirrored_box)
                    if other is not None:
                        kp_pose.yaw = 0.5 * (kp_pose.yaw - pose_mod.keypoint_pose(other.keypoints)[0].yaw)
                evidence.keypoints, evidence.keypoint_pose = keypoints, kp_pose
            else:
                evidence.cue_missed = True
        if evidence.keypoint_pose is None:
            evidence.prior_yaw = self.models.pose_prior.yaw(rgb, face.box)
        if abs(pose_mod.mesh_pose(evidence.mesh.ibug())[0].yaw) >= MIRROR_MIN_YAW:
            mirrored = np.ascontiguousarray(rgb[:, ::-1]) if mirrored is None else mirrored
            evidence.mirror_mesh = self.models.facemesh.fit(mirrored, mirrored_box)
        return evidence

    def _from_file(self, points: np.ndarray, image_size: tuple[int, int], label: str) -> FaceLandmarks:
        p = pose_mod.points_pose_or_none(points, image_size)
        vis = pose_mod.visible_landmarks(*p.angles) if p is not None else np.ones(N_POINTS, bool)
        return FaceLandmarks(points, box_of_points(points), math.nan, label, pose=p, predictor="file", visible=vis)


def _centre_in(box, bounds: tuple) -> bool:
    x, y, w, h = (float(v) for v in box)
    return bounds[0] <= x + w / 2 <= bounds[2] and bounds[1] <= y + h / 2 <= bounds[3]


def _pose_back(pose: pose_mod.Pose | None, turn: upright.Turned) -> pose_mod.Pose | None:
    """A pose read on `turn`'s image, in the original photo's frame."""
    if pose is None:
        return None
    return pose_mod.Pose(pose.yaw, pose.pitch, turn.roll_back(pose.roll), pose.confidence, pose.source)


def uses_blazeface(chain: list[DetectorSpec], rules: LandmarksSettings) -> bool:
    """Whether the chain or the pose model's image cue runs BlazeFace."""
    return any(s.name == "blazeface" for s in chain) or (rules.pose_model == "facemesh" and rules.yaw_cue == "blazeface")


def nme(points: np.ndarray, truth: np.ndarray) -> float:
    """Mean point-to-point error of (68, 2) `points` over the outer-eye-corner distance of `truth`."""
    from .schema import OUTER_EYE_CORNERS

    iod = float(np.linalg.norm(truth[OUTER_EYE_CORNERS[0]] - truth[OUTER_EYE_CORNERS[1]]))
    return float(np.mean(np.linalg.norm(points.astype(np.float64) - truth, axis=1)) / iod)

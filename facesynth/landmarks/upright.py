"""Faces turned in the image plane: a photo on its side or upside down, a head tilted far over.

dlib's predictor and FaceMesh both lay out an upright face. On LFW photos turned in the image
plane the default chain still finds most faces, but from ~45 degrees on their 68 points are not
on the face (`scripts/bench_landmarks.py` section 4, 48 photos: on the face at 45 / 60 / 90 /
180 degrees 21 / 0 / 0 / 0 of them, the rest written off the face or not found), and a render
samples the photo at those points. Where the two layouts disagree (`suspect`), `turn_upright`
tries the image turned by quarter and eighth turns and by the layouts' own roll, and keeps the
turn where they agree; the landmarker reads the face there and maps its points back
(`Turned.back`), and tries a photo it finds no face on turned by quarter turns.

dlib's and FaceMesh's layouts of an upright face lie a median 0.045 of FaceMesh's eye distance
apart (LFW, 1,248 faces: 2 % from 0.1 on, the most 0.3); on a face turned 180 degrees both may
lay an upright face over it and still agree to 0.11-0.15, the turned read to 0.04. Profiles
read apart too (dlib's layout under-turns them), but there the gate writes the large-pose points
and only FaceMesh finding no face, or a roll, starts a search.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

LAYOUT_GAP = 0.10  # dlib's vs FaceMesh's points, median distance / FaceMesh's eye distance: from here they may disagree
ACCEPT_GAP = 0.10  # a turn is kept where the two agree this well (and better than unturned)
ROLL_SUSPECT = 35.0  # |roll| (degrees) either layout reads from which dlib's predictor is no longer reliable
ROLL_REFUSE = 40.0  # |roll| from which dlib's points are refused when no upright reading is found (LFW: none beyond 30)
QUARTER_TURNS = (180.0, 90.0, -90.0)
TURNS = QUARTER_TURNS + (135.0, -135.0, 45.0, -45.0)  # tried on a face found turned: within 25 deg of any roll
REFINE_MIN = 5.0  # degrees of roll left after a turn beyond which the turn is refined once
LEVEL_MIN = 20.0  # |roll| a layout reads from which levelling it is tried (dlib's predictor holds to ~30)
MESH_MIN_SCORE = 0.5  # a turn FaceMesh finds no face on (its face score below this) is no upright reading
# dlib's predictor starts from a dlib-hog-like box; on a turned photo the detector's box may sit off
# the face (on an upside-down face HOG boxes the chin and mouth), so the box is placed from FaceMesh's
# points: median dlib-hog box against its 68 points on 4,936 LFW faces: centre 0.08 of the points'
# height above theirs, side 1.06 x their longer side
BOX_FROM_POINTS = (-0.08, 1.06)


def eye_roll(points68: np.ndarray) -> float:
    """Degrees the eye line of (68, 2+) iBUG points is rolled in the image (y down; 0 level,
    positive: the subject's left eye lower; +-180: upside down)."""
    p = np.asarray(points68, np.float64)[:, :2]
    v = p[42:48].mean(0) - p[36:42].mean(0)
    return math.degrees(math.atan2(v[1], v[0]))


def layout_gap(dlib_points: np.ndarray, mesh68: np.ndarray) -> float:
    """Median distance between dlib's (68, 2) and FaceMesh's (68, 2+) points over FaceMesh's
    eye distance (at least 1 px)."""
    m = np.asarray(mesh68, np.float64)[:, :2]
    iod = max(float(np.linalg.norm(m[36:42].mean(0) - m[42:48].mean(0))), 1.0)
    return float(np.median(np.linalg.norm(np.asarray(dlib_points, np.float64) - m, axis=1)) / iod)


@dataclass
class Turned:
    """An image turned by `degrees` (positive: the content turns clockwise as shown, y down)
    about its centre, into a canvas that holds all of it.

    Attributes:
        image: the turned (H', W', ...) image. degrees: the turn.
        A: float64 (2, 3) maps original pixel centres (x, y) to the turned image's.
    """

    image: np.ndarray
    degrees: float
    A: np.ndarray

    def points(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) original pixels -> turned image pixels (float64)."""
        return np.asarray(points, np.float64)[:, :2] @ self.A[:, :2].T + self.A[:, 2]

    def back(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) turned image pixels -> original pixels (float32)."""
        Ai = cv2.invertAffineTransform(self.A)
        return (np.asarray(points, np.float64)[:, :2] @ Ai[:, :2].T + Ai[:, 2]).astype(np.float32)

    def box_back(self, box) -> np.ndarray:
        """An (x, y, w, h) box in the turned image -> the original's box holding its corners."""
        x, y, w, h = (float(v) for v in box)
        c = self.back(np.array([[x, y], [x + w, y], [x, y + h], [x + w, y + h]]))
        lo, hi = c.min(0), c.max(0)
        return np.array([lo[0], lo[1], hi[0] - lo[0], hi[1] - lo[1]], np.float32)

    def roll_back(self, roll: float) -> float:
        """A roll (degrees, the pose's convention) read on the turned image -> the original's:
        turning the content clockwise on screen reads as a roll that much lower."""
        return (roll + self.degrees + 180.0) % 360.0 - 180.0

    def box(self, box) -> np.ndarray:
        """An (x, y, w, h) face box in the turned image: the same size about its turned centre
        (face boxes are near-square)."""
        x, y, w, h = (float(v) for v in box)
        c = self.points(np.array([[x + w / 2, y + h / 2]]))[0]
        return np.array([c[0] - w / 2, c[1] - h / 2, w, h], np.float32)


def turn_image(image: np.ndarray, degrees: float) -> Turned:
    """`image` turned by `degrees` about its centre (`Turned`); quarter turns are exact (nearest
    pixel), other turns bilinear with the borders replicated."""
    h, w = image.shape[:2]
    a = math.radians(degrees)
    quarter = abs(degrees / 90.0 - round(degrees / 90.0)) < 1e-9
    c, s = (round(math.cos(a)), round(math.sin(a))) if quarter else (math.cos(a), math.sin(a))
    W = int(math.ceil(abs(w * c) + abs(h * s) - 1e-9))  # quarter turns: exactly h x w or w x h
    H = int(math.ceil(abs(w * s) + abs(h * c) - 1e-9))
    # x' = R (x - centre) + centre', with R turning clockwise on screen (y down) for degrees > 0
    R = np.array([[c, -s], [s, c]], np.float64)
    src_c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    dst_c = np.array([(W - 1) / 2.0, (H - 1) / 2.0])
    A = np.hstack([R, (dst_c - R @ src_c)[:, None]])
    flags = cv2.INTER_NEAREST if quarter else cv2.INTER_LINEAR
    out = cv2.warpAffine(image, A, (W, H), flags=flags, borderMode=cv2.BORDER_REPLICATE)
    return Turned(out, float(degrees), A)


def predictor_box(points68: np.ndarray) -> np.ndarray:
    """A dlib-hog-like (x, y, w, h) box for dlib's predictor from (68, 2+) points of an upright
    face (`BOX_FROM_POINTS`)."""
    p = np.asarray(points68, np.float64)[:, :2]
    lo, hi = p.min(0), p.max(0)
    dy, scale = BOX_FROM_POINTS
    side = scale * float(max(hi - lo))
    c = (lo + hi) / 2 + (0.0, dy * float(hi[1] - lo[1]))
    return np.array([c[0] - side / 2, c[1] - side / 2, side, side], np.float32)


def roll_read(dlib_points: np.ndarray, mesh68: np.ndarray, pose=None) -> float:
    """The largest |roll| (degrees) dlib's points, FaceMesh's or the gate's pose (a `pose.Pose`
    or None) read the face at."""
    rolls = [eye_roll(dlib_points), eye_roll(mesh68)] + ([pose.roll] if pose is not None else [])
    return max(abs(r) for r in rolls)


def rolled(dlib_points: np.ndarray, mesh68: np.ndarray, pose=None) -> bool:
    """Whether any of them reads the face rolled `ROLL_SUSPECT` degrees or more (`roll_read`)."""
    return roll_read(dlib_points, mesh68, pose) >= ROLL_SUSPECT


def suspect(dlib_points: np.ndarray, mesh68: np.ndarray, mesh_score: float, frontal_layout: bool) -> bool:
    """Whether a face's layouts say it may be turned in the image plane: either reads a roll of
    `ROLL_SUSPECT` or more; FaceMesh finds no face (`mesh_score`); or its points lie `LAYOUT_GAP`
    or more from dlib's where the gate wrote dlib's or refused the face (`frontal_layout`; a
    profile's large-pose points disagree with dlib's by nature)."""
    if rolled(dlib_points, mesh68) or mesh_score < MESH_MIN_SCORE:
        return True
    return frontal_layout and layout_gap(dlib_points, mesh68) >= LAYOUT_GAP


def turn_upright(image: np.ndarray, box, layouts, dlib_points: np.ndarray, mesh68: np.ndarray
                 ) -> tuple[Turned, np.ndarray, float] | None:
    """The turn of `image` that brings the face in `box` upright, or None.

    `layouts(turned_image, turned_box)` reads the face there: (dlib's points, FaceMesh's fit, the
    box dlib's predictor started from); `dlib_points`, `mesh68` are the unturned ones. Tried: the
    quarter and eighth turns and the turns levelling each unturned layout's own roll; a turn is
    kept when FaceMesh finds a face there and the two layouts agree within `ACCEPT_GAP` and better
    than on the photo as it is (read as given and read the same way as the turns), then refined
    once by the roll dlib's points still read.
    Returns (turn, the face's box in the turned image, the layouts' gap there), or None.
    """
    best = None  # (gap, turn, box, dlib points)
    start_gap = layout_gap(dlib_points, mesh68)
    tries = list(TURNS)
    for roll in (eye_roll(dlib_points), eye_roll(mesh68)):
        if abs(roll) >= LEVEL_MIN and all(abs(roll + t) > REFINE_MIN for t in tries):
            tries.append(-roll)

    def read(degrees: float, face_box) -> tuple[float, Turned, np.ndarray, np.ndarray] | None:
        t = turn_image(image, degrees)
        d, mesh, used = layouts(t.image, t.box(face_box))
        if mesh.score < MESH_MIN_SCORE:
            return None
        return layout_gap(d, mesh.ibug()), t, used, d

    unturned = read(0.0, box)  # the photo as it is, read the same way: a turn must beat it
    if unturned is not None:
        start_gap = min(start_gap, unturned[0])
    for degrees in tries:
        r = read(degrees, box)
        if r is not None and r[0] < start_gap and (best is None or r[0] < best[0]):
            best = r
    if best is None or best[0] > ACCEPT_GAP:
        return None
    left = eye_roll(best[3])
    if abs(left) >= REFINE_MIN:  # dlib's predictor is most accurate upright: level what the turn left
        r = read(best[1].degrees - left, box)
        if r is not None and r[0] <= best[0]:
            best = r
    return best[1], best[2], best[0]

"""Aligned face chips for dlib's face ResNet: dlib's own 5-point predictor and ``get_face_chip``.

`face_chip` aligns from given landmarks (5 points of dlib's 5-point model, or the 68 iBUG
points), so a caller with its own landmarks (e.g. rendered views with known points) gets the
same chip dlib would make from a detection with those parts. `FivePointAligner` is what the
embedder uses: the 5-point predictor inside a face box, then the chip.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

CHIP_SIZE = 150  # the network's input size
CHIP_PADDING = 0.25  # padding dlib's ResNet was trained with

Box = tuple[float, float, float, float]  # x, y, w, h in pixels

# dlib's 5-point model's points among the 68 iBUG ones (0-based): outer and inner corner of the
# subject's left eye, inner and outer corner of the right eye, base of the nose (their nearest
# 68-point predictions are 0.9 px away on 200 LFW faces)
FIVE_OF_68 = (45, 42, 36, 39, 33)
# the 68 points an aligner needs: dlib's five and ArcFace's (eyes, nose tip, mouth corners)
ALIGN_POINTS = np.r_[np.arange(36, 48), 30, 33, 48, 54]


def five_points(points68: np.ndarray) -> np.ndarray:
    """dlib's 5 points (float64 (5, 2)) of 68 iBUG points."""
    return np.asarray(points68, np.float64)[list(FIVE_OF_68)]


# the inner mouth corners (iBUG 61, 65) that a table's generic shape does not place lie where the
# outer ones (49, 55) are on it; dlib's 68-point chip reads every point but the jaw line (0-16)
INNER_MOUTH_AT = ((60, 48), (64, 54))
CHIP_LAYOUTS = (5, 68)  # how given 68 points align a chip: dlib's 5 of them, or its 68-point chip


def chip_points(points68: np.ndarray, layout: int = 5) -> np.ndarray:
    """The points `face_chip` aligns a face from: float64 (5, 2) dlib's 5 of 68 iBUG points
    (``layout`` 5), or (68, 2) for dlib's 68-point chip (``layout`` 68: its 51 points from the
    brows down; unplaced inner mouth corners taken at the outer ones, the jaw line, which dlib
    does not read, filled), falling back to the 5 where one of the 51 is missing.

    A view turned 55-75 degrees shows the far eye's corners beside the nose: the 5 points put the
    eyes close together and the chip zooms onto the near cheek; the 51 keep the whole face."""
    if layout not in CHIP_LAYOUTS:
        raise ValueError(f"chip layout {layout!r}: expected one of {CHIP_LAYOUTS}")
    p = np.asarray(points68, np.float64)
    if layout == 5:
        return five_points(p)
    q = p.copy()
    for inner, outer in INNER_MOUTH_AT:
        if not np.isfinite(q[inner]).all():
            q[inner] = q[outer]
    if not np.isfinite(q[17:]).all():
        return five_points(p)
    q[:17] = q[17:].mean(0)
    return q


def usable_points(points: np.ndarray | None) -> np.ndarray | None:
    """float64 (68, 2) points if every point an aligner needs is finite, else None."""
    if points is None:
        return None
    p = np.asarray(points, np.float64)
    if p.shape != (68, 2) or not np.isfinite(p[ALIGN_POINTS]).all():
        return None
    return p


def box_of(points: np.ndarray) -> Box:
    """The (x, y, w, h) bounds of the finite points."""
    p = np.asarray(points, np.float64)
    p = p[np.isfinite(p).all(1)]
    lo, hi = p.min(axis=0), p.max(axis=0)
    return (float(lo[0]), float(lo[1]), float(hi[0] - lo[0] + 1), float(hi[1] - lo[1] + 1))


def dlib_rect(box: Box):
    """dlib.rectangle of an (x, y, w, h) box (rounded to pixels, right/bottom inclusive)."""
    import dlib

    x, y, w, h = box
    return dlib.rectangle(round(x), round(y), round(x + w) - 1, round(y + h) - 1)


def face_chip(rgb: np.ndarray, points: np.ndarray, size: int = CHIP_SIZE, padding: float = CHIP_PADDING,
              box: Box | None = None) -> np.ndarray:
    """The aligned chip of a face from its landmarks, as dlib's ``get_face_chip`` makes it.

    Args:
        rgb: (H, W, 3) uint8 RGB image.
        points: (5, 2) points of dlib's 5-point model (outer/inner right eye corner, inner/outer
            left eye corner, nose base) or (68, 2) iBUG points, x, y in pixels (rounded to
            whole pixels, as dlib's shape predictors give them).
        size, padding: chip side in pixels and padding around the landmarks.
        box: the face box the points belong to (only recorded by dlib; default: their bounds).
    Returns:
        (size, size, 3) uint8 RGB chip.
    """
    import dlib

    p = np.asarray(points, np.float64)
    if p.shape not in ((5, 2), (68, 2)) or not np.all(np.isfinite(p)):
        raise ValueError(f"expected 5 or 68 finite (x, y) points, got shape {p.shape}")
    if box is None:
        lo, hi = p.min(axis=0), p.max(axis=0)
        box = (lo[0], lo[1], hi[0] - lo[0] + 1, hi[1] - lo[1] + 1)
    pts = dlib.points([dlib.point(int(round(x)), int(round(y))) for x, y in p])
    shape = dlib.full_object_detection(dlib_rect(box), pts)
    return dlib.get_face_chip(np.ascontiguousarray(rgb), shape, size=size, padding=padding)


class FivePointAligner:
    """dlib's 5-point predictor (``face-recognition-models``) and the chip from its points."""

    def __init__(self, predictor_path: str | Path | None = None, size: int = CHIP_SIZE,
                 padding: float = CHIP_PADDING):
        import dlib

        if predictor_path is None:
            import face_recognition_models as frm

            predictor_path = frm.pose_predictor_five_point_model_location()
        self.path = Path(predictor_path)
        self.size = size
        self.padding = padding
        self._sp = dlib.shape_predictor(str(self.path))

    def points(self, rgb: np.ndarray, box: Box) -> np.ndarray:
        """(5, 2) landmarks of the face in `box`."""
        s = self._sp(rgb, dlib_rect(box))
        return np.array([[s.part(i).x, s.part(i).y] for i in range(s.num_parts)], np.float64)

    def chips(self, rgbs: Sequence[np.ndarray], boxes: Sequence[Box]) -> np.ndarray:
        """(N, size, size, 3) uint8 RGB chips, one per (image, box)."""
        import dlib

        out = np.zeros((len(rgbs), self.size, self.size, 3), np.uint8)
        for i, (rgb, box) in enumerate(zip(rgbs, boxes)):
            out[i] = dlib.get_face_chip(rgb, self._sp(rgb, dlib_rect(box)), size=self.size, padding=self.padding)
        return out

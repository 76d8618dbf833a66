"""The detector chain: `DetectorSpec` steps parsed from the config, `detect_faces` runs one
step on one image, `select_faces` picks the face(s) to keep.

Boxes are (x, y, w, h) float32 in pixels of the full image (0-based, EXIF orientation applied).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import ConfigError, ItemError
from .schema import DETECTORS, SELECT, LandmarksSettings

@dataclass(frozen=True)
class DetectorSpec:
    """One step of the detector chain.

    Attributes:
        name: one of DETECTORS.
        upsample: dlib upsampling steps (dlib-hog, dlib-cnn).
        threshold: dlib-hog ``adjust_threshold`` / dlib-cnn and blazeface minimum confidence.
        max_side: detect on a copy whose longer side is at most this many pixels (0: full size).
    Steps from the config come from `parse_chain`; the defaults here are the neutral values
    (no upsampling, threshold 0, full size) for code that builds a step itself.
    """

    name: str
    upsample: int = 0
    threshold: float = 0.0
    max_side: int = 0

    @property
    def label(self) -> str:
        """Short text recorded as the detector used, e.g. ``dlib-hog`` or ``dlib-hog+up1``."""
        return self.name + (f"+up{self.upsample}" if self.upsample else "")


_SPEC_KEYS = ("detector", "upsample", "threshold", "max_side")


def parse_chain(section) -> list[DetectorSpec]:
    """The detector chain of a ``landmarks`` section (`LandmarksSettings`, or a mapping checked
    through it: missing keys take the schema's defaults): the first detector, then `fallback`."""
    s = section if isinstance(section, LandmarksSettings) else LandmarksSettings.from_config(section)
    first = DetectorSpec(s.detector, s.upsample, s.threshold, s.detect_max_side)
    return [first] + parse_fallback(s.fallback, s.detect_max_side)


def parse_fallback(fallback, max_side: int) -> list[DetectorSpec]:
    """``landmarks.fallback`` as detector steps: names or mappings ``{detector, upsample,
    threshold, max_side}`` (a mapping's unset keys: no upsampling, threshold 0, the first
    detector's `max_side`). Raises ConfigError naming the bad entry."""
    if not isinstance(fallback, list):
        raise ConfigError("landmarks.fallback must be a list of detector names or mappings")
    chain = []
    for i, entry in enumerate(fallback):
        where = f"landmarks.fallback[{i}]"
        if isinstance(entry, str):
            entry = {"detector": entry}
        if not isinstance(entry, dict) or "detector" not in entry:
            raise ConfigError(f"{where}: expected a detector name or a mapping with 'detector', got {entry!r}")
        unknown = set(entry) - set(_SPEC_KEYS)
        if unknown:
            raise ConfigError(f"{where}: unknown keys {sorted(unknown)} (known: {', '.join(_SPEC_KEYS)})")
        try:
            spec = DetectorSpec(str(entry["detector"]), int(entry.get("upsample", 0)),
                                float(entry.get("threshold", 0.0)), int(entry.get("max_side", max_side)))
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: upsample and max_side must be integers, threshold a number: "
                              f"{entry!r}") from None
        if spec.name not in DETECTORS:
            raise ConfigError(f"{where}: unknown detector {spec.name!r} (expected one of {', '.join(DETECTORS)})")
        if not 0 <= spec.upsample <= 4:
            raise ConfigError(f"{where}: upsample must be in 0..4, got {spec.upsample}")
        if spec.max_side < 0:
            raise ConfigError(f"{where}: max_side must be >= 0, got {spec.max_side}")
        chain.append(spec)
    return chain


# --------------------------------------------------------------------------- detection

@dataclass
class Face:
    """A face box found by one detector step.

    Attributes:
        box: float32 (4,) x, y, w, h in pixels of the full image.
        score: detector score (dlib-hog SVM margin, dlib-cnn confidence), NaN when there is none
            (boxes, file, center-box).
        detector: label of the step that found it (`DetectorSpec.label`).
        keypoints: float (6, 2) BlazeFace's keypoints (``blazeface`` only, else None).
    """

    box: np.ndarray
    score: float
    detector: str
    keypoints: np.ndarray | None = None


# dlib's predictor was trained on dlib-hog boxes; MMOD boxes sit higher and are smaller. Median
# HOG box relative to the MMOD box on 186 LFW View 1 faces both found: centre +0.07 h lower,
# 1.09x the size (centre x: no shift). Mapping CNN boxes so cut the predictor's error on CNN
# boxes from 0.025 to 0.017 (NME against the HOG-box landmarks, 185 other LFW faces).
CNN_TO_HOG_BOX = (0.0, 0.07, 1.09)  # (dx, dy) of the centre in box sizes, scale


# BlazeFace's boxes likewise: median HOG box relative to the BlazeFace box on 498 LFW View 1 faces
# both found (every 10th file): centre +0.035 w right, +0.03 w lower, 0.95x the size.
BLAZE_TO_HOG_BOX = (0.035, 0.03, 0.95)
BLAZE_IMAGE_CROPS = (1.0, 2.0, 3.0)  # blazeface detector: square crops of this x the longer side, until one finds a face


def _cnn_to_hog_box(box: np.ndarray, mapping=CNN_TO_HOG_BOX) -> np.ndarray:
    dx, dy, s = mapping
    x, y, w, h = (float(v) for v in box)
    cx, cy = x + w / 2 + dx * w, y + h / 2 + dy * h
    return np.array([cx - w * s / 2, cy - h * s / 2, w * s, h * s], np.float32)


def _downscale(rgb: np.ndarray, max_side: int) -> tuple[np.ndarray, float]:
    """A copy whose longer side is <= max_side, and the scale applied (1.0: the image itself)."""
    h, w = rgb.shape[:2]
    if max_side <= 0 or max(h, w) <= max_side:
        return rgb, 1.0
    s = max_side / max(h, w)
    small = cv2.resize(rgb, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    return small, small.shape[1] / w


def _rect_to_box(left: float, top: float, right: float, bottom: float, scale: float) -> np.ndarray:
    """dlib's inclusive (l, t, r, b) on an image scaled by `scale` -> (x, y, w, h) on the full image."""
    # pixel edges scale, pixel centres do not: x_full + 0.5 = (x_small + 0.5) / scale
    x = (left + 0.5) / scale - 0.5
    y = (top + 0.5) / scale - 0.5
    return np.array([x, y, (right - left + 1) / scale, (bottom - top + 1) / scale], np.float32)


def detect_faces(rgb: np.ndarray, spec: DetectorSpec, models,
                 item_box: tuple[float, float, float, float] | None = None, box_scale: float = 1.0,
                 center_box_size: float = 0.4) -> list[Face]:
    """Faces found by one detector step on an RGB uint8 (H, W, 3) image.

    ``boxes`` returns the manifest box (scaled by `box_scale` about its centre) or nothing;
    ``center-box`` a centred square of `center_box_size` x the shorter side. ``file`` is handled
    by `FaceLandmarker` (it needs no pixels).
    """
    h, w = rgb.shape[:2]
    if spec.name == "dlib-hog":
        small, s = _downscale(rgb, spec.max_side)
        rects, scores, _ = models.hog.run(small, spec.upsample, spec.threshold)
        return [Face(_rect_to_box(r.left(), r.top(), r.right(), r.bottom(), s), float(sc), spec.label)
                for r, sc in zip(rects, scores)]
    if spec.name == "dlib-cnn":
        small, s = _downscale(rgb, spec.max_side)
        out = []
        for d in models.cnn(small, spec.upsample):
            if d.confidence >= spec.threshold:
                r = d.rect
                box = _rect_to_box(r.left(), r.top(), r.right(), r.bottom(), s)
                out.append(Face(_cnn_to_hog_box(box), float(d.confidence), spec.label))
        return out
    if spec.name == "blazeface":
        # the full-range model wants faces small in its input: a photo the face fills is padded
        for k in BLAZE_IMAGE_CROPS:
            dets = models.blazeface.detect_crop(rgb, (w / 2.0, h / 2.0), k * max(w, h))
            dets = [d for d in dets if d.score >= spec.threshold]
            if dets:
                return [Face(_cnn_to_hog_box(d.box, BLAZE_TO_HOG_BOX), d.score, spec.label, d.keypoints) for d in dets]
        return []
    if spec.name == "boxes":
        if item_box is None:
            return []
        x, y, bw, bh = (float(v) for v in item_box)
        if not (bw > 0 and bh > 0 and all(map(math.isfinite, (x, y, bw, bh)))):
            raise ItemError("bad_box", f"manifest face box {item_box} has no area")
        cx, cy = x + bw / 2, y + bh / 2
        bw, bh = bw * box_scale, bh * box_scale
        return [Face(np.array([cx - bw / 2, cy - bh / 2, bw, bh], np.float32), math.nan, spec.label)]
    if spec.name == "center-box":
        side = center_box_size * min(h, w)
        return [Face(np.array([(w - side) / 2, (h - side) / 2, side, side], np.float32), math.nan, spec.label)]
    raise ValueError(f"detect_faces: {spec.name!r} is not an image detector")


WEAK_SCORE_RATIO = 0.25  # largest/center ignore faces scoring under this fraction of the best


def select_faces(faces: list[Face], image_size: tuple[int, int], mode: str) -> list[Face]:
    """The face(s) to keep: ``largest`` box, the box nearest the image ``center``, or ``all``
    (largest first). `image_size` is (width, height)."""
    if not faces:
        return []
    by_area = sorted(faces, key=lambda f: -float(f.box[2] * f.box[3]))
    if mode == "all":
        return by_area
    # A detection scoring far below the best one in the same image is most likely a false
    # positive (the demo's shoulder patch: 0.05 against 1.57 for the face); never pick it.
    scores = np.array([f.score for f in by_area], np.float64)
    if np.isfinite(scores).all() and scores.max() > 0:
        by_area = [f for f in by_area if f.score >= WEAK_SCORE_RATIO * scores.max()]
    if mode == "largest":
        return by_area[:1]
    if mode == "center":
        c = np.array(image_size, np.float64) / 2.0
        return [min(by_area, key=lambda f: float(np.hypot(*(f.box[:2] + f.box[2:] / 2 - c))))]
    raise ValueError(f"unknown face selection {mode!r} (expected one of {', '.join(SELECT)})")


def box_of_points(points: np.ndarray) -> np.ndarray:
    """Tight (x, y, w, h) float32 box of (N, 2) points."""
    lo, hi = points.min(0), points.max(0)
    return np.array([lo[0], lo[1], hi[0] - lo[0], hi[1] - lo[1]], np.float32)

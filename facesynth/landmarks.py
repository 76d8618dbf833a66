"""`facesynth landmarks`: face detection and 68-point iBUG landmarks over a manifest.

Functional core (numpy in, numpy out):
- `DetectorSpec` one step of the detector chain (``dlib-hog``, ``dlib-cnn``, ``boxes``,
  ``file``, ``center-box``), `parse_chain` builds the chain from the config;
- `Models` the dlib models from the ``face-recognition-models`` package (loaded lazily, never
  downloaded);
- `detect_faces` one step on one image, `select_faces`, `predict_landmarks`;
- `FaceLandmarker.find` the whole chain for one image: the first step that finds a usable face
  wins, its name is recorded with every face.

Runner glue: `LandmarkStage` / `LandmarkWriter` write one ``landmarks-XXXXX.npz`` per shard (no
pickle) and, with ``--export pts``, ``<out>/pts/<key>.pts`` 300-W files. Later stages read any
landmarks output with `open_landmarks(path).get(key)`.

Coordinates are 0-based pixels of the image as decoded (EXIF orientation applied); boxes are
(x, y, w, h) in the same pixels.
"""

from __future__ import annotations

import base64
import dataclasses
import io as _io
import json
import math
import os
import re
import time
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from . import imageio, pts
from .config import Field, settings_class
from .digest import file_sha256
from .errors import ConfigError, ItemError
from .manifest import MANIFEST_FIELDS, Item, read_manifest
from .paths import safe_join, safe_relpath
from . import runner
from .runner import Result, ShardWriter, Stage

N_POINTS = 68
DETECTORS = ("dlib-hog", "dlib-cnn", "boxes", "file", "center-box")
SELECT = ("largest", "center", "all")
FACE_SEP = "#face"  # key of face i with select=all: "<item key>#face<i>"
SHARD_GLOB = "landmarks-*.npz"
OUTER_EYE_CORNERS = (36, 45)  # iBUG 68 indices (0-based) used to normalise errors


def _check_chain(value) -> str | None:
    try:
        parse_chain({"detector": "dlib-hog", "fallback": value})
    except ConfigError as e:
        return str(e)
    return None


def _nonneg(v) -> str | None:
    return None if v >= 0 else "must be >= 0"


SCHEMA = {
    "io": {
        **MANIFEST_FIELDS,
        "out": Field(None, str, "output folder (per-shard landmarks-XXXXX.npz, shards/ journals)", required=True),
        "export": Field("none", str, "also write <out>/pts/<key>.pts 300-W files (1-based) with 'pts'",
                        choices=("none", "pts")),
    },
    **imageio.IMAGE_SCHEMA,
    "landmarks": {
        "detector": Field("dlib-hog", str, "first detector of the chain", choices=DETECTORS),
        "upsample": Field(0, int, "times the first detector upsamples the image (finds faces smaller than "
                          "~80 px with dlib-hog; each step makes detection slower)",
                          check=lambda v: None if 0 <= v <= 4 else "must be in 0..4"),
        "threshold": Field(0.0, float, "score threshold of the first detector (dlib-hog adjust_threshold, "
                           "dlib-cnn minimum confidence); lower finds more faces and more false ones"),
        "detect_max_side": Field(800, int, "detect on a copy downscaled so its longer side is at most this "
                                 "(box mapped back; landmarks use full resolution); 0: never downscale",
                                 check=_nonneg),
        "fallback": Field([{"detector": "dlib-hog", "upsample": 1}, {"detector": "dlib-cnn", "max_side": 640}],
                          list, "detectors tried in order when the previous ones find no usable face: names or "
                          "mappings {detector, upsample, threshold, max_side}", check=_check_chain),
        "select": Field("largest", str, "which detected face: largest box, the one nearest the image centre, "
                        "or all (each face its own entry, key '<key>#face<i>', largest first)", choices=SELECT),
        "min_face_size": Field(20, int, "faces whose box is narrower than this (pixels) are ignored; an image "
                               "with only such faces fails as too_small", check=_nonneg),
        "min_image_size": Field(32, int, "images whose shorter side is below this (pixels) fail as too_small",
                                check=_nonneg),
        "box_scale": Field(1.0, float, "boxes detector: scale the manifest box about its centre before the "
                           "predictor (dlib's predictor expects dlib-hog-like boxes)",
                           check=lambda v: None if v > 0 else "must be > 0"),
        "center_box_size": Field(0.4, float, "center-box detector: side of the assumed centred face box as a "
                                 "fraction of the image's shorter side (only for centred crops such as LFW)",
                                 check=lambda v: None if 0 < v <= 1 else "must be in (0, 1]"),
        "file_format": Field("auto", str, "file detector: format of the per-item landmark files",
                             choices=("auto",) + pts.FORMATS),
        "file_base": Field("auto", (str, int), "file detector: coordinates are 0- or 1-based; auto: 1 for 300-W "
                           ".pts with a { } block, 0 for x y rows and CSV", choices=("auto", 0, 1)),
    },
}

LandmarksSettings = settings_class("landmarks", SCHEMA["landmarks"])


# --------------------------------------------------------------------------- detector chain

@dataclass(frozen=True)
class DetectorSpec:
    """One step of the detector chain.

    Attributes:
        name: one of DETECTORS.
        upsample: dlib upsampling steps (dlib-hog, dlib-cnn).
        threshold: dlib-hog ``adjust_threshold`` / dlib-cnn minimum confidence.
        max_side: detect on a copy whose longer side is at most this many pixels (0: full size).
    """

    name: str
    upsample: int = 0
    threshold: float = 0.0
    max_side: int = 800

    @property
    def label(self) -> str:
        """Short text recorded as the detector used, e.g. ``dlib-hog`` or ``dlib-hog+up1``."""
        return self.name + (f"+up{self.upsample}" if self.upsample else "")


_SPEC_KEYS = ("detector", "upsample", "threshold", "max_side")


def parse_chain(section: dict) -> list[DetectorSpec]:
    """The detector chain from a ``landmarks`` config section: the first detector, then `fallback`.

    Fallback entries are detector names or mappings ``{detector, upsample, threshold, max_side}``
    (unset: upsample 0, threshold 0.0, max_side = ``detect_max_side``). Raises ConfigError.
    """
    max_side = int(section.get("detect_max_side", 800))
    first = DetectorSpec(section.get("detector", "dlib-hog"), int(section.get("upsample", 0)),
                         float(section.get("threshold", 0.0)), max_side)
    chain = [first]
    fallback = section.get("fallback") or []
    if not isinstance(fallback, list):
        raise ConfigError("landmarks.fallback must be a list of detector names or mappings")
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
        chain.append(spec)
    for i, spec in enumerate(chain):
        where = "landmarks.detector" if i == 0 else f"landmarks.fallback[{i - 1}]"
        if spec.name not in DETECTORS:
            raise ConfigError(f"{where}: unknown detector {spec.name!r} (expected one of {', '.join(DETECTORS)})")
        if not 0 <= spec.upsample <= 4:
            raise ConfigError(f"{where}: upsample must be in 0..4, got {spec.upsample}")
        if spec.max_side < 0:
            raise ConfigError(f"{where}: max_side must be >= 0, got {spec.max_side}")
    return chain


# --------------------------------------------------------------------------- models

def model_paths() -> dict[str, Path]:
    """Paths of the dlib models shipped by the ``face-recognition-models`` package."""
    try:
        import face_recognition_models as frm
    except ImportError as e:
        raise ConfigError("the face-recognition-models package is missing (pip install "
                          f"face-recognition-models): {e}") from None
    return {"shape_predictor_68": Path(frm.pose_predictor_model_location()),
            "mmod_cnn": Path(frm.cnn_face_detector_model_location())}


class Models:
    """dlib's HOG detector, MMOD CNN detector and 68-point shape predictor, loaded on first use."""

    def __init__(self):
        self._hog = self._cnn = self._predictor = None

    @property
    def hog(self):
        if self._hog is None:
            import dlib

            self._hog = dlib.get_frontal_face_detector()
        return self._hog

    @property
    def cnn(self):
        if self._cnn is None:
            import dlib

            self._cnn = dlib.cnn_face_detection_model_v1(str(_existing(model_paths()["mmod_cnn"])))
        return self._cnn

    @property
    def predictor(self):
        if self._predictor is None:
            import dlib

            self._predictor = dlib.shape_predictor(str(_existing(model_paths()["shape_predictor_68"])))
        return self._predictor


def _existing(p: Path) -> Path:
    if not p.is_file():
        raise ConfigError(f"model file {p} is missing: reinstall face-recognition-models")
    return p


# --------------------------------------------------------------------------- detection

@dataclass
class Face:
    """A face box found by one detector step.

    Attributes:
        box: float32 (4,) x, y, w, h in pixels of the full image.
        score: detector score (dlib-hog SVM margin, dlib-cnn confidence), NaN when there is none
            (boxes, file, center-box).
        detector: label of the step that found it (`DetectorSpec.label`).
    """

    box: np.ndarray
    score: float
    detector: str


# dlib's predictor was trained on dlib-hog boxes; MMOD boxes sit higher and are smaller. Median
# HOG box relative to the MMOD box on 186 LFW View 1 faces both found: centre +0.07 h lower,
# 1.09x the size (centre x: no shift). Mapping CNN boxes so cut the predictor's error on CNN
# boxes from 0.025 to 0.017 (NME against the HOG-box landmarks, 185 other LFW faces).
CNN_TO_HOG_BOX = (0.0, 0.07, 1.09)  # (dx, dy) of the centre in box sizes, scale


def _cnn_to_hog_box(box: np.ndarray) -> np.ndarray:
    dx, dy, s = CNN_TO_HOG_BOX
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


def detect_faces(rgb: np.ndarray, spec: DetectorSpec, models: Models,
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


def _dlib_rect(box: np.ndarray):
    import dlib

    x, y, w, h = (float(v) for v in box)
    return dlib.rectangle(int(round(x)), int(round(y)), int(round(x + w - 1)), int(round(y + h - 1)))


def predict_landmarks(rgb: np.ndarray, box: np.ndarray, predictor) -> np.ndarray:
    """68 iBUG points (float32 (68, 2), 0-based x, y pixels) by dlib's predictor inside `box`."""
    shape = predictor(rgb, _dlib_rect(box))
    return np.array([(p.x, p.y) for p in shape.parts()], np.float32)


def box_of_points(points: np.ndarray) -> np.ndarray:
    """Tight (x, y, w, h) float32 box of (N, 2) points."""
    lo, hi = points.min(0), points.max(0)
    return np.array([lo[0], lo[1], hi[0] - lo[0], hi[1] - lo[1]], np.float32)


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
    """

    points: np.ndarray
    box: np.ndarray
    score: float
    detector: str
    face_index: int = 0
    n_faces: int = 1


class FaceLandmarker:
    """The detector chain + face selection + predictor for single images.

    Args:
        chain: detector steps tried in order until one finds a usable face.
        select: ``largest`` | ``center`` | ``all``.
        min_face_size: boxes narrower than this (pixels) are ignored.
        min_image_size: images with a shorter side below this fail as ``too_small``.
        box_scale, center_box_size: see `detect_faces`.
        file_format, file_base: how ``file`` reads per-item landmark files (`facesynth.pts`).
        models: shared `Models` (default: a new lazy set).
    """

    def __init__(self, chain: list[DetectorSpec], select: str = "largest", min_face_size: int = 20,
                 min_image_size: int = 32, box_scale: float = 1.0, center_box_size: float = 0.4,
                 file_format: str = "auto", file_base: int | str = "auto", models: Models | None = None):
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

    @classmethod
    def from_config(cls, section: dict, models: Models | None = None) -> "FaceLandmarker":
        """From a ``landmarks`` config section (missing keys take the schema defaults)."""
        s = LandmarksSettings.from_config(section).to_config()
        return cls(parse_chain(s), s["select"], s["min_face_size"], s["min_image_size"], s["box_scale"],
                   s["center_box_size"], s["file_format"], s["file_base"], models)

    @property
    def needs_pixels(self) -> bool:
        """False when the chain is only ``file`` (image size from the header suffices)."""
        return any(s.name != "file" for s in self.chain)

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
            ``bad_landmarks`` (the landmark file is missing or malformed).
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
                return [FaceLandmarks(p, box_of_points(p), math.nan, spec.label)]
            if rgb is None:
                raise ValueError(f"find: detector {spec.name} needs the image pixels")
            faces = detect_faces(rgb, spec, self.models, box, self.box_scale, self.center_box_size)
            usable = [f for f in faces if f.box[2] >= self.min_face_size]
            small += len(faces) - len(usable)
            chosen = select_faces(usable, image_size, self.select)
            if chosen:
                ranked = select_faces(usable, image_size, "all")
                return [FaceLandmarks(predict_landmarks(rgb, f.box, self.models.predictor), f.box, f.score,
                                      f.detector, next(i for i, g in enumerate(ranked) if g is f), len(usable))
                        for f in chosen]
        if small:
            raise ItemError("too_small", f"only faces narrower than landmarks.min_face_size = "
                            f"{self.min_face_size} px found (detectors tried: {', '.join(tried)})")
        if all(s.name == "file" for s in self.chain):
            raise ItemError("no_landmarks", "the manifest has no landmarks file for this item")
        raise ItemError("no_face", f"no face found (detectors tried: {', '.join(tried)})")


def nme(points: np.ndarray, truth: np.ndarray) -> float:
    """Mean point-to-point error of (68, 2) `points` over the outer-eye-corner distance of `truth`."""
    iod = float(np.linalg.norm(truth[OUTER_EYE_CORNERS[0]] - truth[OUTER_EYE_CORNERS[1]]))
    return float(np.mean(np.linalg.norm(points.astype(np.float64) - truth, axis=1)) / iod)


# --------------------------------------------------------------------------- runner stage

def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a, "<f4").tobytes()).decode("ascii")


def _unb64(s: str, shape: tuple[int, ...]) -> np.ndarray:
    return np.frombuffer(base64.b64decode(s), "<f4").reshape(shape).astype(np.float32)


def _num(v: float, nd: int) -> float | None:
    return None if v is None or not math.isfinite(v) else round(float(v), nd)


def face_key(item_key: str, face_index: int, select: str) -> str:
    """Key of a face entry: the item key, or ``<key>#face<i>`` with select=all."""
    return f"{item_key}{FACE_SEP}{face_index}" if select == "all" else item_key


class LandmarkStage(Stage):
    """Runner stage: one item -> its face(s) with 68 points, box, score, detector, image size.

    The journal record holds everything the shard file needs (points as base64 float32), so a
    killed shard resumes without redoing finished items.
    """

    name = "landmarks"

    def __init__(self, config: dict):
        super().__init__(config)
        section = LandmarksSettings.from_config(config.get("landmarks")).to_config()
        self.section = section
        self.limits = imageio.ImageSettings.from_config(config.get("image"))
        self.export = (config.get("io", {}).get("export") or "none")
        FaceLandmarker.from_config(section)  # reject a bad chain before any work starts
        self._landmarker: FaceLandmarker | None = None
        self._versions: dict | None = None

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_landmarker"] = None  # each worker loads its models itself (setup_worker)
        return d

    def setup_worker(self) -> None:
        self._landmarker = FaceLandmarker.from_config(self.section)
        self._landmarker.models.predictor  # load the 100 MB predictor once, before the first item

    def process(self, item: Item) -> Result:
        if self._landmarker is None:
            self.setup_worker()
        lm = self._landmarker
        if lm.needs_pixels:
            photo = imageio.read_image_scaled(item.path, self.limits)
            rgb = cv2.cvtColor(photo.image, cv2.COLOR_BGR2RGB)
            size = photo.size
            if photo.reduced:  # decoded reduced (image.max_decode_pixels): map in and out of it
                box = None if item.box is None else tuple(photo.box_to_decoded(item.box))
                faces = [_face_to_full(f, photo) for f in lm.find(rgb, None, box, item.landmarks)]
            else:
                faces = lm.find(rgb, size, item.box, item.landmarks)
        else:  # file-only chain: the header gives the size, no decoding needed
            size = _header_size(item.path, self.limits)
            faces = lm.find(None, size, item.box, item.landmarks)
        sel = self.section["select"]
        record = {
            "path": str(item.path),
            "image_size": [int(size[0]), int(size[1])],
            "faces": [{"key": face_key(item.key, f.face_index, sel), "face_index": f.face_index,
                       "n_faces": f.n_faces, "detector": f.detector, "score": _num(f.score, 4),
                       "box": [round(float(v), 3) for v in f.box], "points": _b64(f.points)}
                      for f in faces],
        }
        return Result(record)

    def output_key(self, item: Item) -> str | None:
        return safe_relpath(item.key) if self.export == "pts" else None  # only --export pts writes per item

    def make_writer(self, out_dir: Path, shard: int) -> "LandmarkWriter":
        return LandmarkWriter(Path(out_dir), shard, export_pts=self.export == "pts")

    def versions(self) -> dict:
        if self._versions is None:
            import dlib

            paths = model_paths()
            self._versions = {"dlib": dlib.__version__,
                              **{f"{k}_sha256": file_sha256(p) for k, p in paths.items() if p.is_file()}}
        return self._versions


def _face_to_full(face: FaceLandmarks, photo: imageio.DecodedImage) -> FaceLandmarks:
    """A face found on a reduced decode, in full-image pixels (``file`` points already are)."""
    if face.detector == "file":
        return face
    return dataclasses.replace(face, points=photo.to_full(face.points), box=photo.box_to_full(face.box))


def _header_size(path: Path, limits: imageio.ImageSettings) -> tuple[int, int]:
    data = imageio.read_regular_file(path, limits.max_bytes, "image")
    if not data:
        raise ItemError("empty_file", f"{path}: file is empty (0 bytes)")
    size = imageio.image_size(data)
    if size is None:  # no size in the header: decode_image says why
        img = imageio.decode_image(data, str(path), limits.max_pixels)
        return img.shape[1], img.shape[0]
    if size[0] * size[1] > limits.max_pixels:
        raise ItemError("too_large", f"{path}: {size[0]}x{size[1]} pixels exceeds the limit of {limits.max_pixels} "
                        "(image.max_pixels)")
    return size


def shard_file(out_dir: Path, shard: int) -> Path:
    return Path(out_dir) / f"landmarks-{shard:05d}.npz"


class LandmarkWriter(ShardWriter):
    """Writes ``landmarks-XXXXX.npz`` at shard close and, with export_pts, one .pts per face."""

    def __init__(self, out_dir: Path, shard: int, export_pts: bool = False):
        self.out_dir = out_dir
        self.shard = shard
        self.export_pts = export_pts

    def write(self, item: Item, result: Result) -> dict:
        if self.export_pts:
            for f in result.record["faces"]:
                p = safe_join(self.out_dir / "pts", f["key"] + ".pts")
                pts.write_points(p, _unb64(f["points"], (N_POINTS, 2)), "pts", base=1)
        return {}

    def close(self, records: list[dict]) -> None:
        from .io import atomic_write_bytes

        arrays = records_to_arrays(records)
        arrays["meta"] = np.array(json.dumps({"format": "facesynth-landmarks", "version": 1, "shard": self.shard,
                                              "written_at": time.strftime("%Y-%m-%dT%H:%M:%S%z")}))
        buf = _io.BytesIO()
        np.savez_compressed(buf, **arrays)
        atomic_write_bytes(shard_file(self.out_dir, self.shard), buf.getvalue())


def records_to_arrays(records: list[dict]) -> dict[str, np.ndarray]:
    """Journal records -> the columns of a shard file (one row per face).

    Columns: key, item_key, path (str); points float32 (N, 68, 2); box float32 (N, 4) x, y, w, h;
    score float32 (N,) (NaN: none); detector (str); image_size int32 (N, 2) width, height;
    face_index, n_faces int16 (N,).
    """
    rows = [(r, f) for r in records for f in r.get("faces", [])]
    n = len(rows)
    return {
        "key": np.array([f["key"] for _, f in rows], dtype=str).reshape(n),
        "item_key": np.array([r["key"] for r, _ in rows], dtype=str).reshape(n),
        "path": np.array([r.get("path", "") for r, _ in rows], dtype=str).reshape(n),
        "points": (np.stack([_unb64(f["points"], (N_POINTS, 2)) for _, f in rows])
                   if n else np.zeros((0, N_POINTS, 2), np.float32)),
        "box": np.array([f["box"] for _, f in rows], np.float32).reshape(n, 4),
        "score": np.array([math.nan if f.get("score") is None else f["score"] for _, f in rows],
                          np.float32).reshape(n),
        "detector": np.array([f["detector"] for _, f in rows], dtype=str).reshape(n),
        "image_size": np.array([r["image_size"] for r, _ in rows], np.int32).reshape(n, 2),
        "face_index": np.array([f.get("face_index", 0) for _, f in rows], np.int16).reshape(n),
        "n_faces": np.array([f.get("n_faces", 1) for _, f in rows], np.int16).reshape(n),
    }


# --------------------------------------------------------------------------- reading landmarks

_RECORD_FIELDS = ("item_key", "path", "box", "score", "detector", "image_size", "face_index", "n_faces")


class LandmarkStore:
    """Read-only landmarks by key, whatever produced them (see `open_landmarks`).

    `get(key)` -> float32 (68, 2) 0-based (x, y) pixels or None; `record(key)` -> dict with
    points, box, score, detector, image_size, ...; `failure(key)` -> {code, message} when the
    landmarks run recorded a failure for that item; `faces(item_key)` -> the keys of an item's
    faces (several with select=all).
    """

    def __init__(self, columns: dict[str, np.ndarray], sources: list[Path],
                 failures: dict[str, dict] | None = None):
        self.columns = columns
        self.sources = sources
        self._failures = failures or {}
        self._index = {k: i for i, k in enumerate(columns["key"].tolist())}
        self._by_item: dict[str, list[str]] = {}
        for k, ik in zip(columns["key"].tolist(), columns["item_key"].tolist()):
            self._by_item.setdefault(ik, []).append(k)

    def __len__(self) -> int:
        return len(self._index)

    def __contains__(self, key: str) -> bool:
        return key in self._index

    def keys(self) -> list[str]:
        return list(self._index)

    def get(self, key: str) -> np.ndarray | None:
        i = self._index.get(key)
        return None if i is None else self.columns["points"][i]

    def record(self, key: str) -> dict | None:
        i = self._index.get(key)
        if i is None:
            return None
        c = self.columns
        score = float(c["score"][i])
        return {"key": key, "points": c["points"][i], "item_key": str(c["item_key"][i]), "path": str(c["path"][i]),
                "box": c["box"][i].tolist(), "score": None if math.isnan(score) else round(score, 4),
                "detector": str(c["detector"][i]), "image_size": c["image_size"][i].tolist(),
                "face_index": int(c["face_index"][i]), "n_faces": int(c["n_faces"][i])}

    def faces(self, item_key: str) -> list[str]:
        return list(self._by_item.get(item_key, []))

    def failure(self, key: str) -> dict | None:
        return self._failures.get(key)

    def failures(self) -> dict[str, dict]:
        return dict(self._failures)


_NPZ_ERRORS = (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error)


def _journal_keys(folder: Path, shard: int | None) -> list[str]:
    """Item keys a landmarks run journaled for `shard` (to name the items of a lost shard file)."""
    if shard is None:
        return []
    return list(runner.latest_records(runner.read_journal(folder / "shards" / f"{runner.shard_name(shard)}.journal.jsonl")))


def _load_npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in ("key", "item_key", "path", "points", "box", "score", "detector", "image_size",
                                  "face_index", "n_faces")}


def _concat(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    if not parts:
        return records_to_arrays([])
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _planned_shards(folder: Path) -> int | None:
    try:
        return int(json.loads((folder / "shards" / "plan.json").read_text())["num_shards"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _read_failures(folder: Path) -> dict[str, dict]:
    out: dict[str, dict] = {}
    for p in sorted((folder / "shards").glob("shard-*.done.json")):
        try:
            for f in json.loads(p.read_text()).get("failures", []):
                out[f["key"]] = {"code": f.get("code"), "message": f.get("message")}
        except (OSError, ValueError, KeyError, TypeError):
            continue
    return out


def _point_files(folder: Path) -> Iterator[tuple[str, Path]]:
    for p in sorted(folder.rglob("*")):
        if p.suffix.lower() in (".pts", ".txt", ".csv") and p.is_file():
            yield str(p.relative_to(folder).with_suffix("").as_posix()), p


def open_landmarks(path: str | os.PathLike, base: int | str = "auto") -> LandmarkStore:
    """Open landmarks for later stages, whatever their source.

    `path` may be:
    - a ``facesynth landmarks`` output folder: every finished shard's ``landmarks-XXXXX.npz``
      (shards beyond the folder's current plan are ignored; failures come from the done files);
    - one such ``.npz`` file;
    - a folder of point files (``.pts``/``.txt``/``.csv``, any `facesynth.pts` format, e.g. the
      ``pts/`` export or a 300-W tree): key = path relative to the folder without extension;
      `base` says how those files count pixels (auto: 1 for 300-W .pts, else 0).
    Raises:
        FileNotFoundError: `path` does not exist or holds no landmarks.
    """
    p = Path(path)
    if p.is_file():
        try:
            return LandmarkStore(_load_npz(p), [p])
        except _NPZ_ERRORS as e:
            raise ConfigError(f"landmarks {p}: not a facesynth landmarks file ({type(e).__name__})") from None
    if not p.is_dir():
        raise FileNotFoundError(f"landmarks {p}: no such file or folder")
    files = sorted(f for f in p.glob(SHARD_GLOB) if f.is_file())
    if files:
        planned = _planned_shards(p)
        if planned is not None:
            files = [f for f in files if _shard_index(f) is not None and _shard_index(f) < planned]
        parts, seen = [], set()
        failures = _read_failures(p)
        for f in files:
            try:
                cols = _load_npz(f)
            except _NPZ_ERRORS as e:  # its items fail as bad_landmarks; the other shards serve
                why = (f"{f.name} is unreadable ({type(e).__name__}): rerun `facesynth landmarks` for shard "
                       f"{_shard_index(f)} with --overwrite")
                for key in _journal_keys(p, _shard_index(f)):
                    failures[key] = {"code": "bad_landmarks", "message": why}
                continue
            keep = np.array([k not in seen for k in cols["key"].tolist()], bool)
            seen.update(cols["key"].tolist())
            parts.append({k: v[keep] for k, v in cols.items()} if not keep.all() else cols)
        return LandmarkStore(_concat(parts), files, failures)
    point_files = list(_point_files(p))
    if not point_files:
        raise FileNotFoundError(f"landmarks {p}: no {SHARD_GLOB} shard files and no .pts/.txt/.csv point files")
    keys, pts_list, boxes, bad = [], [], [], {}
    for key, f in point_files:
        try:
            pt = pts.read_points(f, base=base, n_points=N_POINTS)
        except ItemError as e:  # one bad file (a stray README.txt) fails its own key only
            bad[key] = {"code": "bad_landmarks", "message": e.message}
            continue
        keys.append(key)
        pts_list.append(pt)
        boxes.append(box_of_points(pt))
    point_files = [(k, f) for k, f in point_files if k not in bad]
    n = len(keys)
    if not n:
        return LandmarkStore(records_to_arrays([]), [], bad)
    cols = {"key": np.array(keys, dtype=str), "item_key": np.array(keys, dtype=str),
            "path": np.array([str(f) for _, f in point_files], dtype=str),
            "points": np.stack(pts_list), "box": np.stack(boxes),
            "score": np.full(n, np.nan, np.float32), "detector": np.array(["file"] * n, dtype=str),
            "image_size": np.zeros((n, 2), np.int32), "face_index": np.zeros(n, np.int16),
            "n_faces": np.ones(n, np.int16)}
    return LandmarkStore(cols, [f for _, f in point_files], bad)


def _shard_index(f: Path) -> int | None:
    m = re.fullmatch(r"landmarks-(\d+)\.npz", f.name)
    return int(m.group(1)) if m else None


# --------------------------------------------------------------------------- command

def run(cfg: dict, progress: bool = True) -> dict:
    """`facesynth landmarks`: the whole command on an effective config; returns a summary dict."""
    items = read_manifest(cfg["io"]["manifest"], cfg["io"].get("root"))
    stage = LandmarkStage(cfg)
    out = Path(cfg["io"]["out"])
    summary = runner.run_job(stage, items, out, cfg.get("run", {}), progress=progress)
    detectors: dict[str, int] = {}
    for r in summary.records:
        for f in r.get("faces", []):
            detectors[f["detector"]] = detectors.get(f["detector"], 0) + 1
    return {**summary.to_dict(), "out": str(out), "faces_by_detector": detectors,
            "text": summary.text() + ("\nfaces by detector: " + ", ".join(f"{k} ({v})" for k, v in
                                                                          sorted(detectors.items()))
                                      if detectors else "")}

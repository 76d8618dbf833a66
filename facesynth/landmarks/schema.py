"""The ``landmarks`` config schema (one source for every default), `LandmarksSettings` generated
from it, and the stage's constants."""

from __future__ import annotations

from .. import imageio, pts
from ..config import Field, settings_class
from ..errors import ConfigError
from ..manifest import MANIFEST_FIELDS

N_POINTS = 68
DETECTORS = ("dlib-hog", "dlib-cnn", "blazeface", "boxes", "file", "center-box")
SELECT = ("largest", "center", "all")
PREDICTORS = ("auto", "dlib", "facemesh")
POSE_MODELS = ("facemesh", "none")
YAW_CUES = ("blazeface", "hog")
FACE_SEP = "#face"  # key of face i with select=all: "<item key>#face<i>"
SHARD_GLOB = "landmarks-*.npz"
OUTER_EYE_CORNERS = (36, 45)  # iBUG 68 indices (0-based) used to normalise errors


def _check_chain(value) -> str | None:
    from .detectors import parse_fallback

    try:
        parse_fallback(value, 0)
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
                           "dlib-cnn and blazeface minimum confidence); lower finds more faces and more false ones"),
        "detect_max_side": Field(800, int, "detect on a copy downscaled so its longer side is at most this "
                                 "(box mapped back; landmarks use full resolution); 0: never downscale",
                                 check=_nonneg),
        "fallback": Field([{"detector": "dlib-hog", "upsample": 1}, {"detector": "dlib-cnn", "max_side": 640},
                           {"detector": "dlib-cnn", "upsample": 1, "max_side": 320},
                           {"detector": "blazeface", "threshold": 0.6}],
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
        "predictor": Field("auto", str, "68 points from: auto (dlib's predictor for near-frontal faces, MediaPipe "
                           "FaceMesh's points fitted to the pose beyond landmarks.frontal_max_yaw), dlib (always; "
                           "faces the pose model calls turned too far fail as unreliable_landmarks), facemesh",
                           choices=PREDICTORS),
        "pose_model": Field("facemesh", str, "per-face pose and confidence from MediaPipe FaceMesh (a 2.4 MB model "
                            "fetched once, see README) with an image cue (yaw_cue); none: pose from the 68 "
                            "points alone (no large-pose path, no unreliable_landmarks gate)", choices=POSE_MODELS),
        "yaw_cue": Field("blazeface", str, "pose model: the image cue read beside FaceMesh for faces it under-turns "
                         "(beyond ~45 deg) or finds no face on: blazeface (the pose of MediaPipe BlazeFace's 6 "
                         "keypoints, eyes, nose, mouth, ear tragions; a 1.1 MB model fetched once, see README; the "
                         "HOG prior where it finds no face), hog (a HOG yaw prior shipped with facesynth)",
                         choices=YAW_CUES),
        "frontal_max_yaw": Field(45.0, float, "auto predictor: faces whose |yaw| is below this keep dlib's points",
                                 check=lambda v: None if 0 <= v <= 90 else "must be in 0..90"),
        "max_pose_disagreement": Field(15.0, float, "unreliable_landmarks when the pose model reads the face turned "
                                       "further than dlib's 68 points' own pose by more than this (degrees of yaw)",
                                       check=lambda v: None if v > 0 else "must be > 0"),
        "upright": Field(True, bool, "pose model: a face whose dlib and FaceMesh layouts disagree or read it rolled "
                         "35 deg or more is read again on the photo turned upright (quarter turns and the layouts' "
                         "own roll; a photo on its side or upside down, a head tilted far over), points mapped back"),
        "min_confidence": Field(0.3, float, "unreliable_landmarks when the pose confidence is below this (0..1; "
                                "0: never fail on confidence)",
                                check=lambda v: None if 0 <= v <= 1 else "must be in 0..1"),
    },
}


LandmarksSettings = settings_class("landmarks", SCHEMA["landmarks"])

"""The landmark stage's models: dlib's (from the ``face-recognition-models`` package, never
downloaded) and MediaPipe FaceMesh (`facemesh`), all loaded lazily."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ConfigError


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
    """The models of the landmarks stage, each loaded on first use (so a worker process loads
    its own; nothing is pickled): dlib's HOG detector, MMOD CNN detector and 68-point shape
    predictor (from face-recognition-models), MediaPipe FaceMesh and BlazeFace (`facemesh`,
    `blazeface`, fetched once into the cache, see `facesynth.model`) and the HOG yaw prior
    (`pose_prior`, shipped)."""

    def __init__(self):
        self._hog = self._cnn = self._predictor = self._facemesh = self._prior = self._blazeface = None

    def __getstate__(self):
        return {k: None for k in self.__dict__}  # never ship loaded models down a pipe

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

    @property
    def facemesh(self):
        if self._facemesh is None:
            from .facemesh import FaceMesh

            self._facemesh = FaceMesh.load()
        return self._facemesh

    @property
    def blazeface(self):
        if self._blazeface is None:
            from .blazeface import BlazeFace

            self._blazeface = BlazeFace.load()
        return self._blazeface

    @property
    def pose_prior(self):
        if self._prior is None:
            from .prior import PosePrior

            self._prior = PosePrior.load()
        return self._prior


def _existing(p: Path) -> Path:
    if not p.is_file():
        raise ConfigError(f"model file {p} is missing: reinstall face-recognition-models")
    return p


def _dlib_rect(box: np.ndarray):
    import dlib

    x, y, w, h = (float(v) for v in box)
    return dlib.rectangle(int(round(x)), int(round(y)), int(round(x + w - 1)), int(round(y + h - 1)))


def predict_landmarks(rgb: np.ndarray, box: np.ndarray, predictor) -> np.ndarray:
    """68 iBUG points (float32 (68, 2), 0-based x, y pixels) by dlib's predictor inside `box`."""
    shape = predictor(rgb, _dlib_rect(box))
    return np.array([(p.x, p.y) for p in shape.parts()], np.float32)

"""An image-based yaw estimate that reads faces up to full profile, where FaceMesh under-turns.

A softmax classifier over yaw bins (-90..90 in steps of 15 degrees) on HOG features of the
detector box's grey crop; the estimate is the probability-weighted mean bin. Trained by
``scripts/fit_pose_prior.py`` on facesynth's own renders of LFW View 1 (DevTrain people) at
known yaws 0..90, mirrored, with jitter of the box, resolution, contrast and image borders
(``data/pose_prior.npz``: a (features x bins) weight matrix, ~90 KB). It is made antisymmetric at
run time: half the difference of the crop's and its mirror's estimates, so a mirrored face reads
the opposite yaw exactly.
"""

from __future__ import annotations

import math
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from ..errors import ConfigError

CROP = 64          # HOG window (pixels)
CROP_SCALE = 1.4   # crop side = this x the (dlib-hog-like) box width, about the box centre
DATA = Path(__file__).with_name("data") / "pose_prior.npz"


@lru_cache(maxsize=1)
def _hog() -> cv2.HOGDescriptor:
    return cv2.HOGDescriptor((CROP, CROP), (16, 16), (8, 8), (8, 8), 9)


def face_crop(image: np.ndarray, box, scale: float = CROP_SCALE, shift=(0.0, 0.0), angle: float = 0.0) -> np.ndarray:
    """uint8 (CROP, CROP) grey crop about the centre of `box` (x, y, w, h), side `scale` x w;
    `shift` moves the centre by fractions of w, `angle` (degrees) turns the crop."""
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    x, y, w, h = (float(v) for v in box)
    cx, cy = x + w / 2 + shift[0] * w, y + h / 2 + shift[1] * w
    k = CROP / (scale * w)
    A = cv2.getRotationMatrix2D((cx, cy), angle, k)
    A[:, 2] += np.array([CROP / 2 - cx, CROP / 2 - cy])
    return cv2.warpAffine(gray, A, (CROP, CROP), flags=cv2.INTER_AREA, borderMode=cv2.BORDER_REPLICATE)


def features(crop: np.ndarray) -> np.ndarray:
    """float32 (F,) HOG features of a (CROP, CROP) grey crop (contrast-normalized first)."""
    c = cv2.equalizeHist(np.ascontiguousarray(crop, np.uint8))
    return _hog().compute(c).reshape(-1)


class PosePrior:
    """`yaw(image, box)` -> degrees (tables' convention: > 0 shows the subject's right cheek).

    Args:
        weights: float (F, K) per feature and yaw bin; bias: float (K,); yaws: float (K,) the
            bins' yaws (degrees).
    """

    def __init__(self, weights: np.ndarray, bias: np.ndarray, yaws: np.ndarray):
        self.weights = np.asarray(weights, np.float32)
        self.bias = np.asarray(bias, np.float32)
        self.yaws = np.asarray(yaws, np.float32)

    @classmethod
    def load(cls, path: Path = DATA) -> PosePrior:
        try:
            with np.load(path, allow_pickle=False) as z:
                return cls(z["weights"], z["bias"], z["yaws"])
        except (OSError, KeyError) as e:
            raise ConfigError(f"the pose prior {path} is missing or damaged ({e}): reinstall facesynth") from None

    def expected_yaw(self, feats: np.ndarray) -> np.ndarray:
        """float (N,) the mean yaw under the softmax of (N, F) features."""
        logits = np.atleast_2d(feats) @ self.weights + self.bias
        logits -= logits.max(1, keepdims=True)
        p = np.exp(logits)
        return (p @ self.yaws) / p.sum(1)

    def yaw(self, image: np.ndarray, box) -> float:
        crop = face_crop(image, box)
        a, b = self.expected_yaw(np.stack([features(crop), features(np.ascontiguousarray(crop[:, ::-1]))]))
        return float(0.5 * (a - b))


def yaw_error(a: float, b: float) -> float:
    return abs(math.remainder(a - b, 360.0))

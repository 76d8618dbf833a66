"""MediaPipe FaceMesh: 468 face points with depth from a 192 x 192 crop, run by LiteRT
(``ai-edge-litert``, one thread), and their mapping to the 68 iBUG points.

The model file (`facesynth.model.FACEMESH`) is fetched once into the cache (or read from the
mirror) and sha256-checked. `FaceMesh.fit` runs it twice per face as MediaPipe does: on a crop
from the detector box, then on a crop from the first pass's points (rotated upright). Points
come back in pixels of the full image; z is depth in the same pixel units, larger = farther.

The mapping to iBUG (``data/facemesh_ibug.npz``, made by ``scripts/fit_facemesh_ibug.py``) is
measured: each iBUG point is a fixed weighted sum of a few FaceMesh vertices, least-squares
fitted to dlib's points on 1,532 frontal LFW View 1 faces (held-out NME 0.039 against dlib);
the file also holds the 68 points' 3D reference shape in the model frame of the tables (mm)
for the pose fit (`facesynth.landmarks.pose`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from ..errors import ConfigError
from .litert import open_model

INPUT_SIZE = 192
BOX_CROP = 1.6     # first pass: crop side = this x the (dlib-hog-like) box width
POINTS_CROP = 1.5  # second pass: crop side = this x the first pass's points' extent (MediaPipe's ROI)
EYE_OUTER = (33, 263)  # FaceMesh vertices at the outer eye corners (image left, image right when frontal)
DATA = Path(__file__).with_name("data") / "facemesh_ibug.npz"


@dataclass
class MeshFit:
    """FaceMesh's answer for one face.

    Attributes:
        points: float64 (468, 3) x, y pixels of the full image, z depth (same units, larger
            = farther from the camera).
        score: the model's face-presence probability (0..1) on the final crop.
    """

    points: np.ndarray
    score: float

    def ibug(self) -> np.ndarray:
        """float64 (68, 3) iBUG points (x, y pixels, z depth) as the mapping's weighted sums."""
        return ibug_points(self.points)


@lru_cache(maxsize=1)
def ibug_mapping() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertex int (68, K), weight float64 (68, K), reference float64 (68, 3) mm, model frame)."""
    try:
        with np.load(DATA, allow_pickle=False) as z:
            return z["vertex"].astype(np.int64), z["weight"].astype(np.float64), z["reference"].astype(np.float64)
    except (OSError, KeyError) as e:
        raise ConfigError(f"the FaceMesh-to-iBUG mapping {DATA} is missing or damaged ({e}): reinstall facesynth")


def ibug_points(points468: np.ndarray) -> np.ndarray:
    vertex, weight, _ = ibug_mapping()
    return np.einsum("kj,kjc->kc", weight, np.asarray(points468, np.float64)[vertex])


def crop_matrix(center, side: float, angle: float, size: int = INPUT_SIZE) -> np.ndarray:
    """float64 (2, 3) affine map image -> crop: a square of `side` pixels about `center`,
    turned by `angle` radians (so a face rolled by `angle` comes out upright)."""
    c, s = math.cos(angle), math.sin(angle)
    k = size / side
    A = np.array([[c * k, s * k, 0.0], [-s * k, c * k, 0.0]])
    A[:, 2] = np.array([size / 2.0, size / 2.0]) - A[:, :2] @ np.asarray(center, np.float64)
    return A


def roi_from_points(points: np.ndarray, scale: float = POINTS_CROP) -> tuple[np.ndarray, float, float]:
    """(center, side, angle) of the crop around (N, >=2) FaceMesh points, upright by their eye line."""
    d = points[EYE_OUTER[1], :2] - points[EYE_OUTER[0], :2]
    angle = math.atan2(d[1], d[0])
    c, s = math.cos(angle), math.sin(angle)
    R = np.array([[c, s], [-s, c]])
    q = points[:, :2] @ R.T
    lo, hi = q.min(0), q.max(0)
    return R.T @ ((lo + hi) / 2), float(max(hi - lo) * scale), angle


class FaceMesh:
    """The FaceMesh interpreter (one per process; not thread-safe)."""

    def __init__(self, model_path: str | Path):
        self.interpreter, self._input, outputs = open_model(model_path, "landmarks.pose_model=facemesh")
        self._points, self._score = outputs[468 * 3], outputs[1]

    @classmethod
    def load(cls) -> FaceMesh:
        """From the model cache (fetched and verified on first use)."""
        from ..model import FACEMESH, fetch_file

        return cls(fetch_file(FACEMESH))

    def run(self, rgb: np.ndarray, center, side: float, angle: float = 0.0) -> MeshFit:
        """One pass on the crop (`crop_matrix`) of an RGB uint8 (H, W, 3) image."""
        A = crop_matrix(center, side, angle)
        crop = cv2.warpAffine(rgb, A, (INPUT_SIZE, INPUT_SIZE), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        self.interpreter.set_tensor(self._input, (crop.astype(np.float32) * (1.0 / 255.0))[None])
        self.interpreter.invoke()
        p = self.interpreter.get_tensor(self._points).reshape(468, 3).astype(np.float64)
        logit = float(self.interpreter.get_tensor(self._score).reshape(-1)[0])
        Ai = cv2.invertAffineTransform(A)
        xy = p[:, :2] @ Ai[:, :2].T + Ai[:, 2]
        z = p[:, 2] * (side / INPUT_SIZE)
        return MeshFit(np.column_stack([xy, z]), 1.0 / (1.0 + math.exp(-max(-50.0, min(50.0, logit)))))

    def fit(self, rgb: np.ndarray, box: np.ndarray, angle: float = 0.0) -> MeshFit:
        """FaceMesh on the face in `box` (x, y, w, h; dlib-hog-like), two passes.

        `rgb`: uint8 (H, W, 3) or gray (H, W). `angle`: roll guess (radians) for the first crop.
        """
        if rgb.ndim == 2:
            rgb = cv2.cvtColor(rgb, cv2.COLOR_GRAY2RGB)
        x, y, w, h = (float(v) for v in box)
        first = self.run(rgb, (x + w / 2, y + h / 2), BOX_CROP * w, angle)
        center, side, ang = roi_from_points(first.points)
        return self.run(rgb, center, side, ang)

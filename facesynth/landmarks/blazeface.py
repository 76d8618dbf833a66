"""MediaPipe BlazeFace (full range): a face box and 6 keypoints (both eyes, nose tip, mouth
centre, both ear tragions) that also holds on profiles, run by LiteRT on a crop about a face
box that another detector found.

The model file (`facesynth.model.BLAZEFACE`) is fetched once into the cache (or read from the
mirror) and sha256-checked. The full-range model is trained on faces that fill a small part of
its 192 x 192 input: `BlazeFace.around` runs it on a square crop of 3 x the box width about
the box centre (then 2.5, 4 and 2 x where it finds none), so a face that fills its photo (a
UMIST profile) is as small there as in the model's own data (run on the whole 92 x 112 photo,
it finds 2 % of UMIST's profiles at 75-90 degrees; on the 3 x crop, 92-100 %).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .litert import open_model

INPUT_SIZE = 192
GRID = 48                # full-range model: one anchor per cell of a 48 x 48 grid (stride 4)
CROPS = (3.0, 2.5, 4.0, 2.0)  # crop side / the detector box's width, tried in turn until one finds a face
MIN_SCORE = 0.5          # MediaPipe's own threshold for this model
KEYPOINTS = ("right_eye", "left_eye", "nose_tip", "mouth", "right_tragion", "left_tragion")  # the subject's sides


@dataclass
class BlazeDetection:
    """One BlazeFace detection, in pixels of the full image.

    Attributes:
        box: float64 (4,) x, y, w, h. score: 0..1.
        keypoints: float64 (6, 2) x, y in `KEYPOINTS` order.
    """

    box: np.ndarray
    score: float
    keypoints: np.ndarray


def _anchors() -> np.ndarray:
    g = (np.arange(GRID) + 0.5) / GRID
    ax, ay = np.meshgrid(g, g)
    return np.column_stack([ax.ravel(), ay.ravel()])


class BlazeFace:
    """The BlazeFace interpreter (one per process; not thread-safe)."""

    def __init__(self, model_path):
        self.interpreter, self._input, outputs = open_model(model_path, "BlazeFace")
        self._reg, self._cls = outputs[16], outputs[1]
        self._anchors = _anchors()

    @classmethod
    def load(cls) -> BlazeFace:
        """From the model cache (fetched and verified on first use)."""
        from ..model import BLAZEFACE, fetch_file

        return cls(fetch_file(BLAZEFACE))

    def detect_crop(self, rgb: np.ndarray, center, side: float) -> list[BlazeDetection]:
        """Detections (best first, overlaps removed) on the square crop of `side` pixels about
        `center` of an RGB uint8 (H, W, 3) or grey image (borders replicated)."""
        if rgb.ndim == 2:
            rgb = cv2.cvtColor(rgb, cv2.COLOR_GRAY2RGB)
        k = INPUT_SIZE / side
        A = np.array([[k, 0.0, INPUT_SIZE / 2 - k * center[0]], [0.0, k, INPUT_SIZE / 2 - k * center[1]]])
        crop = cv2.warpAffine(rgb, A, (INPUT_SIZE, INPUT_SIZE), flags=cv2.INTER_AREA if k < 1 else cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REPLICATE)
        self.interpreter.set_tensor(self._input, (crop.astype(np.float32) * (1 / 127.5) - 1.0)[None])
        self.interpreter.invoke()
        reg = self.interpreter.get_tensor(self._reg)[0].astype(np.float64)
        logit = self.interpreter.get_tensor(self._cls)[0, :, 0].astype(np.float64)
        score = 1.0 / (1.0 + np.exp(-np.clip(logit, -50, 50)))
        keep = np.flatnonzero(score >= MIN_SCORE)
        out: list[BlazeDetection] = []
        for i in keep[np.argsort(-score[keep])]:
            r = reg[i] / INPUT_SIZE
            c = r[:2] + self._anchors[i]
            wh = r[2:4]
            kp = r[4:16].reshape(6, 2) + self._anchors[i]
            to_image = lambda p: (np.asarray(p) * INPUT_SIZE - A[:, 2]) / k  # noqa: E731
            box = np.concatenate([to_image(c - wh / 2), wh * INPUT_SIZE / k])
            if all(_iou(box, o.box) < 0.3 for o in out):
                out.append(BlazeDetection(box, float(score[i]), to_image(kp)))
        return out

    def around(self, rgb: np.ndarray, box) -> BlazeDetection | None:
        """The detection nearest the centre of `box` (x, y, w, h) on a crop about it (`CROPS`
        x its size, the first that finds a face), or None when BlazeFace finds no face there."""
        x, y, w, h = (float(v) for v in box)
        c = np.array([x + w / 2, y + h / 2])
        for scale in CROPS:
            dets = self.detect_crop(rgb, c, scale * max(w, h))
            if dets:
                return min(dets, key=lambda d: float(np.hypot(*(d.box[:2] + d.box[2:] / 2 - c))) / max(w, 1e-9) - d.score)
        return None


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    x1, y1 = max(a[0], b[0]), max(a[1], b[1])
    x2, y2 = min(a[0] + a[2], b[0] + b[2]), min(a[1] + a[3], b[1] + b[3])
    inter = max(0.0, x2 - x1) * max(0.0, y2 - y1)
    return inter / max(a[2] * a[3] + b[2] * b[3] - inter, 1e-12)


def roi(det: BlazeDetection, scale: float = 1.5) -> tuple[np.ndarray, float, float]:
    """(center, side, angle) of MediaPipe's FaceMesh crop from a detection: the box centre,
    `scale` x its longer side, turned so the eye line is level."""
    d = det.keypoints[1] - det.keypoints[0]
    angle = math.atan2(d[1], d[0])
    return det.box[:2] + det.box[2:] / 2, float(max(det.box[2:]) * scale), angle

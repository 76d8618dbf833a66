"""Where the face is in an image (`FaceFinder`): the manifest's box when given (IJB-A style),
else dlib's HOG detector, else a centred square box. The centred fallback is what makes crops
work: a rendered 224x224 profile view has no detectable face but is framed the same way every
time, and an LFW crop whose face HOG misses still has it in the middle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

Box = tuple[float, float, float, float]  # x, y, w, h in pixels

FACE_MODES = ("auto", "detect", "box", "center")


def center_box(shape: tuple[int, ...], fraction: float) -> Box:
    """Square box of side `fraction` * min(H, W), centred in an image of `shape` (H, W, ...)."""
    h, w = shape[:2]
    side = fraction * min(h, w)
    return ((w - side) / 2.0, (h - side) / 2.0, side, side)


@dataclass
class FaceFinder:
    """Chooses the face box of an image: manifest box, HOG detection or centred box.

    Attributes mirror the ``embed`` config keys (upsample, select, center_box).
    """

    upsample: int = 1
    select: str = "largest"
    center_box: float = 0.45
    _detector: object = None

    def _detect(self, rgb: np.ndarray) -> Box | None:
        import dlib

        if self._detector is None:
            self._detector = dlib.get_frontal_face_detector()
        dets = self._detector(rgb, 0)  # ~4x cheaper than upsampling; enough for faces >= ~80 px
        if len(dets) == 0 and self.upsample > 0:
            dets = self._detector(rgb, self.upsample)
        if len(dets) == 0:
            return None
        boxes = np.array([[d.left(), d.top(), d.width(), d.height()] for d in dets], dtype=np.float64)
        if self.select == "center":
            h, w = rgb.shape[:2]
            c = boxes[:, :2] + boxes[:, 2:] / 2.0
            i = int(np.argmin(np.hypot(c[:, 0] - w / 2.0, c[:, 1] - h / 2.0)))
        else:
            i = int(np.argmax(boxes[:, 2] * boxes[:, 3]))
        return tuple(float(v) for v in boxes[i])

    def find(self, rgb: np.ndarray, box: Box | None, mode: str, center: float | None = None) -> tuple[Box, str]:
        """(box, how) with how in {"box", "hog", "center"}; `mode` is one of FACE_MODES;
        `center` overrides the centred box's fraction."""
        if mode not in FACE_MODES:
            raise ValueError(f"unknown face mode {mode!r}")
        if box is not None and mode in ("auto", "box"):
            return tuple(float(v) for v in box), "box"
        if mode in ("auto", "detect"):
            found = self._detect(rgb)
            if found is not None:
                return found, "hog"
        return center_box(rgb.shape, self.center_box if center is None else center), "center"

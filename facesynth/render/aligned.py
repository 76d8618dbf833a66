"""The in-plane aligned view (``render.aligned``): a similarity transform of the photo that puts
its landmarks on a reference layout measured on LFW; no 3D."""

from __future__ import annotations

import functools

import cv2
import numpy as np

from .. import ibug
from .source import Source
from .warp import INTERPOLATIONS, sample_cubic, to_uint8, uses_fused_sampler


def similarity_transform(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Least-squares similarity (rotation, uniform scale, translation; no reflection).

    Args: src, dst: float (N, 2) corresponding points. Returns float64 (2, 3) A with
    dst ~ A @ [x, y, 1].
    """
    s = np.asarray(src, np.float64)
    d = np.asarray(dst, np.float64)
    ms, md = s.mean(0), d.mean(0)
    s0, d0 = s - ms, d - md
    n = float((s0 * s0).sum())
    if n <= 0:
        raise ValueError("degenerate points for a similarity transform")
    a = float((s0 * d0).sum()) / n
    b = float((s0[:, 0] * d0[:, 1] - s0[:, 1] * d0[:, 0]).sum()) / n
    A = np.array([[a, -b], [b, a]])
    return np.hstack([A, (md - A @ ms)[:, None]])


def reference_points(size: int, scale: float = 1.0, layout: np.ndarray = ibug.REFERENCE_LAYOUT) -> np.ndarray:
    """float64 (68, 2): the reference layout in pixels of a `size` x `size` aligned image,
    zoomed by `scale` about the image centre (scale > 1: tighter crop)."""
    L = (np.asarray(layout, np.float64) - 0.5) * scale + 0.5
    return L * size - 0.5


def align_inplane(source: Source, landmarks2d: np.ndarray, size: int = 224, scale: float = 1.0,
                  interpolation: str = "cubic", points=ibug.INNER_FACE,
                  layout: np.ndarray = ibug.REFERENCE_LAYOUT, kernel: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """In-plane aligned view: similarity transform of the landmarks to the reference layout.

    Args:
        source: the prepared input; landmarks2d: float (68, 2) in the original image's pixels.
        size: output side (px); scale: zoom of the layout (see `reference_points`).
        points: landmark indices used for the fit (default: all but the pose-dependent jaw).
        kernel: as in `render_view` (the aligned view is a warp of a pixel grid).
    Returns:
        (uint8 (size, size, 3) image, float64 (2, 3) transform original image -> output).
    """
    ref = reference_points(size, scale, layout)
    L = np.asarray(landmarks2d, np.float64)
    ok = np.asarray(points)[np.isfinite(L[points]).all(1)]
    A = similarity_transform(L[ok], ref[ok])
    # where the output's corners come from: an affine map's samples are inside their hull
    Ai = cv2.invertAffineTransform(A)
    if uses_fused_sampler(kernel, interpolation, source):
        # output pixel (x, y, 0) -> photo pixel Ai [x y 1]: a 3x4 matrix whose z column is 0
        M = np.zeros((3, 4))
        M[:2, [0, 1, 3]] = Ai
        M[2, 3] = 1.0
        return sample_cubic(source, _pixel_points(size), M), A
    corners = np.array([[-1, -1, 1], [size, -1, 1], [-1, size, 1], [size, size, 1]], np.float64) @ Ai.T
    if source.inside(corners.min(0), corners.max(0)):
        res = cv2.warpAffine(source.base, A, (size, size), flags=INTERPOLATIONS[interpolation],
                             borderMode=cv2.BORDER_REPLICATE)
    else:
        Ap = A.copy()
        Ap[:, 2] -= A[:, :2] @ np.array([source.pad, source.pad], np.float64)  # from the padded frame
        res = cv2.warpAffine(source.image, Ap, (size, size), flags=INTERPOLATIONS[interpolation],
                             borderMode=source.border, borderValue=source.border_value)
    return to_uint8(res), A


@functools.lru_cache(maxsize=4)
def _pixel_points(size: int) -> np.ndarray:
    """float32 (3, size, size) planes x, y, 0 of every pixel of a size x size image (read-only)."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    g = np.ascontiguousarray(np.stack([xx, yy, np.zeros_like(xx)]))
    g.flags.writeable = False
    return g


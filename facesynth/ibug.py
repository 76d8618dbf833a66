"""The 68-point iBUG / 300-W landmark markup: index groups, the left/right flip permutation,
and a reference layout for in-plane (similarity) alignment.

Indices are 0-based (the 300-W ``.pts`` files and ``ibug_to_sfm.txt`` count from 1).
"Right" and "left" are the subject's: the subject's right eye (36-41) is on the image's left
in a frontal photo.
"""

from __future__ import annotations

import math

import numpy as np

N_LANDMARKS = 68

JAW = np.arange(0, 17)
RIGHT_BROW = np.arange(17, 22)
LEFT_BROW = np.arange(22, 27)
NOSE_BRIDGE = np.arange(27, 31)
NOSE_BASE = np.arange(31, 36)
NOSE = np.arange(27, 36)
RIGHT_EYE = np.arange(36, 42)
LEFT_EYE = np.arange(42, 48)
EYES = np.arange(36, 48)
BROWS = np.arange(17, 27)
OUTER_MOUTH = np.arange(48, 60)
INNER_MOUTH = np.arange(60, 68)
MOUTH = np.arange(48, 68)
INNER_FACE = np.arange(17, 68)  # everything but the jaw contour (which slides with pose)

RIGHT_EYE_OUTER, LEFT_EYE_OUTER = 36, 45  # inter-ocular distance is measured between these
NOSE_TIP = 30
CHIN = 8


def _flip_permutation() -> np.ndarray:
    """Index map such that ``mirrored = flip_x(points)[FLIP_PERMUTATION]`` keeps semantics."""
    pairs = [(i, 16 - i) for i in range(8)]                      # jaw contour around the chin (8)
    pairs += [(17 + i, 26 - i) for i in range(5)]                # brows, outer to inner
    pairs += [(31, 35), (32, 34)]                                # nostrils (27-30, 33 on the midline)
    pairs += [(36, 45), (37, 44), (38, 43), (39, 42), (40, 47), (41, 46)]   # eyes
    pairs += [(48, 54), (49, 53), (50, 52), (55, 59), (56, 58)]  # outer lip (51, 57 on the midline)
    pairs += [(60, 64), (61, 63), (65, 67)]                      # inner lip (62, 66 on the midline)
    perm = np.arange(N_LANDMARKS)
    for a, b in pairs:
        perm[a], perm[b] = b, a
    return perm


FLIP_PERMUTATION = _flip_permutation()


def flip_landmarks(points: np.ndarray, width: int) -> np.ndarray:
    """Landmarks of the horizontally mirrored image.

    Args:
        points: float (68, 2) pixel coordinates (x, y), pixel centres at integers.
        width: image width in pixels.
    Returns:
        float32 (68, 2): x -> width - 1 - x, rows permuted so index i still means the same
        facial point (e.g. 36 is again the subject's right outer eye corner).
    """
    p = np.asarray(points, np.float32)
    out = np.empty_like(p)
    out[:, 0] = (width - 1) - p[:, 0]
    out[:, 1] = p[:, 1]
    return out[FLIP_PERMUTATION]


def interocular(points: np.ndarray) -> float:
    """Distance (pixels) between the outer eye corners 36 and 45 of (68, 2) points."""
    p = np.asarray(points)
    return math.dist(p[LEFT_EYE_OUTER].tolist(), p[RIGHT_EYE_OUTER].tolist())


# Reference layout for in-plane alignment, in units of the aligned image's side (x right,
# y down; a pixel centre i sits at (i + 0.5) / side). Measured: the generalized-Procrustes mean
# of dlib's 68 landmarks on 2,487 LFW deep-funneled images (250 x 250; frame of the raw mean
# kept), then made left/right symmetric (averaged with its mirror through FLIP_PERMUTATION),
# so it is upright and centred. Inter-ocular (outer corners) distance 0.226.
REFERENCE_LAYOUT = np.array([
    [0.3065, 0.4616], [0.3081, 0.5123], [0.3128, 0.5630], [0.3220, 0.6130],
    [0.3402, 0.6600], [0.3695, 0.7016], [0.4071, 0.7360], [0.4504, 0.7634],
    [0.5000, 0.7714], [0.5496, 0.7634], [0.5929, 0.7360], [0.6305, 0.7016],
    [0.6598, 0.6600], [0.6780, 0.6130], [0.6872, 0.5630], [0.6919, 0.5123],
    [0.6935, 0.4616], [0.3485, 0.4230], [0.3709, 0.4012], [0.4033, 0.3935],
    [0.4374, 0.3973], [0.4693, 0.4099], [0.5307, 0.4099], [0.5626, 0.3973],
    [0.5967, 0.3935], [0.6291, 0.4012], [0.6515, 0.4230], [0.5000, 0.4475],
    [0.5000, 0.4792], [0.5000, 0.5109], [0.5000, 0.5437], [0.4621, 0.5673],
    [0.4801, 0.5744], [0.5000, 0.5804], [0.5199, 0.5744], [0.5379, 0.5673],
    [0.3868, 0.4553], [0.4066, 0.4437], [0.4301, 0.4437], [0.4508, 0.4580],
    [0.4287, 0.4622], [0.4058, 0.4623], [0.5492, 0.4580], [0.5699, 0.4437],
    [0.5934, 0.4437], [0.6132, 0.4553], [0.5942, 0.4623], [0.5713, 0.4622],
    [0.4254, 0.6335], [0.4520, 0.6194], [0.4796, 0.6134], [0.5000, 0.6179],
    [0.5204, 0.6134], [0.5480, 0.6194], [0.5746, 0.6335], [0.5490, 0.6599],
    [0.5219, 0.6712], [0.5000, 0.6733], [0.4781, 0.6712], [0.4510, 0.6599],
    [0.4368, 0.6343], [0.4795, 0.6291], [0.5000, 0.6309], [0.5205, 0.6291],
    [0.5632, 0.6343], [0.5209, 0.6473], [0.5000, 0.6498], [0.4791, 0.6473],
], np.float32)

"""A tiny synthetic generic face for tests: an ellipsoidal face patch with a nose bump and
made-up landmark vertices, shaped and placed like the Surrey Face Model (mm, y up, face towards
+z) so it bakes with the same default framing — no model download needed.
"""

from __future__ import annotations

import numpy as np

from facesynth.bake import scene_from_shape
from facesynth.model import N_LANDMARKS, FaceShape

SYNTHETIC_SOURCE = "synthetic-ellipsoid-v1"

# (x, y) of the 68 iBUG landmarks on the synthetic face (mm); None = no fixed vertex
# (the jaw contour and the inner mouth corners, as in the SFM).
_LANDMARK_XY: list[tuple[float, float] | None] = (
    [None] * 8 + [(0.0, -74.0)] + [None] * 8
    + [(-55, 45), (-45, 50), (-34, 52), (-23, 50), (-12, 46)]              # right brow 18-22
    + [(12, 46), (23, 50), (34, 52), (45, 50), (55, 45)]                   # left brow 23-27
    + [(0, 34), (0, 24), (0, 14), (0, 3)]                                  # nose bridge 28-31
    + [(-13, -8), (-6.5, -10), (0, -11), (6.5, -10), (13, -8)]             # nose base 32-36
    + [(-45, 32), (-38, 36), (-28, 36), (-19, 32), (-28, 28), (-38, 28)]   # right eye 37-42
    + [(19, 32), (28, 36), (38, 36), (45, 32), (38, 28), (28, 28)]         # left eye 43-48
    + [(-25, -38), (-16, -33), (-7, -31), (0, -31.5), (7, -31), (16, -33),
       (25, -38), (16, -44), (7, -47), (0, -47.5), (-7, -47), (-16, -44)]  # outer lip 49-60
    + [None, (-8, -36), (0, -36.5), (8, -36), None, (8, -40), (0, -40.5), (-8, -40)]  # inner lip 61-68
)


def synthetic_face(rings: int = 36, sectors: int = 96, index: int = 0) -> FaceShape:
    """An open face surface: the front of an ellipsoid over an elliptic footprint, plus a nose.

    Returns a `model.FaceShape` with ~rings*sectors vertices and landmark vertices chosen as
    the nearest vertices to `_LANDMARK_XY`.
    """
    ax, ay, az = 73.0, 140.0, 100.0  # ellipsoid semi-axes
    cy, cz = 10.0, -105.0           # ellipsoid centre (x = 0)
    fx, fy = 72.0, 88.0             # footprint semi-axes (face outline)
    r = np.linspace(0, 1, rings + 1)[1:]
    phi = np.arange(sectors) * (2 * np.pi / sectors)
    rr, pp = np.meshgrid(r, phi, indexing="ij")
    x = np.concatenate([[0.0], (fx * rr * np.cos(pp)).ravel()])
    y = np.concatenate([[cy], (cy + fy * rr * np.sin(pp)).ravel()])
    s = np.clip(1 - (x / ax) ** 2 - ((y - cy) / ay) ** 2, 0, None)
    # a nose: a Gaussian ridge that ends sharply below its tip at (0, 3)
    below = np.clip(-(y - 3.0), 0, None) / 12.0
    nose = 24.0 * np.exp(-(x ** 2 / (2 * 8.0 ** 2) + (y - 3.0) ** 2 / (2 * 16.0 ** 2)) - below)
    z = cz + az * np.sqrt(s) + nose
    V = np.stack([x, y, z], 1)
    # centre fan, then quads between rings; (x, y) counter-clockwise -> normals towards +z
    j = np.arange(sectors)
    faces = [np.stack([np.zeros(sectors, int), 1 + j, 1 + (j + 1) % sectors], 1)]
    for i in range(rings - 1):
        a = 1 + i * sectors + j
        b = 1 + i * sectors + (j + 1) % sectors
        faces += [np.stack([a, a + sectors, b], 1), np.stack([b, a + sectors, b + sectors], 1)]
    F = np.vstack(faces).astype(np.int64)
    lv = np.full(N_LANDMARKS, -1, np.int64)
    for k, xy in enumerate(_LANDMARK_XY):
        if xy is not None:
            lv[k] = int(np.argmin((x - xy[0]) ** 2 + (y - xy[1]) ** 2))
    return FaceShape(vertices=V, faces=F, landmark_vertices=lv, index=index, source=SYNTHETIC_SOURCE,
                     name="synthetic ellipsoid")


def synthetic_scene(context: str = "head+background", ears: bool = True):
    """`bake.Scene` of the synthetic face (stitched into the generic head with background
    planes, or alone with ``context="face"``); builds in well under a second."""
    return scene_from_shape(synthetic_face(), context=context, ears=ears)[0]


def pan_rotation(degrees: float) -> np.ndarray:
    """float64 (3, 3): a camera's turn in place about its own vertical axis (camera frame). A
    camera R, t turned so (Q R, Q t) sees the same face off the image centre; in the image that
    is the homography K Q K^-1."""
    a = np.radians(degrees)
    return np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])

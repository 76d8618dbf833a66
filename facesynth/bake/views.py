"""Target views of the bake: the camera and angle conventions every table follows.

Conventions
-----------
Model frame: millimetres, y up, face looking towards +z, the subject's right at -x.
Camera: OpenCV pinhole (x right, y down, z forward), pixel centres at integer coordinates,
so pixel (row i, column j) is the point (x=j, y=i); ``K[R|t]`` maps a model point X to the
camera point ``R X + t``.

Angles (degrees), identical to `facesynth.camera.rotation_from_angles` so that a PnP fit of
an input photo and a baked table speak the same language::

    R = diag(1, -1, -1) @ Rz(roll) @ Rx(pitch) @ Ry(yaw)

* yaw > 0: the head turns about its vertical axis so that the nose points towards the image's
  right — the subject turns to their own left and shows their RIGHT cheek (iBUG jaw points
  1-8, right eye 37-42 stay visible; the left eye 43-48 is the far side). The default poses
  are yaw 0, 22, 40, 55, 75 at pitch 0: one side only; render mirrors inputs to that side.
* pitch > 0: the nose points down in the image (the face looks down).
* roll > 0: the head turns counter-clockwise in the image.
Tables are named by these angles (`tables.table_name`): ``shape03_yaw40_pitch00``.

Framing: every view orbits the same model point ``ViewSpec.center`` (the centroid of the SFM
mean's inner-face landmarks, near the bridge of the nose) at the same ``distance``; the
optical axis passes through it and it projects to the principal point. So the face is centred
and has the same scale (focal / distance pixels per mm at that depth) in every view of every
shape; only the pose changes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# The orbit centre: centroid of the inner-face landmarks (iBUG 18-68) of the SFM mean shape.
DEFAULT_CENTER = (0.0, 6.0, -22.0)
_R_FRONT = np.diag([1.0, -1.0, -1.0])  # frontal view: model axes -> OpenCV camera axes


@dataclass(frozen=True)
class ViewSpec:
    """Target image and camera framing shared by all views of a bake.

    Attributes:
        size: (height, width) in pixels.
        focal: focal length in pixels (fx = fy).
        principal_point: (cx, cy) in pixels; None = image centre ((W-1)/2, (H-1)/2).
        distance: mm from the camera centre to `center`.
        center: model point (mm) the camera orbits and looks at.
    """

    size: tuple[int, int] = (224, 224)
    focal: float = 750.0
    principal_point: tuple[float, float] | None = None
    distance: float = 1000.0
    center: tuple[float, float, float] = DEFAULT_CENTER

    @property
    def K(self) -> np.ndarray:
        """float64 (3, 3) intrinsics."""
        h, w = self.size
        cx, cy = self.principal_point if self.principal_point is not None else ((w - 1) / 2.0, (h - 1) / 2.0)
        return np.array([[self.focal, 0.0, cx], [0.0, self.focal, cy], [0.0, 0.0, 1.0]])


def pose_rotation(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """float64 (3, 3) model -> camera rotation of a pose in degrees (see module docstring)."""
    y, p, r = np.radians([yaw, pitch, roll])
    cy, sy, cp, sp, cr, sr = np.cos(y), np.sin(y), np.cos(p), np.sin(p), np.cos(r), np.sin(r)
    Ry = np.array([[cy, 0, sy], [0, 1.0, 0], [-sy, 0, cy]])
    Rx = np.array([[1.0, 0, 0], [0, cp, -sp], [0, sp, cp]])
    Rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1.0]])
    return _R_FRONT @ Rz @ Rx @ Ry


def target_camera(yaw: float, pitch: float, roll: float,
                  view: ViewSpec = ViewSpec()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K, R, t) of a target view: float64 (3, 3), (3, 3), (3,).

    The camera looks at ``view.center`` from ``view.distance`` mm: ``R @ center + t = (0, 0,
    distance)``, so the centre projects to the principal point.
    """
    R = pose_rotation(yaw, pitch, roll)
    t = np.array([0.0, 0.0, float(view.distance)]) - R @ np.asarray(view.center, np.float64)
    return view.K, R, t


def pixel_rays(K: np.ndarray, R: np.ndarray, t: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre (3,) and unit ray directions (H*W, 3) in the model frame, row-major."""
    h, w = size
    jj, ii = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pix = np.stack([jj.ravel(), ii.ravel(), np.ones(h * w)], 1)
    d_cam = pix @ np.linalg.inv(K).T
    d = d_cam @ R  # R^T d_cam, row-wise
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return -R.T @ t, d

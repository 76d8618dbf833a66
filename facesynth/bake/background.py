"""The background of each baked view: a back plane through the head, and a side plane for
strongly turned views (see `Background`).

All coordinates: millimetres, model frame (y up, face towards +z).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..tables import REGION_BACK_PLANE, REGION_SIDE_PLANE

PLANE_EXTENT = 2500.0  # mm; large enough to fill the frame of every default view
BACK_GAP = 20.0  # mm between the back of the face and the back plane (~12.5 cm behind the nose tip)
SIDE_FROM_YAW = 60.0  # degrees: views turned at least this far get the side plane


@dataclass(frozen=True)
class Background:
    """The background of a view: a back plane through the head and, for strongly turned views,
    a side plane folded forward from it.

    The back plane z = `z` faces +z, parallel to the frontal image plane, just behind the face
    and through the head, a little behind its widest section (as the paper's own tables have
    it): a frontal photo sees it face-on, so its own background is resampled without
    stretching; and the head meets it where the head is (nearly) widest, so what a turned view
    shows beside the head is what the photo shows beside it, never a part of the plane that the
    head hides in the photo (a second copy of the head's edge). Views turned by |yaw| >=
    `side_from` would meet the back plane at a grazing angle in front of the face; for them
    the plane folds forward along a vertical line `gap` mm beyond the head, at half the view's
    yaw, so that the photo and the view see that side plane equally foreshortened (no
    streaks). A side plane perpendicular to the back plane (edge-on to a frontal photo) would
    sample one thin column of the photo.

    Attributes: z: depth of the back plane (mm); bounds: float (2, 3) min/max corner of the
    head; extent: mm the planes reach beyond the head; side_from: degrees; gap: mm.
    """

    z: float
    bounds: np.ndarray
    extent: float = PLANE_EXTENT
    side_from: float = SIDE_FROM_YAW
    gap: float = 10.0

    def planes(self, yaw: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vertices (N, 3), faces (M, 3) and regions (M,) uint8 of the background of a view of
        this yaw (degrees; the side plane goes on the far side: +x for yaw > 0)."""
        lo, hi = np.asarray(self.bounds, np.float64)
        E, zb = self.extent, self.z
        y0, y1 = lo[1] - E, hi[1] + E
        x0, x1 = lo[0] - E, hi[0] + E
        side = abs(yaw) >= self.side_from
        if side:  # the back plane stops at the fold
            if yaw > 0:
                x1 = hi[0] + self.gap
            else:
                x0 = lo[0] - self.gap
        V = [[x0, y0, zb], [x1, y0, zb], [x1, y1, zb], [x0, y1, zb]]
        F = [[0, 1, 2], [0, 2, 3]]
        R = [REGION_BACK_PLANE] * 2
        if side:
            beta = np.radians(0.5 * abs(yaw))
            sgn = 1.0 if yaw > 0 else -1.0
            xf = x1 if yaw > 0 else x0
            far = [xf + sgn * E * np.cos(beta), zb + E * np.sin(beta)]
            V += [[xf, y0, zb], [far[0], y0, far[1]], [far[0], y1, far[1]], [xf, y1, zb]]
            F += [[4, 5, 6], [4, 6, 7]] if yaw > 0 else [[4, 6, 5], [4, 7, 6]]
            R += [REGION_SIDE_PLANE] * 2
        return np.array(V, np.float64), np.array(F, np.int64), np.array(R, np.uint8)

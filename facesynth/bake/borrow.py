"""The side of the head a turned view shows behind the face (issue 13): points that a frontal
photo sees edge-on, replaced by points it sees well (``bake.head_side``).

A table's U need not be where its rays hit: render projects each pixel's point into the photo
and samples there, so a point the photo sees well can stand in for one it sees edge-on. A
turned view shows the side of the head behind the face (hair, temple, the ear's place); a
near-frontal photo — most photos, and every photo after render's mirroring is turned towards
the side the view shows — sees that side as a thin strip along the head's outline, so the true
points stretch a few photo pixels over tens of view pixels (the horizontal smear of hair and
skull) and, near the outline, reach points hidden behind the head (a fold: a second contour).

`even_head_side` keeps each pixel's row and spreads the frontal view's band between the head's
outline and the face evenly over the view's band between the head's outline and the face, so
the strip is stretched 2-3x everywhere instead of ~8x at the outline, and never folds; the
borrowed points are the head points the frontal view (same shape, same framing: `frontal_view`)
sees there, blended with the true points by the option's weight and faded in from the rows
where the face begins and ends (no seam in the hair above and below).

All coordinates: millimetres, model frame; images (H, W) row-major, pixel centres at integers.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..tables import REGION_FACE, REGION_HEAD
from .mesh import smoothstep
from .views import ViewSpec, pixel_rays, target_camera

FEATHER_ROWS = 24  # rows over which `even_head_side` fades in below the top and above the bottom face row


@dataclass
class FrontalView:
    """What the frontal camera (yaw, pitch, roll 0; same framing) sees of a scene.

    Attributes: region: uint8 (H, W); U: float64 (H, W, 3) its points (NaN: nothing); K, R, t:
    its camera."""

    region: np.ndarray
    U: np.ndarray
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray


def frontal_view(scene, view: ViewSpec) -> FrontalView:
    """The scene's `FrontalView` (cast once per scene and framing)."""
    from .scene import first_hits

    base = scene._base or scene
    key = ("frontal", view)
    if key not in base._views:
        front = base.for_yaw(0.0)
        K, R, t = target_camera(0.0, 0.0, 0.0, view)
        C, d = pixel_rays(K, R, t, view.size)
        tri, dist = first_hits(front, C, d)
        h, w = view.size
        region = np.where(tri >= 0, front.tri_region[np.maximum(tri, 0)], 0).astype(np.uint8)
        U = np.where((tri >= 0)[:, None], C + d * np.where(np.isfinite(dist), dist, 0.0)[:, None], np.nan)
        base._views[key] = FrontalView(region.reshape(h, w), U.reshape(h, w, 3), K, R, t)
    return base._views[key]


def even_head_side(region: np.ndarray, U: np.ndarray, front: FrontalView, weight: float,
                   left: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(bool (H, W) changed pixels, float64 (N, 3) their new points): in each row with face in
    both views, the view's head pixels between the head's outline and the face (on the `left`
    of the face: a view with yaw > 0; else the right) take the point the frontal view sees at
    the same fraction of its own band, blended with the true point by `weight` (0..1)."""
    H, W = region.shape
    if not left:
        ch, pts = even_head_side(region[:, ::-1], U[:, ::-1], FrontalView(
            front.region[:, ::-1], front.U[:, ::-1], front.K, front.R, front.t), weight, True)
        full = np.zeros((H, W, 3))
        full[ch] = pts
        ch, full = ch[:, ::-1], full[:, ::-1]
        return ch, full[ch]
    body_v, face_v = np.isin(region, (REGION_FACE, REGION_HEAD)), region == REGION_FACE
    body_f, face_f = np.isin(front.region, (REGION_FACE, REGION_HEAD)), front.region == REGION_FACE
    rows = face_v.any(1) & face_f.any(1) & body_v.any(1) & body_f.any(1)
    a_v, f_v = body_v.argmax(1).astype(np.float64), face_v.argmax(1).astype(np.float64)
    a_f, f_f = body_f.argmax(1).astype(np.float64), face_f.argmax(1).astype(np.float64)
    cols = np.arange(W)[None, :]
    changed = rows[:, None] & (region == REGION_HEAD) & (cols < f_v[:, None]) & (cols >= a_v[:, None])
    ys, xs = np.nonzero(changed)
    tt = (xs - a_v[ys]) / np.maximum(f_v[ys] - a_v[ys], 1.0)
    xf = a_f[ys] + tt * (f_f[ys] - a_f[ys])
    Uf = np.nan_to_num(front.U.astype(np.float32))
    borrowed = cv2.remap(Uf, xf.astype(np.float32).reshape(-1, 1), ys.astype(np.float32).reshape(-1, 1),
                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).reshape(-1, 3).astype(np.float64)
    r = np.flatnonzero(rows)
    to_edge = np.minimum(np.arange(H) - r.min(), r.max() - np.arange(H)) if len(r) else np.zeros(H)
    w = weight * smoothstep(to_edge / FEATHER_ROWS)[ys, None]
    return changed, (1.0 - w) * U[ys, xs] + w * borrowed


def borrow_from_frontal(scene, yaw: float, pitch: float, roll: float, view: ViewSpec, U: np.ndarray,
                        region: np.ndarray) -> None:
    """Apply the scene's `head_side` to one baked view in place (U: float (H, W, 3); region:
    uint8 (H, W)); only views turned about the vertical axis by at least `head_side_from`
    degrees, with a head."""
    if scene.head_side <= 0 or abs(yaw) < max(scene.head_side_from, 1e-6) or pitch != 0 or roll != 0 \
            or scene.background is None:
        return
    changed, pts = even_head_side(region, U, frontal_view(scene, view), scene.head_side, left=yaw > 0)
    U[changed] = pts

"""The side of the head a turned view shows behind the face (issue 13): points that a frontal
photo sees edge-on, replaced by points it sees well (``bake.head_side``).

A table's U need not be where its rays hit: render projects each pixel's point into the photo
and samples there, so a point the photo sees well can stand in for one it sees edge-on. A
turned view shows the side of the head behind the face (hair, temple, the ear's place); a
near-frontal photo — most photos, and every photo after render's mirroring is turned towards
the side the view shows — sees that side as a thin strip along the head's outline, so the true
points stretch a few photo pixels over tens of view pixels (the horizontal smear of hair and
skull) and, near the outline, reach points hidden behind the head (a fold: a second contour).

`even_head_side` keeps each pixel's row and lays the frontal view's band between the head's
outline and the face over the view's band between the head's outline and the face, never
folding: by default (``bake.head_side_texture: mirror``) repeated from the face outward at the
frontal view's own scale, mirrored at each end, so the hair keeps the photo's texture scale
instead of being stretched 2-8x into horizontal streaks (``stretch``: spread once, evenly). The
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
    from .scene import first_hits, tidy_face_region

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
        base._views[key] = FrontalView(tidy_face_region(region.reshape(h, w)), U.reshape(h, w, 3), K, R, t)
    return base._views[key]


TEXTURES = ("mirror", "stretch")  # bake.head_side_texture
MIRROR_SMOOTH_ROWS = 6.0  # rows (sigma) over which the mirrored band's length is smoothed: no zigzag between rows
MIRROR_MIN_PERIOD = 8.0  # view px: the least run of one mirrored copy (rows whose band is a few px wide)


def _mirror_band(d: np.ndarray, length: np.ndarray, period: np.ndarray) -> np.ndarray:
    """Position (0..length) in a band of `length` px at a distance `d` from its start, the
    band repeated, mirrored at each end, once every `period` px of d."""
    ph = np.mod(d / period, 2.0)
    return np.where(ph <= 1.0, ph, 2.0 - ph) * length


def _smoothed_length(length: np.ndarray, rows: np.ndarray, sigma: float) -> np.ndarray:
    """float (H,): per row `length` or, where smaller, its mean over the `rows` near it
    (Gaussian of `sigma` rows)."""
    num = cv2.GaussianBlur(np.where(rows, length, 0.0).reshape(-1, 1), (1, 0), sigmaX=0.1, sigmaY=sigma).ravel()
    den = cv2.GaussianBlur(rows.astype(np.float64).reshape(-1, 1), (1, 0), sigmaX=0.1, sigmaY=sigma).ravel()
    return np.minimum(length, np.where(den > 1e-6, num / np.maximum(den, 1e-6), length))


def even_head_side(region: np.ndarray, U: np.ndarray, front: FrontalView, weight: float,
                   left: bool = True, texture: str = "mirror") -> tuple[np.ndarray, np.ndarray]:
    """(bool (H, W) changed pixels, float64 (N, 3) their new points): in each row with face in
    both views, the view's head pixels between the head's outline and the face (on the `left`
    of the face: a view with yaw > 0; else the right) take a point the frontal view sees in
    its own band between the head's outline and the face, blended with the true point by
    `weight` (0..1). `texture` ``stretch``: the band spread once over the view's, at the same
    fraction of it (2-8x wider: horizontal streaks); ``mirror``: the band repeated from the
    face outward at the frontal view's scale, mirrored at each end (each copy at least
    `MIRROR_MIN_PERIOD` px), so the hair keeps the photo's own texture scale."""
    H, W = region.shape
    if not left:
        ch, pts = even_head_side(region[:, ::-1], U[:, ::-1], FrontalView(
            front.region[:, ::-1], front.U[:, ::-1], front.K, front.R, front.t), weight, True, texture)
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
    if texture == "stretch":
        tt = (xs - a_v[ys]) / np.maximum(f_v[ys] - a_v[ys], 1.0)
        xf = a_f[ys] + tt * (f_f[ys] - a_f[ys])
    elif texture == "mirror":
        L = _smoothed_length(np.maximum(f_f - 0.5 - a_f, 1.0), rows, MIRROR_SMOOTH_ROWS)[ys]
        xf = f_f[ys] - 0.5 - _mirror_band(f_v[ys] - 0.5 - xs, L, np.maximum(L, MIRROR_MIN_PERIOD))
    else:
        raise ValueError(f"head_side texture {texture!r}: expected one of {TEXTURES}")
    Uf = np.nan_to_num(front.U.astype(np.float32))
    borrowed = cv2.remap(Uf, xf.astype(np.float32).reshape(-1, 1), ys.astype(np.float32).reshape(-1, 1),
                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).reshape(-1, 3).astype(np.float64)
    r = np.flatnonzero(rows)
    to_edge = np.minimum(np.arange(H) - r.min(), r.max() - np.arange(H)) if len(r) else np.zeros(H)
    w = weight * smoothstep(to_edge / FEATHER_ROWS)[ys, None]
    return changed, (1.0 - w) * U[ys, xs] + w * borrowed


def borrow_from_frontal(scene, yaw: float, pitch: float, roll: float, view: ViewSpec, U: np.ndarray,
                        region: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Apply the scene's `head_side` to one baked view in place (U: float (H, W, 3); region:
    uint8 (H, W)); only views turned about the vertical axis by at least `head_side_from`
    degrees, with a head. Returns (int64 (N,) flat indices of the changed pixels, float (N, 3)
    their true points) or None when nothing changed."""
    if scene.head_side <= 0 or abs(yaw) < max(scene.head_side_from, 1e-6) or pitch != 0 or roll != 0 \
            or scene.background is None:
        return None
    changed, pts = even_head_side(region, U, frontal_view(scene, view), scene.head_side, left=yaw > 0,
                                  texture=scene.head_side_texture)
    true = U[changed].copy()
    U[changed] = pts
    return np.flatnonzero(changed), true

"""Destreak: pixels the photo sees at a grazing angle take their colour from a thin strip of the
photo and show as streaks; they fade into a blurred copy of the view. Head and background pixels
(``render.destreak``) by how grazing the photo sees them; face pixels (``render.face_stretch_blur``)
by how much wider the view shows them than the photo does (the cheek towards the ear of a 40-75
degree view of a frontal photo), so the face the photo sees well is never changed."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..tables import REGION_FACE, REGION_NONE, LookupTable
from .surface import SurfaceSamples, facing, smoothstep, surface_samples, table_camera_center


@dataclass
class Grazing(SurfaceSamples):
    """Per-table data of `destreak`: half-resolution samples of every pixel with a surface
    (face, head, back and side planes) with their normals, to find those the input camera sees
    at a grazing angle — their colour comes from a thin strip of the photo and shows as streaks.

    Attributes (besides the `SurfaceSamples`, stride 2):
        face_idx: int (F,) indices of the samples that are face pixels.
        view_cos: float32 (N,) cos of the angle at which the table's own camera sees each sample.
        allow: float32 (H, W) 1 on the non-face pixels, 0 on the face (exactly): without the face's
            own smoothing its pixels stay untouched.
    """

    face_idx: np.ndarray
    view_cos: np.ndarray
    allow: np.ndarray


def prepare_grazing(table: LookupTable) -> Grazing | None:
    """The table's `Grazing` data (None when it has no surface pixel)."""
    U = np.asarray(table.U, np.float32)
    region = np.asarray(table.region)
    ok = np.isfinite(U).all(2) & np.isfinite(np.asarray(table.normal)).all(2) & (region != REGION_NONE)
    fields, flat = surface_samples(table, ok, 2)
    if not len(flat):
        return None
    samples = SurfaceSamples(**fields)
    return Grazing(**fields, face_idx=np.flatnonzero(region.reshape(-1)[flat] == REGION_FACE),
                   view_cos=np.maximum(facing(samples, table_camera_center(table)), 0.0).astype(np.float32),
                   allow=(ok & (region != REGION_FACE)).astype(np.float32))


@dataclass(frozen=True)
class DestreakParams:
    """Which pixels fade into a blurred copy of the view (Gaussian of `sigma` px): with `context`,
    non-face pixels seen at a grazing angle in the photo (cos(normal, direction to the input
    camera) below `hi`, fully below `lo`); with `face_stretch` (None: off), face pixels the view
    shows more than that many times wider than the photo does (cos in the view / cos in the
    photo), fully at twice that. Their colour comes from a thin strip of the photo and would show
    as streaks."""

    lo: float = 0.05
    hi: float = 0.3
    sigma: float = 6.0
    context: bool = True
    face_stretch: float | None = None


def destreak_inplace(view: np.ndarray, cam_center: np.ndarray, g: Grazing, params: DestreakParams) -> np.ndarray:
    """Blend the grazing pixels of a rendered view with its blur (see `DestreakParams`), writing
    into `view` itself (a view the caller just rendered). Returns `view`."""
    H, W = view.shape[:2]
    cos = facing(g, np.asarray(cam_center, np.float32).reshape(3))
    if params.context:
        w = 1.0 - smoothstep(params.lo, params.hi, cos)
        if params.face_stretch is None:
            w[g.face_idx] = 0.0
    else:
        w = np.zeros(len(cos), np.float32)
    if params.face_stretch is not None:
        f = g.face_idx
        stretch = g.view_cos[f] / np.maximum(cos[f], 1e-3)  # unseen (cos <= 0): fully
        w[f] = smoothstep(params.face_stretch, 2.0 * params.face_stretch, stretch)
    on = w > 1.0 / 512
    if not on.any():
        return view
    small = np.zeros(g.small[0] * g.small[1], np.float32)
    small[g.idx] = w
    small = small.reshape(g.small)
    # only the box of the pixels that change (and the blur's reach) is resized, blurred, blended
    k = 4
    pad = int(np.ceil(3 * params.sigma)) + 2 * k
    ys, xs = np.divmod(g.idx[on], g.small[1])
    y0, x0 = (max(0, (int(a.min()) * 2 - pad) // k * k) for a in (ys, xs))
    y1, x1 = (min(n, -(-(int(a.max()) * 2 + 2 + pad) // k) * k) for a, n in ((ys, H), (xs, W)))
    box = view[y0:y1, x0:x1]
    h, wd = box.shape[:2]
    wmap = cv2.resize(small, (W, H), interpolation=cv2.INTER_LINEAR)[y0:y1, x0:x1]
    if params.face_stretch is None:
        wmap *= g.allow[y0:y1, x0:x1]
    # blur on a 1/4 copy: cheap, and wide enough to wash out stripes
    tiny = cv2.resize(box, (max(1, wd // k), max(1, h // k)), interpolation=cv2.INTER_AREA)
    tiny = cv2.GaussianBlur(tiny, (0, 0), params.sigma / k)
    blurred = cv2.resize(tiny, (wd, h), interpolation=cv2.INTER_LINEAR)
    view[y0:y1, x0:x1] = cv2.blendLinear(box, blurred, 1.0 - wmap, wmap)
    return view

"""Destreak (``render.destreak``): head and background pixels the photo sees at a grazing angle
take their colour from a thin strip of the photo and show as streaks; they fade into a blurred
copy of the view. Face pixels are never changed."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..tables import REGION_FACE, REGION_NONE, LookupTable
from .surface import SurfaceSamples, facing, smoothstep, surface_samples


@dataclass
class Grazing(SurfaceSamples):
    """Per-table data of `destreak`: half-resolution samples of the non-face pixels (head,
    back and side planes) with their normals, to find those the input camera sees at a grazing
    angle — their colour comes from a thin strip of the photo and shows as streaks.

    Attributes (besides the `SurfaceSamples`, stride 2):
        allow: float32 (H, W) 1 on the pixels destreak may change, 0 on the face (exactly).
    """

    allow: np.ndarray


def prepare_grazing(table: LookupTable) -> Grazing | None:
    """The table's `Grazing` data (None when it has nothing but face)."""
    H, W = table.U.shape[:2]
    U = np.asarray(table.U, np.float32)
    region = np.asarray(table.region)
    ok = np.isfinite(U).all(2) & np.isfinite(np.asarray(table.normal)).all(2) & (region != REGION_NONE) \
        & (region != REGION_FACE)
    fields, flat = surface_samples(table, ok, 2)
    if not len(flat):
        return None
    return Grazing(**fields, allow=ok.astype(np.float32))


@dataclass(frozen=True)
class DestreakParams:
    """Non-face pixels seen at a grazing angle in the photo (cos(normal, direction to the input
    camera) below `hi`, fully below `lo`) fade into a blurred copy of the view (Gaussian of
    `sigma` px): their colour comes from a thin strip of the photo and would show as streaks."""

    lo: float = 0.05
    hi: float = 0.3
    sigma: float = 6.0


def destreak_inplace(view: np.ndarray, cam_center: np.ndarray, g: Grazing, params: DestreakParams) -> np.ndarray:
    """Blend grazing non-face pixels of a rendered view with its blur (see `DestreakParams`),
    writing into `view` itself (a view the caller just rendered); face pixels are never
    changed. Returns `view`."""
    H, W = view.shape[:2]
    w = 1.0 - smoothstep(params.lo, params.hi, facing(g, np.asarray(cam_center, np.float32).reshape(3)))
    if not (w > 1.0 / 512).any():
        return view
    small = np.zeros(g.small[0] * g.small[1], np.float32)
    small[g.idx] = w
    wmap = cv2.resize(small.reshape(g.small), (W, H), interpolation=cv2.INTER_LINEAR)
    wmap *= g.allow
    # blur on a 1/4 copy: cheap, and wide enough to wash out stripes
    k = 4
    tiny = cv2.resize(view, (W // k, H // k), interpolation=cv2.INTER_AREA)
    tiny = cv2.GaussianBlur(tiny, (0, 0), params.sigma / k)
    blurred = cv2.resize(tiny, (W, H), interpolation=cv2.INTER_LINEAR)
    cv2.blendLinear(view, blurred, 1.0 - wmap, wmap, dst=view)
    return view


"""Frontalized views of turned photos: the frontal view of a photo turned ``frontalize_min_yaw`` to
``frontalize_max_yaw`` away from the camera, whether a fixed ``targets`` list or
``render.frontalize`` asked for it. That photo shows one half of the face, and the frontal view
needs both.

Soft symmetry (`symmetry`) is not enough here. A pixel takes its mirror's colour only as far as
the mirror is seen better than the pixel itself. So a far-half pixel that the photo sees at a
grazing angle, or just beyond the silhouette, keeps part of its own colour. On a profile that
colour is the wall behind it (pale patches on the far cheek and forehead). Soft symmetry also
never touches the eyes, so the far eye shows the background (a white blot).

A frontalized view is what the near half shows, mirrored: the far half (beyond `MIDLINE_BAND`
of the midline) takes its mirror's colour entirely, far eye included. It looks the wrong way no
more than a mirror does, and the photo does not show it anyway. The near half keeps what the
photo shows. `prepare_frontalizer` holds a frontal table's mirror data once (eyes included);
`frontalize_inplace` applies it to one view.

With head and background the mirror stops at the head's outline (`solid_only`): beyond it the
context mirror's band (`context_mirror`) carries the far side's background, and the rest stays
the photo's own. Mirrored whole, the view was symmetric to its edges: two of every person, logo
or curtain fold beside the head.

A view turned a little (less than `RIM_VIEW_MAX`) of such a photo sees its far side better
than the photo does, and the generic face's far edge lands beyond the person's: a black wedge
of wall down the cheek, the next person's face or hair at the jaw. There only the rim of the
face (`context_mirror.rim_weight`, never the eyes) and the head take their mirror (`rim_only`): the far
eye and the middle of the face are the photo's, which dlib's descriptor reads closer to the
photo than their mirror."""

from __future__ import annotations

import dataclasses

import numpy as np

from ..tables import REGION_FACE, REGION_HEAD, LookupTable
from .camera import px_per_mm
from .context_mirror import EYE_FEATHER, is_mirror_frontal, rim_weight
from .surface import smoothstep
from .symmetry import Symmetry, blend_mirror_inplace, prepare_symmetry

MIDLINE_BAND = 8.0  # mm: far-half points this far from the midline (x = 0) take their mirror's colour fully
RIM_VIEW_MAX = 25.0  # degrees: views turned less than this (but not frontal) take the rim's mirror alone


def frontalizer_kind(yaw: float, roll: float) -> str | None:
    """How a view of this pose of a photo turned frontalize_min_yaw or more is frontalized:
    ``full`` (frontal: the far half, eyes included), ``rim`` (turned less than RIM_VIEW_MAX: the
    face's rim and the head) or None."""
    if is_mirror_frontal(yaw, roll):
        return "full"
    return "rim" if abs(yaw) < RIM_VIEW_MAX and abs(roll) < 0.51 else None


def prepare_frontalizer(table: LookupTable, mirror_tol: float = 6.0, solid_only: bool = False,
                        rim_only: bool = False) -> Symmetry | None:
    """The mirror data of `table` for frontalized views. It is soft symmetry's
    (`prepare_symmetry`), but the eye regions may take their mirror's colour too; `solid_only`:
    only face and head pixels (the background keeps its own colour); `rim_only`: only the head
    and the face's outer `context_mirror.RIM` mm (`rim_weight`), never the eyes nor from them. None when no pixel has a mirror in the view."""
    if rim_only:
        sym = prepare_symmetry(table, eye_feather=EYE_FEATHER, mirror_tol=mirror_tol)
    else:
        no_eyes = dataclasses.replace(table, eye_mask=np.zeros_like(np.asarray(table.eye_mask, bool)))
        sym = prepare_symmetry(no_eyes, eye_feather=0.0, mirror_tol=mirror_tol)
    if sym is None:
        return None
    # what frontalize_inplace does not read (normals, the projected pairs and occluders of soft
    # symmetry's weights) is dropped: a worker holds one of these per frontal and 22-degree table
    sym = dataclasses.replace(sym, n=sym.n[:0], nP=sym.nP[:0], PP=sym.PP[:0], both=sym.both[:0],
                              occluders=dataclasses.replace(sym.occluders, points=sym.occluders.points[:0]))
    if not (solid_only or rim_only):
        return sym
    region = np.asarray(table.region)
    face = region == REGION_FACE
    if rim_only:
        w = np.where(face, rim_weight(face, px_per_mm(table.K, table.R, table.t)), region == REGION_HEAD)
        w = w.astype(np.float32)
    else:
        w = (face | (region == REGION_HEAD)).astype(np.float32)
    return dataclasses.replace(sym, keep_map=sym.keep_map * w, keep_map_face=sym.keep_map_face * w)


def far_half_weights(sym: Symmetry, cam_center: np.ndarray, band: float = MIDLINE_BAND) -> np.ndarray:
    """float32 (N,) mirror weight of each of `sym`'s samples: 0 on the half of the model
    (x, mm) that faces the input camera (centre `cam_center`, (3,) model frame), rising smoothly
    to 1 over `band` mm beyond the midline on the far half. Two cases give all zeros: a camera
    on the midline (no far half) and samples without a mirror (`sym.keep` 0)."""
    side = float(np.sign(np.asarray(cam_center, np.float64).reshape(3)[0]))
    if side == 0.0:
        return np.zeros(len(sym.P), np.float32)
    far = -side * sym.P[:, 0]
    return (smoothstep(0.0, band, far) * sym.keep).astype(np.float32)


def frontalize_inplace(view: np.ndarray, cam_center: np.ndarray, sym: Symmetry, face_only: bool = False,
                       kernel: str = "auto", band: float = MIDLINE_BAND) -> np.ndarray:
    """Give the far half of a `view` (uint8 (H, W, 3), just rendered; written into and returned)
    its mirror's colour (`far_half_weights`), as far as `sym.keep_map` lets it. `sym` comes from
    `prepare_frontalizer`; `face_only`: only face pixels whose mirror is a face pixel (``face`` context)."""
    return blend_mirror_inplace(view, sym, far_half_weights(sym, cam_center, band), face_only, kernel)

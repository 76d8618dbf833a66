"""Pixels whose colour the photo cannot give faithfully fade into a blurred copy of the view.

Destreak: pixels the photo sees at a grazing angle take their colour from a thin strip of the
photo and show as streaks. Head and background pixels (``render.destreak``) fade by how grazing
the photo sees them; face pixels (``render.face_stretch_blur``) by how much wider the view shows
them than the photo does (the cheek towards the ear of a 40-75 degree view of a frontal photo),
so the face the photo sees well is never changed.

Contour blur (``render.contour_blur``, `Contour`): in a view turned CONTOUR_MIN_YAW degrees or
more the outline of face and head against the background is the generic head's, not the
person's, and the background just beyond it samples the photo just beside the person's head:
their own far cheek, ear or hair where they stand past the generic outline (a second ear, a
second copy of the head's edge). Those background pixels fade into the blurred view, fully next
to the head and not at all `band` px away: the generic outline shows as a soft edge, and what the
photo cannot place beside it as soft colour, not as a sharp detail in the wrong place. (A blur
of the background alone, keeping the outline hard, gains less identity and loses faces at
75 degrees: docs/benchmarks.md.)

Stretched rows (``render.stretch_smooth``, `RowStretch`): the cheek a 40-75 degree view of a
frontal photo reveals comes from the few photo pixels at the face's edge, each photo pixel laid
over several view pixels along the row: every photo row's own shading runs out as a horizontal
streak, and where the photo's outline steps by a pixel from one row to the next, the streak's end
steps by several (stair-steps). Those face pixels are smoothed across the rows only (a Gaussian
along the view's columns among face pixels): the streaks go, and what runs along the rows (the
jaw's outline, the cheek's shading towards the ear) stays sharp. (An isotropic blur,
``face_stretch_blur``, also finds more faces but costs identity: docs/benchmarks.md.)"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..tables import REGION_BACK_PLANE, REGION_FACE, REGION_HEAD, REGION_NONE, REGION_SIDE_PLANE, LookupTable
from . import native
from .pixels import put_pixels, take_pixels
from .surface import SurfaceSamples, facing, revealed_side, smoothstep, surface_samples, table_camera_center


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
    pad = int(np.ceil(3 * params.sigma)) + 2 * BLUR_STEP
    ys, xs = np.divmod(g.idx[on], g.small[1])
    y0, y1, x0, x1 = _blur_box(int(ys.min()) * 2, int(ys.max()) * 2 + 2, int(xs.min()) * 2, int(xs.max()) * 2 + 2,
                               pad, (H, W))
    wmap = cv2.resize(small, (W, H), interpolation=cv2.INTER_LINEAR)[y0:y1, x0:x1]
    if params.face_stretch is None:
        wmap *= g.allow[y0:y1, x0:x1]
    return blend_blurred_inplace(view, wmap, (y0, y1, x0, x1), params.sigma)


BLUR_STEP = 4  # the blur runs on a 1/BLUR_STEP copy: cheap, and wide enough to wash out stripes


def _blur_box(y0: int, y1: int, x0: int, x1: int, pad: int, size: tuple[int, int]) -> tuple[int, int, int, int]:
    """The box (y0, y1, x0, x1) of pixels y0..y1, x0..x1 (exclusive ends) grown by `pad` and
    aligned to BLUR_STEP, clipped to `size` (H, W)."""
    k = BLUR_STEP
    H, W = size
    return (max(0, (y0 - pad) // k * k), min(H, -(-(y1 + pad) // k) * k),
            max(0, (x0 - pad) // k * k), min(W, -(-(x1 + pad) // k) * k))


def blend_blurred_inplace(view: np.ndarray, wmap: np.ndarray, box: tuple[int, int, int, int],
                          sigma: float) -> np.ndarray:
    """Blend the `box` (y0, y1, x0, x1) of `view` (uint8 (H, W, 3)) with its Gaussian blur of
    `sigma` px by `wmap` (float32 (y1 - y0, x1 - x0): 0 keeps the pixel, 1 takes the blur), in
    place. Returns `view`."""
    y0, y1, x0, x1 = box
    k = BLUR_STEP
    part = view[y0:y1, x0:x1]
    h, wd = part.shape[:2]
    tiny = cv2.resize(part, (max(1, wd // k), max(1, h // k)), interpolation=cv2.INTER_AREA)
    tiny = cv2.GaussianBlur(tiny, (0, 0), sigma / k)
    blurred = cv2.resize(tiny, (wd, h), interpolation=cv2.INTER_LINEAR)
    view[y0:y1, x0:x1] = cv2.blendLinear(part, blurred, 1.0 - wmap, wmap)
    return view


@dataclass
class Contour:
    """Per-table data of the contour blur: the weight of the blurred view on each pixel of `box`.

    Attributes: box: (y0, y1, x0, x1) the pixels it changes and the blur's reach (aligned to
    BLUR_STEP); weight: float32 (y1 - y0, x1 - x0) 1 on background pixels next to the face or
    head, falling smoothly to 0 at `band` px from them, 0 on face and head pixels; sigma: the
    blur's width in px (the box reaches far enough for it)."""

    box: tuple[int, int, int, int]
    weight: np.ndarray
    sigma: float

    @property
    def nbytes(self) -> int:
        return self.weight.nbytes


CONTOUR_SIGMA_PAD = 3.0  # sigmas of blur reach around the changed pixels
# degrees: views turned less show the head's outline about where the photo shows the person's
# (what lies beside it there is what the photo shows beside them): left sharp
CONTOUR_MIN_YAW = 39.0


def prepare_contour(table: LookupTable, band: float, sigma: float, min_yaw: float = CONTOUR_MIN_YAW
                    ) -> Contour | None:
    """The table's `Contour` for background pixels within `band` px of the face and head (full
    weight on the nearer half of the band; `sigma`: the blur's, for the box's reach), or None when
    the view is turned less than `min_yaw` degrees or no background pixel is that near."""
    region = np.asarray(table.region)
    back = np.isin(region, (REGION_BACK_PLANE, REGION_SIDE_PLANE)) & np.isfinite(np.asarray(table.U)).all(2)
    if abs(float(table.yaw)) < min_yaw or not (region == REGION_FACE).any() or not back.any():
        return None
    body = np.isin(region, (REGION_FACE, REGION_HEAD))
    dist = cv2.distanceTransform((~body).astype(np.uint8), cv2.DIST_L2, 3)
    w = np.where(back, 1.0 - smoothstep(0.5 * band, band, dist), 0.0).astype(np.float32)
    on = w > 1.0 / 512
    if not on.any():
        return None
    ys, xs = np.nonzero(on)
    box = _blur_box(int(ys.min()), int(ys.max()) + 1, int(xs.min()), int(xs.max()) + 1,
                    int(np.ceil(CONTOUR_SIGMA_PAD * sigma)) + 2 * BLUR_STEP, region.shape)
    y0, y1, x0, x1 = box
    return Contour(box, np.ascontiguousarray(w[y0:y1, x0:x1]), float(sigma))


def contour_blur_inplace(view: np.ndarray, c: Contour) -> np.ndarray:
    """Fade the background beside the head of a rendered view into the view's blur (`Contour`),
    in place. Returns `view`."""
    return blend_blurred_inplace(view, c.weight, c.box, c.sigma)


# stretch_smooth: the smoothing's width across the rows, as a share of the view's height (2.5 px
# at 224: the streaks go; 2-3.5 px measured alike, docs/benchmarks.md), and the views it looks at
ROW_SIGMA = 0.011
ROW_MIN_YAW = 35.0  # degrees: less turned views reveal no cheek to speak of (as beyond_jaw's MIN_YAW)
ROW_STEP = 2  # view px between the points whose photo distance reads the stretch (less noisy than 1)


@dataclass
class RowStretch:
    """Per-table data of `smooth_stretched_rows_inplace`: the face pixels on the side a turned view
    reveals (beyond the nose's line) that a photo may show stretched along the row.

    Attributes: rows, cols: int32 (N,) those pixels in the (H, W) view, row-major order; planar:
    float32 (3, 3N) their points, then those ROW_STEP px along the row towards the nose, then
    ROW_STEP rows below (x, y, z rows: the C pass reads them four at a time); face: uint8 (H, W)
    1 on the view's face; taps: float32 (2R + 1,) the smoothing across the rows (a Gaussian of
    ROW_SIGMA of the view's height); box: (y0, y1, x0, x1) the pixels and the smoothing's reach."""

    rows: np.ndarray
    cols: np.ndarray
    planar: np.ndarray
    face: np.ndarray
    taps: np.ndarray
    box: tuple[int, int, int, int]

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.rows, self.cols, self.planar, self.face, self.taps))


def _column_taps(sigma: float) -> int:
    """The smoothing kernel's length for `sigma` px (OpenCV's: 3 sigma each side)."""
    return 2 * int(np.ceil(3.0 * sigma)) + 1


def prepare_row_stretch(table: LookupTable, min_yaw: float = ROW_MIN_YAW) -> RowStretch | None:
    """The table's `RowStretch`, or None for views turned less than `min_yaw` degrees (or without
    a revealed face)."""
    if abs(float(table.yaw)) < min_yaw - 1e-6:
        return None
    U = np.asarray(table.U, np.float32)
    face = (np.asarray(table.region) == REGION_FACE) & np.isfinite(U).all(2)
    revealed = revealed_side(table)
    if revealed is None:
        return None
    left = float(table.yaw) > 0  # the revealed side: left of the nose for views turned to the image's right
    k = ROW_STEP
    step = k if left else -k  # the neighbour along the row, towards the nose
    along, below = np.zeros_like(face), np.zeros_like(face)
    if left:
        along[:, :-k] = face[:, k:]
    else:
        along[:, k:] = face[:, :-k]
    below[:-k] = face[k:]
    pick = face & along & below & revealed
    if not pick.any():
        return None
    H = face.shape[0]
    sigma = ROW_SIGMA * H
    py, px = np.nonzero(pick)
    reach = int(np.ceil(3.0 * sigma)) + 1
    box = (max(0, int(py.min()) - reach), min(H, int(py.max()) + reach + 1), int(px.min()), int(px.max()) + 1)
    points = np.concatenate([U[py, px], U[py, px + step], U[py + k, px]])
    taps = cv2.getGaussianKernel(_column_taps(sigma), sigma).reshape(-1).astype(np.float32)
    return RowStretch(py.astype(np.int32), px.astype(np.int32), np.ascontiguousarray(points.T, np.float32),
                      face.astype(np.uint8), taps, box)


def smooth_stretched_rows_inplace(view: np.ndarray, rs: RowStretch, M: np.ndarray, threshold: float,
                                  kernel: str = "auto") -> np.ndarray:
    """Smooth across the rows (`RowStretch`) the face pixels of a view just sampled (uint8 (H, W,
    3), in place) that the input camera M (3, 4) shows stretched along the row: more than
    `threshold` times as many view px per photo px along the row as down the column (a stretch,
    not the photo's scale: a small photo's view is not smoothed all over), fully from twice that.
    ``kernel: auto`` runs it as one C pass where built (the same view to within one grey level).
    Returns `view`."""
    if native.use(kernel, "rows") and view.flags.c_contiguous:
        native.row_smooth(view, rs.planar, M, rs.rows, rs.cols, rs.face, rs.taps, threshold, rs.box)
        return view
    points = np.ascontiguousarray(rs.planar.T).reshape(-1, 1, 3)
    q = cv2.convertPointsFromHomogeneous(cv2.transform(points, np.asarray(M, np.float32))).reshape(3, -1, 2)
    along = np.abs(q[1, :, 0] - q[0, :, 0])  # photo px a step along the row
    down = np.abs(q[2, :, 1] - q[0, :, 1])  # ... and down the column
    w = smoothstep(threshold, 2.0 * threshold, down / np.maximum(along, 1e-4))
    on = np.flatnonzero(w > 1.0 / 512)
    if not len(on):
        return view
    ys, xs = rs.rows[on], rs.cols[on]
    # the smoothing on the box of the pixels that change and its reach across the rows only
    reach = len(rs.taps) // 2
    H, W = rs.face.shape
    y0, y1, x0, x1 = max(0, int(ys.min()) - reach), min(H, int(ys.max()) + reach + 1), int(xs.min()), int(xs.max()) + 1
    part, face = view[y0:y1, x0:x1], rs.face[y0:y1, x0:x1]
    num = cv2.sepFilter2D(cv2.bitwise_and(part, part, mask=face).astype(np.float32), -1, np.ones(1, np.float32),
                          rs.taps, borderType=cv2.BORDER_CONSTANT)  # among face pixels only: the side of the
    norm = cv2.sepFilter2D(face.astype(np.float32), -1, np.ones(1, np.float32), rs.taps,  # head never bleeds in
                           borderType=cv2.BORDER_CONSTANT)
    at = (ys - y0) * (x1 - x0) + (xs - x0)
    smooth = num.reshape(-1, 3)[at] / np.maximum(norm.reshape(-1)[at], 1e-6)[:, None]
    idx = ys.astype(np.int64) * W + xs
    own = take_pixels(view, idx).astype(np.float32)
    put_pixels(view, idx, (own + (smooth - own) * w[on, None] + 0.5).astype(np.uint8))
    return view

"""Soft symmetry (``render.symmetry``): pixels of a rendered view whose surface the photo shows
badly (back-facing, strongly foreshortened, or hidden behind the face) take the colour of their
mirror pixel with a smooth weight, only where the mirror is seen better. Eye regions are never
changed (a cross-eyed face otherwise). `prepare_symmetry` holds what a table needs, once;
`soft_symmetry` applies it to one view."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..tables import REGION_BACK_PLANE, REGION_FACE, REGION_HEAD, LookupTable
from . import native
from .occlusion import Occluders, depth_grid, prepare_occluders
from .surface import SurfaceSamples, facing, project_points, smoothstep, surface_samples

SYMMETRY_REGIONS = (REGION_FACE, REGION_HEAD, REGION_BACK_PLANE)
# with the occlusion fill on, the back plane is the fill's: the background hidden behind the head
# in the photo is sampled from beside the head there, and a mirror would lay the other side's
# background over it, with the hair past the generic outline on that side (a second head's edge)
SYMMETRY_REGIONS_FILLED = (REGION_FACE, REGION_HEAD)
SYMMETRY_STRIDE = 2  # soft-symmetry weights are computed on every 2nd pixel of every 2nd row
BOTH_ROW = 256  # remap-map row length of `Symmetry.both`


@dataclass(frozen=True)
class SymmetryParams:
    """How much of a pixel's colour comes from its mirror (smooth weights).

    A pixel is *bad* in the input view when it is foreshortened: cos(angle between its normal
    and the direction to the input camera) below `hi`, fully bad below `lo` (back-facing); or
    when `occlusion` is on and it lies more than `occlusion_tol` mm behind the nearest surface
    the input camera sees there (fully bad at twice that). It takes its mirror's colour with
    weight max(0, bad(pixel) - bad(mirror)) * keep (keep = 0 on and near the eye regions), so
    a pixel and its mirror that are seen equally well (a frontal photo) keep their colours.
    """

    lo: float = 0.0
    hi: float = 0.3
    occlusion: bool = True
    occlusion_tol: float = 15.0


@dataclass
class Symmetry(SurfaceSamples):
    """Per-table data of soft symmetry: which pixels may take their mirror's colour.

    Weights are computed on a coarse sample of the pixels (every SYMMETRY_STRIDE-th; they
    are smoothed anyway) and applied at full resolution through `keep_map`, which is exactly 0
    on the eye regions.

    Attributes (besides the `SurfaceSamples`: face / head / back-plane pixels outside the eye
    regions whose mirrored 3D point is seen in this view):
        keep: float32 (N,) 1 far from the eyes, smoothly to 0 at the (mirrored) eye mask.
        both: float32 (L, 1, 3) `P`, its mirror image (x -> -x), then padding to a multiple
            of BOTH_ROW points (`_both`).
        keep_map: float32 (H, W) keep on every pixel, 0 where no mirroring is allowed (eye
            regions, pixels without a valid mirror); keep_map_face: the same, restricted to
            face pixels whose mirror is a face pixel (``face`` context).
        mirror_xy: float32 (H, W, 2) the pixel seeing each pixel's mirrored point (itself where
            there is none), a nearest-neighbour remap map.
        occluders: the face/head points (`occlusion.Occluders`, every 2nd pixel) splatted into
            a depth buffer in the input view to find pixels hidden behind the face (e.g. the far
            side of the head behind the nose and cheek), which normals alone cannot see.
    """

    keep: np.ndarray
    both: np.ndarray
    keep_map: np.ndarray
    keep_map_face: np.ndarray
    mirror_xy: np.ndarray
    occluders: Occluders

    @property
    def nbytes(self) -> int:
        return super().nbytes + self.occluders.nbytes


def _both(P: np.ndarray) -> np.ndarray:
    """float32 (L, 1, 3): P (N, 3), its mirror image (x -> -x), then copies of P[0] up to a
    multiple of BOTH_ROW points (so the projected points reshape into a remap map)."""
    both = np.concatenate([P, P * np.array([-1.0, 1.0, 1.0], np.float32)])
    pad = (-len(both)) % BOTH_ROW
    if pad:
        both = np.concatenate([both, np.repeat(P[:1], pad, 0)])
    return np.ascontiguousarray(both.reshape(-1, 1, 3), np.float32)


def prepare_symmetry(table: LookupTable, eye_feather: float, mirror_tol: float,
                     regions=SYMMETRY_REGIONS) -> Symmetry | None:
    """The table's `Symmetry` data (None when no pixel may take a mirror's colour)."""
    H, W = table.U.shape[:2]
    U = np.asarray(table.U, np.float32)
    region = np.asarray(table.region)
    finite = np.isfinite(U).all(2)
    solid = finite & ((region == REGION_FACE) | (region == REGION_HEAD))
    valid = finite & np.isin(region, regions)
    if not valid.any():
        return None
    # the pixel that sees each point's mirror image (x -> -x) in this same view
    Um = U * np.array([-1.0, 1.0, 1.0], np.float32)
    q = project_points(Um, table.K, table.R, table.t)
    with np.errstate(invalid="ignore"):
        qx, qy = np.rint(q[..., 0]), np.rint(q[..., 1])
        inside = valid & (qx >= 0) & (qx < W) & (qy >= 0) & (qy < H)
    mi = np.where(inside, qy * W + qx, 0).astype(np.int64)
    flatU = U.reshape(-1, 3)
    ok = inside & valid.reshape(-1)[mi].reshape(H, W)
    with np.errstate(invalid="ignore"):
        ok &= np.linalg.norm(flatU[mi].reshape(H, W, 3) - Um, axis=2) < mirror_tol
    eye = np.asarray(table.eye_mask, bool)
    eye_any = eye | (eye.reshape(-1)[mi].reshape(H, W) & ok)
    ok &= ~eye_any  # eye pixels keep their own colour; no pixel takes an eye's colour
    if not ok.any():
        return None
    dist = cv2.distanceTransform((~eye_any).astype(np.uint8), cv2.DIST_L2, 3)
    keep = np.clip(dist / max(eye_feather, 1e-6), 0, 1) if eye_feather > 0 else (dist > 0).astype(np.float32)
    keep = np.where(ok, keep * keep * (3 - 2 * keep), 0).astype(np.float32)
    face = region == REGION_FACE
    keep_face = np.where(face & face.reshape(-1)[mi].reshape(H, W), keep, 0).astype(np.float32)
    yy, xx = np.mgrid[0:H, 0:W]
    mxy = np.where(ok[..., None], np.stack([mi.reshape(H, W) % W, mi.reshape(H, W) // W], -1),
                   np.stack([xx, yy], -1)).astype(np.float32)
    fields, flat = surface_samples(table, ok, SYMMETRY_STRIDE)
    return Symmetry(**fields, keep=keep.reshape(-1)[flat].astype(np.float32), both=_both(fields["P"]),
                    keep_map=keep, keep_map_face=keep_face, mirror_xy=np.ascontiguousarray(mxy),
                    occluders=prepare_occluders(U, solid))


def _hidden_depth(sym: Symmetry, M: np.ndarray, kernel: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """mm by which each point of `sym.P` and of its mirror lies behind the depth buffer of the
    occluders in the input view of camera M (3, 4); <= 0 means seen. ``kernel: auto`` splats the
    buffer in C (`occlusion.depth_grid`; its depths within 1e-3 mm of numpy's)."""
    zb, Mg, _ = depth_grid(sym.occluders, M, kernel=kernel)
    # hidden only if the whole 3x3 neighbourhood is nearer: a cell on the silhouette holds
    # both the occluder's edge and what is seen just beside it
    zb = cv2.dilate(zb, np.ones((3, 3), np.uint8))
    qp = cv2.transform(sym.both, Mg)  # the points and their mirrors in one pass
    cp = cv2.convertPointsFromHomogeneous(qp)
    cp -= np.float32(0.5)  # nearest-neighbour remap rounds; the splat above truncated
    # look the cells up with a nearest remap (4x cheaper than numpy indexing) on rows of
    # BOTH_ROW points; cells outside the grid read the border value "nothing hides here"
    z = cv2.remap(zb, cp.reshape(-1, BOTH_ROW, 2), None, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                  borderValue=1e9)
    n = len(sym.P)
    d = qp[:2 * n, 0, 2] - z.reshape(-1)[:2 * n]
    return d[:n], d[n:]


def symmetry_weights(sym: Symmetry, cam_center: np.ndarray, params: SymmetryParams,
                     M: np.ndarray | None = None, kernel: str = "auto") -> np.ndarray:
    """float32 (N,) weight of the mirrored colour for each of `sym.idx` (0 = own colour).

    Args:
        cam_center: float (3,) input camera centre, model frame (mm).
        M: float (3, 4) input camera matrix (needed for `params.occlusion`).
        kernel: ``auto`` = the C pass where built (one loop instead of ~25 numpy passes; equal
            to float rounding), ``opencv`` = numpy.
    """
    C = np.asarray(cam_center, np.float32).reshape(3)
    dp = dm = None
    if params.occlusion and M is not None:
        dp, dm = _hidden_depth(sym, np.asarray(M, np.float32), kernel)
    if native.use(kernel, "symmetry"):
        return native.symmetry_weights(sym.P, sym.n, sym.PP, sym.nP, sym.keep, C, params.lo, params.hi, dp, dm,
                                       params.occlusion_tol)
    bad_p = 1.0 - smoothstep(params.lo, params.hi, facing(sym, C))
    bad_m = 1.0 - smoothstep(params.lo, params.hi, facing(sym, C * np.array([-1, 1, 1], np.float32)))
    if dp is not None:
        tol = params.occlusion_tol
        bad_p = np.maximum(bad_p, smoothstep(tol, 2 * tol, dp))
        bad_m = np.maximum(bad_m, smoothstep(tol, 2 * tol, dm))
    # take the mirror's colour only as far as the mirror is seen better than the pixel itself
    return np.clip(bad_p - bad_m, 0.0, 1.0) * sym.keep


def soft_symmetry(view: np.ndarray, cam_center: np.ndarray, sym: Symmetry, params: SymmetryParams,
                  face_only: bool = False, M: np.ndarray | None = None, kernel: str = "auto") -> np.ndarray:
    """A copy of `view` whose self-occluded / foreshortened pixels take their mirror's colour
    (`soft_symmetry_inplace`); `view` is not changed."""
    return soft_symmetry_inplace(view.copy(), cam_center, sym, params, face_only, M, kernel)


def soft_symmetry_inplace(view: np.ndarray, cam_center: np.ndarray, sym: Symmetry, params: SymmetryParams,
                          face_only: bool = False, M: np.ndarray | None = None, kernel: str = "auto") -> np.ndarray:
    """Blend self-occluded / foreshortened pixels with their mirror's colour, writing into
    `view` itself (a view the caller just rendered).

    The weights (`symmetry_weights`, on the half-resolution sample) are upsampled, smoothed
    over a few pixels (the occlusion test works on a coarse depth buffer) and multiplied by
    `sym.keep_map`, which is exactly 0 on the eye regions: eye-mask pixels are never changed.

    Args:
        view: uint8 (H, W, 3) rendered view (written into and returned).
        cam_center: float (3,) input camera centre, model frame (mm).
        sym: the table's `Symmetry`. params: weights.
        face_only: only face pixels whose mirror is a face pixel may change (``face`` context).
        M: float (3, 4) input camera matrix K^I [R | t] (for the occlusion test).
        kernel: ``auto`` = facesynth's C passes when built (the same views to within one grey
            level), ``opencv`` = numpy and OpenCV.
    """
    return blend_mirror_inplace(view, sym, symmetry_weights(sym, cam_center, params, M, kernel=kernel), face_only,
                                kernel)


def blend_mirror_inplace(view: np.ndarray, sym: Symmetry, w: np.ndarray, face_only: bool = False,
                         kernel: str = "auto") -> np.ndarray:
    """Blend each pixel of `view` (uint8 (H, W, 3), written into and returned) with its mirror
    pixel's colour by the weights `w` (float32 (N,), one per `sym.idx` sample), upsampled,
    smoothed and multiplied by `sym.keep_map` (`keep_map_face` when `face_only`)."""
    H, W = view.shape[:2]
    on = w > 1.0 / 512
    if not on.any():
        return view
    small = np.zeros(sym.small[0] * sym.small[1], np.float32)
    small[sym.idx] = np.where(on, w, 0)  # weights below 1/512 would not change a uint8 pixel
    wmap = cv2.resize(small.reshape(sym.small), (W, H), interpolation=cv2.INTER_LINEAR)
    # only the box around the weighted pixels changes (often a small part of the view): the
    # upsampling spreads a cell by < 1 cell, the 5x5 blur by 2 px, so a margin of 2 cells + 2 px
    # of zeros makes the blur inside the box exact
    cells = sym.idx[on]
    st, W2 = SYMMETRY_STRIDE, sym.small[1]
    m = 2 * st + 2
    y0, y1 = max(0, int(cells.min() // W2) * st - m), min(H, int(cells.max() // W2) * st + m + 1)
    x0, x1 = max(0, int((cells % W2).min()) * st - m), min(W, int((cells % W2).max()) * st + m + 1)
    box = (slice(y0, y1), slice(x0, x1))
    wmap = cv2.GaussianBlur(wmap[box], (5, 5), 1.2)
    keep_map = sym.keep_map_face if face_only else sym.keep_map
    if native.use(kernel, "symmetry") and view.flags.c_contiguous:
        native.mirror_blend(view, (y0, y1, x0, x1), wmap, keep_map, sym.mirror_xy)
        return view
    wmap *= keep_map[box]
    mirrored = cv2.remap(view, sym.mirror_xy[box], None, cv2.INTER_NEAREST)
    # (view * (1 - w) + mirrored * w) / 1: exactly `view` where w == 0 (the eyes)
    view[box] = cv2.blendLinear(view[box], mirrored, 1.0 - wmap, wmap)
    return view


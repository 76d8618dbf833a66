"""What the photo's camera cannot see behind the head, per view (``render.occlusion_fill``).

A view less turned than the photo (a 75-degree view of a profile whose camera sees it from 82
degrees) shows background in front of the face that the face hides in the photo: those
background-plane pixels sample the person's own nose, lips and chin there (a second profile
line); a frontal view of a photo turned 15 degrees or more, or a 22-degree view of one turned
10 degrees or more further round, shows beside the far side of the head background the head
hides in the photo (the head's edge, or the face, a second time). Per view and input camera M
(`occlusion_fill_inplace`; which views and photos: `uncovers_face_side`):

1. the view's face and head points are splatted with M into a coarse depth buffer over the head's
   projected extent (`depth_grid`, shared with soft symmetry's occlusion test), joined by the hull
   of the photo's landmarks (the person's nose and chin where they stand past the generic face)
   and by the lower jaw's hull swept one face height down (`neck_points`: the person's throat,
   which stands in front of the generic neck; left out, it was mirrored outwards as a dark patch
   under the chin), and grown by `grow` x the head's projected size to absorb the generic
   shape's misfit;
2. every cell inside that silhouette gets the offset to its reflection across the nearest cell
   outside it that the fill may sample (`fill_offsets`: not the band just beyond the photo's frame,
   where the out-of-image fill still carries the frame's own pixels): what the photo shows just
   beyond the head's outline, mirrored outwards, so the fill carries the background's texture (no
   streaks); smoothed, the offset falls to 0 where the silhouette ends (no seam);
3. each background-plane pixel of the view whose sample lies nearer the head in the photo than the
   pixel lies from the head in the view (uncovered background; one as far from both shows what
   the photo shows beside the head, e.g. hair past the generic outline, and is left alone), or
   inside its outline, samples the photo at its point plus that offset, weighted smoothly by how
   much nearer (`hidden_samples`: one C pass over the pixels, then the view's own sampler on the
   moved ones), so it shows the photo's background beside the head.

Views turned less than FILL_MIN_YAW take the same fill worked out once per table, on the generic
head, for the nearest of a few turns of the photo (`ContextOcclusion.turned_fill`): each moved
pixel keeps the point on the background beside the head that the fill found, so a photo's view
only resamples those pixels (the frontal views of turned photos are common, and the fill's
depth buffer a photo costs as much as the view itself). What it leaves out there: the hull of
the photo's landmarks, and the photo's own pitch and distance.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from ..tables import REGION_BACK_PLANE, REGION_FACE, REGION_HEAD, REGION_SIDE_PLANE
from . import native
from .camera import HEAD_CENTER
from .pixels import put_pixels

EMPTY_DEPTH = 1e9  # depth-buffer value of a cell no occluder covers
OFFSET_SIGMA = 1.5  # cells: smoothing of the fill's offset field


@dataclass
class Occluders:
    """Face and head points of one view (every 2nd pixel of every 2nd row) to splat into a depth
    buffer in the input view.

    Attributes:
        points: float32 (M, 1, 3) the points (mm). box: float32 (8, 1, 3) their bounding box's
            corners. grid: cells across their projected extent (~3 table px a cell).
    """

    points: np.ndarray
    box: np.ndarray
    grid: int

    @property
    def nbytes(self) -> int:
        return self.points.nbytes + self.box.nbytes


def prepare_occluders(U: np.ndarray, solid: np.ndarray) -> Occluders | None:
    """The `Occluders` of a table: U float32 (H, W, 3) points, solid bool (H, W) its face and head
    pixels (None when there are none)."""
    if not solid.any():
        return None
    sub = np.zeros_like(solid)
    sub[::2, ::2] = solid[::2, ::2]
    occ = np.ascontiguousarray(U[sub].reshape(-1, 1, 3), np.float32)
    sy, sx = np.nonzero(solid)
    grid = int(np.clip(max(np.ptp(sx), np.ptp(sy)) / 3.0, 8, 256))
    P = occ.reshape(-1, 3)
    lo, hi = P.min(0), P.max(0)
    box = np.array([[(hi if (k >> i) & 1 else lo)[i] for i in range(3)] for k in range(8)], np.float32)
    return Occluders(occ, box.reshape(8, 1, 3), grid)


def depth_grid(occ: Occluders, M: np.ndarray, margin: int = 0, kernel: str = "opencv"
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The occluders' depth buffer in the input view of camera M (3, 4).

    The grid spans the occluders' projected 3D box in `occ.grid` cells (plus `margin` cells each
    side), folded into the camera matrix so one cv2.transform gives cell coordinates directly.
    Cells the splats missed inside the surface take their neighbours' nearest depth (a closing of
    the covered cells, so the silhouette does not grow). ``kernel: auto`` splats in C.

    Returns:
        (zb float32 (G, G) nearest depth per cell (mm; EMPTY_DEPTH where nothing covers it), Mg
        float32 (3, 4) = A M the camera matrix into cell coordinates (x, y, depth), A float32
        (3, 3) photo px -> cells).
    """
    qb = cv2.convertPointsFromHomogeneous(cv2.transform(occ.box, M)).reshape(-1, 2)
    lo, hi = qb.min(0), qb.max(0)
    inv = occ.grid / max(float((hi - lo).max()), 1e-6)
    A = np.array([[inv, 0, margin - lo[0] * inv], [0, inv, margin - lo[1] * inv], [0, 0, 1.0]], np.float32)
    Mg = A @ M
    g = occ.grid + 1 + 2 * margin
    P = occ.points
    if native.use(kernel, "occlusion"):
        zb = native.depth_splat(P, Mg, g)
    else:
        q = cv2.transform(P, Mg)
        c = cv2.convertPointsFromHomogeneous(q).reshape(-1, 2).astype(np.int32)
        ok = (c >= 0).all(1) & (c < g).all(1)
        zbuf = np.full(g * g, np.inf, np.float32)
        np.minimum.at(zbuf, c[ok, 1] * g + c[ok, 0], q[ok, 0, 2])
        zb = zbuf.reshape(g, g)
    occupied = np.isfinite(zb).astype(np.uint8)
    zb[occupied == 0] = EMPTY_DEPTH
    holes = cv2.morphologyEx(occupied, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)) > occupied
    if holes.any():
        zb = np.where(holes, cv2.erode(zb, np.ones((3, 3), np.uint8)), zb)
    return zb, Mg.astype(np.float32), A


@dataclass
class ContextOcclusion:
    """Per-table data of the occlusion fill: the occluders and the pixels it may change.

    Attributes:
        occluders: the view's face and head points (`Occluders`): what may hide a background
            pixel in the photo (the person's nose, lips, chin, forehead copied beside the profile).
        idx: int32 (N,) flat indices into the context warp's box of its background-plane pixels
            within REACH of the face and head in the view (farther ones are never hidden).
        warp_points: float32 (h, w, 3) the context warp's points (`Warp.U`, shared, not a copy).
        gap: uint8 (N,) each pixel's distance to the face and head in the view, half table px.
        yaw: degrees, the table's viewing yaw (its pose's yaw; `camera.viewing_yaw`).
        px_per_mm: table px per mm, vertically, at the occluders' centre.
        side: int8 (N,) each pixel's side of the head: -1 / +1 its point more than SIDE_MARGIN mm
            left / right of the head's centre (model x), 0 between (`far_side`).
        of_parent: int (N,) for a `far_side` subset, its pixels' positions in the whole table's.
        camera: (K, R, t) float64 the table's camera, for `turned_fill`.
    """

    occluders: Occluders
    idx: np.ndarray
    warp_points: np.ndarray
    gap: np.ndarray
    yaw: float
    px_per_mm: float
    side: np.ndarray | None = None
    of_parent: np.ndarray | None = None
    camera: tuple | None = None
    _far: dict = field(default_factory=dict, repr=False)  # far_side's subsets, made on first use
    _turned: dict = field(default_factory=dict, repr=False)  # turned_fill's, made on first use

    def turned_fill(self, photo_yaw: float, grow: float) -> "TurnedFill":
        """The fill of this view (turned less than FILL_MIN_YAW) for a photo turned `photo_yaw`
        degrees (viewing yaw), from the nearest of LESS_TURNED_BINS (`turned_fill_for`)."""
        turn = float(photo_yaw) - self.yaw
        step = min(LESS_TURNED_BINS, key=lambda b: abs(b - abs(turn)))
        key = (step if turn > 0 else -step, round(float(grow), 4))
        if key not in self._turned:
            self._turned[key] = turned_fill_for(self, *key)
        return self._turned[key]

    def far_side(self, photo_yaw: float) -> "ContextOcclusion":
        """The pixels on the side of the head away from a photo turned further round than this
        view (`photo_yaw` degrees, viewing yaw): there the head hides the background the view
        shows (on LFW, 99.1 % of the pixels the whole fill moves in the median view, and 0.8 %
        more than SIDE_MARGIN mm past the head's centre on the other side). Itself when its yaw
        is the view's."""
        turn = float(photo_yaw) - self.yaw
        if self.side is None or turn == 0:
            return self
        key = 1 if turn > 0 else -1
        if key not in self._far:
            keep = self.side != -key
            self._far[key] = replace(self, idx=self.idx[keep], gap=self.gap[keep], side=None,
                                     of_parent=np.flatnonzero(keep), _far={}, _turned={})
        return self._far[key]

    @property
    def points(self) -> np.ndarray:
        """float32 (N, 1, 3) the 3D points (mm) of the `idx` pixels (gathered when a view needs
        them: the fill runs on few views, and a worker holds every table)."""
        return self.warp_points.reshape(-1, 3)[self.idx].reshape(-1, 1, 3)

    @property
    def nbytes(self) -> int:
        """The table's arrays and the subsets and fills made so far (`far_side`, `turned_fill`)."""
        own = self.idx.nbytes + self.gap.nbytes + (self.side.nbytes if self.side is not None else 0)
        made = sum(p.idx.nbytes + p.gap.nbytes + p.of_parent.nbytes for p in self._far.values()) + \
            sum(f.nbytes for f in self._turned.values())
        return self.occluders.nbytes + own + made


FILL_REGIONS = (REGION_BACK_PLANE, REGION_SIDE_PLANE)
GAP_SLACK = 0.03  # of the head's size: how much nearer the head a sample may lie than its pixel does
REACH = 0.3  # fraction of the view's width: background pixels farther from the head are never hidden
TURNED_FURTHER = 3.0  # degrees: a view turned this much further round than the photo uncovers nothing the face hid
# degrees: views less turned than this (their face meets the head, hair and ears on both sides)
# are filled only for photos turned at least LESS_TURNED further round: there the head hides a
# wide strip of background in the photo (a second head's edge beside the view's). For photos
# nearer the view's own yaw the strip is a few px, the person's hair and beard stand past the
# generic head there, and a fill from beyond its outline cuts them with the wall's colour. A view
# turned FACE_EDGE_YAW or more shows background beside its face's far cheek: there a photo turned
# LESS_TURNED_FACE_EDGE further already copies the face itself beside it (a second face)
FILL_MIN_YAW = 39.0
LESS_TURNED = 15.0
FACE_EDGE_YAW = 20.0
LESS_TURNED_FACE_EDGE = 10.0
# mm: on those views the fill looks at the side of the head away from the photo's camera and this
# far past the head's centre (`camera.HEAD_CENTER`): half the pixels, the fill's cost
SIDE_MARGIN = 20.0
# degrees further round: such a view's fill is worked out once per table for each of these turns
# (the nearest used), on the generic head, so a photo's view only resamples its pixels
LESS_TURNED_BINS = (10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0, 50.0, 60.0)
MIN_SHIFT = 0.5  # px: a pixel whose sample the fill moves less than this keeps its own


def prepare_context_occlusion(U: np.ndarray, region: np.ndarray, box: tuple, warp_points: np.ndarray,
                              K: np.ndarray, R: np.ndarray, t: np.ndarray, yaw: float,
                              regions=FILL_REGIONS) -> ContextOcclusion | None:
    """The table's `ContextOcclusion` for the context warp with bounding box `box` (y0, y1, x0,
    x1) and points `warp_points` (float32 (y1 - y0, x1 - x0, 3)): U float32 (H, W, 3), region
    uint8 (H, W), K, R, t the table's camera, `yaw` its pose's yaw (degrees; a baked view's viewing
    yaw, `camera.viewing_yaw`). None when the view has no face or no background pixel near it.
    Every view gets one: whether a photo's view is filled is `uncovers_face_side`'s choice."""
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64).reshape(3)
    yaw = float(yaw)
    finite = np.isfinite(U).all(2)
    solid = finite & np.isin(region, (REGION_FACE, REGION_HEAD))
    face = finite & (region == REGION_FACE)
    occ = prepare_occluders(U, solid)
    if occ is None or not face.any():
        return None
    gap = cv2.distanceTransform((~solid).astype(np.uint8), cv2.DIST_L2, 3)
    y0, y1, x0, x1 = box
    sub = (finite & np.isin(region, regions) & (gap <= REACH * U.shape[1]))[y0:y1, x0:x1]
    if not sub.any():
        return None
    idx = np.flatnonzero(sub)
    half_px = np.minimum(np.rint(2 * gap[y0:y1, x0:x1].reshape(-1)[idx]), 255).astype(np.uint8)
    x = warp_points.reshape(-1, 3)[idx, 0] - HEAD_CENTER[0]
    side = np.where(x > SIDE_MARGIN, 1, np.where(x < -SIDE_MARGIN, -1, 0)).astype(np.int8)
    K = np.asarray(K, np.float64)
    return ContextOcclusion(occ, idx.astype(np.int32), warp_points, half_px, yaw,
                            _px_per_mm(K @ np.column_stack([R, t]), occ), side, camera=(K, R, t))


@dataclass
class TurnedFill:
    """What the fill changes in a view turned less than FILL_MIN_YAW for photos turned some
    degrees further round: sel uint16 / int32 (k,) positions into the table's
    `ContextOcclusion.idx`; planar float32 (3, 1, k) the points they sample instead (mm, on the
    background beside the head; the fused sampler's layout, so a view reads them as they are)."""

    sel: np.ndarray
    planar: np.ndarray

    @property
    def points(self) -> np.ndarray:
        """float32 (k, 3) the same points (a view of `planar`)."""
        return self.planar.reshape(3, -1).T

    @property
    def nbytes(self) -> int:
        return self.sel.nbytes + self.planar.nbytes


def turned_fill_for(co: ContextOcclusion, turn: float, grow: float) -> TurnedFill:
    """`co`'s fill for a photo turned `turn` degrees further round than its view, worked out once
    on the generic head: the fill (`hidden_samples`, on the side away from the photo) with the
    table's camera turned that far about the head's centre, each moved pixel's new sample carried
    back to the background (the plane through the pixel's own point, facing the view's axis)."""
    from .camera import turned_yaw

    K, R, t = co.camera
    H = np.asarray(HEAD_CENTER, np.float64)
    Rs = turned_yaw(R, turn)
    ts = R @ H + t - Rs @ H  # the head's centre where the table's camera has it
    part = co.far_side(co.yaw + turn)
    M = K @ np.column_stack([Rs, ts])
    sel, xy, _ = hidden_samples(part, M, grow, (1 << 20, 1 << 20), 0.0, None, kernel="auto")
    P = part.points.reshape(-1, 3)[sel].astype(np.float64)
    C = -Rs.T @ ts
    d = np.column_stack([xy, np.ones(len(xy))]) @ np.linalg.inv(K).T @ Rs  # rays, model frame
    lam = (P[:, 2] - C[2]) / np.where(np.abs(d[:, 2]) > 1e-9, d[:, 2], 1e-9)
    Q = C + lam[:, None] * d
    own = P @ M[:, :3].T + M[:, 3]
    moved = np.hypot(*(xy - own[:, :2] / own[:, 2:3]).T) > MIN_SHIFT
    sel = (sel if part.of_parent is None else part.of_parent[sel])[moved]
    return TurnedFill(sel.astype(np.uint16 if len(co.idx) <= 1 << 16 else np.int32),
                      np.ascontiguousarray(Q[moved].T.reshape(3, 1, -1), np.float32))


def _vertical_step(M: np.ndarray, occ: Occluders, dy: float) -> np.ndarray:
    """float64 (2,) px: where a step of `dy` mm up the model's vertical axis from the occluders'
    centre moves in the image of camera M (3, 4)."""
    c = occ.box.reshape(-1, 3).astype(np.float64).mean(0)
    q = np.column_stack([np.stack([c, c + (0.0, dy, 0.0)]), np.ones(2)]) @ np.asarray(M, np.float64).T
    p = q[:, :2] / q[:, 2:3]
    return p[1] - p[0]


def _px_per_mm(M: np.ndarray, occ: Occluders) -> float:
    """px per mm, vertically, at the occluders' centre in the view of camera M (3, 4)."""
    return float(np.hypot(*_vertical_step(M, occ, 1.0)))


def uncovers_face_side(co: ContextOcclusion, photo_yaw: float) -> bool:
    """Whether the occlusion fill applies to this view and photo (`photo_yaw`: the viewing yaw
    of its camera, `camera.viewing_yaw`, the yaw `near_view` and the index use): a view turned at
    least FILL_MIN_YAW degrees (its profile edge meets the background) and not more than
    TURNED_FURTHER degrees further round than the photo (further round, the face moves over
    background the photo shows and uncovers none); a view turned less, when the photo is turned
    at least LESS_TURNED degrees further round than it (a frontal view: either way;
    LESS_TURNED_FACE_EDGE for views turned FACE_EDGE_YAW or more)."""
    if co.yaw == 0:
        further = -abs(float(photo_yaw))
    else:  # how much further round the view is turned than the photo
        further = (co.yaw - float(photo_yaw)) * np.sign(co.yaw)
    if abs(co.yaw) >= FILL_MIN_YAW:
        return further <= TURNED_FURTHER
    return further <= -(LESS_TURNED_FACE_EDGE if abs(co.yaw) >= FACE_EDGE_YAW else LESS_TURNED)


def grown(zb: np.ndarray, cells: int) -> np.ndarray:
    """The depth buffer `zb` with its silhouette grown by `cells` (a min filter: the grown cells
    keep the nearest depth)."""
    if cells <= 0:
        return zb
    return cv2.erode(zb, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * cells + 1,) * 2))


def fill_offsets(inside: np.ndarray, bad: np.ndarray, kernel: str = "opencv") -> np.ndarray:
    """float32 (G, G, 2): per cell of `inside` (bool (G, G): the grown face silhouette) the offset
    (cells) to its reflection across the nearest *trusted* cell, one not in `bad` (bool (G, G):
    the grown face and head, and the band just beyond the photo's frame where the out-of-image
    fill still carries the frame's own pixels, e.g. a nose cut by it); 0 elsewhere; smoothed
    (OFFSET_SIGMA). Where the reflection falls on a bad cell again (a concave outline), the
    offset ends one cell beyond that nearest trusted cell. ``kernel: auto``: the nearest cells by
    C's two-pass propagation (OpenCV: a distance transform with labels; the two differ by a
    fraction of a cell where two cells are nearly as near)."""
    g = inside.shape[0]
    if not inside.any() or bad.all():
        return np.zeros((g, g, 2), np.float32)
    if native.use(kernel, "occlusion"):
        off = native.reflect_offsets(bad, inside)
    else:
        off = np.zeros((g, g, 2), np.float32)
        _, labels = cv2.distanceTransformWithLabels(bad.astype(np.uint8), cv2.DIST_L2, 5,
                                                    labelType=cv2.DIST_LABEL_PIXEL)
        oy, ox = np.nonzero(~bad)  # label k (1-based) is the k-th trusted cell in scan order
        iy, ix = np.nonzero(inside)
        lab = labels[iy, ix] - 1
        qx, qy = ox[lab].astype(np.float32), oy[lab].astype(np.float32)
        dx, dy = qx - ix, qy - iy
        rx, ry = np.rint(qx + dx).astype(np.int64), np.rint(qy + dy).astype(np.int64)
        inb = (rx >= 0) & (rx < g) & (ry >= 0) & (ry < g)
        back = ~inb
        back[inb] = bad[ry[inb], rx[inb]]
        n = np.maximum(np.hypot(dx, dy), 1e-6)
        off[iy, ix, 0] = np.where(back, dx + dx / n, 2 * dx)
        off[iy, ix, 1] = np.where(back, dy + dy / n, 2 * dy)
    # the nearest trusted cell jumps between neighbouring cells; smoothed, the fill's texture
    # follows the outline without cell-shaped patches
    cv2.GaussianBlur(off, (0, 0), OFFSET_SIGMA, dst=off)
    return off


def frame_band(g: int, A: np.ndarray, size: tuple, far: float) -> np.ndarray | None:
    """bool (g, g): the cells of a depth grid (photo px -> cells: the 3x3 similarity `A` of
    `depth_grid`) whose centre lies beyond the photo's frame (`size` (w, h)) by less than `far`
    px; None when `far` <= 0."""
    if far <= 0:
        return None
    c = (np.arange(g, dtype=np.float32) + 0.5 - np.float32(A[0, 2])) / np.float32(A[0, 0])  # photo x of the columns
    r = (np.arange(g, dtype=np.float32) + 0.5 - np.float32(A[1, 2])) / np.float32(A[1, 1])
    w, h = size
    ox = np.maximum(-c, c - (w - 1))  # > 0 beyond the frame
    oy = np.maximum(-r, r - (h - 1))
    out = np.maximum(ox[None, :], oy[:, None])
    return (out > 0) & (out < far)


def add_hull(zb: np.ndarray, A: np.ndarray, points: np.ndarray) -> None:
    """Cover the convex hull of photo points (float (N, 2) px; NaN rows ignored) in the depth
    grid `zb` (photo px -> cells: `A`), in place: its empty cells take the nearest depth of the
    grid (what lies behind the face lies behind them too)."""
    p = np.asarray(points, np.float64)
    p = p[np.isfinite(p).all(1)]
    covered = zb < EMPTY_DEPTH
    if len(p) < 3 or not covered.any():
        return
    c = p @ np.asarray(A, np.float64)[:2, :2].T + np.asarray(A, np.float64)[:2, 2]
    hull = cv2.convexHull(np.round(c * 16).astype(np.int32))
    m = np.zeros(zb.shape, np.uint8)
    cv2.fillConvexPoly(m, hull, 1, cv2.LINE_8, 4)
    zb[(m > 0) & ~covered] = zb[covered].min()


MIN_JAW_SPAN = 0.2  # of the face's height: a lower jaw narrower than this across gives no neck


def neck_points(landmarks: np.ndarray, M: np.ndarray, occ: Occluders, size: tuple, reach: float = 1.0
                ) -> np.ndarray:
    """float (2k, 2) photo px: the lower jaw's landmarks (iBUG 4-12) and the same moved `reach` x the
    face's height down the head's vertical axis in the photo (camera M), held inside the photo's
    frame (`size` (w, h); beyond it the out-of-image fill's band is never a source anyway): their
    hull is the person's neck and throat below the chin, which the generic neck (thinner, further
    back) does not cover. Empty when the jaw's points span less than MIN_JAW_SPAN x the face's
    height across."""
    p = np.asarray(landmarks, np.float64)
    jaw = p[4:13][np.isfinite(p[4:13]).all(1)]
    if len(jaw) < 2:
        return np.empty((0, 2))
    down = _vertical_step(M, occ, -1.0)
    down /= max(np.hypot(*down), 1e-9)
    ok = np.isfinite(p).all(1)
    height = float(np.ptp(p[ok] @ down)) if ok.sum() > 1 else 0.0
    if np.ptp(jaw @ np.array([down[1], -down[0]])) < MIN_JAW_SPAN * height:
        return np.empty((0, 2))  # no jaw line to sweep (points stacked on one spot)
    w, h = size
    return np.clip(np.vstack([jaw, jaw + reach * height * down]), 0.0, (w - 1.0, h - 1.0))


def hidden_samples(co: ContextOcclusion, M: np.ndarray, grow: float, size: tuple, far: float = 0.0,
                   landmarks: np.ndarray | None = None, tol: float = 15.0, kernel: str = "opencv"
                   ) -> tuple[np.ndarray, np.ndarray, int]:
    """The background pixels of a view that lie behind the face in the photo, and where they
    sample instead.

    Args:
        co: the table's `ContextOcclusion`. M: float (3, 4) input camera matrix.
        grow: the silhouettes grow by this fraction of the head's projected size.
        size: (w, h) of the photo. far: px beyond its frame within which the out-of-image fill
            still carries the frame's own pixels (`Source.far`): never sampled for the fill.
        landmarks: float (68, 2) the photo's landmarks (px; NaN rows ignored) or None: their
            convex hull joins the face's silhouette (the person's nose, lips and chin where they
            stand past the generic face's outline), and so does the neck below the chin
            (`neck_points`).
        tol: mm; a pixel this far or less behind the nearest occluder counts as seen.
        kernel: ``auto`` = the C passes (`native`), ``opencv`` = numpy and OpenCV.
    Returns:
        (sel int (k,) into `co.idx`: the pixels that sample elsewhere, xy float32 (k, 2) the
        photo pixels they sample, count of the `co` pixels behind the grown face silhouette).
    """
    Mf = np.asarray(M, np.float32)
    # the grid reaches far enough round the head for its grown outline and the frame's band
    qb = cv2.convertPointsFromHomogeneous(cv2.transform(co.occluders.box, Mf)).reshape(-1, 2)
    cells = co.occluders.grid / max(float(np.ptp(qb, 0).max()), 1e-6)
    g_cells = int(round(grow * co.occluders.grid))
    margin = int(np.ceil(g_cells + far * cells)) + 2
    zf, Mg, A = depth_grid(co.occluders, Mf, margin, kernel)
    if landmarks is not None:
        add_hull(zf, A, landmarks)
        add_hull(zf, A, neck_points(landmarks, Mf, co.occluders, size))
    # signed distance (cells) of each cell to the head's outline in the photo, < 0 inside
    head = (zf < EMPTY_DEPTH).astype(np.uint8)
    sd = cv2.distanceTransform(1 - head, cv2.DIST_L2, 3) - cv2.distanceTransform(head, cv2.DIST_L2, 3)
    zf = grown(zf, g_cells)
    inside = zf < EMPTY_DEPTH
    bad = inside.copy()
    band = frame_band(zf.shape[0], A, size, far)
    if band is not None:
        bad |= band
    off = fill_offsets(inside, bad, kernel)
    # a pixel that lies as far from the head in the view as its sample does in the photo shows
    # what the photo shows beside the head (the person's hair past the generic outline, on a
    # view turned like the photo): left alone; one whose sample lies nearer the head (or inside
    # it) than the pixel lies from the head in the view is uncovered background, and so is one
    # whose sample lies inside the head's outline (fully a cell inside)
    gap_cells = 0.5 * float(A[0, 0]) * _px_per_mm(Mf, co.occluders) / co.px_per_mm  # per gap unit
    slack = max(GAP_SLACK * co.occluders.grid, 1.0)
    if native.use(kernel, "occlusion"):
        return native.occlusion_lookup(co.warp_points, co.idx, Mg, Mf, zf, off, 1.0 / float(A[0, 0]), tol, sd,
                                       co.gap, gap_cells, slack)
    points = co.points
    q = cv2.transform(points, Mg)
    c = cv2.convertPointsFromHomogeneous(q)  # (N, 1, 2) cell coordinates
    c -= np.float32(0.5)  # remap samples at cell centres; the splat truncated
    n = len(co.idx)
    row = 1024
    pad = (-n) % row
    cm = np.concatenate([c, np.full((pad, 1, 2), -1e4, np.float32)]) if pad else c
    cm = cm.reshape(-1, row, 2)
    z = cv2.remap(zf, cm, None, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=EMPTY_DEPTH)
    o = cv2.remap(off, cm, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    d = cv2.remap(sd, cm, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=1e4)
    z = z.reshape(-1)[:n]
    o = o.reshape(-1, 2)[:n]
    d = d.reshape(-1)[:n]
    gate = np.clip(np.maximum((co.gap * np.float32(gap_cells) - d - slack) / slack, -d), 0, 1)
    o = o * (gate * gate * (3 - 2 * gate))[:, None]
    depth = q[:, 0, 2]
    hidden = depth > z + tol
    # offsets interpolate to 0 at the grown outline; a pixel in front of the occluder is seen
    moved = (np.maximum(np.abs(o[:, 0]), np.abs(o[:, 1])) > 0.02) & ~((z < EMPTY_DEPTH) & (depth <= z + tol))
    sel = np.flatnonzero(moved)
    xy = cv2.convertPointsFromHomogeneous(cv2.transform(points[sel], Mf)).reshape(-1, 2)
    xy += o[sel] / np.float32(A[0, 0])
    return sel, xy, int(hidden.sum())


def sample_photo(source, xy: np.ndarray, interpolation: str, kernel: str) -> np.ndarray:
    """uint8 (k, 3) the photo (with its out-of-image fill) sampled at float32 (k, 2) pixels, by the
    same sampler the views use."""
    from .warp import INTERPOLATIONS, sample_cubic, uses_fused_sampler

    k = len(xy)
    if uses_fused_sampler(kernel, interpolation, source):
        U = np.empty((3, 1, k), np.float32)
        U[0, 0], U[1, 0], U[2, 0] = xy[:, 0], xy[:, 1], 1.0
        return sample_cubic(source, U, np.eye(3, 4)).reshape(k, 3)
    maps = (xy + np.float32(source.pad)).reshape(k, 1, 2)
    res = cv2.remap(source.image, maps, None, INTERPOLATIONS[interpolation], borderMode=source.border,
                    borderValue=source.border_value)
    if res.dtype != np.uint8:
        cv2.threshold(res, 0.0, 0.0, cv2.THRESH_TOZERO, dst=res)
        res = cv2.convertScaleAbs(res)
    return res.reshape(k, 3)


def occlusion_fill_inplace(res: np.ndarray, source, co: ContextOcclusion, M: np.ndarray, photo_yaw: float,
                           grow: float, landmarks: np.ndarray | None = None, interpolation: str = "cubic",
                           kernel: str = "auto") -> int:
    """Resample, in `res` (uint8 (h, w, 3), the warp's box of a view just sampled), the
    background pixels the face hides in the photo from beside the head (`hidden_samples`);
    nothing when the view is turned further round than the photo (`uncovers_face_side`).
    Returns the number of hidden pixels."""
    if not uncovers_face_side(co, photo_yaw):
        return 0
    if abs(co.yaw) < FILL_MIN_YAW:
        from .warp import resample_pixels

        tf = co.turned_fill(photo_yaw, grow)
        if len(tf.sel):
            resample_pixels(res, co.idx[tf.sel], source, tf.points, tf.planar, M, interpolation, kernel)
        return len(tf.sel)
    sel, xy, hidden = hidden_samples(co, M, grow, (source.width, source.height), source.far, landmarks,
                                     kernel=kernel)
    if len(sel):
        put_pixels(res, co.idx[sel], sample_photo(source, xy, interpolation, kernel))
    return hidden


def ghost_share(co: ContextOcclusion, M: np.ndarray, photo_yaw: float, size: tuple, view_pixels: int,
                grow: float | None = None, far: float = 0.0, landmarks: np.ndarray | None = None,
                tol: float = 15.0, kernel: str = "auto", mirrored: np.ndarray | None = None) -> tuple[float, float]:
    """(hidden, ghost): the shares of a view's `view_pixels` that are background-plane pixels
    whose own photo sample lies behind the face from the input camera M (the generic face's
    silhouette, not grown, joined by the hull of the photo's `landmarks`): what copies the face
    beside itself, a second profile line; and of those that still sample there after the
    occlusion fill with `grow` (None: no fill, ghost = hidden) or, `mirrored` (bool (N,) over
    `co.idx`), take the colour of their mirror image instead (`context_mirror`; then no fill). A
    measure for benches."""
    Mf = np.asarray(M, np.float32)
    zf, Mg, A = depth_grid(co.occluders, Mf, 2)
    if landmarks is not None:
        add_hull(zf, A, landmarks)
    points = co.points
    q = cv2.transform(points, Mg)
    xy = cv2.convertPointsFromHomogeneous(cv2.transform(points, Mf)).reshape(-1, 2)

    def behind(p: np.ndarray) -> np.ndarray:
        c = p @ A[:2, :2].T + A[:2, 2] - 0.5
        z = cv2.remap(zf, c.reshape(-1, 1, 2).astype(np.float32), None, cv2.INTER_NEAREST,
                      borderMode=cv2.BORDER_CONSTANT, borderValue=EMPTY_DEPTH).reshape(-1)
        return q[:, 0, 2] > z + tol

    hidden = behind(xy)
    before = int(hidden.sum())
    if mirrored is not None:
        return before / view_pixels, int((hidden & ~mirrored).sum()) / view_pixels
    if grow is not None and uncovers_face_side(co, photo_yaw):
        if abs(co.yaw) < FILL_MIN_YAW:  # as the fill does
            tf = co.turned_fill(photo_yaw, grow)
            pts = np.ascontiguousarray(tf.points).reshape(-1, 1, 3)
            xy[tf.sel] = cv2.convertPointsFromHomogeneous(cv2.transform(pts, Mf)).reshape(-1, 2)
        else:
            sel, moved, _ = hidden_samples(co, Mf, grow, size, far, landmarks, tol, kernel)
            xy[sel] = moved
    return before / view_pixels, int(behind(xy).sum()) / view_pixels

"""Hair or skin behind the jaw of a turned view (``render.jaw_side``).

The bake lays the photo's hair from beside the temples over the side of the head behind a
turned face (``bake.head_side_texture: temple``), down to the chin's row. For long hair that is
what a turned head shows there; for short hair it is a dark lock behind the jaw ending in a hard
line at the chin. The tables also carry, for the rows below the temples, the skin just inside
the face's edge repeated outwards (`bake.borrow.jaw_skin`), which ``auto`` (the default) and
``skin`` lay there, faded in over the ear's height and in the jaw's shade: on long hair it reads
as hair tucked behind the ear. (``skin`` refuses tables without it; ``auto`` renders them as
they are.)

``match`` chooses per photo instead: what the photo shows beside the jaw (the first copy of those
rows, `ROLE_BAND`) is compared with the hair beside the temples, the jaw's skin and the
background beyond the head's outline (median colours in CIELAB); like the hair, the hair stays,
else the skin. Looked at photo by photo on two samples of 300 LFW photos, the colours cannot tell
long hair from a dark collar, suit, shadow or wall beside a short-haired jaw: of the 40 and 54
photos it gave the hair, 33 and 39 were short-haired (a dark lock behind their jaw), no better
than a blind draw (three photos in four are short-haired). All photo samples but the skin are
pixels the view has already sampled. A photo's first turned view decides and its other views
take the same choice (`JawChoice`): one person, one hair style in every view.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..tables import (REGION_BACK_PLANE, REGION_FACE, REGION_HEAD, REGION_SIDE_PLANE, ROLE_BAND, ROLE_HAIR,
                      ROLE_JAW, LookupTable)
from .pixels import put_pixels, take_pixels
from .surface import project_points, smoothstep

MODES = ("auto", "skin", "match", "hair")  # render.jaw_side
SOFTNESS = 8.0  # CIELAB units (OpenCV's 8-bit scale) over which the choice passes from hair to skin
REF_SAMPLES = 64  # pixels at most whose median colour stands for each reference (evenly spread)
BG_REACH = 16  # view px beyond the head's outline, on the jaw's rows, whose background is the reference
# the neck behind the jaw lies in the jaw's shade: the skin is darkened by SHADE_EDGE at the face's
# edge, falling to SHADE_FAR over SHADE_PX view px (without it the jaw merges into the neck: a
# wider jaw, and fewer faces found)
SHADE_EDGE, SHADE_FAR, SHADE_PX = 0.3, 0.1, 10.0
# ... but only below the ear: in front of the ear the cheek runs on into the side of the head, and a
# shade there drew the face's edge as a dark crease from the ear down. It fades in from the row of
# iBUG point SHADE_FROM[0] (the nose's base: about the ear lobe's height) to that of SHADE_FROM[1]
# (the lower lip: about the jaw's angle; the contour points have no fixed point on the shape)
SHADE_FROM = (33, 57)
# the skin ends at the face's last row, and the neck's own points below it sample the collar: a
# straight line across the neck at the chin's row. The neck's UNDER_ROWS rows below the skin fade
# from it into the view as sampled: the mean of the skin's last UNDER_LAST rows, smoothed over
# UNDER_WIDTH columns (no streaks down from a single pixel). On every view with the skin: at 40
# degrees its end is a line across the neck from the chin back, as at 55-75
UNDER_ROWS, UNDER_LAST, UNDER_WIDTH = 10, 3, 9


def neck_shade(dist: np.ndarray, span: float = SHADE_PX) -> np.ndarray:
    """float32 gain (same shape as `dist`) of skin `dist` px from the face's edge, in the jaw's
    shade: 1 - SHADE_EDGE at the edge, rising to 1 - SHADE_FAR over `span` px."""
    d = np.asarray(dist, np.float32)
    return np.float32(1.0 - SHADE_FAR) - np.float32(SHADE_EDGE - SHADE_FAR) * np.exp(d * np.float32(-1.0 / span))


@dataclass
class JawChoice:
    """One photo's choice: `mode` (``auto`` or ``skin``: the skin; ``match``: by the photo's
    colours) and, once its first view has made it, `share` (0 hair .. 1 skin), which its other
    views reuse."""

    mode: str = "auto"
    share: float | None = None

    def __post_init__(self):
        if self.mode not in ("auto", "skin", "match"):
            raise ValueError(f"jaw_side mode {self.mode!r}: expected 'auto', 'skin' or 'match'")


@dataclass
class JawSide:
    """Per-table data of the choice (flat pixel indices into the (H, W) view).

    Attributes: skin_idx: int64 (N,) the pixels with a skin alternative; skin_points: float32
    (N, 3) their points (mm); skin_weight: float32 (N, 1) its full weight (0..1); skin_gain:
    float32 (N, 1) the jaw's shade on it (`SHADE_EDGE`: colour x 0.7 at the face); band_idx,
    hair_idx, bg_idx: int64 the pixels showing what the photo has beside the jaw, the hair beside
    the temples, and the background beyond the head's outline on the jaw's rows; under: the neck
    below the skin (`under_neck`) or None."""

    skin_idx: np.ndarray
    skin_points: np.ndarray
    skin_weight: np.ndarray
    skin_gain: np.ndarray
    band_idx: np.ndarray
    hair_idx: np.ndarray
    bg_idx: np.ndarray
    planar: np.ndarray = None  # float32 (3, 1, N) the skin points as the fused sampler reads them
    under: "UnderNeck | None" = None

    def __post_init__(self):
        if self.planar is None:
            self.planar = np.ascontiguousarray(self.skin_points.T.reshape(3, 1, -1))

    @property
    def nbytes(self) -> int:
        return sum(v.nbytes for v in vars(self).values() if isinstance(v, np.ndarray)) + \
            (self.under.nbytes if self.under is not None else 0)


@dataclass
class UnderNeck:
    """The neck below the skin behind the jaw (flat pixel indices into the (H, W) view).

    Attributes: last: int64 (UNDER_LAST, C) per column of the skin, its last rows' pixels; idx:
    int64 (M,) the neck pixels below them (head region, within UNDER_ROWS rows); column: int64 (M,)
    each one's column (0 .. C - 1); weight: float32 (M, 1) the skin's share there, falling from
    1 - 1 / (UNDER_ROWS + 1) under the skin to 0."""

    last: np.ndarray
    idx: np.ndarray
    column: np.ndarray
    weight: np.ndarray

    @property
    def nbytes(self) -> int:
        return sum(v.nbytes for v in vars(self).values())


def under_neck(skin_idx: np.ndarray, region: np.ndarray) -> UnderNeck | None:
    """The `UnderNeck` of the skin pixels `skin_idx` (flat, into the (H, W) `region`), or None
    when no head pixel lies below them."""
    H, W = region.shape
    ys, xs = np.divmod(np.asarray(skin_idx, np.int64), W)
    bottom = np.full(W, -1, np.int64)
    np.maximum.at(bottom, xs, ys)
    cols = np.flatnonzero(bottom >= 0)
    if not len(cols):
        return None
    last = np.stack([np.maximum(bottom[cols] - j, 0) * W + cols for j in range(UNDER_LAST)])
    d = np.arange(1, UNDER_ROWS + 1)
    y = bottom[cols][None, :] + d[:, None]  # (UNDER_ROWS, C)
    c = np.broadcast_to(np.arange(len(cols)), y.shape)
    x = np.broadcast_to(cols, y.shape)
    ok = y < H
    ok[ok] = region[y[ok], x[ok]] == REGION_HEAD  # the neck: never the face or the background
    if not ok.any():
        return None
    w = np.broadcast_to((1.0 - d / (UNDER_ROWS + 1.0))[:, None], y.shape)
    return UnderNeck(last, (y * W + x)[ok], c[ok], w[ok].astype(np.float32).reshape(-1, 1))


def prepare_jaw_side(table: LookupTable) -> JawSide | None:
    """The table's `JawSide`, or None when its bake left no skin alternative (other textures,
    tables baked before it, views without a borrowed side)."""
    if table.side_index is None or table.side_skin_points is None or table.side_role is None:
        return None
    idx = np.asarray(table.side_index, np.int64)
    role = np.asarray(table.side_role)
    pts = np.asarray(table.side_skin_points, np.float32).reshape(-1, 3)
    wt = np.asarray(table.side_skin_weight, np.float32)
    has = np.isfinite(pts).all(1) & (wt > 0)
    band, hair = idx[role == ROLE_BAND], idx[role == ROLE_HAIR]
    if not has.any() or not len(band) or not len(hair):
        return None
    H, W = table.size
    ys, xs = np.divmod(idx[np.isin(role, (ROLE_BAND, ROLE_JAW))], W)
    left = float(table.yaw) > 0  # the side borrowed: left of the face for views turned to the image's right
    rows = np.unique(ys)
    outer = np.array([xs[ys == r].min() if left else xs[ys == r].max() for r in rows])
    step = np.arange(1, BG_REACH + 1)
    cx = (outer[:, None] - step) if left else (outer[:, None] + step)
    cy = np.broadcast_to(rows[:, None], cx.shape)
    ok = (cx >= 0) & (cx < W)
    cx, cy = cx[ok], cy[ok]
    region = np.asarray(table.region)
    back = np.isin(region[cy, cx], (REGION_BACK_PLANE, REGION_SIDE_PLANE)) & \
        np.isfinite(np.asarray(table.U)[cy, cx]).all(1)
    dist = cv2.distanceTransform((region != REGION_FACE).astype(np.uint8), cv2.DIST_L2, 3).reshape(-1)[idx[has]]
    gain = 1.0 - (1.0 - neck_shade(dist)) * below_ear(table, idx[has] // W)
    return JawSide(idx[has], np.ascontiguousarray(pts[has]), wt[has].reshape(-1, 1), gain.reshape(-1, 1),
                   _spread(band), _spread(hair), _spread((cy[back] * W + cx[back]).astype(np.int64)),
                   under=under_neck(idx[has], region))


def below_ear(table: LookupTable, rows: np.ndarray) -> np.ndarray:
    """float32 (N,) per view row in `rows`, the share of the jaw's shade there: 0 down to the ear
    lobe's height, 1 from the jaw's angle on (`SHADE_FROM`, smooth in between; 1 everywhere when
    the table does not place those points)."""
    ya, yb = project_points(np.asarray(table.landmarks3d, np.float64)[list(SHADE_FROM)], table.K, table.R,
                            table.t)[:, 1]
    if not (np.isfinite(ya) and np.isfinite(yb)) or yb - ya < 1.0:
        return np.ones(len(rows), np.float32)
    return smoothstep(float(ya), float(yb), np.asarray(rows, np.float32))


def _spread(idx: np.ndarray, k: int = REF_SAMPLES) -> np.ndarray:
    """At most `k` of `idx`, evenly spread."""
    return idx if len(idx) <= k else idx[np.linspace(0, len(idx) - 1, k).astype(np.int64)]


def _median_labs(*parts: np.ndarray) -> list[np.ndarray | None]:
    """Per uint8 (k, 3) BGR array, its median colour in CIELAB (float32 (3,); None when empty)."""
    lab = cv2.cvtColor(np.ascontiguousarray(np.concatenate(parts), np.uint8).reshape(-1, 1, 3), cv2.COLOR_BGR2LAB)
    lab = lab.reshape(-1, 3).astype(np.float32)
    out, i = [], 0
    for p in parts:
        k = len(p)
        out.append(np.sort(lab[i:i + k], 0)[k // 2] if k else None)
        i += k
    return out


def skin_share(band: np.ndarray, hair: np.ndarray, skin: np.ndarray, background: np.ndarray) -> float:
    """0 (hair) .. 1 (skin) behind the jaw, from uint8 (k, 3) BGR samples of what the photo shows
    beside the jaw, of its hair beside the temples, of the jaw's skin and of the background
    (may be empty): skin unless the band beside the jaw looks more like the hair than like the
    skin or the background, smoothly over `SOFTNESS`."""
    b, h, s, g = _median_labs(band, hair, skin, background)
    to_hair = float(np.linalg.norm(b - h))
    to_other = float(np.linalg.norm(b - s))
    if g is not None:
        to_other = min(to_other, float(np.linalg.norm(b - g)))
    return float(np.clip(0.5 + (to_hair - to_other) / (2.0 * SOFTNESS), 0.0, 1.0))


def jaw_side_inplace(view: np.ndarray, source, js: JawSide, M: np.ndarray, choice: JawChoice | str = "auto",
                     interpolation: str = "cubic", kernel: str = "auto", skin_source=None) -> float:
    """Blend the skin alternative into a view just sampled (uint8 (H, W, 3), in place) with the
    input camera M (3, 4), by the photo's `choice` (``auto``, ``skin``: the skin; ``match``: made
    here by `skin_share` if it has not been yet; a mode string: a choice for this view alone).
    `skin_source`: the Source the laid skin is sampled from (`beyond_jaw`'s copy of the photo,
    whose wall beyond a narrower jaw is the jaw's skin; None: `source`); the choice reads
    `source`. Returns the share of skin applied (0: the view is unchanged)."""
    if isinstance(choice, str):
        choice = JawChoice(choice)
    from .warp import resample_pixels, sample_points

    laid = source if skin_source is None else skin_source
    flat = view.reshape(-1, 3)
    if choice.mode != "match":
        choice.share = 1.0
    elif choice.share is None:  # the photo's first view with the choice: made on the photo's own skin
        step = max(1, len(js.skin_idx) // REF_SAMPLES)
        skin = sample_points(source, js.skin_points[::step], np.ascontiguousarray(js.planar[..., ::step]), M,
                             interpolation, kernel)
        choice.share = skin_share(take_pixels(flat, js.band_idx), take_pixels(flat, js.hair_idx), skin,
                                  take_pixels(flat, js.bg_idx))
    share = choice.share
    if share > 0:  # (1 - share * w) * v + share * w * gain * skin: between the two, so within 0..255
        take = js.skin_weight.reshape(-1) * np.float32(share)
        mix = np.stack([np.float32(1.0) - take, take * js.skin_gain.reshape(-1)])
        resample_pixels(view, js.skin_idx, laid, js.skin_points, js.planar, M, interpolation, kernel, mix=mix)
        if js.under is not None:
            fade_under_inplace(flat, js.under, share)
    return share


def fade_under_inplace(flat: np.ndarray, un: UnderNeck, share: float) -> None:
    """Fade the neck below the skin (uint8 (H * W, 3) view, in place) from the skin's colour, by
    `share` of `un`'s weights."""
    c = take_pixels(flat, un.last.reshape(-1)).reshape(*un.last.shape, 3).astype(np.float32).mean(0)  # (C, 3)
    c = cv2.blur(c.reshape(-1, 1, 3), (1, UNDER_WIDTH), borderType=cv2.BORDER_REPLICATE).reshape(-1, 3)
    v = take_pixels(flat, un.idx).astype(np.float32)
    v += (c[un.column] - v) * (un.weight * np.float32(share))
    v += np.float32(0.5)
    put_pixels(flat, un.idx, v.astype(np.uint8))

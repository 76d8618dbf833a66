"""The side of the head a turned view shows behind the face (issue 13): points that a frontal
photo sees edge-on, replaced by points it sees well (``bake.head_side``).

A table's U need not be where its rays hit: render projects each pixel's point into the photo
and samples there, so a point the photo sees well can stand in for one it sees edge-on. A
turned view shows the side of the head behind the face (hair, temple, the ear's place); a
near-frontal photo — most photos, and every photo after render's mirroring is turned towards
the side the view shows — sees that side as a thin strip along the head's outline, so the true
points stretch a few photo pixels over tens of view pixels (the horizontal smear of hair and
skull) and, near the outline, reach points hidden behind the head (a fold: a second contour).

`even_head_side` lays the frontal view's band between the head's outline and the face over the
view's band between the head's outline and the face, never folding. ``bake.head_side_texture``:
``mirror`` keeps each pixel's row and repeats that row's band from the face outward at the
frontal view's own scale, mirrored at each end, so the hair keeps the photo's texture scale
instead of being stretched 2-8x into horizontal streaks (``stretch``: spread once, evenly). But
what the band holds is repeated with it: at the ear's height a few px of ear, earring or glasses
arm, three or four times; at the jaw's, the collar, neck or background beside the chin. The
default, ``temple``, lays each row's own band once at the face (the face's edge and the contrast
beside the jaw as ``mirror``) and fills the rest from the temple rows (`temple_rows`: where the
frontal band is wide, hair or skin over the side of the head), their inner part without the skin
next to the face (`TEMPLE_OUTER_FROM` .. `TEMPLE_INNER` of the band), mirrored like ``mirror``.
The borrowed points are the head points the frontal view (same shape, same framing:
`frontal_view`) sees there, blended with the true points by the option's weight and faded in
from the rows where the face begins and ends (no seam in the hair above and below; the temple
rows' points run on to the face's last row, where they meet the neck's true points). Above the
face, `crown_reach` gives each head pixel over the crown its ray from the bridge of the nose and a
probe along those rays, for render to lay a bald head's crown out of its scalp (``hair_reach``).

All coordinates: millimetres, model frame; images (H, W) row-major, pixel centres at integers.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..tables import REACH_MIN, REGION_FACE, REGION_HEAD, ROLE_BAND, ROLE_HAIR, ROLE_JAW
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


TEXTURES = ("temple", "mirror", "stretch")  # bake.head_side_texture
MIRROR_SMOOTH_ROWS = 6.0  # rows (sigma) over which the mirrored band's length is smoothed: no zigzag between rows
MIRROR_MIN_PERIOD = 8.0  # view px: the least run of one mirrored copy (rows whose band is a few px wide)
TEMPLE_MIN_BAND = 0.09  # of the frontal face's widest row: the least frontal band of a temple row
TEMPLE_TOP_WIDTH = 0.2  # of the frontal face's widest row: the least face of a row the jaw rows take the band of
TEMPLE_INNER = 0.75  # of a temple row's band, the part next to the face `temple` repeats (less background
# beyond a head narrower than the generic outline)
TEMPLE_OUTER_FROM = 0.35  # ... from this far out: the repeats leave out the skin beside the temple, so
# they do not alternate skin and hair (chevrons over the side of the head); the first copy keeps it


def _mirror_band(d: np.ndarray, length: np.ndarray, period: np.ndarray) -> np.ndarray:
    """Position (0..length) in a band of `length` px at a distance `d` from its start, the
    band repeated, mirrored at each end, once every `period` px of d."""
    ph = np.mod(d / period, 2.0)
    return np.where(ph <= 1.0, ph, 2.0 - ph) * length


def temple_rows(face: np.ndarray, band: np.ndarray, rows: np.ndarray, min_band: float = TEMPLE_MIN_BAND) -> np.ndarray:
    """int (H,): the frontal row each row takes its band from with ``temple``. The temple rows
    (from the face's top down to the first row whose frontal band, `band` px, is under
    `min_band` of the face's widest row: hair or skin over the side of the head) are their
    own; the rows below them (the ear's height, where the band is a few px of ear, earring or
    glasses arm, and the jaw's, where it holds the collar, neck or background beside the chin)
    take the temple rows again, reflected back into them (continuous from row to row) from the
    first one whose face is `TEMPLE_TOP_WIDTH` of its widest row (not the face's first few rows,
    a cap whose band is the forehead). `face`: bool (H, W) the frontal view's face; `rows`: bool
    (H,) the rows with a band."""
    out = np.arange(len(rows))
    r = np.flatnonzero(rows)
    if not len(r):
        return out
    top = int(r.min())
    narrow = r[(band[r] < min_band * face[r].sum(1).max()) & (r > top + 1)]
    bottom = int(narrow.min()) - 1 if len(narrow) else int(r.max())
    # the reflection turns within the rows where the face is already wide: the face's first rows
    # are a cap of a few px, anywhere along the row, and their band spans the forehead (taken
    # once for a jaw row, a line of forehead across the side of the head)
    width = face[r].sum(1)
    wide = r[(width >= TEMPLE_TOP_WIDTH * width.max()) & (r <= bottom)]
    first = int(wide.min()) if len(wide) else top
    period = 2 * (bottom - first)
    if period <= 0:
        out[r] = np.where(r <= bottom, r, first)
        return out
    ph = np.mod(r - first, period)
    out[r] = np.where(r <= bottom, r, first + np.where(ph <= period // 2, ph, period - ph))
    return out


def _smoothed_length(length: np.ndarray, rows: np.ndarray, sigma: float) -> np.ndarray:
    """float (H,): per row `length` or, where smaller, its mean over the `rows` near it
    (Gaussian of `sigma` rows)."""
    num = cv2.GaussianBlur(np.where(rows, length, 0.0).reshape(-1, 1), (1, 0), sigmaX=0.1, sigmaY=sigma).ravel()
    den = cv2.GaussianBlur(rows.astype(np.float64).reshape(-1, 1), (1, 0), sigmaX=0.1, sigmaY=sigma).ravel()
    return np.minimum(length, np.where(den > 1e-6, num / np.maximum(den, 1e-6), length))


def _flipped(region: np.ndarray, U: np.ndarray, front: FrontalView) -> tuple:
    """The view's and the frontal view's arrays mirrored left to right (the right side of the
    face done as the left)."""
    return region[:, ::-1], U[:, ::-1], FrontalView(front.region[:, ::-1], front.U[:, ::-1], front.K, front.R, front.t)


@dataclass
class _Bands:
    """Per row, where the head's outline and the face begin on the left of the view (`a_v`,
    `f_v`) and of the frontal view (`a_f`, `f_f`; float (H,) columns); `rows`: bool (H,) the
    rows with both in both views; `changed`: bool (H, W) the view's head pixels between the two
    (ys, xs: their rows and columns, in `np.nonzero` order); `face_f`: the frontal face."""

    rows: np.ndarray
    a_v: np.ndarray
    f_v: np.ndarray
    a_f: np.ndarray
    f_f: np.ndarray
    face_f: np.ndarray
    changed: np.ndarray
    ys: np.ndarray
    xs: np.ndarray


def _bands(region: np.ndarray, front_region: np.ndarray) -> _Bands:
    W = region.shape[1]
    body_v, face_v = np.isin(region, (REGION_FACE, REGION_HEAD)), region == REGION_FACE
    body_f, face_f = np.isin(front_region, (REGION_FACE, REGION_HEAD)), front_region == REGION_FACE
    rows = face_v.any(1) & face_f.any(1) & body_v.any(1) & body_f.any(1)
    a_v, f_v = body_v.argmax(1).astype(np.float64), face_v.argmax(1).astype(np.float64)
    a_f, f_f = body_f.argmax(1).astype(np.float64), face_f.argmax(1).astype(np.float64)
    cols = np.arange(W)[None, :]
    changed = rows[:, None] & (region == REGION_HEAD) & (cols < f_v[:, None]) & (cols >= a_v[:, None])
    ys, xs = np.nonzero(changed)
    return _Bands(rows, a_v, f_v, a_f, f_f, face_f, changed, ys, xs)


def _sample_points(front: FrontalView, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """float64 (N, 3) the frontal view's points at float pixels (x, y) (bilinear)."""
    Uf = np.nan_to_num(front.U.astype(np.float32))
    return cv2.remap(Uf, x.astype(np.float32).reshape(-1, 1), y.astype(np.float32).reshape(-1, 1),
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).reshape(-1, 3).astype(np.float64)


def _first_copy(b: _Bands) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(float (H,) each row's frontal band length, smoothed over rows; float (N,) each changed
    pixel's distance from the view's face edge; bool (N,) the pixels of a row's first copy, at the
    face) as ``mirror`` and ``temple`` lay the band."""
    L = _smoothed_length(np.maximum(b.f_f - 0.5 - b.a_f, 1.0), b.rows, MIRROR_SMOOTH_ROWS)
    d = b.f_v[b.ys] - 0.5 - b.xs
    return L, d, d < np.maximum(L[b.ys], MIRROR_MIN_PERIOD)


def _row_fades(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float (H,) each row's distance (rows) below the first and above the last of `rows`."""
    H = len(rows)
    r = np.flatnonzero(rows)
    return (np.arange(H) - r.min(), r.max() - np.arange(H)) if len(r) else (np.zeros(H), np.zeros(H))


def even_head_side(region: np.ndarray, U: np.ndarray, front: FrontalView, weight: float,
                   left: bool = True, texture: str = "mirror") -> tuple[np.ndarray, np.ndarray]:
    """(bool (H, W) changed pixels, float64 (N, 3) their new points): in each row with face in
    both views, the view's head pixels between the head's outline and the face (on the `left`
    of the face: a view with yaw > 0; else the right) take a point the frontal view sees in
    its own band between the head's outline and the face, blended with the true point by
    `weight` (0..1). `texture` ``stretch``: the band spread once over the view's, at the same
    fraction of it (2-8x wider: horizontal streaks); ``mirror``: the band repeated from the
    face outward at the frontal view's scale, mirrored at each end (each copy at least
    `MIRROR_MIN_PERIOD` px), so the hair keeps the photo's own texture scale; ``temple``: the
    row's own band once, as ``mirror``, then the band of the row's `temple_rows` row from
    `TEMPLE_OUTER_FROM` to `TEMPLE_INNER` of it out from the face, repeated the same way (no ear,
    earring or collar repeated down the side of the head)."""
    H, W = region.shape
    if not left:
        ch, pts = even_head_side(*_flipped(region, U, front), weight, True, texture)
        full = np.zeros((H, W, 3))
        full[ch] = pts
        ch, full = ch[:, ::-1], full[:, ::-1]
        return ch, full[ch]
    b = _bands(region, front.region)
    rows, a_v, f_v, a_f, f_f, ys, xs = b.rows, b.a_v, b.f_v, b.a_f, b.f_f, b.ys, b.xs
    src = ys  # the frontal row each pixel samples
    if texture == "stretch":
        tt = (xs - a_v[ys]) / np.maximum(f_v[ys] - a_v[ys], 1.0)
        xf = a_f[ys] + tt * (f_f[ys] - a_f[ys])
    elif texture in ("mirror", "temple"):
        src, pos, _ = _band_positions(b, texture)
        xf = f_f[src] - 0.5 - pos
    else:
        raise ValueError(f"head_side texture {texture!r}: expected one of {TEXTURES}")
    w = _blend_weight(b, src, weight)
    return b.changed, (1.0 - w) * U[ys, xs] + w * _sample_points(front, xf, src)


def _band_positions(b: _Bands, texture: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``mirror`` and ``temple``'s layout of the changed pixels: (int (N,) the frontal row each
    samples, float (N,) its distance (frontal px) from that row's face edge, float (N,) the
    fraction of that row's band its copy reaches out to: 1, or `TEMPLE_INNER` for ``temple``'s
    copies of the temple rows after their first, which start at `TEMPLE_OUTER_FROM` of it)."""
    L, d, own = _first_copy(b)
    src, length = b.ys, L[b.ys]
    start = np.zeros_like(length)
    if texture == "temple":
        src = np.where(own, b.ys, temple_rows(b.face_f, b.f_f - b.a_f, b.rows)[b.ys])
        start = np.where(own, 0.0, TEMPLE_OUTER_FROM * L[src])
        length = np.where(own, length, (TEMPLE_INNER - TEMPLE_OUTER_FROM) * L[src])
    pos = start + _mirror_band(d, length, np.maximum(length, MIRROR_MIN_PERIOD))
    return src, pos, np.where(own, 1.0, (start + length) / L[src])


def _blend_weight(b: _Bands, src: np.ndarray, weight: float) -> np.ndarray:
    """float (N, 1) each changed pixel's weight of its borrowed point against its true one:
    `weight`, faded in from the rows where the face begins and ends."""
    to_top, to_bottom = _row_fades(b.rows)
    fade = smoothstep(np.minimum(to_top, to_bottom) / FEATHER_ROWS)[b.ys]
    # points taken from the temple rows run on to the face's last row: faded into the true
    # points there, their blend would sample the cheek between the two (a skin-coloured slab)
    fade = np.where(src != b.ys, smoothstep(to_top / FEATHER_ROWS)[b.ys], fade)
    return weight * fade[:, None]


PROBE_ROWS = 12  # temple rows on which `temple_reach`'s probe crosses the frontal band
PROBE_FRACTIONS = np.linspace(0.0, 1.5, 31)  # where along the band (0 the face's edge, 1 the head's outline)


def temple_reach(region: np.ndarray, U: np.ndarray, front: FrontalView, weight: float,
                 left: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For ``temple``'s changed pixels (same mask, same order as `even_head_side`): (bool (H, W)
    the mask, float32 (N,) the fraction of the band each one's copy spans (0: the jaw rows' own
    band, not the temple rows'), float64 (N, 3) its point drawn in to `REACH_MIN` of its distance
    from the face's edge (mm, blended as its point is; NaN where the fraction is 0), float32 (N,)
    where its temple row lies among the probe's rows (0 .. R - 1), float32 (R, S, 3) the probe:
    frontal points across R temple rows' bands at `PROBE_FRACTIONS` (NaN: nothing there)).

    The generic head's outline holds the volume of a full head of hair. Beside the temples of a
    photo with short or flat hair, or of a narrower head, the band's outer part is the
    background, and ``temple`` repeats it over the side of the head (light ribs between dark
    locks). Render reads per photo and probe row, from the probe, how far out the hair reaches,
    and draws the points in that far (linearly between the two points stored)."""
    H, W = region.shape
    if not left:
        ch, ext, short, prow, probe = temple_reach(*_flipped(region, U, front), weight, True)
        full = np.zeros((H, W, 5))
        full[ch] = np.c_[ext, short, prow]
        ch, full = ch[:, ::-1], full[:, ::-1]
        f = full[ch]
        return ch, f[:, 0].astype(np.float32), f[:, 1:4], f[:, 4].astype(np.float32), probe
    b = _bands(region, front.region)
    src, pos, ext = _band_positions(b, "temple")
    temple = temple_rows(b.face_f, b.f_f - b.a_f, b.rows)
    ext = np.where((temple[b.ys] == b.ys) | (src != b.ys), ext, 0.0)  # the jaw rows' own band: not the temples'
    w = _blend_weight(b, src, weight)
    short = (1.0 - w) * U[b.ys, b.xs] + w * _sample_points(front, b.f_f[src] - 0.5 - REACH_MIN * pos, src)
    short[ext <= 0] = np.nan
    L, _, _ = _first_copy(b)
    rows = np.flatnonzero(b.rows & (temple == np.arange(H)))
    if not len(rows):
        return b.changed, np.zeros(len(src), np.float32), short, np.zeros(len(src), np.float32), \
            np.full((0, len(PROBE_FRACTIONS), 3), np.nan, np.float32)
    rows = rows[np.unique(np.linspace(0, len(rows) - 1, PROBE_ROWS).round().astype(int))]
    x = b.f_f[rows, None] - 0.5 - PROBE_FRACTIONS[None, :] * L[rows, None]
    y = np.broadcast_to(rows[:, None], x.shape).astype(np.float64)
    probe = _sample_points(front, x.ravel(), y.ravel()).reshape(x.shape + (3,))
    seen = cv2.remap(np.isfinite(front.U).all(2).astype(np.float32), x.astype(np.float32),
                     y.astype(np.float32), cv2.INTER_NEAREST, borderValue=0.0) > 0
    probe[~seen] = np.nan
    prow = np.interp(src, rows, np.arange(len(rows))).astype(np.float32)
    return b.changed, ext.astype(np.float32), short, prow, probe.astype(np.float32)


# the crown: above the brows, the generic head's outline holds a full head of hair too. Over a bald or
# close-cropped scalp its outer part is the wall behind the person, which a turned view shows as a
# glassy dome of wall over the head. Each head pixel there carries, along a ray from the bridge of
# the nose in the frontal view, the frontal points at the face's top edge and CROWN_INNER of the
# dome's depth inside it, and a probe crosses the dome on CROWN_RAYS rays (`crown_reach`): render
# reads per photo how far the scalp or hair reaches and lays the crown out of what lies inside that
CROWN_RAYS = np.linspace(-60.0, 60.0, 9)  # degrees from straight up, the probe's rays
CROWN_SECTOR = (45.0, 70.0)  # degrees from straight up: the crown's pixels fade back to their own points between
# these (the temples' rows beside the face are `temple_reach`'s)
CROWN_INNER = 1.0  # of the dome's depth: how far inside the face's top edge render may mirror the crown from
# (a head narrower than the generic face at the temples has its outline there)...
CROWN_FLOOR = 0.6  # ... but no further in than this share of the way from the bridge of the nose (no brow)
CROWN_FRACTIONS = np.linspace(-CROWN_INNER, 1.5, 41)  # the crown probe's points along each ray (0 the face's top
# edge, 1 the head's outline; its first, where the inner points lie)
NOSE_BRIDGE = 27  # iBUG point the crown's rays leave from (the top of the nose's bridge)
CROWN_BIN = 1.0  # degrees: the polar bins the face's edge and the head's outline are read in


def _frontal_pixels(front: FrontalView, P: np.ndarray) -> np.ndarray:
    """float64 (N, 2) where the frontal camera sees float (N, 3) points (mm; NaN behind it)."""
    q = (np.asarray(P, np.float64) @ front.R.T + np.asarray(front.t, np.float64).reshape(3)) @ front.K.T
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(q[:, 2:3] > 0, q[:, :2] / q[:, 2:3], np.nan)


def _polar(center: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(angle from straight up, degrees, positive to the image's right; radius, px) of frontal pixels."""
    dx, dy = xs - center[0], ys - center[1]
    return np.degrees(np.arctan2(dx, -dy)), np.hypot(dx, dy)


def _outline_radii(center: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """float (B,) per CROWN_BIN bin of angles -90 .. 90 degrees, the farthest pixel of `mask`
    (bool (H, W)) from `center` (frontal px), bins without one interpolated from their neighbours."""
    ys, xs = np.nonzero(mask)
    ang, rad = _polar(center, xs.astype(np.float64), ys.astype(np.float64))
    n = int(round(180.0 / CROWN_BIN))
    b = np.floor((ang + 90.0) / CROWN_BIN).astype(np.int64)
    ok = (b >= 0) & (b < n)
    out = np.full(n, -np.inf)
    np.maximum.at(out, b[ok], rad[ok])
    have = np.isfinite(out)
    if not have.any():
        return np.zeros(n)
    return np.interp(np.arange(n), np.flatnonzero(have), out[have])


def _at_angle(radii: np.ndarray, ang: np.ndarray) -> np.ndarray:
    """The `_outline_radii` at angles `ang` (degrees), linearly between bin centres."""
    centres = -90.0 + CROWN_BIN * (np.arange(len(radii)) + 0.5)
    return np.interp(ang, centres, radii)


def crown_reach(region: np.ndarray, U: np.ndarray, front: FrontalView, center: np.ndarray,
                keep: np.ndarray) -> dict:
    """The crown's data for one turned view, as `BorrowedSide`'s ``crown`` (the arrays of
    `LookupTable`'s ``crown_*``): index: int64 (N,) flat indices of the view's head pixels over
    the crown; edge, inner: float64 (N, 3) the frontal points on each one's ray at the face's top
    edge and `CROWN_INNER` of the dome's depth inside it, at most `CROWN_FLOOR` of the way in (mm);
    fraction: float32 (N,) how far out its true point lies (0 the face's top edge, 1 the head's
    outline); inner_fraction: float32 (N,) how far inside the edge the inner point lies (same
    units); weight: float32 (N,) the share of the crown's layout there (fading out between the
    `CROWN_SECTOR` angles); keep: float32 (N,) the true point's share of its baked point (`keep`'s
    value, float (H, W): 1 but on the borrowed side); ray: float32 (N,) where its ray lies among
    `CROWN_RAYS` (0 .. R - 1); probe: float32 (R, S, 3) frontal points along each ray at
    `CROWN_FRACTIONS` (NaN: nothing).

    Rays leave `center` (frontal px, the bridge of the nose); along each, the frontal face's edge
    and the head's outline (`_outline_radii`) bound the dome. U: float (H, W, 3) the view's true
    points (mm, NaN: none)."""
    face_f = front.region == REGION_FACE
    body_f = np.isin(front.region, (REGION_FACE, REGION_HEAD))
    r_face, r_out = _outline_radii(center, face_f), _outline_radii(center, body_f)
    head = np.flatnonzero((region == REGION_HEAD).ravel() & np.isfinite(U.reshape(-1, 3)).all(1))
    xy = _frontal_pixels(front, U.reshape(-1, 3)[head])
    ang, rad = _polar(center, xy[:, 0], xy[:, 1])
    re, ro = _at_angle(r_face, ang), _at_angle(r_out, ang)
    on = np.isfinite(rad) & (np.abs(ang) < CROWN_SECTOR[1]) & (rad > re + 0.5) & (ro > re + 1.0)
    idx, ang, rad, re, ro = head[on], ang[on], rad[on], re[on], ro[on]
    a = np.radians(ang)
    along = lambda r: _sample_points(front, center[0] + np.sin(a) * r, center[1] - np.cos(a) * r)
    depth = ro - re
    fade = smoothstep((CROWN_SECTOR[1] - np.abs(ang)) / (CROWN_SECTOR[1] - CROWN_SECTOR[0]))
    ra = np.radians(CROWN_RAYS)
    e, o = _at_angle(r_face, CROWN_RAYS), _at_angle(r_out, CROWN_RAYS)
    r_probe = e[:, None] + CROWN_FRACTIONS[None, :] * (o - e)[:, None]
    px = center[0] + np.sin(ra)[:, None] * r_probe
    py = center[1] - np.cos(ra)[:, None] * r_probe
    probe = _sample_points(front, px.ravel(), py.ravel()).reshape(px.shape + (3,))
    seen = cv2.remap(np.isfinite(front.U).all(2).astype(np.float32), px.astype(np.float32),
                     py.astype(np.float32), cv2.INTER_NEAREST, borderValue=0.0) > 0
    probe[~seen] = np.nan
    r_in = np.maximum(re - CROWN_INNER * depth, CROWN_FLOOR * re)
    return dict(index=idx.astype(np.int64), edge=along(re), inner=along(r_in),
                inner_fraction=((re - r_in) / depth).astype(np.float32),
                fraction=((rad - re) / depth).astype(np.float32), weight=fade.astype(np.float32),
                keep=keep.reshape(-1)[idx].astype(np.float32),
                ray=np.interp(ang, CROWN_RAYS, np.arange(len(CROWN_RAYS))).astype(np.float32),
                probe=probe.astype(np.float32))


def side_keep(region: np.ndarray, front: FrontalView, weight: float, left: bool = True) -> np.ndarray:
    """float (H, W): per pixel of the view, its true point's share of its baked point: 1 but on the
    pixels ``temple`` borrows (`even_head_side`), 1 - their blend weight there."""
    if not left:
        flipped = FrontalView(front.region[:, ::-1], front.U[:, ::-1], front.K, front.R, front.t)
        return side_keep(region[:, ::-1], flipped, weight, True)[:, ::-1]
    b = _bands(region, front.region)
    keep = np.ones(region.shape)
    keep[b.changed] = 1.0 - _blend_weight(b, _band_positions(b, "temple")[0], weight)[:, 0]
    return keep


JAW_SKIN_INSET = 6.0  # frontal px inside the face's edge where the jaw's skin is taken (its outline's shade left out)
JAW_SKIN_BAND = 8.0  # frontal px of the jaw's skin repeated outwards, mirrored at each end
JAW_FADE_ROWS = 12.0  # rows below the temple rows over which the skin fades in (ear height)


def jaw_skin(region: np.ndarray, U: np.ndarray, front: FrontalView, weight: float,
             left: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For the pixels `even_head_side` changes (same mask, same order): (bool (H, W) the mask,
    uint8 (N,) role, float64 (N, 3) skin points (NaN: none), float32 (N,) skin weight).

    Below the temple rows (`temple_rows`: the ear's height down to the chin) ``temple`` lays the
    temple rows' hair behind the jaw: right for long hair, a dark lock behind the jaw of a
    short-haired face. The alternative, chosen per photo at render time: the skin just inside the
    face's edge on the same row (`JAW_SKIN_INSET`, `JAW_SKIN_BAND` px of it repeated outwards,
    mirrored at each end), faded into the true points at the face's last row as the row's own band
    is, and faded in, in colour, over `JAW_FADE_ROWS` rows below the temple rows (the weight).
    Roles: `ROLE_BAND` the first copy of a jaw row (what the photo shows beside the jaw: hair,
    neck or background), `ROLE_HAIR` the temple rows (the photo's hair or skin beside the
    temples), `ROLE_JAW` the rest of the jaw rows; `ROLE_NONE` elsewhere."""
    H, W = region.shape
    if not left:
        ch, role, skin, wt = jaw_skin(*_flipped(region, U, front), weight, True)
        full = np.zeros((H, W, 5))
        full[ch] = np.c_[role, skin, wt]
        ch, full = ch[:, ::-1], full[:, ::-1]
        f = full[ch]
        return ch, f[:, 0].astype(np.uint8), f[:, 1:4], f[:, 4].astype(np.float32)
    b = _bands(region, front.region)
    rows, a_f, f_f, ys, xs = b.rows, b.a_f, b.f_f, b.ys, b.xs
    n = len(ys)
    role = np.zeros(n, np.uint8)
    skin = np.full((n, 3), np.nan)
    wt = np.zeros(n, np.float32)
    jaw_rows = rows & (temple_rows(b.face_f, f_f - a_f, rows) != np.arange(H))
    if not jaw_rows.any() or weight <= 0:
        return b.changed, role, skin, wt
    bottom = int(np.flatnonzero(jaw_rows).min()) - 1  # the temple rows' last
    _, d, own = _first_copy(b)
    jaw = jaw_rows[ys]
    role[~jaw] = ROLE_HAIR
    role[jaw] = np.where(own[jaw], ROLE_BAND, ROLE_JAW)
    band = np.full(int(jaw.sum()), JAW_SKIN_BAND)
    xj = f_f[ys[jaw]] + 0.5 + JAW_SKIN_INSET + _mirror_band(d[jaw], band, band)
    to_top, to_bottom = _row_fades(rows)
    w = weight * smoothstep(np.minimum(to_top, to_bottom) / FEATHER_ROWS)[ys[jaw], None]
    skin[jaw] = (1.0 - w) * U[ys[jaw], xs[jaw]] + w * _sample_points(front, xj, ys[jaw])
    wt[jaw] = smoothstep((ys[jaw] - bottom) / JAW_FADE_ROWS)
    return b.changed, role, skin, wt


@dataclass
class BorrowedSide:
    """What `borrow_from_frontal` changed in one view (the table's ``side_*`` arrays).

    Attributes: index: int64 (N,) flat pixel indices; true_points: float (N, 3) their true points
    (mm); role, skin_points, skin_weight: `jaw_skin`'s, reach_extent, reach_points, reach_row,
    probe: `temple_reach`'s; crown: `crown_reach`'s (None unless ``temple``)."""

    index: np.ndarray
    true_points: np.ndarray
    role: np.ndarray | None = None
    skin_points: np.ndarray | None = None
    skin_weight: np.ndarray | None = None
    reach_extent: np.ndarray | None = None
    reach_points: np.ndarray | None = None
    reach_row: np.ndarray | None = None
    probe: np.ndarray | None = None
    crown: dict | None = None


def borrow_from_frontal(scene, yaw: float, pitch: float, roll: float, view: ViewSpec, U: np.ndarray,
                        region: np.ndarray) -> BorrowedSide | None:
    """Apply the scene's `head_side` to one baked view in place (U: float (H, W, 3); region:
    uint8 (H, W)); only views turned about the vertical axis by at least `head_side_from`
    degrees, with a head. Returns what changed (`BorrowedSide`, with the jaw rows' skin
    alternative and the temples' reach for ``temple``) or None when nothing did."""
    if scene.head_side <= 0 or abs(yaw) < max(scene.head_side_from, 1e-6) or pitch != 0 or roll != 0 \
            or scene.background is None:
        return None
    front = frontal_view(scene, view)
    changed, pts = even_head_side(region, U, front, scene.head_side, left=yaw > 0, texture=scene.head_side_texture)
    side = BorrowedSide(np.flatnonzero(changed), U[changed].copy())
    if scene.head_side_texture == "temple":
        ch, side.role, side.skin_points, side.skin_weight = jaw_skin(region, U, front, scene.head_side, left=yaw > 0)
        assert np.array_equal(ch, changed)
        ch, side.reach_extent, side.reach_points, side.reach_row, side.probe = temple_reach(
            region, U, front, scene.head_side, left=yaw > 0)
        assert np.array_equal(ch, changed)
        center = _frontal_pixels(front, np.asarray(scene.landmarks3d, np.float64)[NOSE_BRIDGE:NOSE_BRIDGE + 1])[0]
        side.crown = crown_reach(region, U, front, center, side_keep(region, front, scene.head_side, left=yaw > 0))
    U[changed] = pts
    return side

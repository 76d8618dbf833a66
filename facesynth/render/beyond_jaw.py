"""The person's own jaw line in the cheek of a turned view (``render.beyond_jaw``, issue 13).

The generic face has one width for every photo. Where a person's face is narrower, the generic
face's edge projects into the photo beyond their jaw, and the face pixels in between sample what
the photo shows there: the wall, collar or hair beside the jaw. A frontal view shows that as the
person's own outline, which is right. A view turned towards that side shows it *inside* the
cheek: a wedge of wall between the jaw and the side of the head (the demo's light patch at mouth
height). Filling the wedge with the cheek's skin removes the person's outline too, which a face
descriptor reads (the identity distance rises). ``skin`` keeps the outline:

- `jaw_skin_photo`: the photo's pixels just beyond the jaw line (the landmarks' contour on the side
  the views turn towards, drawn in a little: it often lies on the wall just beyond the cheek) take
  the colour of the jaw's skin just inside it, darkened as the neck is in the jaw's shade
  (`jaw_side`'s shade: darkest at the line);
- `prepare_beyond_jaw`: per table turned `MIN_YAW` or more, the face pixels on the side the view
  reveals (beyond the nose line) near the face's edge;
- `beyond_jaw_inplace`: those pixels sample that copy of the photo instead of the photo. Beyond
  the jaw line the copy differs; elsewhere it is the photo, so the view is unchanged there. The
  skin `jaw_side` lays behind the jaw samples the same copy (its points lie on the generic face's
  edge, beyond a narrower jaw: the wall too).

Photos turned as far as the view (their own side of the face is in the photo: the renderer's
true-side tables) are left as they are. Coordinates: photo px, pixel centres at integers.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .. import ibug
from ..tables import REGION_FACE, LookupTable
from .jaw_side import neck_shade
from .surface import project_points, revealed_side

MODES = ("skin", "photo")  # render.beyond_jaw
MIN_YAW = 35.0  # degrees: views turned this far (measured on LFW: the 22-degree view's wedge is a sliver,
# and its fill cost identity there)
EDGE_BAND = 0.35  # of the face's width in the view: the face pixels near its revealed edge that are resampled
# (at 55-75 degrees samples beyond a narrower jaw lie up to a third of the width in: at 0.2 the demo
# kept a light fleck of wall at mouth height)
REACH = 0.3  # of the photo's jaw width: how far beyond the jaw line the photo's pixels are repainted
FADE_OUT = 0.4  # of REACH: the outer part of it over which the repaint fades back into the photo
WORK_WIDTH = 48.0  # px across the jaw of the grid the repaint is worked out on (a smooth field)
SHADE_SPAN = 0.1  # of the photo's jaw width: the shade's fall-off from the line (jaw_side's SHADE_PX in view px)
SUBPIXEL = 3  # fractional bits of the polygon rasterisation
SKIN_DEPTH = 0.1  # of the photo's jaw width: the skin inside the line whose colour the shade takes
INSET = 0.05  # of the photo's jaw width: how far inside the landmarks' jaw line the repaint starts
JAW_TAPER = (1, 3)  # iBUG contour points over which the repaint fades in from the ear down (the ear stays)


@dataclass
class CheekSide:
    """Per-table data: the face pixels `beyond_jaw_inplace` resamples.

    Attributes: idx: int64 (N,) flat indices into the (H, W) view; points: float32 (N, 3) their
    points (mm); planar: float32 (3, 1, N) the same as the fused sampler reads them; left: the
    revealed side is left of the nose (views turned to the image's right, yaw > 0)."""

    idx: np.ndarray
    points: np.ndarray
    planar: np.ndarray
    left: bool

    @property
    def nbytes(self) -> int:
        return self.idx.nbytes + self.points.nbytes + self.planar.nbytes


def prepare_beyond_jaw(table: LookupTable) -> CheekSide | None:
    """The table's `CheekSide`, or None for views turned less than `MIN_YAW` (or with no face)."""
    if abs(float(table.yaw)) < MIN_YAW - 1e-6:
        return None
    U = np.asarray(table.U, np.float32)
    face = (np.asarray(table.region) == REGION_FACE) & np.isfinite(U).all(2)
    if not face.any():
        return None
    H, W = face.shape
    left = float(table.yaw) > 0
    revealed = revealed_side(table)  # beyond the nose line
    if revealed is None:
        return None
    L2 = project_points(np.asarray(table.landmarks3d, np.float64), table.K, table.R, table.t)
    ys = np.arange(H, dtype=np.float32)[:, None]
    width = float(np.ptp(np.nonzero(face)[1])) + 1.0
    edge = cv2.distanceTransform(face.astype(np.uint8), cv2.DIST_L2, 3)
    below_eyes = ys > np.nanmin(L2[ibug.EYES, 1])  # the jaw line starts below the ear: nothing above the eyes
    pick = face & revealed & below_eyes & (edge <= EDGE_BAND * width)
    idx = np.flatnonzero(pick)
    if not len(idx):
        return None
    pts = np.ascontiguousarray(U.reshape(-1, 3)[idx])
    return CheekSide(idx.astype(np.int64), pts, np.ascontiguousarray(pts.T.reshape(3, 1, -1)), left)


def jaw_skin_photo(photo: np.ndarray, landmarks: np.ndarray, left: bool) -> np.ndarray | None:
    """A copy of uint8 (H, W, 3) `photo` whose pixels beyond the jaw line on one side (`left`:
    the image's left, iBUG contour points 1-8; else 8-15), within `REACH` of the jaw's width,
    take the colour of the skin just inside the line, shaded (module docs) and faded in from
    beside the ear (`JAW_TAPER`); None when there is nothing to repaint (no finite jaw, a jaw
    outside the photo). The repaint is smooth: it is worked out on a grid `WORK_WIDTH` px across
    the jaw (its cost does not grow with the photo) and blended in at the photo's resolution."""
    lm = np.asarray(landmarks, np.float64)
    a, b = JAW_TAPER
    jaw = lm[ibug.JAW[a:9]] if left else lm[ibug.JAW[8:17 - a]][::-1]  # (K, 2) from beside the ear to the chin
    outline = np.concatenate([lm[ibug.JAW], lm[ibug.BROWS][::-1]])  # the face's polygon: jaw, then brows
    width = float(np.linalg.norm(lm[ibug.JAW[-1]] - lm[ibug.JAW[0]]))
    if not np.isfinite(outline).all() or width < 4.0:
        return None
    h, w = photo.shape[:2]
    reach = REACH * width
    x0, y0 = np.maximum(np.floor(jaw.min(0) - reach - 2).astype(int), 0)
    x1, y1 = np.minimum(np.ceil(jaw.max(0) + reach + 3).astype(int), (w, h))
    if x1 - x0 < 4 or y1 - y0 < 4:
        return None
    crop = photo[y0:y1, x0:x1]
    k = max(1.0, width / WORK_WIDTH)  # photo px per grid px
    gw, gh = max(2, int(round((x1 - x0) / k))), max(2, int(round((y1 - y0) / k)))
    sx, sy = gw / (x1 - x0), gh / (y1 - y0)  # grid px per photo px (the grid spans the crop exactly)
    grid = lambda pts: (pts - (x0, y0) + 0.5) * (sx, sy) - 0.5  # noqa: E731  photo px -> grid px
    fixed = lambda pts: [np.round(grid(pts) * (1 << SUBPIXEL)).astype(np.int32)]  # noqa: E731
    # the ribbon beyond the line: the line and the line pushed out by `reach` along its normals
    tangent = np.gradient(jaw, axis=0)
    normal = np.stack([tangent[:, 1], -tangent[:, 0]], 1)
    normal /= np.maximum(np.hypot(normal[:, :1], normal[:, 1:]), 1e-9)
    normal *= np.sign(((jaw - lm[ibug.NOSE_TIP]) * normal).sum(1, keepdims=True) + 1e-9)  # outwards
    # the line drawn in by INSET: the landmarks' contour often lies on the wall just beyond the cheek
    jaw = jaw - normal * (INSET * width)
    outline = outline.copy()
    if left:
        outline[a:9] = jaw
    else:
        outline[8:17 - a] = jaw[::-1]
    ribbon = np.concatenate([jaw - normal, (jaw + normal * (reach + 2 * k))[::-1]])
    inside = np.zeros((gh, gw), np.uint8)
    cv2.fillPoly(inside, fixed(outline), 1, cv2.LINE_8, SUBPIXEL)
    zone = np.zeros_like(inside)
    cv2.fillPoly(zone, fixed(ribbon), 1, cv2.LINE_8, SUBPIXEL)
    zone &= 1 - inside
    if not zone.any() or not inside.any():
        return None
    dist = cv2.distanceTransform(1 - inside, cv2.DIST_L2, 3) * np.float32(k)  # photo px beyond the outline
    # the colour of the skin just inside the line, carried outwards (a normalised blur of the face's
    # pixels near the line: its colour, not its texture)
    small = cv2.resize(crop, (gw, gh), interpolation=cv2.INTER_LINEAR) if k > 1.0 else crop  # blurred below
    skin_w = ((inside > 0) & (cv2.distanceTransform(inside, cv2.DIST_L2, 3) * k <= SKIN_DEPTH * width))
    colour = _carried_colour(small, skin_w.astype(np.float32), (REACH + SKIN_DEPTH) * width / k)
    colour *= neck_shade(dist, SHADE_SPAN * width)[..., None]  # the neck in the jaw's shade, as behind the jaw
    # faded in from beside the ear (along the chord from the taper's first point to its last), with a
    # soft step at the line and no edge where the reach ends
    p0, chord = grid(jaw[0]), grid(jaw[b - a]) - grid(jaw[0])
    chord = (chord / max(float(chord @ chord), 1e-9)).astype(np.float32)
    f = np.clip((np.arange(gh, dtype=np.float32)[:, None] - np.float32(p0[1])) * chord[1] +
                (np.arange(gw, dtype=np.float32)[None, :] - np.float32(p0[0])) * chord[0], 0.0, 1.0)
    alpha = np.minimum(dist * np.float32(1.0 / max(1.5, width / 80.0, k)), 1.0)
    end = np.clip((np.float32(reach) - dist) * np.float32(1.0 / (FADE_OUT * reach)), 0.0, 1.0)
    alpha *= end * end * (3.0 - 2.0 * end)
    alpha *= f * f * (3.0 - 2.0 * f)
    alpha *= zone
    colour = np.clip(colour + 0.5, 0, 255).astype(np.uint8)
    if k > 1.0:  # back to the photo's resolution: both fields are smooth
        colour = cv2.resize(colour, (x1 - x0, y1 - y0), interpolation=cv2.INTER_LINEAR)
        alpha = cv2.resize(alpha, (x1 - x0, y1 - y0), interpolation=cv2.INTER_LINEAR)
        face = np.zeros(alpha.shape, np.uint8)  # the face's own pixels stay as they are, to the pixel
        cv2.fillPoly(face, [np.round((outline - (x0, y0)) * (1 << SUBPIXEL)).astype(np.int32)], 1, cv2.LINE_8,
                     SUBPIXEL)
        alpha[face > 0] = 0.0
    out = photo.copy()
    out[y0:y1, x0:x1] = cv2.blendLinear(colour, crop, alpha, 1.0 - alpha)
    return out


def _carried_colour(img: np.ndarray, weight: np.ndarray, reach: float) -> np.ndarray:
    """float32 (h, w, 3): the colour of uint8 `img` under float32 (h, w) `weight` (0..1), carried
    `reach` px around it by a normalised blur (two box passes of that width: every pixel within
    reach has some weight)."""
    box = int(reach + 1.0) | 1
    num = cv2.blur(cv2.blur(img.astype(np.float32) * weight[..., None], (box, box)), (box, box))
    den = cv2.blur(cv2.blur(weight, (box, box)), (box, box))
    num /= np.maximum(den, 1e-6)[..., None]
    return num


def beyond_jaw_inplace(view: np.ndarray, jaw_source, cheek: CheekSide, M: np.ndarray, interpolation: str = "cubic",
                       kernel: str = "auto") -> None:
    """Resample the table's revealed face pixels of a view just sampled (uint8 (H, W, 3), in
    place) from `jaw_source` (the `Source` of `jaw_skin_photo`) with the input camera M (3, 4)."""
    from .warp import resample_pixels

    resample_pixels(view, cheek.idx, jaw_source, cheek.points, cheek.planar, M, interpolation, kernel)


class JawPhoto:
    """One photo's `jaw_skin_photo` copies as `Source`s, made on first use per side and shared
    by the photo's views. `source` is the prepared photo, `landmarks` (68, 2) its landmarks (px,
    in the orientation it is sampled in)."""

    def __init__(self, source, landmarks: np.ndarray):
        self.base, self.landmarks = source, landmarks
        self._sides: dict[bool, object] = {}

    def source(self, left: bool):
        """The retouched photo's Source for one side, or None when it has nothing to repaint."""
        if left not in self._sides:
            photo = jaw_skin_photo(self.base.photo, self.landmarks, left)
            self._sides[left] = None if photo is None else self.base.with_photo(photo)
        return self._sides[left]

"""Soft symmetry for the head and the background beside it in a frontal view
(``render.symmetry_context``).

A photo turned 15 degrees or more sees the far side of the head (the side away from its camera)
at a grazing angle and hides the background beside it behind the head, and the person's hair
stands past the generic head there. Sampled as it is, the frontal view of such a photo shows the
head's far edge twice (the real head's edge or hair, then the generic head's, a second head
beside the first); the occlusion fill, which moves the hidden background out from beside the
head, cuts the hair past the generic outline into steps and leaves an ear or a collar floating
beside the head. Soft symmetry mends the face from its mirror image; this mends the head and the
background beside it on the far side the same way: they take the view's mirror image (x -> -x,
what the photo shows of the near side, which it sees well), in full over the head and over a band
beyond the head's outline that widens with the photo's turn (`BAND_PER_DEGREE`: the strip the head
hides in the photo grows with it, and so does the hair the photo shows squeezed there), fading out
beyond it (`BAND_FADE`) into the background the photo shows itself. The face is soft symmetry's
but for its rim (`RIM`): where the person's far cheek is narrower than the generic one, or the turn
moves its outline in, the photo's own outline lands inside the generic face's edge, a thin second
contour down the cheek even on photos turned 5-10 degrees; the rim takes its mirror too (not the
eyes). The head comes out as symmetric as the face does, its hair the near side's.

Only frontal tables (yaw and roll 0, any pitch: the camera stands in the head's plane of symmetry,
so the mirror image of what a pixel sees is what the pixel mirrored about the principal point's
column sees, whatever the surface) and views soft symmetry or ``frontalize`` runs on; the renderer
then leaves the occlusion fill out of the view (what it would move lies in the mirrored band).

Units: mm in the model frame (x the head's left-right axis, 0 its midline), table pixels.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from ..tables import REGION_BACK_PLANE, REGION_FACE, REGION_HEAD, REGION_SIDE_PLANE
from .camera import px_per_mm
from .surface import smoothstep

TURN_FROM = 5.0  # degrees, the photo's viewing yaw: below it the view is left as it is (both sides seen
# alike) ...
TURN_FULL = 10.0  # ... and from here on mirrored in full (smoothly in between)
FAR_FROM = 35.0  # mm past the midline on the far side where the mirror begins (the crown and forehead
# between, which the photo sees well, stay its own: the person's parting) ...
FAR_RAMP = 20.0  # ... and over how many mm it comes in fully
BAND_PER_DEGREE = 1.0  # mm of background beyond the head's outline mirrored in full, per degree of turn
BAND_FADE = 25.0  # mm beyond that over which the mirror fades out into the photo's own background
RIM = 20.0  # mm inside the face's edge that its far side's mirror reaches ...
RIM_FULL = 8.0  # ... in full within this of the edge
EYE_FEATHER = 3.0  # px over which the rim's mirror fades out towards the eye regions (never on them)
WEIGHT_SIGMA = 1.5  # px: the weights smoothed (no step where the rest of the face begins)
TURN_STEP = 2.5  # degrees: the band is worked out once per table and side for turns this far apart
CONTEXT_REGIONS = (REGION_HEAD, REGION_BACK_PLANE, REGION_SIDE_PLANE)


@dataclass
class ContextMirror:
    """Per frontal table: where its head and background pixels lie, for the weights of the mirror.

    Attributes:
        sides: {side: (x0, x1, far, gap, eyes)} for a photo whose camera stands on `side` (+1 / -1,
            model x) of the head: the columns x0..x1 of the other side's head, background and
            face rim pixels (whose mirror columns lie in the view), float32 (H, x1 - x0) `far`
            how far each lies on that side (`FAR_FROM`, `FAR_RAMP`: 0 .. 1), times the rim's
            weight on the face (`RIM`; 0 on the rest of the face, the eyes and pixels without a
            point), `gap` its distance from the face and head in the view (mm at the head's
            centre's scale; 0 on them) and `eyes` int32 (k,) the flat indices in the box of the
            eye pixels and of those whose mirror is one (their weight stays exactly 0).
        mirror_sum: column c's mirror column is mirror_sum - c (twice the principal point's
            column, rounded).
    """

    sides: dict
    mirror_sum: int
    _bands: dict = field(default_factory=dict, repr=False)  # `band_weights`, made on first use

    @property
    def nbytes(self) -> int:
        own = sum(far.nbytes + gap.nbytes + eyes.nbytes for _, _, far, gap, eyes in self.sides.values())
        return own + sum(q.nbytes for _, q in filter(None, self._bands.values()))


def is_mirror_frontal(yaw: float, roll: float) -> bool:
    """Whether a table of this pose sees its mirror image (x -> -x) as its own, flipped."""
    return abs(yaw) < 0.51 and abs(roll) < 0.51


def rim_weight(face: np.ndarray, scale: float) -> np.ndarray:
    """float64 (H, W): the far side's mirror weight on bool (H, W) `face` by how far each pixel
    lies inside its edge (`scale` px per mm): 1 within RIM_FULL mm, falling to 0 at RIM."""
    inside = cv2.distanceTransform(face.astype(np.uint8), cv2.DIST_L2, 3) / scale  # mm in from the edge
    return 1.0 - smoothstep(RIM_FULL, RIM, inside)


def prepare_context_mirror(U: np.ndarray, region: np.ndarray, eye_mask: np.ndarray, K: np.ndarray, R: np.ndarray,
                           t: np.ndarray) -> ContextMirror | None:
    """The `ContextMirror` of a frontal table: U float (H, W, 3) its points, region uint8 (H, W),
    eye_mask bool (H, W), K, R, t its camera. None when it has no pixel off the midline to mirror."""
    H, W = region.shape
    finite = np.isfinite(U).all(2)
    mirror_sum = int(round(2.0 * float(K[0, 2])))
    cols = np.arange(W)
    in_view = ((mirror_sum - cols >= 0) & (mirror_sum - cols < W))[None, :]
    face = finite & (region == REGION_FACE)
    solid = finite & np.isin(region, (REGION_FACE, REGION_HEAD))
    scale = px_per_mm(K, R, t)  # at the head's centre
    gap = (cv2.distanceTransform((~solid).astype(np.uint8), cv2.DIST_L2, 3) / scale).astype(np.float32)
    eyes = np.asarray(eye_mask, bool)
    eyes = eyes | eyes[:, np.clip(mirror_sum - cols, 0, W - 1)]  # nor does an eye's colour go anywhere
    clear = smoothstep(0.0, EYE_FEATHER, cv2.distanceTransform((~eyes).astype(np.uint8), cv2.DIST_L2, 3))
    weight = np.where(face, rim_weight(face, scale) * clear,
                      np.isin(region, CONTEXT_REGIONS).astype(np.float64))
    weight = np.where(finite & in_view, weight, 0.0)
    x = np.where(finite, U[..., 0], 0.0).astype(np.float32)
    sides = {}
    for side in (1, -1):
        far = (weight * smoothstep(FAR_FROM, FAR_FROM + FAR_RAMP, -side * x)).astype(np.float32)
        on = np.flatnonzero((far > 0).any(0))
        if len(on):
            x0, x1 = int(on.min()), int(on.max()) + 1
            sides[side] = (x0, x1, np.ascontiguousarray(far[:, x0:x1]), np.ascontiguousarray(gap[:, x0:x1]),
                           np.flatnonzero(eyes[:, x0:x1]).astype(np.int32))
    return ContextMirror(sides, mirror_sum) if sides else None


def mirrors(photo_yaw: float | None) -> bool:
    """Whether a frontal view of a photo whose camera sees the head turned `photo_yaw` degrees
    (its viewing yaw) takes the context's mirror at all."""
    return photo_yaw is not None and abs(float(photo_yaw)) > TURN_FROM


def band_weights(cm: ContextMirror, side: int, turn: float) -> tuple[tuple[int, int, int, int], np.ndarray] | None:
    """(box (y0, y1, x0, x1) of the pixels that mirror, uint8 weights (y1 - y0, x1 - x0) of the mirror
    image in 1/255) for a photo whose camera stands on `side` (+1 / -1) and sees the head turned
    `turn` degrees, before the turn's ramp; None when nothing mirrors. Worked out once per side
    for the nearest multiple of TURN_STEP (the band moves by TURN_STEP x BAND_PER_DEGREE mm)."""
    key = (side, int(round(turn / TURN_STEP)))
    if key not in cm._bands:
        cm._bands[key] = None
        if side in cm.sides:
            x0, x1, far, gap, eyes = cm.sides[side]
            band = BAND_PER_DEGREE * key[1] * TURN_STEP
            u = np.clip((band + BAND_FADE - gap) * np.float32(1.0 / BAND_FADE), 0.0, 1.0)
            w = u * u * (3.0 - 2.0 * u)  # 1 - smoothstep(band, band + BAND_FADE, gap) ...
            w *= far  # ... on the far side
            cv2.GaussianBlur(w, (0, 0), WEIGHT_SIGMA, dst=w)
            w.reshape(-1)[eyes] = 0.0  # the blur spread a little onto them
            q = np.rint(w * 255.0).astype(np.uint8)
            rows, cols = np.flatnonzero(q.any(1)), np.flatnonzero(q.any(0))
            if len(rows):
                y0, y1, c0, c1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
                cm._bands[key] = ((y0, y1, x0 + c0, x0 + c1), np.ascontiguousarray(q[y0:y1, c0:c1]))
    return cm._bands[key]


def context_weights(cm: ContextMirror, cam_center: np.ndarray, photo_yaw: float
                    ) -> tuple[tuple[int, int, int, int], np.ndarray] | None:
    """(box (y0, y1, x0, x1), float32 weights (y1 - y0, x1 - x0) of the mirror image) for the view
    of a photo whose camera stands at `cam_center` (float (3,), model frame, mm) and sees the head
    turned `photo_yaw` degrees; None when nothing mirrors."""
    turn = abs(float(photo_yaw))
    ramp = float(smoothstep(TURN_FROM, TURN_FULL, turn))
    side = 1 if float(np.asarray(cam_center).reshape(3)[0]) >= 0 else -1
    got = band_weights(cm, side, turn) if ramp > 0 else None
    if got is None:
        return None
    box, q = got
    w = q.astype(np.float32)
    w *= np.float32(ramp / 255.0)
    return box, w


def context_mirror_inplace(view: np.ndarray, cm: ContextMirror, cam_center: np.ndarray, photo_yaw: float
                           ) -> np.ndarray:
    """Blend the far side's head and background of `view` (uint8 (H, W, 3), the whole frontal view
    as sampled, written into and returned) with its mirror image by `context_weights`."""
    got = context_weights(cm, cam_center, photo_yaw)
    if got is None:
        return view
    (y0, y1, x0, x1), w = got
    m0, m1 = cm.mirror_sum - (x1 - 1), cm.mirror_sum - x0 + 1  # the box's mirror columns, in order
    mirrored = cv2.flip(view[y0:y1, m0:m1], 1)  # (numpy's reversed copy is 30x slower)
    view[y0:y1, x0:x1] = cv2.blendLinear(view[y0:y1, x0:x1], mirrored, 1.0 - w, w)
    return view

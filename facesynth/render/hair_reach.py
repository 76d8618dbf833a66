"""How far out the hair beside the temples reaches, read per photo (``render.hair_reach``).

The bake lays the band between the face's edge and the generic head's outline beside the temples
over the side of the head behind a turned face (``bake.head_side_texture: temple``). That outline
holds the volume of a full head of hair; beside the temples of short or flat hair, or of a
narrower head, the band's outer part is the wall behind the person, and the views repeat it: light
ribs between dark locks over the side of the head. The tables carry a probe across the temple
rows' bands and, per borrowed pixel, its point drawn in towards the face's edge
(`bake.borrow.temple_reach`). Per photo, the probe's colours (CIELAB) are compared with the colour
next to the face and with the background beyond the outline. On each probe row, the share of the
band that is not the wall (nearer the wall's colour than the colour next to the face, and close to
it) is the reach there, and the temples' pixels sample their points drawn in that far (the hair's
texture a little wider, no wall). A photo's first view with a probe reads the reach and its other
views take it (`HairReach`); photos whose hair and background look alike keep the band as baked.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..tables import REACH_MIN, LookupTable

MODES = ("auto", "full")  # render.hair_reach
CONTRAST = 16.0  # CIELAB units (OpenCV's 8-bit scale): hair and background nearer than this cannot be told apart
HAIR_FRACTIONS = (0.05, 0.3)  # of the band, from the face's edge: the hair's reference
WALL_NEAR = 20.0  # CIELAB units: a band sample further than this from the background's colour is not the wall
BACKGROUND_FROM = 1.2  # of the band, from the face's edge: beyond the outline, the background's reference


@dataclass
class HairReach:
    """One photo's reach: `mode` (``auto``) and, once its first view has read it, `reach` (float
    (R,): per probe row, the fraction of the band beside the temples that is not the wall,
    `REACH_MIN` .. 1), which its other views reuse."""

    mode: str = "auto"
    reach: np.ndarray | None = None

    def __post_init__(self):
        if self.mode != "auto":
            raise ValueError(f"hair_reach mode {self.mode!r}: expected 'auto'")


@dataclass
class ReachSide:
    """Per-table data of the reach (flat pixel indices into the (H, W) view).

    Attributes: idx: int64 (N,) the pixels from the temples' band; short, delta: float32 (3, 1, N)
    their points drawn in to `REACH_MIN` and the way from there to their points as baked (mm,
    planar: the fused sampler's layout); extent: float32 (N,) the fraction of the band their copy
    spans; row0, row1: int64 (N,), row_w: float32 (N,) the two probe rows around theirs and the
    second one's weight; probe: float32 (M, 3) the probe's points that see something (mm) and
    probe_planar, the same (3, 1, M); probe_row: int64 (M,) their row of the R (`n_rows`) temple
    rows; probe_fraction: float32 (M,) where along the band (0 the face's edge, 1 the outline)."""

    idx: np.ndarray
    short: np.ndarray
    delta: np.ndarray
    extent: np.ndarray
    row0: np.ndarray
    row1: np.ndarray
    row_w: np.ndarray
    probe: np.ndarray
    probe_planar: np.ndarray
    probe_row: np.ndarray
    probe_fraction: np.ndarray
    n_rows: int

    @property
    def nbytes(self) -> int:
        return sum(v.nbytes for v in vars(self).values() if isinstance(v, np.ndarray))


def prepare_hair_reach(table: LookupTable) -> ReachSide | None:
    """The table's `ReachSide`, or None when its bake left no probe (other textures, tables baked
    before it, views without a borrowed side)."""
    if table.side_index is None or table.side_reach_points is None or table.side_probe is None:
        return None
    ext = np.asarray(table.side_reach_extent, np.float32)
    short = np.asarray(table.side_reach_points, np.float32).reshape(-1, 3)
    probe = np.asarray(table.side_probe, np.float32)
    has = (ext > 0) & np.isfinite(short).all(1)
    seen = np.isfinite(probe).all(2)
    if not has.any() or not seen.any():
        return None
    idx = np.asarray(table.side_index, np.int64)[has]
    points = np.asarray(table.U, np.float32).reshape(-1, 3)[idx]
    R = int(probe.shape[0])
    row = np.clip(np.asarray(table.side_reach_row, np.float32)[has], 0, R - 1)
    row0 = np.floor(row).astype(np.int64)
    row1 = np.minimum(row0 + 1, R - 1)
    planar = lambda a: np.ascontiguousarray(a.T.reshape(3, 1, -1), np.float32)
    prow, pcol = np.nonzero(seen)
    return ReachSide(idx, planar(short[has]), planar(points - short[has]), ext[has], row0, row1,
                     (row - row0).astype(np.float32), np.ascontiguousarray(probe[seen]), planar(probe[seen]),
                     prow.astype(np.int64), np.asarray(table.side_probe_fractions, np.float32)[pcol], R)


def read_reach(lab: np.ndarray, row: np.ndarray, fraction: np.ndarray, n_rows: int) -> np.ndarray:
    """float (R,) per temple row, the share of the band beside the temples that is hair
    (`REACH_MIN` .. 1), from float32 (M, 3) CIELAB colours of the photo on the R = `n_rows` rows
    (`row`: int (M,)) at `fraction` (M,) of the band: the share of the band, up to the outline,
    whose colour is nearer the hair's (next to the face) than the background's (beyond the
    outline), smoothed over neighbouring rows. All 1 when the two references are missing or look
    alike (`CONTRAST`)."""
    near = (fraction >= HAIR_FRACTIONS[0]) & (fraction <= HAIR_FRACTIONS[1])
    far = fraction >= BACKGROUND_FROM
    if not near.any() or not far.any():
        return np.ones(n_rows)
    hair, bg = np.median(lab[near], 0), np.median(lab[far], 0)
    gap = hair - bg
    if float(gap @ gap) < CONTRAST ** 2:
        return np.ones(n_rows)
    band = fraction <= 1.0
    to_hair, to_bg = lab[band] - hair, lab[band] - bg
    d_bg = np.einsum("ij,ij->i", to_bg, to_bg)
    not_wall = (np.einsum("ij,ij->i", to_hair, to_hair) <= d_bg) | (d_bg > WALL_NEAR ** 2)
    n = np.bincount(row[band], minlength=n_rows)
    share = np.bincount(row[band], weights=not_wall, minlength=n_rows) / np.maximum(n, 1)
    share = np.where(n > 0, share, share[n > 0].mean() if (n > 0).any() else 1.0)
    padded = np.r_[share[:1], share, share[-1:]]
    share = 0.25 * padded[:-2] + 0.5 * padded[1:-1] + 0.25 * padded[2:]  # no row alone decides
    return np.clip(share, REACH_MIN, 1.0)


def hair_reach_inplace(view: np.ndarray, source, rs: ReachSide, M: np.ndarray, choice: HairReach | str = "auto",
                       interpolation: str = "cubic", kernel: str = "auto") -> np.ndarray:
    """Resample, in a view just sampled (uint8 (H, W, 3), in place) with the input camera M
    (3, 4), the temples' pixels at their points drawn in to the photo's reach (`choice`'s,
    read here by `read_reach` if it has not been yet; a mode string: read for this view alone).
    Returns the reach per probe row (all 1: the view is unchanged)."""
    from .warp import resample_pixels, sample_points

    if isinstance(choice, str):
        choice = HairReach(choice)
    if choice.reach is None:
        rgb = sample_points(source, rs.probe, rs.probe_planar, M, interpolation, kernel)
        lab = cv2.cvtColor(rgb.reshape(-1, 1, 3), cv2.COLOR_BGR2LAB).reshape(-1, 3).astype(np.float32)
        choice.reach = read_reach(lab, rs.probe_row, rs.probe_fraction, rs.n_rows)
    reach = np.asarray(choice.reach, np.float32)
    if reach.min() >= 1.0:
        return choice.reach
    if len(reach) != rs.n_rows:  # read on a table with other probe rows: the same heights
        reach = np.interp(np.linspace(0, len(reach) - 1, rs.n_rows), np.arange(len(reach)), reach).astype(np.float32)
    at = reach[rs.row0] + rs.row_w * (reach[rs.row1] - reach[rs.row0])
    c = np.minimum(at / rs.extent, np.float32(1.0))  # >= REACH_MIN / extent >= REACH_MIN
    t = (c - np.float32(REACH_MIN)) * np.float32(1.0 / (1.0 - REACH_MIN))
    planar = rs.delta * t  # (3, 1, N); the pixels left at their point sample what they had
    planar += rs.short
    resample_pixels(view, rs.idx, source, planar.reshape(3, -1).T, planar, M, interpolation, kernel)
    return choice.reach

"""How far out the hair beside the temples reaches, read per photo (``render.hair_reach``).

The bake lays the band between the face's edge and the generic head's outline beside the temples
over the side of the head behind a turned face (``bake.head_side_texture: temple``). That outline
holds the volume of a full head of hair; beside the temples of short or flat hair, or of a
narrower head, the band's outer part is the wall behind the person, and the views repeat it: light
ribs between dark locks over the side of the head. The tables carry a probe across the temple
rows' bands and, per borrowed pixel, its point drawn in towards the face's edge
(`bake.borrow.temple_reach`). Per photo: the probe's colours (CIELAB) are compared with the hair
next to the face and with the background beyond the outline; on each probe row, the share of the
band that looks like hair is the reach there, and the temples' pixels sample their points drawn in
that far (the hair's texture a little wider, no wall). A photo's first view with a probe reads the reach and its other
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
BACKGROUND_FROM = 1.2  # of the band, from the face's edge: beyond the outline, the background's reference


@dataclass
class HairReach:
    """One photo's reach: `mode` (``auto``) and, once its first view has read it, `reach` (float
    (R,): per probe row, the fraction of the band beside the temples that is hair, `REACH_MIN`
    .. 1), which its other views reuse."""

    mode: str = "auto"
    reach: np.ndarray | None = None

    def __post_init__(self):
        if self.mode != "auto":
            raise ValueError(f"hair_reach mode {self.mode!r}: expected 'auto'")


@dataclass
class ReachSide:
    """Per-table data of the reach (flat pixel indices into the (H, W) view).

    Attributes: idx: int64 (N,) the pixels from the temples' band; points, short: float32 (N, 3)
    their points as baked and drawn in to `REACH_MIN` (mm); extent: float32 (N,) the fraction of
    the band their copy spans; row: float32 (N,) where their temple row lies among the probe's
    rows; probe: float32 (M, 3) the probe's points that see something (mm),
    at probe_row, probe_col: int64 (M,) of an (R, S) grid across R temple rows at `fractions`:
    float32 (S,) of the band."""

    idx: np.ndarray
    points: np.ndarray
    short: np.ndarray
    extent: np.ndarray
    row: np.ndarray
    probe: np.ndarray
    probe_row: np.ndarray
    probe_col: np.ndarray
    fractions: np.ndarray
    n_rows: int = 0  # R
    planar: np.ndarray = None  # float32 (3, 1, M) the probe as the fused sampler reads it

    def __post_init__(self):
        if self.planar is None:
            self.planar = np.ascontiguousarray(self.probe.T.reshape(3, 1, -1))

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
    row, col = np.nonzero(seen)
    return ReachSide(idx, np.ascontiguousarray(points), np.ascontiguousarray(short[has]), ext[has],
                     np.asarray(table.side_reach_row, np.float32)[has], np.ascontiguousarray(probe[seen]),
                     row.astype(np.int64), col.astype(np.int64), np.asarray(table.side_probe_fractions, np.float32),
                     int(probe.shape[0]))


def read_reach(lab: np.ndarray, fractions: np.ndarray) -> np.ndarray:
    """float (R,) per temple row, the share of the band beside the temples that is hair
    (`REACH_MIN` .. 1), from float32 (R, S, 3) CIELAB colours of the photo across the R rows at
    `fractions` (S,) of the band (NaN: nothing there): the share of the band, up to the outline,
    whose colour is nearer the hair's (next to the face) than the background's (beyond the
    outline), smoothed over neighbouring rows. All 1 when the two references are missing or look
    alike (`CONTRAST`)."""
    R = lab.shape[0]
    seen = np.isfinite(lab).all(2)
    near = seen & ((fractions >= HAIR_FRACTIONS[0]) & (fractions <= HAIR_FRACTIONS[1]))[None, :]
    far = seen & (fractions >= BACKGROUND_FROM)[None, :]
    if not near.any() or not far.any():
        return np.ones(R)
    hair, bg = np.median(lab[near], 0), np.median(lab[far], 0)
    if float(np.linalg.norm(hair - bg)) < CONTRAST:
        return np.ones(R)
    like_hair = np.linalg.norm(lab - hair, axis=2) <= np.linalg.norm(lab - bg, axis=2)
    band = seen & (fractions <= 1.0)[None, :]
    n = band.sum(1)
    share = (like_hair & band).sum(1) / np.maximum(n, 1)
    share = np.where(n > 0, share, share[n > 0].mean() if (n > 0).any() else 1.0)
    padded = np.r_[share[:1], share, share[-1:]]
    share = 0.25 * padded[:-2] + 0.5 * padded[1:-1] + 0.25 * padded[2:]  # no row alone decides
    return np.clip(share, REACH_MIN, 1.0)


def hair_reach_inplace(view: np.ndarray, source, rs: ReachSide, M: np.ndarray, choice: HairReach | str = "auto",
                       interpolation: str = "cubic", kernel: str = "auto") -> float:
    """Resample, in a view just sampled (uint8 (H, W, 3), in place) with the input camera M
    (3, 4), the temples' pixels at their points drawn in to the photo's reach (`choice`'s,
    read here by `read_reach` if it has not been yet; a mode string: read for this view alone).
    Returns the reach per probe row (all 1: the view is unchanged)."""
    from .warp import sample_points

    if isinstance(choice, str):
        choice = HairReach(choice)
    if choice.reach is None:
        rgb = sample_points(source, rs.probe, rs.planar, M, interpolation, kernel)
        lab = cv2.cvtColor(rgb.reshape(-1, 1, 3), cv2.COLOR_BGR2LAB).reshape(-1, 3).astype(np.float32)
        grid = np.full((rs.n_rows, len(rs.fractions), 3), np.nan, np.float32)
        grid[rs.probe_row, rs.probe_col] = lab
        choice.reach = read_reach(grid, rs.fractions)
    reach = np.interp(rs.row, np.arange(len(choice.reach)), choice.reach).astype(np.float32)
    c = np.clip(reach / rs.extent, REACH_MIN, 1.0)
    move = c < 0.999
    if not move.any():
        return choice.reach
    t = ((c[move] - REACH_MIN) / (1.0 - REACH_MIN))[:, None]
    short = rs.short[move]
    pts = np.ascontiguousarray(short + t * (rs.points[move] - short), np.float32)
    view.reshape(-1, 3)[rs.idx[move]] = sample_points(source, pts, np.ascontiguousarray(pts.T.reshape(3, 1, -1)), M,
                                                       interpolation, kernel)
    return choice.reach

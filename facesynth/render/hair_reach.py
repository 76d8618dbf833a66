"""How far the hair beside the temples and over the crown reaches, read per photo (``render.hair_reach``).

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

The crown the same way: above the face the generic outline's hair volume lies over the wall
behind a bald or close-cropped head, which a turned view showed as a glassy dome of wall. The
tables carry, per crown pixel, its ray from the bridge of the nose (the frontal points at the face's
top edge and inside it, and how far out it lies) and a probe along those rays
(`bake.borrow.crown_reach`). The photo's reach per ray, read against the colour just inside the
face's top edge, lays the crown out of what lies within it (`crown_layout`: the scalp or hair out
to the reach and the forehead's top inside the edge, mirrored at each end): never the wall, the
photo's texture scale kept. On the borrowed side's first rows, where the crown's true points and
the temples' borrowed ones are blended, each draw applies to its own share of the point. Views of
photos that see their own side (`Renderer.with_true_side`) keep the crown's, on the true points.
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
CROWN_NEAR = (-0.3, -0.05)  # of the dome's depth, from the face's top edge: the crown's reference (inside the face's
# edge: the forehead's top, scalp or hair; above it a bald head's dome is the wall already)
CROWN_SCALP = 0.6  # of the dome's depth: before a wall darker than the forehead, the least reach read as a bald
# scalp's (shorter: a hairline, dark hair that looks like the wall; the crown is left as baked)


@dataclass
class HairReach:
    """One photo's reach: `mode` (``auto``) and, once its first view with each probe has read it,
    `reach` (float (R,): per temple probe row, the fraction of the band beside the temples that is
    not the wall, `REACH_MIN` .. 1) and `crown` (float (R,): the same per ray over the crown),
    which its other views reuse."""

    mode: str = "auto"
    reach: np.ndarray | None = None
    crown: np.ndarray | None = None

    def __post_init__(self):
        if self.mode != "auto":
            raise ValueError(f"hair_reach mode {self.mode!r}: expected 'auto'")


@dataclass
class Probe:
    """Where a reach is read: points: float32 (M, 3) the probe's points that see something (mm) and
    planar, the same (3, 1, M); row: int64 (M,) their row (temples) or ray (crown) of `n_rows`;
    fraction: float32 (M,) where along the band (0 the face's edge, 1 the head's outline)."""

    points: np.ndarray
    planar: np.ndarray
    row: np.ndarray
    fraction: np.ndarray
    n_rows: int

    @property
    def nbytes(self) -> int:
        return sum(v.nbytes for v in vars(self).values() if isinstance(v, np.ndarray))


@dataclass
class ReachSide:
    """Per-table data of the reach (flat pixel indices into the (H, W) view).

    Attributes: idx: int64 (N,) the pixels drawn in (the temples' band, the crown, or both);
    base: float32 (3, 1, N) their points as the table holds them (mm, planar: the fused sampler's
    layout); temple: float32 (3, 1, N) the way from each one's point drawn in fully by the
    temples' reach (`REACH_MIN`) to its base (0 off the temples); extent: float32 (N,) the
    fraction of the band beside the temples each one's copy spans (1 off the temples); row0, row1:
    int64 (N,), row_w: float32 (N,) the two probe rows around theirs and the second one's weight;
    true, edge, inner: float32 (3, 1, N) the crown's true points and the frontal points on their
    rays at the face's top edge and inside it; fraction, inner_fraction: float32 (N,) how far out
    the true point and how far in the inner one lie (of the dome's depth: 1 the head's outline); share: float32 (N,) the
    crown layout's share of the point (0 off the crown); ray0, ray1, ray_w: the crown's rays as the
    rows; temple_probe, crown_probe: `Probe` or None."""

    idx: np.ndarray
    base: np.ndarray
    temple: np.ndarray
    extent: np.ndarray
    row0: np.ndarray
    row1: np.ndarray
    row_w: np.ndarray
    true: np.ndarray
    edge: np.ndarray
    inner: np.ndarray
    fraction: np.ndarray
    share: np.ndarray
    inner_fraction: np.ndarray
    ray0: np.ndarray
    ray1: np.ndarray
    ray_w: np.ndarray
    temple_probe: Probe | None
    crown_probe: Probe | None

    @property
    def nbytes(self) -> int:
        return sum(v.nbytes for v in vars(self).values() if isinstance(v, (np.ndarray, Probe)))


def _planar(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(a, np.float32).reshape(-1, 3).T.reshape(3, 1, -1))


def _probe(probe: np.ndarray, fractions: np.ndarray) -> Probe | None:
    probe = np.asarray(probe, np.float32)
    seen = np.isfinite(probe).all(2)
    if not seen.any():
        return None
    prow, pcol = np.nonzero(seen)
    pts = np.ascontiguousarray(probe[seen])
    return Probe(pts, _planar(pts), prow.astype(np.int64), np.asarray(fractions, np.float32)[pcol], int(probe.shape[0]))


def _between(pos: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    pos = np.clip(np.asarray(pos, np.float32), 0, n - 1)
    lo = np.floor(pos).astype(np.int64)
    return lo, np.minimum(lo + 1, n - 1), (pos - lo).astype(np.float32)


def prepare_hair_reach(table: LookupTable, true_side: bool = False) -> ReachSide | None:
    """The table's `ReachSide`, or None when its bake left no probe (other textures, tables baked
    before it, views without a borrowed side). `true_side`: for the table with its borrowed side
    back on its true points (`Renderer.with_true_side`): the crown's draw-in alone, on them."""
    if table.side_index is None:
        return None
    H, W = table.size
    U = np.asarray(table.U, np.float32).reshape(-1, 3)
    true = U.copy()
    side_idx = np.asarray(table.side_index, np.int64)
    true[side_idx] = np.asarray(table.side_points, np.float32).reshape(-1, 3)
    parts = {}  # flat pixel -> row
    t_idx = np.zeros(0, np.int64)
    t_probe = None
    if not true_side and table.side_reach_points is not None and table.side_probe is not None:
        ext = np.asarray(table.side_reach_extent, np.float32)
        short = np.asarray(table.side_reach_points, np.float32).reshape(-1, 3)
        has = (ext > 0) & np.isfinite(short).all(1)
        t_probe = _probe(table.side_probe, table.side_probe_fractions)
        if has.any() and t_probe is not None:
            t_idx, t_short, t_ext = side_idx[has], short[has], ext[has]
            t_row = np.asarray(table.side_reach_row, np.float32)[has]
        else:
            t_probe = None
    c_idx = np.zeros(0, np.int64)
    c_probe = None
    if table.crown_index is not None and table.crown_probe is not None:
        c_probe = _probe(table.crown_probe, table.crown_probe_fractions)
        if c_probe is not None and len(table.crown_index):
            c_idx = np.asarray(table.crown_index, np.int64)
            keep = np.ones(len(c_idx), np.float32) if true_side else np.asarray(table.crown_keep, np.float32)
            c_share = keep * np.asarray(table.crown_weight, np.float32)
        else:
            c_probe = None
    if t_probe is None and c_probe is None:
        return None
    idx = np.union1d(t_idx, c_idx)
    base = (true if true_side else U)[idx]
    n = len(idx)
    temple = np.zeros((n, 3), np.float32)
    extent = np.ones(n, np.float32)
    row, ray = np.zeros(n, np.float32), np.zeros(n, np.float32)
    edge, inner = base.copy(), base.copy()
    fraction, share, inner_fraction = np.ones(n, np.float32), np.zeros(n, np.float32), np.ones(n, np.float32)
    if t_probe is not None:
        at = np.searchsorted(idx, t_idx)
        temple[at] = U[t_idx] - t_short
        extent[at], row[at] = t_ext, t_row
    if c_probe is not None:
        at = np.searchsorted(idx, c_idx)
        edge[at] = np.asarray(table.crown_edge, np.float32).reshape(-1, 3)
        inner[at] = np.asarray(table.crown_inner, np.float32).reshape(-1, 3)
        fraction[at] = np.maximum(np.asarray(table.crown_fraction, np.float32), np.float32(1e-3))
        share[at], ray[at] = c_share, np.asarray(table.crown_ray, np.float32)
        inner_fraction[at] = np.maximum(np.asarray(table.crown_inner_fraction, np.float32), np.float32(1e-3))
    r0, r1, rw = _between(row, t_probe.n_rows if t_probe is not None else 1)
    a0, a1, aw = _between(ray, c_probe.n_rows if c_probe is not None else 1)
    return ReachSide(idx, _planar(base), _planar(temple), extent, r0, r1, rw, _planar(true[idx]), _planar(edge),
                     _planar(inner), fraction, share, inner_fraction, a0, a1, aw, t_probe, c_probe)


def read_reach(lab: np.ndarray, row: np.ndarray, fraction: np.ndarray, n_rows: int,
               near: tuple[float, float] = HAIR_FRACTIONS, floor: float = REACH_MIN,
               dark_wall_reach: float | None = None) -> np.ndarray:
    """float (R,) per temple row, the share of the band beside the temples that is hair
    (`REACH_MIN` .. 1), from float32 (M, 3) CIELAB colours of the photo on the R = `n_rows` rows
    (`row`: int (M,)) at `fraction` (M,) of the band: the share of the band, up to the outline,
    whose colour is nearer the hair's (next to the face) than the background's (beyond the
    outline), smoothed over neighbouring rows. All 1 when the two references are missing or look
    alike (`CONTRAST`). `near`: where along the band the hair's reference lies; `floor`: the least
    reach returned; `dark_wall_reach`: where the background is not lighter than the reference,
    all 1 too unless the share reaches this over the middle half of the rows (the crown, whose
    reference is the forehead's top: hair is darker than skin, so a wall darker than the skin
    passes for the hair, except beyond a bald scalp, which runs far over the face's edge; a short
    read there is a hairline)."""
    near = (fraction >= near[0]) & (fraction <= near[1])
    far = fraction >= BACKGROUND_FROM
    if not near.any() or not far.any():
        return np.ones(n_rows)
    hair, bg = np.median(lab[near], 0), np.median(lab[far], 0)
    gap = hair - bg
    if float(gap @ gap) < CONTRAST ** 2:
        return np.ones(n_rows)
    band = (fraction >= 0.0) & (fraction <= 1.0)
    to_hair, to_bg = lab[band] - hair, lab[band] - bg
    d_bg = np.einsum("ij,ij->i", to_bg, to_bg)
    not_wall = (np.einsum("ij,ij->i", to_hair, to_hair) <= d_bg) | (d_bg > WALL_NEAR ** 2)
    n = np.bincount(row[band], minlength=n_rows)
    share = np.bincount(row[band], weights=not_wall, minlength=n_rows) / np.maximum(n, 1)
    share = np.where(n > 0, share, share[n > 0].mean() if (n > 0).any() else 1.0)
    padded = np.r_[share[:1], share, share[-1:]]
    share = 0.25 * padded[:-2] + 0.5 * padded[1:-1] + 0.25 * padded[2:]  # no row alone decides
    if dark_wall_reach is not None and bg[0] <= hair[0] and share[n_rows // 4:n_rows - n_rows // 4].mean() < dark_wall_reach:
        return np.ones(n_rows)
    return np.clip(share, floor, 1.0)


def _read(source, probe: Probe, M: np.ndarray, interpolation: str, kernel: str, **how) -> np.ndarray:
    from .warp import sample_points

    rgb = sample_points(source, probe.points, probe.planar, M, interpolation, kernel)
    lab = cv2.cvtColor(rgb.reshape(-1, 1, 3), cv2.COLOR_BGR2LAB).reshape(-1, 3).astype(np.float32)
    return read_reach(lab, probe.row, probe.fraction, probe.n_rows, **how)


def crown_layout(fraction: np.ndarray, reach: np.ndarray, inner: np.ndarray) -> np.ndarray:
    """float32 (N,) where along its ray (0 the face's top edge, 1 the head's outline; down to
    -`inner` inside the edge) each crown pixel `fraction` out samples, for the photo's `reach`
    there (float (N,), 0..1): itself within the reach; beyond it, the scalp or hair within the
    reach and the forehead's top `inner` (N,) deep, laid out from the edge and mirrored at each end (the
    photo's texture scale kept, no wall, no seam at the edge)."""
    f = np.asarray(fraction, np.float32)
    a = np.asarray(reach, np.float32)
    m = np.asarray(inner, np.float32)
    span = a + m
    ph = np.mod(f - a, np.float32(2.0) * span)
    folded = np.where(ph <= span, a - ph, ph - span - m)
    return np.where(f <= a, f, folded).astype(np.float32)


def _per_pixel(reach: np.ndarray, n_rows: int, r0: np.ndarray, r1: np.ndarray, w: np.ndarray) -> np.ndarray:
    reach = np.asarray(reach, np.float32)
    if len(reach) != n_rows:  # read on a table with other probe rows: the same heights (or rays)
        reach = np.interp(np.linspace(0, len(reach) - 1, n_rows), np.arange(len(reach)), reach).astype(np.float32)
    return reach[r0] + w * (reach[r1] - reach[r0])


def hair_reach_inplace(view: np.ndarray, source, rs: ReachSide, M: np.ndarray, choice: HairReach | str = "auto",
                       interpolation: str = "cubic", kernel: str = "auto") -> np.ndarray | None:
    """Resample, in a view just sampled (uint8 (H, W, 3), in place) with the input camera M
    (3, 4), the temples' and the crown's pixels at their points drawn in to the photo's reach
    (`choice`'s, read here by `read_reach` where it has not been yet; a mode string: read for this
    view alone). Returns the temples' reach per probe row (None: this table has no temples' probe;
    all 1 with the crown's all 1 too: the view is unchanged)."""
    from .warp import resample_pixels

    if isinstance(choice, str):
        choice = HairReach(choice)
    tp, cp = rs.temple_probe, rs.crown_probe
    if tp is not None and choice.reach is None:
        choice.reach = _read(source, tp, M, interpolation, kernel)
    if cp is not None and choice.crown is None:
        choice.crown = _read(source, cp, M, interpolation, kernel, near=CROWN_NEAR, floor=0.0,
                             dark_wall_reach=CROWN_SCALP)
    use_t = tp is not None and float(np.min(choice.reach)) < 1.0
    use_c = cp is not None and float(np.min(choice.crown)) < 1.0
    if not (use_t or use_c):
        return choice.reach if tp is not None else None
    planar = rs.base.copy()  # (3, 1, N); a pixel left at its point samples what it had
    span = np.float32(1.0 / (1.0 - REACH_MIN))
    if use_t:
        at = _per_pixel(choice.reach, tp.n_rows, rs.row0, rs.row1, rs.row_w)
        c = np.minimum(at / rs.extent, np.float32(1.0))  # >= REACH_MIN / extent >= REACH_MIN
        planar -= rs.temple * ((np.float32(1.0) - c) * span)
    if use_c:
        at = _per_pixel(choice.crown, cp.n_rows, rs.ray0, rs.ray1, rs.ray_w)
        u = crown_layout(rs.fraction, at, rs.inner_fraction)
        out = np.where(u >= 0, u / rs.fraction, np.float32(0.0))  # of the way out to the true point
        inside = np.where(u < 0, -u / rs.inner_fraction, np.float32(0.0))  # ... in to the inner one
        laid = rs.edge + out * (rs.true - rs.edge) + inside * (rs.inner - rs.edge)
        planar += (laid - rs.true) * rs.share
    resample_pixels(view, rs.idx, source, planar.reshape(3, -1).T, planar, M, interpolation, kernel)
    return choice.reach if tp is not None else None

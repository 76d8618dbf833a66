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
from . import native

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


@dataclass(frozen=True)
class _Masks:
    """Where along a probe `read_reach` looks: near (the reference), far (the background), band
    (bool (M,)); the band's rows (int64) and their counts per row (n_rows,)."""

    near: np.ndarray
    far: np.ndarray
    band: np.ndarray
    band_row: np.ndarray
    count: np.ndarray

    @staticmethod
    def of(row: np.ndarray, fraction: np.ndarray, n_rows: int, near: tuple[float, float]) -> "_Masks":
        band = (fraction >= 0.0) & (fraction <= 1.0)
        return _Masks((fraction >= near[0]) & (fraction <= near[1]), fraction >= BACKGROUND_FROM, band, row[band],
                      np.bincount(row[band], minlength=n_rows))


@dataclass
class Probe:
    """Where a reach is read: points: float32 (M, 3) the probe's points that see something (mm) and
    planar, the same (3, 1, M); row: int64 (M,) their row (temples) or ray (crown) of `n_rows`;
    fraction: float32 (M,) where along the band (0 the face's edge, 1 the head's outline); the
    masks `read_reach` takes of them, made once (`masks`)."""

    points: np.ndarray
    planar: np.ndarray
    row: np.ndarray
    fraction: np.ndarray
    n_rows: int

    def masks(self, near: tuple[float, float]) -> "_Masks":
        cache = self.__dict__.setdefault("_masks", {})
        if near not in cache:
            cache[near] = _Masks.of(self.row, self.fraction, self.n_rows, near)
        return cache[near]

    @property
    def nbytes(self) -> int:
        return sum(v.nbytes for v in vars(self).values() if isinstance(v, np.ndarray))


@dataclass
class ReachSide:
    """Per-table data of the reach (flat pixel indices into the (H, W) view).

    Attributes: idx: int64 (N,) the pixels drawn in: the crown's first (`n_crown` of them), the
    temples' from `temple_from` on (a pixel of both lies in both ranges); base: float32 (3, 1, N)
    their points as the table holds them (mm, planar: the fused sampler's layout); share: float32
    (N,) the crown layout's share of each one's point (0 off the crown).
    Temples (Nt = N - temple_from): temple: float32 (3, 1, Nt) the way from each one's point
    drawn in fully by the temples' reach (`REACH_MIN`) to its base; extent: float32 (Nt,) the
    fraction of the band beside the temples each one's copy spans; row0, row1: int64 (Nt,), row_w:
    float32 (Nt,) the two probe rows around theirs and the second one's weight.
    Crown (Nc = `n_crown`): fraction, inner_fraction: float32 (Nc,) how far out its true point
    and how far in its inner one (the frontal point on its ray inside the face's top edge) lie
    (of the dome's depth: 1 the head's outline); out_way, in_way: float32 (3, 1, Nc) share times
    the way from the face's top edge on its ray out to the true point and in to the inner one;
    ray0, ray1, ray_w: the crown's rays as the rows. temple_probe, crown_probe: `Probe` or None."""

    idx: np.ndarray
    base: np.ndarray
    share: np.ndarray
    temple_from: int
    temple: np.ndarray
    extent: np.ndarray
    row0: np.ndarray
    row1: np.ndarray
    row_w: np.ndarray
    n_crown: int
    fraction: np.ndarray
    inner_fraction: np.ndarray
    out_way: np.ndarray
    in_way: np.ndarray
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
    c_only = np.setdiff1d(c_idx, t_idx)  # in pixel order: the sampler reads the photo and writes the view in turn
    both = np.intersect1d(c_idx, t_idx)
    idx = np.concatenate([c_only, both, np.setdiff1d(t_idx, c_idx)])  # crown [0, n_crown), temples [temple_from, N)
    n_crown, temple_from = len(c_idx), len(c_only)
    where = np.full(H * W, -1, np.int64)
    where[idx] = np.arange(len(idx))
    base = (true if true_side else U)[idx]
    share = np.zeros(len(idx), np.float32)
    nt = len(idx) - temple_from
    temple, extent, row = np.zeros((nt, 3), np.float32), np.ones(nt, np.float32), np.zeros(nt, np.float32)
    if len(t_idx):
        at = where[t_idx] - temple_from
        temple[at] = U[t_idx] - t_short
        extent[at], row[at] = t_ext, t_row
    fraction, inner_fraction = np.ones(n_crown, np.float32), np.ones(n_crown, np.float32)
    out_way, in_way = np.zeros((n_crown, 3), np.float32), np.zeros((n_crown, 3), np.float32)
    ray = np.zeros(n_crown, np.float32)
    if n_crown:
        at = where[c_idx]
        edge = np.asarray(table.crown_edge, np.float32).reshape(-1, 3)
        inner = np.asarray(table.crown_inner, np.float32).reshape(-1, 3)
        share[at] = c_share
        out_way[at] = c_share[:, None] * (true[c_idx] - edge)
        in_way[at] = c_share[:, None] * (inner - edge)
        fraction[at] = np.maximum(np.asarray(table.crown_fraction, np.float32), np.float32(1e-3))
        inner_fraction[at] = np.maximum(np.asarray(table.crown_inner_fraction, np.float32), np.float32(1e-3))
        ray[at] = np.asarray(table.crown_ray, np.float32)
    r0, r1, rw = _between(row, t_probe.n_rows if t_probe is not None else 1)
    a0, a1, aw = _between(ray, c_probe.n_rows if c_probe is not None else 1)
    return ReachSide(idx, _planar(base), share, temple_from, _planar(temple), extent, r0, r1, rw, n_crown, fraction,
                     inner_fraction, _planar(out_way), _planar(in_way), a0, a1, aw, t_probe, c_probe)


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
    return _reach(lab, _Masks.of(row, fraction, n_rows, near), n_rows, floor, dark_wall_reach)


def _reach(lab: np.ndarray, at: _Masks, n_rows: int, floor: float, dark_wall_reach: float | None) -> np.ndarray:
    """`read_reach` on a probe's masks."""
    if not at.near.any() or not at.far.any():
        return np.ones(n_rows)
    hair, bg = _median_rows(lab[at.near]), _median_rows(lab[at.far])
    gap = hair - bg
    if float(gap @ gap) < CONTRAST ** 2:
        return np.ones(n_rows)
    in_band = lab[at.band]
    to_hair, to_bg = in_band - hair, in_band - bg
    d_bg = np.einsum("ij,ij->i", to_bg, to_bg)
    not_wall = (np.einsum("ij,ij->i", to_hair, to_hair) <= d_bg) | (d_bg > WALL_NEAR ** 2)
    n = at.count
    share = np.bincount(at.band_row, weights=not_wall, minlength=n_rows) / np.maximum(n, 1)
    if not n.all():
        share = np.where(n > 0, share, share[n > 0].mean() if n.any() else 1.0)
    padded = np.concatenate((share[:1], share, share[-1:]))
    share = 0.25 * padded[:-2] + 0.5 * padded[1:-1] + 0.25 * padded[2:]  # no row alone decides
    if (dark_wall_reach is not None and float(bg[0]) <= float(hair[0])
            and float(share[n_rows // 4:n_rows - n_rows // 4].mean()) < dark_wall_reach):
        return np.ones(n_rows)
    return np.clip(share, floor, 1.0)


def _median_rows(a: np.ndarray) -> np.ndarray:
    """np.median(a, 0) of a float (K, C) array, without np.median's overhead on small arrays."""
    s = np.sort(a, axis=0)
    k = len(s)
    return (s[(k - 1) // 2].astype(np.float64) + s[k // 2]) * 0.5


def _read(source, probe: Probe, M: np.ndarray, interpolation: str, kernel: str,
          near: tuple[float, float] = HAIR_FRACTIONS, floor: float = REACH_MIN,
          dark_wall_reach: float | None = None) -> np.ndarray:
    from .warp import sample_points

    rgb = sample_points(source, probe.points, probe.planar, M, interpolation, kernel)
    return _reach(lab8(rgb), probe.masks(near), probe.n_rows, floor, dark_wall_reach)


def lab8(bgr: np.ndarray) -> np.ndarray:
    """float32 (N, 3) CIELAB on OpenCV's 8-bit scale (L 0..255, a and b offset by 128) of uint8 (N, 3)
    BGR colours, by the float conversion (on a probe's few hundred samples about half the 8-bit
    one's time; within 2 units of it)."""
    f = cv2.cvtColor(np.asarray(bgr, np.float32).reshape(-1, 1, 3) * np.float32(1.0 / 255.0), cv2.COLOR_BGR2LAB)
    return f.reshape(-1, 3) * np.float32([2.55, 1.0, 1.0]) + np.float32([0.0, 128.0, 128.0])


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
    period = span + span
    ph = f - a  # past the reach; the layout is a triangle wave of it: a at 0, -m at span, a at the period
    if (ph >= period).any():  # a second fold (np.mod is slow)
        ph = ph - period * np.floor(ph / period)
    return np.where(f <= a, f, np.abs(ph - span) - m).astype(np.float32, copy=False)


def _crown_shift(rs: ReachSide, crown: np.ndarray) -> np.ndarray:
    """float32 (3, 1, `n_crown`) the move of the crown's pixels (of `rs`) for the photo's reach
    `crown` per ray (float32 (R,), `_per_ray`): each one's point laid out (`crown_layout`) along
    its ray, by its share (`native.crown_move` does the same in one pass)."""
    at = _per_pixel(crown, len(crown), rs.ray0, rs.ray1, rs.ray_w)
    u = crown_layout(rs.fraction, at, rs.inner_fraction)
    out = np.maximum(u, np.float32(0.0)) / rs.fraction  # of the way out to the true point
    inside = np.maximum(-u, np.float32(0.0)) / rs.inner_fraction  # ... in to the inner one
    return (out - np.float32(1.0)) * rs.out_way + inside * rs.in_way


def _per_ray(reach: np.ndarray, n_rows: int) -> np.ndarray:
    """float32 (n_rows,) a reach read per probe row, on a table with `n_rows` of them."""
    reach = np.asarray(reach, np.float32)
    if len(reach) != n_rows:  # read on a table with other probe rows: the same heights (or rays)
        reach = np.interp(np.linspace(0, len(reach) - 1, n_rows), np.arange(len(reach)), reach).astype(np.float32)
    return reach


def _per_pixel(reach: np.ndarray, n_rows: int, r0: np.ndarray, r1: np.ndarray, w: np.ndarray) -> np.ndarray:
    reach = _per_ray(reach, n_rows)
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
    lo = 0 if use_c else rs.temple_from  # only the pixels whose points move are resampled
    hi = len(rs.idx) if use_t else rs.n_crown
    planar = rs.base[..., lo:hi].copy()  # (3, 1, hi - lo)
    if use_t:
        at = _per_pixel(choice.reach, tp.n_rows, rs.row0, rs.row1, rs.row_w)
        c = np.minimum(at / rs.extent, np.float32(1.0))  # >= REACH_MIN / extent >= REACH_MIN
        span = np.float32(1.0 / (1.0 - REACH_MIN))
        planar[..., rs.temple_from - lo:] -= rs.temple * ((np.float32(1.0) - c) * span)
    idx = rs.idx[lo:hi]
    if use_c:
        crown = _per_ray(choice.crown, cp.n_rows)
        if native.use(kernel, "reach"):  # and of the crown's own pixels only those that move are resampled
            limit = rs.temple_from if use_t else rs.n_crown
            k, moved = native.crown_move(planar, limit, rs.fraction, rs.inner_fraction, rs.ray0, rs.ray1, rs.ray_w,
                                         rs.out_way, rs.in_way, crown, idx)
            idx = np.concatenate((moved, idx[limit:]))
            planar = np.concatenate((planar[..., :k], planar[..., limit:]), axis=2)
        else:
            planar[..., :rs.n_crown] += _crown_shift(rs, crown)
    if len(idx):
        resample_pixels(view, idx, source, planar.reshape(3, -1).T, planar, M, interpolation, kernel)
    return choice.reach if tp is not None else None

"""The table side of the render: a baked `LookupTable` with everything that does not depend on
the input computed once per worker (`prepare_table`): per context the 3D points a view samples
(`Warp`), and the data of soft symmetry and destreak."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..tables import REGION_FACE, REGION_NONE, LookupTable
from .beyond_jaw import CheekSide, prepare_beyond_jaw
from .context_mirror import ContextMirror, is_mirror_frontal, prepare_context_mirror
from .destreak import Contour, Grazing, RowStretch, prepare_contour, prepare_grazing, prepare_row_stretch
from .hair_reach import ReachSide, prepare_hair_reach
from .jaw_side import JawSide, prepare_jaw_side
from .occlusion import ContextOcclusion, prepare_context_occlusion
from .surface import project_points
from .symmetry import SYMMETRY_REGIONS, SYMMETRY_REGIONS_FILLED, Symmetry, prepare_symmetry

CONTEXTS = ("head+background", "face")


@dataclass
class Warp:
    """The part of a table one context samples: its bounding box and 3D points.

    Attributes:
        box: (y0, y1, x0, x1) bounding box of the context's pixels in the table frame.
        U: float32 (y1 - y0, x1 - x0, 3) contiguous 3D points (mm); pixels outside the
            context hold the context's mean point so the map stays finite and coherent.
        hole: uint8 (same h, w) 1 on pixels of the box outside the context (they get the
            background colour), or None when there are none.
    """

    box: tuple[int, int, int, int]
    U: np.ndarray
    hole: np.ndarray | None
    _planar: np.ndarray | None = field(default=None, repr=False)

    @property
    def planar(self) -> np.ndarray:
        """float32 (3, h, w) contiguous x, y, z planes of `U` (the fused kernel's input; made on
        first use, so workers on the OpenCV path do not hold it)."""
        if self._planar is None:
            self._planar = np.ascontiguousarray(self.U.transpose(2, 0, 1))
        return self._planar


@dataclass
class PreparedTable:
    """A LookupTable with everything input-independent precomputed.

    Attributes:
        name, yaw, pitch, roll, shape_index: from the table.
        size: (H, W) of the view. region: uint8 (H, W); eye_mask: bool (H, W).
        landmarks3d, landmarks_visible: the shape's landmarks and this view's visibility.
        landmarks2d: float32 (68, 2) where the table's camera sees the landmarks (NaN rows
            for jaw points with no fixed vertex).
        warps: context name -> Warp. symmetry: Symmetry or None (not prepared / no face).
        context_mirror: ContextMirror (for `symmetry_context`: a frontal table with soft symmetry,
            head+background) or None.
        grazing: Grazing (for `destreak`) or None (not prepared / nothing but face).
        occlusion: ContextOcclusion (for `occlusion_fill`, head+background) or None.
        contour: Contour (for `contour_blur`, head+background) or None.
        jaw_side: JawSide (for `jaw_side`, head+background) or None.
        hair_reach: ReachSide (for `hair_reach`, head+background) or None; true_side_reach: the
            crown's alone on the borrowed side's true points (`Renderer.with_true_side`) or None.
        beyond_jaw: CheekSide (for `beyond_jaw`, head+background, views turned 35 degrees or more) or None.
        row_stretch: RowStretch (for `stretch_smooth`, views turned 35 degrees or more) or None.
    """

    name: str
    yaw: float
    pitch: float
    roll: float
    shape_index: int
    size: tuple[int, int]
    region: np.ndarray
    eye_mask: np.ndarray
    landmarks3d: np.ndarray
    landmarks_visible: np.ndarray
    landmarks2d: np.ndarray
    warps: dict = field(default_factory=dict)
    symmetry: Symmetry | None = None
    context_mirror: ContextMirror | None = None
    grazing: Grazing | None = None
    occlusion: ContextOcclusion | None = None
    contour: Contour | None = None
    jaw_side: JawSide | None = None
    hair_reach: ReachSide | None = None
    true_side_reach: ReachSide | None = None
    beyond_jaw: CheekSide | None = None
    row_stretch: RowStretch | None = None

    @property
    def nbytes(self) -> int:
        n = self.region.nbytes + self.eye_mask.nbytes
        for w in self.warps.values():
            n += w.U.nbytes + (w.hole.nbytes if w.hole is not None else 0)
            n += w._planar.nbytes if w._planar is not None else 0
        for part in (self.symmetry, self.context_mirror, self.grazing, self.occlusion, self.contour, self.jaw_side,
                     self.hair_reach, self.true_side_reach, self.beyond_jaw, self.row_stretch):
            n += part.nbytes if part is not None else 0
        return n


def _warp(U: np.ndarray, mask: np.ndarray) -> Warp | None:
    if not mask.any():
        return None
    ys, xs = np.nonzero(mask)
    y0, y1, x0, x1 = int(ys.min()), int(ys.max()) + 1, int(xs.min()), int(xs.max()) + 1
    sub = U[y0:y1, x0:x1].astype(np.float32)
    m = mask[y0:y1, x0:x1]
    hole = None
    if not m.all():
        sub = sub.copy()
        sub[~m] = sub[m].mean(0)
        hole = (~m).astype(np.uint8)
    return Warp((y0, y1, x0, x1), np.ascontiguousarray(sub), hole)


def prepare_table(table: LookupTable, contexts=CONTEXTS, symmetry: bool = True,
                  eye_feather: float = 3.0, mirror_tol: float = 6.0, grazing: bool = False,
                  occlusion: bool = False, contour: tuple[float, float] | None = None,
                  jaw_side: bool = False, hair_reach: bool = False, beyond_jaw: bool = False,
                  row_stretch: bool = False, context_mirror: bool = False) -> PreparedTable:
    """Precompute what rendering with `table` needs and does not depend on the input.

    Args:
        table: a baked LookupTable.
        contexts: which of ``head+background`` (every pixel with a 3D point) and ``face``
            (face region only) to prepare.
        symmetry: also prepare soft symmetry (`Symmetry`; with `occlusion`, on the face and head only:
            the background behind the head is the occlusion fill's).
        eye_feather: px over which the mirrored colour fades out towards the eye regions.
        mirror_tol: mm; a pixel's mirror pixel must see a point this close to its mirrored point.
        grazing: also prepare `destreak` (`Grazing`).
        occlusion: also prepare the occlusion fill of the head+background context
            (`ContextOcclusion`).
        contour: (band px, blur sigma px), or None: also prepare the contour blur of the
            head+background context (`Contour`).
        jaw_side: also prepare the per-photo hair or skin behind the jaw (`JawSide`).
        hair_reach: also prepare the per-photo reach of the hair beside the temples and over the
            crown (`ReachSide`, and the crown's for the table on its true side).
        beyond_jaw: also prepare the revealed face pixels that sample the photo's jaw skin beyond the
            person's jaw line (`CheekSide`).
        row_stretch: also prepare the revealed face pixels a photo may show stretched along the row
            (`RowStretch`).
        context_mirror: with `symmetry`, on a frontal table: also prepare the mirror of the head and
            background beside it (`ContextMirror`, head+background).
    """
    U = np.asarray(table.U, np.float32)
    finite = np.isfinite(U).all(2)
    region = np.asarray(table.region, np.uint8)
    masks = {"head+background": finite & (region != REGION_NONE), "face": finite & (region == REGION_FACE)}
    warps = {}
    for c in contexts:
        if c not in masks:
            raise ValueError(f"context must be one of {CONTEXTS}, got {c!r}")
        w = _warp(U, masks[c])
        if w is not None:
            warps[c] = w
    L3 = np.asarray(table.landmarks3d, np.float32)
    L2 = project_points(L3, table.K, table.R, table.t).astype(np.float32)
    sym = prepare_symmetry(table, eye_feather, mirror_tol, SYMMETRY_REGIONS_FILLED if occlusion
                           else SYMMETRY_REGIONS) if symmetry else None
    return PreparedTable(
        name=table.name, yaw=float(table.yaw), pitch=float(table.pitch), roll=float(table.roll),
        shape_index=int(table.shape_index), size=(U.shape[0], U.shape[1]), region=region.copy(),
        eye_mask=np.asarray(table.eye_mask, bool).copy(), landmarks3d=L3.copy(),
        landmarks_visible=np.asarray(table.landmarks_visible, bool).copy(), landmarks2d=L2,
        warps=warps, symmetry=sym,
        context_mirror=prepare_context_mirror(U, region, table.eye_mask, table.K, table.R, table.t)
        if context_mirror and sym is not None and "head+background" in warps and
        is_mirror_frontal(table.yaw, table.roll) else None,
        grazing=prepare_grazing(table) if grazing else None,
        occlusion=prepare_context_occlusion(U, region, warps["head+background"].box, warps["head+background"].U,
                                            table.K, table.R, table.t, table.yaw)
        if occlusion and "head+background" in warps else None,
        contour=prepare_contour(table, *contour) if contour is not None and "head+background" in warps else None,
        jaw_side=prepare_jaw_side(table) if jaw_side and "head+background" in warps else None,
        hair_reach=prepare_hair_reach(table) if hair_reach and "head+background" in warps else None,
        true_side_reach=prepare_hair_reach(table, true_side=True) if hair_reach and "head+background" in warps
        else None,
        beyond_jaw=prepare_beyond_jaw(table) if beyond_jaw and "head+background" in warps else None,
        row_stretch=prepare_row_stretch(table) if row_stretch else None)


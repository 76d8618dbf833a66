"""The baked lookup table of one (shape, target pose): what each output pixel sees in 3D.

A table is one ``.npz`` file written by ``facesynth bake`` and read with ``allow_pickle=False``.
Coordinates are in the model frame, millimetres, face looking towards +z, y up.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

REGION_NONE, REGION_FACE, REGION_HEAD, REGION_BACK_PLANE, REGION_SIDE_PLANE = 0, 1, 2, 3, 4
REGION_NAMES = {0: "none", 1: "face", 2: "head", 3: "back_plane", 4: "side_plane"}
# LookupTable.side_role: what a borrowed side pixel is to render's choice of hair or skin behind the jaw
ROLE_NONE, ROLE_BAND, ROLE_HAIR, ROLE_JAW = 0, 1, 2, 3
# LookupTable.side_reach_points: each point drawn in to this fraction of its distance from the face's edge
REACH_MIN = 0.3


@dataclass
class LookupTable:
    """Per-pixel 3D points of one baked view.

    Attributes:
        U: float32 (H, W, 3) 3D point (mm, model frame) seen at each pixel; NaN where no hit.
        region: uint8 (H, W) 0 none, 1 face, 2 head/neck (and ears), 3 back plane, 4 side plane.
        normal: float32 (H, W, 3) unit surface normal at the hit (model frame); NaN where no hit.
        eye_mask: bool (H, W) eye regions in this view (never mirrored by soft symmetry).
        landmarks3d: float32 (68, 3) iBUG landmarks on this shape (mm); NaN rows for points
            with no fixed vertex (jaw contour 1-8, 10-17, inner mouth corners 61, 65).
        landmarks_visible: bool (68,) landmark has a fixed point and is seen in this view.
        K: float64 (3, 3) target intrinsics (pixels).
        R: float64 (3, 3), t: float64 (3,) target extrinsics: projecting U with K[R|t] gives
            back each pixel's own (x, y) (pixel centres at integer coordinates).
        yaw, pitch, roll: target pose in degrees; shape_index: which generic shape.
        meta: dict with at least ``model_sha256``, ``config_hash``, ``facesynth_version``.
        side_index: int64 (N,) flat pixel indices whose U the bake took from the frontal view
            (`bake.head_side`: the side of the head behind a turned face, textured for photos
            that do not see it), or None; side_points: float32 (N, 3) their true points (mm),
            for photos turned far enough to see that side themselves.
        side_role: uint8 (N,) or None: what each borrowed pixel is to render's per-photo choice
            of hair or skin behind the jaw (`bake.borrow.jaw_skin`: 1 the band beside the jaw, 2
            the temple rows, 3 the rest of the jaw rows, 0 none); side_skin_points: float32 (N, 3)
            the jaw rows' skin alternative (mm; NaN: none); side_skin_weight: float32 (N,) its
            weight (0..1).
        side_reach_extent: float32 (N,) or None: the fraction of the band beside the temples
            each borrowed pixel's copy spans (`bake.borrow.temple_reach`; 0: not the temples');
            side_reach_points: float32 (N, 3) its point drawn in towards the face's edge (mm; NaN:
            none); side_reach_row: float32 (N,) where its temple row lies among the probe's rows;
            side_probe: float32 (R, S, 3) points across R temple rows' bands at
            side_probe_fractions: float32 (S,) (0 the face's edge, 1 the head's outline; NaN: none).
        crown_index: int64 (M,) or None: flat indices of the head pixels over the crown
            (`bake.borrow.crown_reach`: the generic outline's hair volume above the brows);
            crown_edge, crown_inner: float32 (M, 3) the frontal points on each one's ray (from the
            bridge of the nose) at the face's top edge and inside it (mm); crown_fraction and
            crown_inner_fraction: float32 (M,) how far out along the ray its true point and how far in
            the inner point lie (of the dome's depth: 0 the edge, 1 the head's outline);
            crown_weight: float32 (M,) the share of the crown's layout there (fading out towards
            the temples); crown_keep: float32 (M,) the true point's share of the pixel's U (1 but
            on the borrowed side); crown_ray: float32 (M,) where its ray lies among the probe's
            rays; crown_probe: float32 (R, S, 3) points along R rays over the crown at
            crown_probe_fractions: float32 (S,) (0 the face's top edge; NaN: none).
    """

    U: np.ndarray
    region: np.ndarray
    normal: np.ndarray
    eye_mask: np.ndarray
    landmarks3d: np.ndarray
    landmarks_visible: np.ndarray
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    yaw: float
    pitch: float
    roll: float
    shape_index: int
    meta: dict = field(default_factory=dict)
    side_index: np.ndarray | None = None
    side_points: np.ndarray | None = None
    side_role: np.ndarray | None = None
    side_skin_points: np.ndarray | None = None
    side_skin_weight: np.ndarray | None = None
    side_reach_extent: np.ndarray | None = None
    side_reach_points: np.ndarray | None = None
    side_reach_row: np.ndarray | None = None
    side_probe: np.ndarray | None = None
    side_probe_fractions: np.ndarray | None = None
    crown_index: np.ndarray | None = None
    crown_edge: np.ndarray | None = None
    crown_inner: np.ndarray | None = None
    crown_inner_fraction: np.ndarray | None = None
    crown_fraction: np.ndarray | None = None
    crown_weight: np.ndarray | None = None
    crown_keep: np.ndarray | None = None
    crown_ray: np.ndarray | None = None
    crown_probe: np.ndarray | None = None
    crown_probe_fractions: np.ndarray | None = None

    def with_true_side(self) -> "LookupTable":
        """This table with its borrowed side pixels back on their true points (itself when none
        were borrowed; the crown's draw-in kept, on the true points alone)."""
        if self.side_index is None or not len(self.side_index):
            return self
        U = self.U.copy()
        U.reshape(-1, 3)[self.side_index] = self.side_points
        keep = None if self.crown_keep is None else np.ones_like(self.crown_keep)
        return replace(self, U=U, side_index=None, side_points=None, crown_keep=keep,
                       **{k: None for k in _SIDE_EXTRAS})

    @property
    def size(self) -> tuple[int, int]:
        """(height, width) in pixels."""
        return self.U.shape[0], self.U.shape[1]

    @property
    def name(self) -> str:
        """Readable file stem, e.g. ``shape03_yaw40_pitch00`` (``_roll..`` only when non-zero)."""
        return table_name(self.shape_index, self.yaw, self.pitch, self.roll)

    def save(self, path: str | os.PathLike) -> Path:
        """Write atomically (temp file, fsync, rename) as compressed npz; returns the path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = dict(
            U=self.U.astype(np.float32), region=self.region.astype(np.uint8),
            normal=self.normal.astype(np.float32), eye_mask=self.eye_mask.astype(bool),
            landmarks3d=self.landmarks3d.astype(np.float32),
            landmarks_visible=self.landmarks_visible.astype(bool),
            K=np.asarray(self.K, np.float64), R=np.asarray(self.R, np.float64),
            t=np.asarray(self.t, np.float64).reshape(3),
            yaw=np.float64(self.yaw), pitch=np.float64(self.pitch), roll=np.float64(self.roll),
            shape_index=np.int64(self.shape_index), meta=np.array(json.dumps(self.meta, sort_keys=True)),
        )
        if self.side_index is not None:
            arrays.update(side_index=np.asarray(self.side_index, np.int64),
                          side_points=np.asarray(self.side_points, np.float32).reshape(-1, 3))
        if self.side_index is not None and self.side_skin_points is not None:
            arrays.update(side_role=np.asarray(self.side_role, np.uint8),
                          side_skin_points=np.asarray(self.side_skin_points, np.float32).reshape(-1, 3),
                          side_skin_weight=np.asarray(self.side_skin_weight, np.float32))
        if self.side_index is not None and self.side_reach_points is not None:
            arrays.update(side_reach_extent=np.asarray(self.side_reach_extent, np.float32),
                          side_reach_points=np.asarray(self.side_reach_points, np.float32).reshape(-1, 3),
                          side_reach_row=np.asarray(self.side_reach_row, np.float32),
                          side_probe=np.asarray(self.side_probe, np.float32),
                          side_probe_fractions=np.asarray(self.side_probe_fractions, np.float32))
        if self.crown_index is not None:
            arrays.update(crown_index=np.asarray(self.crown_index, np.int64),
                          crown_edge=np.asarray(self.crown_edge, np.float32).reshape(-1, 3),
                          crown_inner=np.asarray(self.crown_inner, np.float32).reshape(-1, 3),
                          crown_inner_fraction=np.asarray(self.crown_inner_fraction, np.float32),
                          crown_fraction=np.asarray(self.crown_fraction, np.float32),
                          crown_weight=np.asarray(self.crown_weight, np.float32),
                          crown_keep=np.asarray(self.crown_keep, np.float32),
                          crown_ray=np.asarray(self.crown_ray, np.float32),
                          crown_probe=np.asarray(self.crown_probe, np.float32),
                          crown_probe_fractions=np.asarray(self.crown_probe_fractions, np.float32))
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".npz", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez_compressed(f, **arrays)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "LookupTable":
        """Read a table written by `save` (no pickle)."""
        with np.load(path, allow_pickle=False) as z:
            return cls(
                U=z["U"], region=z["region"], normal=z["normal"], eye_mask=z["eye_mask"],
                landmarks3d=z["landmarks3d"], landmarks_visible=z["landmarks_visible"],
                K=z["K"], R=z["R"], t=z["t"], yaw=float(z["yaw"]), pitch=float(z["pitch"]),
                roll=float(z["roll"]), shape_index=int(z["shape_index"]),
                meta=json.loads(str(z["meta"])),
                side_index=z["side_index"] if "side_index" in z.files else None,
                side_points=z["side_points"] if "side_points" in z.files else None,
                **{k: z[k] if k in z.files else None for k in _SIDE_EXTRAS + CROWN_FIELDS},
            )


# the borrowed side's per-photo alternatives (`LookupTable`), each stored only with side_index
_SIDE_EXTRAS = ("side_role", "side_skin_points", "side_skin_weight", "side_reach_extent", "side_reach_points",
                "side_reach_row", "side_probe", "side_probe_fractions")
# the crown's draw-in (`LookupTable`), all or none
CROWN_FIELDS = ("crown_index", "crown_edge", "crown_inner", "crown_inner_fraction", "crown_fraction", "crown_weight",
          "crown_keep", "crown_ray", "crown_probe", "crown_probe_fractions")


def table_name(shape_index: int, yaw: float, pitch: float, roll: float = 0.0) -> str:
    """File stem of a table: ``shape03_yaw40_pitch00``; negative angles as ``m``: ``pitchm10``."""

    def ang(v: float) -> str:
        s = f"{abs(v):02.0f}" if float(v).is_integer() else f"{abs(v):04.1f}".replace(".", "p")
        return ("m" if v < 0 else "") + s

    name = f"shape{shape_index:02d}_yaw{ang(yaw)}_pitch{ang(pitch)}"
    if roll:
        name += f"_roll{ang(roll)}"
    return name


def load_index(tables_dir: str | os.PathLike) -> list[dict]:
    """Entries of a bake's ``index.json``: each has ``file``, ``shape_index``, ``yaw``, ``pitch``,
    ``roll`` (file relative to `tables_dir`)."""
    p = Path(tables_dir) / "index.json"
    with open(p, encoding="utf-8") as f:
        return json.load(f)["tables"]

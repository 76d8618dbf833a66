"""Per-table surface samples and how an input camera sees them: shared by soft symmetry and
destreak, which both ask, per input, at what angle the photo's camera sees each surface point."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import ibug
from ..tables import LookupTable


@dataclass
class SurfaceSamples:
    """Every `stride`-th pixel (of every stride-th row) of a table's chosen region, with its 3D
    point and normal: what per-input tests of how the input camera sees the surface need
    (`_facing`), precomputed so that each is a few mat-vecs.

    Attributes:
        idx: int32 (N,) flat indices of the samples into the (H2, W2) = ceil((H, W) / stride)
            coarse grid; small: (H2, W2).
        P: float32 (N, 3) their 3D points (mm); n: float32 (N, 3) unit normals facing the
            table camera; nP, PP: float32 (N,) n.P and |P|^2.
    """

    idx: np.ndarray
    small: tuple
    P: np.ndarray
    n: np.ndarray
    nP: np.ndarray
    PP: np.ndarray

    @property
    def nbytes(self) -> int:
        return sum(v.nbytes for v in vars(self).values() if isinstance(v, np.ndarray))


def surface_samples(table: LookupTable, mask: np.ndarray, stride: int) -> tuple[dict, np.ndarray]:
    """(SurfaceSamples fields, int (N,) flat pixel indices) of the `mask` pixels on the
    stride grid."""
    H, W = mask.shape
    sample = np.zeros((H, W), bool)
    sample[::stride, ::stride] = mask[::stride, ::stride]
    ys, xs = np.nonzero(sample)
    flat = ys * W + xs
    P = np.asarray(table.U, np.float32).reshape(-1, 3)[flat]
    n = np.asarray(table.normal, np.float32).reshape(-1, 3)[flat]
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    C = table_camera_center(table).astype(np.float32)
    n[((C - P) * n).sum(1) < 0] *= -1  # every surface seen by the table camera faces it
    W2 = (W + stride - 1) // stride
    fields = dict(idx=((ys // stride) * W2 + xs // stride).astype(np.int32), small=((H + stride - 1) // stride, W2),
                  P=np.ascontiguousarray(P), n=np.ascontiguousarray(n), nP=(n * P).sum(1).astype(np.float32),
                  PP=(P * P).sum(1).astype(np.float32))
    return fields, flat


def table_camera_center(table: LookupTable) -> np.ndarray:
    """float64 (3,) the centre of a table's camera in the model frame (mm)."""
    return -np.asarray(table.R, np.float64).T @ np.asarray(table.t, np.float64).reshape(3)


def project_points(P: np.ndarray, K, R, t) -> np.ndarray:
    """float64 (..., 2) pixels of float (..., 3) points P (mm) seen by the camera K [R | t]."""
    q = (np.asarray(P, np.float64) @ np.asarray(R, np.float64).T + np.asarray(t, np.float64).reshape(3)) @ np.asarray(K, np.float64).T
    with np.errstate(invalid="ignore", divide="ignore"):
        return q[..., :2] / q[..., 2:3]


def revealed_side(table: LookupTable) -> np.ndarray | None:
    """bool (H, W): the pixels on the side of the nose's line (through the bridge and the tip as the
    table's camera sees them) that a turned view reveals: left of it for views turned to the
    image's right (yaw > 0), else right of it. None when the table does not place those points."""
    L2 = project_points(np.asarray(table.landmarks3d, np.float64), table.K, table.R, table.t)
    top, tip = L2[ibug.NOSE_BRIDGE[0]], L2[ibug.NOSE_TIP]
    if not (np.isfinite(top).all() and np.isfinite(tip).all()):
        return None
    H, W = np.asarray(table.region).shape
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    dy = tip[1] - top[1]
    line_x = top[0] + (tip[0] - top[0]) * ((ys - top[1]) / dy if abs(dy) > 1e-6 else 0.0)
    return (xs < line_x) if float(table.yaw) > 0 else (xs > line_x)


def smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    """0 below e0, 1 above e1, the cubic 3t^2 - 2t^3 in between (element-wise)."""
    t = np.clip((x - e0) * (1.0 / max(e1 - e0, 1e-6)), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def facing(sym, C: np.ndarray) -> np.ndarray:
    """float32 (N,) cos of the angle between each point's normal and its direction to the
    camera centre C (3,)."""
    C = np.asarray(C, np.float32)
    d2 = sym.P @ (-2.0 * C)
    d2 += sym.PP
    d2 += float(C @ C)
    np.maximum(d2, 1e-6, out=d2)
    cos = sym.n @ C
    cos -= sym.nP
    cos /= np.sqrt(d2, out=d2)
    return cos


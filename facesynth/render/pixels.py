"""Gather and scatter of a view's pixels by flat index: the few hundred to few thousand pixels a
view's touch-ups read and rewrite (the jaw's skin, the temples' reach, the cheek, the fill).

numpy's fancy indexing of (N, 3) rows is a 2-D gather, several times slower than the same bytes
read as one 3-byte item per pixel; these helpers do the latter and give the same arrays."""

from __future__ import annotations

import numpy as np


def check_view(view: np.ndarray, who: str = "pixels") -> None:
    """ValueError unless `view` is a C-contiguous uint8 (..., 3) array (a strided one would be
    reshaped into a copy, and writes to it lost)."""
    if view.dtype != np.uint8 or view.shape[-1] != 3 or not view.flags.c_contiguous:
        raise ValueError(f"{who}: expected a C-contiguous uint8 (..., 3) view, got {view.dtype} {view.shape}")


def _items(view: np.ndarray) -> np.ndarray:
    """A uint8 (H, W, 3) or (H * W, 3) C-contiguous view's pixels as (H * W,) 3-byte items (shares memory)."""
    check_view(view)
    return view.reshape(-1).view("V3")


def take_pixels(view: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """uint8 (N, 3): the pixels of a uint8 (H, W, 3) view (or (H * W, 3)) at flat indices int (N,)
    (a copy; `view.reshape(-1, 3)[idx]`)."""
    return np.take(_items(view), idx).view(np.uint8).reshape(-1, 3)


def put_pixels(view: np.ndarray, idx: np.ndarray, values: np.ndarray) -> None:
    """Write uint8 (N, 3) `values` to a uint8 (H, W, 3) view (or (H * W, 3)) at flat indices int
    (N,), in place (`view.reshape(-1, 3)[idx] = values`)."""
    _items(view)[idx] = np.ascontiguousarray(values, np.uint8).reshape(-1).view("V3")

"""Landmark point files: 300-W ``.pts``, plain ``x y`` rows, CSV; 0- or 1-based coordinates.

In memory, points are always float32 arrays of shape (N, 2) holding (x, y) in **0-based pixel
coordinates** (the centre of the top-left pixel is (0, 0), as in dlib and OpenCV). Files may
use 1-based coordinates (300-W and MATLAB tools: top-left pixel centre (1, 1)); the ``base``
argument converts on the way in and out.

Formats read (detected from the text, not the file name, since ``.pts`` is used for both):
- ``pts``: 300-W/iBUG -- ``version: 1``, ``n_points: 68``, ``{``, N lines ``x y``, ``}``;
  1-based by convention.
- ``xy``: one ``x y`` pair per line (spaces, tabs or commas), ``#`` comment lines; 0-based by
  convention (e.g. the paper's own sample input).
- ``csv``: comma-separated ``x,y`` rows with an optional header line, or one row of 2N values
  ``x0,y0,x1,y1,...``; 0-based by convention.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from .errors import ItemError, excerpt

FORMATS = ("pts", "xy", "csv")
DEFAULT_BASE = {"pts": 1, "xy": 0, "csv": 0}
_SPLIT = re.compile(r"[\s,;]+")
MAX_FILE_BYTES = 1 << 20  # a 68-point file is ~1 kB; anything this big is not one


def _base(base: int | str, fmt: str) -> int:
    if base in ("auto", None):
        return DEFAULT_BASE[fmt]
    if base in (0, 1, "0", "1"):
        return int(base)
    raise ValueError(f"coordinate base must be 0, 1 or 'auto', got {base!r}")


def detect_format(text: str) -> str:
    """``pts`` if the text has a 300-W ``{ ... }`` block, ``csv`` if its data uses commas, else ``xy``."""
    lines = [ln.strip() for ln in text.splitlines()]
    if "{" in lines:
        return "pts"
    data = [ln for ln in lines if ln and not ln.startswith("#")]
    if data and all("," in ln for ln in data[:3]):
        return "csv"
    return "xy"


def _numbers(line: str) -> list[float] | None:
    """The numbers on one line, or None if any field is not a number (a header line)."""
    fields = [f for f in _SPLIT.split(line.strip()) if f]
    try:
        return [float(f) for f in fields]
    except ValueError:
        return None


def parse_points(text: str, name: str = "<text>", base: int | str = "auto", fmt: str = "auto",
                 n_points: int | None = None) -> np.ndarray:
    """Parse landmark text into float32 (N, 2) 0-based (x, y) pixel coordinates.

    Args:
        text: the file's content.
        name: shown in error messages.
        base: 0, 1, or ``"auto"`` (1 for ``pts``, 0 for ``xy``/``csv``).
        fmt: ``"auto"`` or one of FORMATS.
        n_points: required point count (e.g. 68), or None for any.
    Raises:
        ItemError ``bad_landmarks`` for malformed text, a wrong point count or non-finite values.
    """
    if fmt == "auto":
        fmt = detect_format(text)
    if fmt not in FORMATS:
        raise ValueError(f"unknown landmark format {fmt!r} (expected one of {', '.join(FORMATS)})")
    b = _base(base, fmt)
    lines = text.splitlines()
    declared = None
    if fmt == "pts":
        try:
            start = next(i for i, ln in enumerate(lines) if ln.strip() == "{")
            end = next(i for i in range(start + 1, len(lines)) if lines[i].strip() == "}")
        except StopIteration:
            raise ItemError("bad_landmarks", f"{name}: 300-W .pts without a closing '}}'") from None
        for ln in lines[:start]:
            m = re.match(r"\s*n_points\s*:\s*(\d+)", ln)
            if m:
                declared = int(m.group(1))
        lines = lines[start + 1:end]
    pts = _fast_pairs(lines) if fmt != "csv" else None
    if pts is not None:
        return _checked(pts, name, declared, n_points, b)
    rows: list[list[float]] = []
    for n, ln in enumerate(lines, 1):
        s = ln.strip()
        if not s or s.startswith("#"):
            continue
        vals = _numbers(s)
        if vals is None:
            if fmt == "csv" and not rows:  # a header line such as "x,y"
                continue
            raise ItemError("bad_landmarks", f"{name}: line {n} is not numbers: {excerpt(s, 16)}")
        rows.append(vals)
    if fmt == "csv" and len(rows) == 1 and len(rows[0]) > 2 and len(rows[0]) % 2 == 0:
        rows = [rows[0][i:i + 2] for i in range(0, len(rows[0]), 2)]  # one row x0,y0,x1,y1,...
    if not rows:
        raise ItemError("bad_landmarks", f"{name}: no points")
    if any(len(r) != 2 for r in rows):
        bad = next(r for r in rows if len(r) != 2)
        raise ItemError("bad_landmarks", f"{name}: expected 2 values (x y) per point, got {len(bad)}")
    return _checked(np.asarray(rows, np.float64), name, declared, n_points, b)


def _fast_pairs(lines: list[str]) -> np.ndarray | None:
    """float64 (N, 2) when every line is exactly two numbers separated by blanks (the common
    case, parsed in one C call instead of line by line); None otherwise, and the
    line-by-line parser gives the precise error."""
    text = "\n".join(lines)
    if "#" in text or "," in text or ";" in text:
        return None
    try:
        vals = np.array(text.split(), np.float64)
    except ValueError:
        return None
    if len(vals) == 0 or any(len(ln.split()) != 2 for ln in lines if not ln.isspace() and ln):
        return None
    return vals.reshape(-1, 2)


def _checked(pts: np.ndarray, name: str, declared: int | None, n_points: int | None, base: int) -> np.ndarray:
    if declared is not None and declared != len(pts):
        raise ItemError("bad_landmarks", f"{name}: header says n_points: {declared} but has {len(pts)}")
    if n_points is not None and len(pts) != n_points:
        raise ItemError("bad_landmarks", f"{name}: {len(pts)} points, expected {n_points}")
    if not np.isfinite(pts).all():
        raise ItemError("bad_landmarks", f"{name}: non-finite coordinates")
    return (pts - base).astype(np.float32)


def read_points(path: str | os.PathLike, base: int | str = "auto", fmt: str = "auto",
                n_points: int | None = None) -> np.ndarray:
    """Read a landmark file (any of FORMATS) as float32 (N, 2) 0-based (x, y) pixels.

    Raises ItemError ``missing_file`` or ``bad_landmarks``.
    """
    from .io import read_regular_file

    p = Path(path)
    try:
        text = read_regular_file(p, MAX_FILE_BYTES, "landmark file").decode("utf-8-sig")
    except ItemError as e:
        if e.code == "missing_file":
            raise ItemError("missing_file", f"{p}: no such landmark file") from None
        raise ItemError("bad_landmarks", e.message) from None
    except UnicodeDecodeError:
        raise ItemError("bad_landmarks", f"{p}: not UTF-8 text") from None
    return parse_points(text, str(p), base=base, fmt=fmt, n_points=n_points)


def _check(points: np.ndarray) -> np.ndarray:
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points must have shape (N, 2), got {pts.shape}")
    return pts


def _fmt(v: float) -> str:
    # 6 decimals: float32 coordinates of images up to ~60k px come back to within 1e-6 px
    return f"{v:.6f}"


def format_points(points: np.ndarray, fmt: str = "pts", base: int | str = "auto") -> str:
    """Text of (N, 2) 0-based points in `fmt` (``pts`` 1-based by default, ``xy``/``csv`` 0-based)."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown landmark format {fmt!r} (expected one of {', '.join(FORMATS)})")
    pts = _check(points) + _base(base, fmt)
    body = [f"{_fmt(x)} {_fmt(y)}" if fmt != "csv" else f"{_fmt(x)},{_fmt(y)}" for x, y in pts]
    if fmt == "pts":
        return "version: 1\nn_points: {}\n{{\n{}\n}}\n".format(len(pts), "\n".join(body))
    if fmt == "xy":
        return f"# x y ({_base(base, fmt)}-based pixel coordinates)\n" + "\n".join(body) + "\n"
    return "x,y\n" + "\n".join(body) + "\n"


def write_points(path: str | os.PathLike, points: np.ndarray, fmt: str = "pts",
                 base: int | str = "auto") -> Path:
    """Write points atomically (temp file + rename) in `fmt`; returns the path."""
    from .io import atomic_write_text

    return atomic_write_text(path, format_points(points, fmt, base), fsync=False)

"""Atomic file writes: a reader never sees a half-written file, a killed writer leaves none."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

TMP_PREFIX = ".tmp-"  # temp files of interrupted writes start with this and are swept on resume

# While a shard runs, the runner points temp files at that shard's own scratch folder, so a
# killed run's partial files are removed by deleting one folder instead of scanning the tree.
_temp_dir: Path | None = None


def set_temp_dir(path: str | os.PathLike | None) -> None:
    """Use `path` (same filesystem as the outputs) for temp files; None: beside the target."""
    global _temp_dir
    _temp_dir = Path(path) if path is not None else None
    if _temp_dir is not None:
        _temp_dir.mkdir(parents=True, exist_ok=True)


def fsync_dir(path: Path) -> None:
    """Make a rename inside `path` durable."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | os.PathLike, data: bytes, fsync: bool = True) -> Path:
    """Write `data` to `path` via temp file + fsync + rename (parents created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp_dir = _temp_dir if _temp_dir is not None else path.parent
    fd, tmp = tempfile.mkstemp(prefix=TMP_PREFIX, dir=tmp_dir)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        try:
            os.replace(tmp, path)
        except OSError as e:
            if e.errno != 18:  # EXDEV: scratch folder on another filesystem
                raise
            Path(tmp).unlink(missing_ok=True)
            set_temp_dir(None)
            return atomic_write_bytes(path, data, fsync)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str, fsync: bool = True) -> Path:
    """`atomic_write_bytes` for UTF-8 text."""
    return atomic_write_bytes(path, text.encode("utf-8"), fsync=fsync)


def sweep_temp_files(folder: str | os.PathLike) -> int:
    """Remove temp files left by killed writers below `folder`; returns how many."""
    n = 0
    root = Path(folder)
    if not root.exists():
        return 0
    for p in root.rglob(TMP_PREFIX + "*"):
        if p.is_file():
            p.unlink(missing_ok=True)
            n += 1
    return n

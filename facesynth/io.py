"""Atomic file writes: a reader never sees a half-written file, a killed writer leaves none."""

from __future__ import annotations

import itertools
import os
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


_made_dirs: set[str] = set()  # folders this process created or found (skips a stat per write)
_counter = itertools.count()


def _ensure_dir(folder: str) -> None:
    if folder not in _made_dirs:
        os.makedirs(folder, exist_ok=True)
        _made_dirs.add(folder)


def _open_temp(tmp_dir: str) -> tuple[int, str]:
    """A new temp file in `tmp_dir` (mode 0644 less the umask, unlike mkstemp's 0600): a
    process-unique name, so no random names and no retries in the common case."""
    for _ in range(100):
        tmp = os.path.join(tmp_dir, f"{TMP_PREFIX}{os.getpid()}-{next(_counter)}")
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o644), tmp
        except FileExistsError:  # left by an earlier process with the same pid
            continue
        except FileNotFoundError:  # the folder was removed (e.g. a shard's scratch folder)
            _made_dirs.discard(tmp_dir)
            os.makedirs(tmp_dir, exist_ok=True)
    raise FileExistsError(f"cannot create a temp file in {tmp_dir}")


def atomic_write_bytes(path: str | os.PathLike, data: bytes, fsync: bool = True) -> Path:
    """Write `data` to `path` via temp file (+ fsync) + rename (parents created)."""
    target = os.fspath(path)
    parent = os.path.dirname(target) or "."
    _ensure_dir(parent)
    tmp_dir = os.fspath(_temp_dir) if _temp_dir is not None else parent
    fd, tmp = _open_temp(tmp_dir)
    try:
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
            if fsync:
                os.fsync(fd)
        finally:
            os.close(fd)
        try:
            os.replace(tmp, target)
        except FileNotFoundError:  # the target folder was removed since we made it
            _made_dirs.discard(parent)
            os.makedirs(parent, exist_ok=True)
            os.replace(tmp, target)
        except OSError as e:
            if e.errno != 18:  # EXDEV: scratch folder on another filesystem
                raise
            Path(tmp).unlink(missing_ok=True)
            set_temp_dir(None)
            return atomic_write_bytes(path, data, fsync)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return Path(target)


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

"""Safe file I/O: atomic writes (a reader never sees a half-written file, a killed writer's
temp files are swept) and bounded reads of untrusted files (regular files only, size checked
before a byte is read)."""

from __future__ import annotations

import errno
import itertools
import os
import socket
import stat
import time
from pathlib import Path

from .errors import ItemError

TMP_PREFIX = ".tmp-"  # temp files of interrupted writes start with this and are swept on resume
# temp file names carry host and pid, so a sweep can tell a dead writer's file from a live one's
HOST = "".join(c if c.isalnum() or c in "-_" else "_" for c in socket.gethostname())[:40] or "host"
STALE_TEMP_SECONDS = 3600.0  # a temp file of another host this old is a dead writer's
DEFAULT_MAX_BYTES = 1 << 30  # no input file we read is larger (a 100 MP 16-bit TIFF is 600 MB)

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
        tmp = os.path.join(tmp_dir, f"{TMP_PREFIX}{HOST}-{os.getpid()}-{next(_counter)}")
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


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def _temp_is_stale(name: str, mtime: float, now: float, min_age: float) -> bool:
    """A temp file `name` (``.tmp-<host>-<pid>-<n>``, or an older or mkstemp-style name) is a
    dead writer's: its pid on this host is gone, or it is older than `min_age` seconds."""
    parts = name[len(TMP_PREFIX):].rsplit("-", 2)
    if len(parts) == 3 and parts[0] == HOST and parts[1].isdigit():
        return int(parts[1]) != os.getpid() and not _pid_alive(int(parts[1]))
    return now - mtime > min_age


def atomic_create_text(path: str | os.PathLike, text: str) -> bool:
    """Create `path` holding `text` unless it exists (then False): atomically, so of several
    processes creating it at once exactly one succeeds and none sees a partial file."""
    target = os.fspath(path)
    parent = os.path.dirname(target) or "."
    _ensure_dir(parent)
    fd, tmp = _open_temp(parent)
    try:
        try:
            view = memoryview(text.encode("utf-8"))
            while view:
                view = view[os.write(fd, view):]
            os.fsync(fd)
        finally:
            os.close(fd)
        try:
            os.link(tmp, target)  # fails if the target exists, unlike a rename
        except FileExistsError:
            return False
        except OSError:  # a filesystem without hard links: exclusive, if not atomic for readers
            try:
                fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                return False
            with os.fdopen(fd, "wb") as f:
                f.write(text.encode("utf-8"))
        fsync_dir(Path(parent))
        return True
    finally:
        Path(tmp).unlink(missing_ok=True)


def sweep_temp_files(folder: str | os.PathLike, recursive: bool = False,
                     min_age: float = STALE_TEMP_SECONDS) -> int:
    """Remove temp files of dead writers in `folder` (and below with `recursive`); returns how
    many. A file of a live process is never removed: on this host its pid tells, for a file
    another host wrote (a shared filesystem), only an age over `min_age` seconds does."""
    n = 0
    root = Path(folder)
    if not root.is_dir():
        return 0
    now = time.time()
    for p in (root.rglob(TMP_PREFIX + "*") if recursive else root.glob(TMP_PREFIX + "*")):
        try:
            st = p.lstat()
            if stat.S_ISREG(st.st_mode) and _temp_is_stale(p.name, st.st_mtime, now, min_age):
                p.unlink()
                n += 1
        except OSError:  # gone meanwhile, or not ours to remove
            continue
    return n


# --------------------------------------------------------------------------- bounded reads

_OPEN_ERRORS = {errno.ENOENT: "missing_file", errno.ENOTDIR: "missing_file", errno.ELOOP: "symlink_loop",
                errno.EISDIR: "not_a_file", errno.ENAMETOOLONG: "missing_file"}
_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def read_regular_file(path: str | os.PathLike, max_bytes: int = DEFAULT_MAX_BYTES, what: str = "file") -> bytes:
    """The bytes of the regular file at `path` (symlinks followed).

    Anything else -- a FIFO (reading it would wait forever), a device such as /dev/zero (endless),
    a directory, a socket -- is refused before it is opened, and a file over `max_bytes` before
    a byte is read. `what` names the file in messages ("image", "landmark file").
    Raises ItemError ``missing_file``, ``symlink_loop``, ``not_a_file``, ``too_large``,
    ``unreadable_file``.
    """
    p = os.fspath(path)
    try:
        st = os.stat(p)
        if stat.S_ISREG(st.st_mode):
            fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
                         | getattr(os, "O_BINARY", 0))
            try:
                st = os.fstat(fd)  # the file opened, not the one stat'ed a moment earlier
                if stat.S_ISREG(st.st_mode):
                    if st.st_size > max_bytes:
                        raise ItemError("too_large", f"{p}: {what} is {st.st_size} bytes, over the limit of "
                                        f"{max_bytes}")
                    return _read_fd(fd, st.st_size, max_bytes, p, what)
            finally:
                os.close(fd)
    except ItemError:
        raise
    except OSError as e:
        code = _OPEN_ERRORS.get(e.errno, "unreadable_file")
        reason = {"missing_file": "no such file", "symlink_loop": "a loop of symbolic links",
                  "not_a_file": "not a regular file"}.get(code) or (e.strerror or type(e).__name__).lower()
        raise ItemError(code, f"{p}: cannot read the {what} ({reason})") from None
    kind = next((name for test, name in _KINDS if test(st.st_mode)), "not a regular file")
    raise ItemError("not_a_file", f"{p}: the {what} is {kind}, not a regular file")


def _read_fd(fd: int, size: int, max_bytes: int, path: str, what: str) -> bytes:
    chunks, got = [], 0
    while True:  # read to EOF, but never past max_bytes (the file may grow while we read)
        block = os.read(fd, min(max(size - got, 1 << 16), max_bytes + 1 - got))
        if not block:
            return b"".join(chunks)
        chunks.append(block)
        got += len(block)
        if got > max_bytes:
            raise ItemError("too_large", f"{path}: {what} grew past the limit of {max_bytes} bytes while read")

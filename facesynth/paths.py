"""Output paths built from untrusted keys and subjects that can never leave the output folder."""

from __future__ import annotations

import os
import re
from pathlib import Path

from .errors import ItemError, excerpt

_BAD_CHARS = re.compile(r'[\x00-\x1f<>:"|?*\\]')


class UnsafePathError(ItemError, ValueError):
    """An output path that would leave the output folder (through a symlink inside it): the
    item fails as ``unsafe_output_path``, the job goes on."""

    def __init__(self, parts: tuple, root: str | os.PathLike):
        shown = "/".join(excerpt(str(p), 60) for p in parts)
        super().__init__("unsafe_output_path", f"the output path {shown} escapes the output folder {root} "
                         "(a symbolic link inside it?); nothing written")


def safe_component(name: str) -> str:
    """One path component: control/reserved characters to ``_``, ``.``/``..``/empty to ``_``."""
    name = _BAD_CHARS.sub("_", str(name)).strip()
    if name in ("", ".", ".."):
        return "_"
    return name[:200]


def safe_relpath(key: str) -> str:
    """A relative POSIX path from a key such as ``Aaron/Aaron_0001``.

    ``..`` and empty components, leading ``/`` and backslashes are neutralised, so the result
    joined to any root stays inside it: ``../../x`` -> ``_/_/x``, ``/etc/passwd`` -> ``etc/passwd``.
    """
    parts = [p for p in str(key).replace("\\", "/").split("/") if p != ""]
    if not parts:
        return "_"
    return "/".join(safe_component(p) for p in parts)


def safe_join(root: str | os.PathLike, *parts: str) -> Path:
    """``root / safe_relpath(part) / ...``, checked to be inside `root` (UnsafePathError, a
    ValueError, otherwise)."""
    root_p = Path(root)
    out = root_p.joinpath(*(safe_relpath(p) for p in parts))
    real_root = os.path.realpath(root_p)
    real_out = os.path.realpath(out)
    if os.path.commonpath([real_root, real_out]) != real_root:
        raise UnsafePathError(parts, root_p)
    return out


class SafeRoot:
    """`safe_join` for many files below one root: each distinct parent folder is resolved and
    checked once (a job writes thousands of files per folder; realpath costs a stat per path
    component). The file itself needs no check: an atomic rename onto a symlink replaces the
    link, it does not follow it."""

    def __init__(self, root: str | os.PathLike):
        self.root = os.fspath(root)
        self.real_root = os.path.realpath(self.root)
        self._checked: set[str] = set()

    def join(self, *parts: str) -> str:
        """The path of ``root / safe_relpath(part) / ...`` (UnsafePathError if it escapes root)."""
        out = os.path.join(self.root, *(safe_relpath(p) for p in parts))
        parent = os.path.dirname(out)
        if parent not in self._checked:
            real = os.path.realpath(parent)
            if os.path.commonpath([self.real_root, real]) != self.real_root:
                raise UnsafePathError(parts, self.root)
            self._checked.add(parent)
        return out

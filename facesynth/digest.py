"""Stable digests shared by every stage: of a file's bytes (model checksums in done.json, the
reports and the model download) and of a list of keys (a job's manifest fingerprint, a feature
cache's item set)."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable


def file_sha256(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes (read in 1 MiB blocks)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def keys_sha256(keys: Iterable[str]) -> str:
    """Hex sha256 of keys in order (each as UTF-8, undecodable bytes kept, then a newline)."""
    h = hashlib.sha256()
    for k in keys:
        h.update(k.encode("utf-8", "surrogateescape") + b"\n")
    return h.hexdigest()

"""The landmarks of a render job's items, looked up by key in every worker (`LandmarkIndex`), or
read from the manifest's ``landmarks`` column (`item_landmarks`)."""

from __future__ import annotations

import hashlib
import io as _io
import os
from pathlib import Path

import numpy as np

from .. import ibug
from ..errors import ConfigError, ItemError
from ..io import atomic_write_bytes
from ..landmarks import open_landmarks
from ..manifest import Item
from ..pts import read_points


class LandmarkIndex:
    """Landmarks of a job's items, shared by all workers through two memory-mapped ``.npy``
    files (sorted 64-bit key hashes and the matching (68, 2) points), so a worker holds neither
    the whole landmark store nor a Python dict of millions of keys.

    Built once in the main process (`build`) from `facesynth.landmarks.open_landmarks`.
    """

    def __init__(self, hashes_path: Path, points_path: Path, missing: dict[str, str]):
        self.hashes_path = Path(hashes_path)
        self.points_path = Path(points_path)
        self.missing = missing  # key -> why there are no landmarks (landmarks run failures)
        self._hashes = None
        self._points = None

    @staticmethod
    def key_hash(key: str) -> int:
        return int.from_bytes(hashlib.blake2b(key.encode("utf-8", "surrogateescape"), digest_size=8).digest(), "little")

    @classmethod
    def build(cls, items: list[Item], landmarks_path: str | os.PathLike, folder: Path) -> LandmarkIndex:
        try:
            store = open_landmarks(landmarks_path)
        except FileNotFoundError as e:
            raise ConfigError(f"io.landmarks: {e}") from None
        hashes, points, missing = [], [], {}
        for it in items:
            p = store.get(it.key)
            if p is None:
                faces = store.faces(it.key)
                p = store.get(faces[0]) if faces else None
            if p is None:
                fail = store.failure(it.key)
                missing[it.key] = (f"the landmarks run failed on it ({fail.get('code')}: {fail.get('message')})"
                                   if fail else f"no landmarks for this key in {landmarks_path}")
                continue
            hashes.append(cls.key_hash(it.key))
            points.append(np.asarray(p, np.float32).reshape(ibug.N_LANDMARKS, 2))
        h = np.asarray(hashes, np.uint64)
        order = np.argsort(h, kind="stable")
        pts = np.stack(points)[order] if points else np.zeros((0, ibug.N_LANDMARKS, 2), np.float32)
        folder.mkdir(parents=True, exist_ok=True)
        hp, pp = folder / "render-landmarks.keys.npy", folder / "render-landmarks.points.npy"
        for path, arr in ((hp, h[order]), (pp, pts)):
            buf = _io.BytesIO()
            np.save(buf, np.ascontiguousarray(arr))
            atomic_write_bytes(path, buf.getvalue())
        return cls(hp, pp, missing)

    def get(self, key: str) -> np.ndarray | None:
        """float32 (68, 2) or None."""
        if self._hashes is None:
            self._hashes = np.load(self.hashes_path, mmap_mode="r")
            self._points = np.load(self.points_path, mmap_mode="r")
        if not len(self._hashes):
            return None
        h = np.uint64(self.key_hash(key))
        i = int(np.searchsorted(self._hashes, h))
        if i < len(self._hashes) and self._hashes[i] == h:
            return np.array(self._points[i], np.float32)
        return None

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_hashes"] = d["_points"] = None  # workers map the files themselves
        return d


def item_landmarks(item: Item, index: LandmarkIndex | None) -> np.ndarray:
    """The item's (68, 2) landmarks: its manifest ``landmarks`` file, else the landmark index.
    Raises ItemError ``no_landmarks`` (or the point file's ``missing_file`` / ``bad_landmarks``)."""
    if item.landmarks is not None:
        return read_points(item.landmarks, n_points=ibug.N_LANDMARKS)
    p = index.get(item.key) if index is not None else None
    if p is None:
        why = (index.missing.get(item.key) if index is not None else None) or \
            "no io.landmarks given and no landmarks column in the manifest"
        raise ItemError("no_landmarks", f"{item.key}: {why}")
    return p

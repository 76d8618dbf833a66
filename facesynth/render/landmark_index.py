"""The landmarks of a render job's items, looked up by key in every worker (`LandmarkIndex`), or
read from the manifest's ``landmarks`` column (`item_landmarks`)."""

from __future__ import annotations

import hashlib
import io as _io
import json
import os
from pathlib import Path

import numpy as np

from .. import ibug
from ..errors import ConfigError, ItemError
from ..io import atomic_write_bytes
from ..landmarks.store import open_landmarks  # the submodule: landmarks imports render.camera
from ..manifest import Item
from ..pts import read_points
from .input_pose import InputPose


class LandmarkIndex:
    """Landmarks of a job's items, shared by all workers through three memory-mapped ``.npy``
    files (sorted 64-bit key hashes, the matching (68, 2) points and pose rows: yaw, pitch,
    roll, confidence, then the 68 points' visibility), so a worker holds neither the whole
    landmark store nor a Python dict of millions of keys; why an item has none is in a fourth
    file, read by a worker only when it meets such an item.

    Built once in the main process (`build`) from `facesynth.landmarks.open_landmarks`, in the
    runner's scratch folder of that process: concurrent jobs on one output folder (the tasks of
    an array) each have their own.
    """

    def __init__(self, hashes_path: Path, points_path: Path, missing_path: Path, pose_path: Path | None = None):
        self.hashes_path = Path(hashes_path)
        self.points_path = Path(points_path)
        self.missing_path = Path(missing_path)
        self.pose_path = None if pose_path is None else Path(pose_path)
        self._hashes = None
        self._points = None
        self._pose = None
        self._missing: dict | None = None

    @staticmethod
    def key_hash(key: str) -> int:
        return int.from_bytes(hashlib.blake2b(key.encode("utf-8", "surrogateescape"), digest_size=8).digest(), "little")

    @classmethod
    def build(cls, items: list[Item], landmarks_path: str | os.PathLike, folder: Path) -> LandmarkIndex:
        try:
            store = open_landmarks(landmarks_path)
        except FileNotFoundError as e:
            raise ConfigError(f"io.landmarks: {e}") from None
        hashes, points, poses, missing = [], [], [], {}
        for it in items:
            key = it.key
            p = store.get(key)
            if p is None:
                faces = store.faces(it.key)
                key = faces[0] if faces else key
                p = store.get(key) if faces else None
            if p is None:
                fail = store.failure(it.key)
                # (code, why, whether the landmarks run tried the item and failed, its failure code)
                if fail and fail.get("code") == "bad_landmarks":  # an unreadable point file or shard
                    missing[it.key] = ("bad_landmarks", str(fail.get("message")), False, "")
                elif fail:
                    missing[it.key] = ("no_landmarks", f"the landmarks run failed on it ({fail.get('code')}: "
                                                       f"{fail.get('message')})", True, str(fail.get("code")))
                else:
                    missing[it.key] = ("no_landmarks", f"no landmarks for this key in {landmarks_path}", False, "")
                continue
            hashes.append(cls.key_hash(it.key))
            points.append(np.asarray(p, np.float32).reshape(ibug.N_LANDMARKS, 2))
            poses.append(_pose_row(store.record(key)))
        h = np.asarray(hashes, np.uint64)
        order = np.argsort(h, kind="stable")
        pts = np.stack(points)[order] if points else np.zeros((0, ibug.N_LANDMARKS, 2), np.float32)
        pose_rows = np.stack(poses)[order] if poses else np.zeros((0, POSE_ROW), np.float32)
        folder = Path(folder)
        hp, pp, qp, mp = (folder / f"render-landmarks.{n}" for n in ("keys.npy", "points.npy", "pose.npy", "missing.json"))
        for path, arr in ((hp, h[order]), (pp, pts), (qp, pose_rows)):
            buf = _io.BytesIO()
            np.save(buf, np.ascontiguousarray(arr))
            atomic_write_bytes(path, buf.getvalue(), fsync=False)
        atomic_write_bytes(mp, json.dumps(missing).encode(), fsync=False)
        return cls(hp, pp, mp, qp)

    def _row(self, key: str) -> int | None:
        if self._hashes is None:
            self._hashes = np.load(self.hashes_path, mmap_mode="r")
            self._points = np.load(self.points_path, mmap_mode="r")
            if self.pose_path is not None and self.pose_path.is_file():
                self._pose = np.load(self.pose_path, mmap_mode="r")
        if not len(self._hashes):
            return None
        h = np.uint64(self.key_hash(key))
        i = int(np.searchsorted(self._hashes, h))
        return i if i < len(self._hashes) and self._hashes[i] == h else None

    def get(self, key: str) -> np.ndarray | None:
        """float32 (68, 2) or None."""
        i = self._row(key)
        return None if i is None else np.array(self._points[i], np.float32)

    def pose(self, key: str) -> InputPose | None:
        """The landmarks stage's pose of `key` (None: not recorded)."""
        i = self._row(key)
        if i is None or self._pose is None:
            return None
        row = np.asarray(self._pose[i], np.float32)
        return InputPose(*(float(v) for v in row[:4]), visible=row[4:] > 0.5)

    def missing(self, key: str) -> tuple[str, str] | None:
        """(code, why) of an item without landmarks, or None."""
        if self._missing is None:
            self._missing = json.loads(self.missing_path.read_text())
        m = self._missing.get(key)
        return (m[0], m[1]) if m else None

    def failure(self, key: str) -> str | None:
        """The failure code of the landmarks run on this item (``no_face``,
        ``unreliable_landmarks``, ...), or None when it did not try the item or did not fail."""
        self.missing(key)
        m = self._missing.get(key)
        return m[3] if m and m[2] else None

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_hashes"] = d["_points"] = d["_pose"] = d["_missing"] = None  # workers read the files themselves
        return d


MIN_LANDMARK_SPREAD = 2.0  # pixels: 68 points closer together than this in x or y are no face
POSE_ROW = 4 + ibug.N_LANDMARKS  # yaw, pitch, roll, confidence, 68 visibility flags


def _pose_row(record: dict | None) -> np.ndarray:
    """float32 (POSE_ROW,): yaw, pitch, roll, confidence (NaN: unknown), then visible (0/1)."""
    row = np.full(POSE_ROW, np.nan, np.float32)
    row[4:] = 1.0
    if record:
        if record.get("pose") is not None:
            row[:3] = record["pose"]
        if record.get("pose_confidence") is not None:
            row[3] = record["pose_confidence"]
        if record.get("visible") is not None:
            row[4:] = np.asarray(record["visible"], np.float32)
    return row


def item_landmarks(item: Item, index: LandmarkIndex | None) -> np.ndarray:
    """The item's (68, 2) landmarks: its manifest ``landmarks`` file, else the landmark index.
    Raises ItemError ``no_landmarks`` (or the point file's ``missing_file`` / ``bad_landmarks``;
    ``bad_landmarks`` also for degenerate points: all within a pixel or two in x or in y)."""
    if item.landmarks is not None:
        p = read_points(item.landmarks, n_points=ibug.N_LANDMARKS)
    else:
        p = index.get(item.key) if index is not None else None
    if p is None:
        code, why = (index.missing(item.key) if index is not None else None) or \
            ("no_landmarks", "no io.landmarks given and no landmarks column in the manifest")
        raise ItemError(code, f"{item.key}: {why}")
    p = np.asarray(p, np.float32)
    seen = p[np.isfinite(p).all(axis=1)] if p.ndim == 2 and p.shape[1:] == (2,) else p[:0]
    if p.shape != (ibug.N_LANDMARKS, 2) or len(seen) < 3:
        raise ItemError("bad_landmarks", f"{item.key}: expected 68 (x, y) landmarks, got shape {p.shape} "
                        f"with {len(seen)} finite")
    spread = seen.max(0) - seen.min(0)
    if spread.min() < MIN_LANDMARK_SPREAD:
        raise ItemError("bad_landmarks", f"{item.key}: degenerate landmarks (the 68 points span "
                        f"{spread[0]:.1f} x {spread[1]:.1f} px)")
    return p

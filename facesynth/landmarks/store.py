"""The landmarks output format and its reader.

`records_to_arrays` turns journal records into a shard file's columns (``landmarks-XXXXX.npz``,
no pickle); `open_landmarks(path)` reads any landmarks output (a landmarks folder, one .npz, or a
folder of point files) into a `LandmarkStore`.
"""

from __future__ import annotations

import base64
import json
import math
import os
import re
import zipfile
import zlib
from pathlib import Path
from typing import Iterator

import numpy as np

from .. import pts, runner
from ..errors import ConfigError, ItemError
from .detectors import box_of_points
from .schema import N_POINTS, SHARD_GLOB

COLUMNS = ("key", "item_key", "path", "points", "box", "score", "detector", "image_size", "face_index", "n_faces",
           "pose", "pose_confidence", "pose_source", "predictor", "visible")


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a, "<f4").tobytes()).decode("ascii")


def _unb64(s: str, shape: tuple[int, ...]) -> np.ndarray:
    return np.frombuffer(base64.b64decode(s), "<f4").reshape(shape).astype(np.float32)


def _num(v: float, nd: int) -> float | None:
    return None if v is None or not math.isfinite(v) else round(float(v), nd)


def records_to_arrays(records: list[dict]) -> dict[str, np.ndarray]:
    """Journal records -> the columns of a shard file (one row per face).

    Columns: key, item_key, path (str); points float32 (N, 68, 2); box float32 (N, 4) x, y, w, h;
    score float32 (N,) (NaN: none); detector (str); image_size int32 (N, 2) width, height;
    face_index, n_faces int16 (N,); pose float32 (N, 3) yaw, pitch, roll in degrees (the tables'
    convention; NaN: unknown); pose_confidence float32 (N,) 0..1 (NaN: no pose model);
    pose_source (str: facemesh, keypoints, prior, points); predictor (str: which 68 points: dlib, facemesh,
    fitted, file); visible bool (N, 68) the points that side of the face shows.
    """
    rows = [(r, f) for r in records for f in r.get("faces", [])]
    n = len(rows)

    def col(name, dtype, shape=(), default=None):
        vals = [f.get(name, default) for _, f in rows]
        vals = [default if v is None else v for v in vals]
        return np.array(vals, dtype).reshape((n,) + shape)

    return {
        "key": np.array([f["key"] for _, f in rows], dtype=str).reshape(n),
        "item_key": np.array([r["key"] for r, _ in rows], dtype=str).reshape(n),
        "path": np.array([r.get("path", "") for r, _ in rows], dtype=str).reshape(n),
        "points": (np.stack([_unb64(f["points"], (N_POINTS, 2)) for _, f in rows])
                   if n else np.zeros((0, N_POINTS, 2), np.float32)),
        "box": col("box", np.float32, (4,)),
        "score": col("score", np.float32, default=math.nan),
        "detector": np.array([f["detector"] for _, f in rows], dtype=str).reshape(n),
        "image_size": np.array([r["image_size"] for r, _ in rows], np.int32).reshape(n, 2),
        "face_index": col("face_index", np.int16, default=0),
        "n_faces": col("n_faces", np.int16, default=1),
        "pose": col("pose", np.float32, (3,), default=[math.nan] * 3),
        "pose_confidence": col("pose_confidence", np.float32, default=math.nan),
        "pose_source": np.array([f.get("pose_source") or "" for _, f in rows], dtype=str).reshape(n),
        "predictor": np.array([f.get("predictor") or "" for _, f in rows], dtype=str).reshape(n),
        "visible": np.array([[c == "1" for c in (f.get("visible") or "1" * N_POINTS)] for _, f in rows],
                            bool).reshape(n, N_POINTS),
    }


def visible_text(visible: np.ndarray) -> str:
    """bool (68,) -> the journal's 68-character '0'/'1' string."""
    return "".join("1" if v else "0" for v in np.asarray(visible, bool))


class LandmarkStore:
    """Read-only landmarks by key, whatever produced them (see `open_landmarks`).

    `get(key)` -> float32 (68, 2) 0-based (x, y) pixels or None; `record(key)` -> dict with
    points, box, score, detector, image_size, pose, pose_confidence, predictor, visible, ...;
    `pose(key)` -> (yaw, pitch, roll) and confidence; `failure(key)` -> {code, message} when the
    landmarks run recorded a failure for that item; `faces(item_key)` -> the keys of an item's
    faces (several with select=all).
    """

    def __init__(self, columns: dict[str, np.ndarray], sources: list[Path],
                 failures: dict[str, dict] | None = None):
        self.columns = columns
        self.sources = sources
        self._failures = failures or {}
        self._index = {k: i for i, k in enumerate(columns["key"].tolist())}
        self._by_item: dict[str, list[str]] = {}
        for k, ik in zip(columns["key"].tolist(), columns["item_key"].tolist()):
            self._by_item.setdefault(ik, []).append(k)

    def __len__(self) -> int:
        return len(self._index)

    def __contains__(self, key: str) -> bool:
        return key in self._index

    def keys(self) -> list[str]:
        return list(self._index)

    def get(self, key: str) -> np.ndarray | None:
        i = self._index.get(key)
        return None if i is None else self.columns["points"][i]

    def record(self, key: str) -> dict | None:
        i = self._index.get(key)
        if i is None:
            return None
        c = self.columns
        score = float(c["score"][i])
        return {"key": key, "points": c["points"][i], "item_key": str(c["item_key"][i]), "path": str(c["path"][i]),
                "box": c["box"][i].tolist(), "score": None if math.isnan(score) else round(score, 4),
                "detector": str(c["detector"][i]), "image_size": c["image_size"][i].tolist(),
                "face_index": int(c["face_index"][i]), "n_faces": int(c["n_faces"][i]),
                "pose": None if not np.isfinite(c["pose"][i]).all() else [round(float(a), 3) for a in c["pose"][i]],
                "pose_confidence": _opt(c["pose_confidence"][i]), "pose_source": str(c["pose_source"][i]) or None,
                "predictor": str(c["predictor"][i]) or None, "visible": c["visible"][i]}

    def pose(self, key: str) -> tuple[tuple[float, float, float] | None, float | None]:
        """((yaw, pitch, roll) degrees or None, confidence or None) recorded for `key`."""
        i = self._index.get(key)
        if i is None:
            return None, None
        p = self.columns["pose"][i]
        return (tuple(float(a) for a in p) if np.isfinite(p).all() else None), _opt(self.columns["pose_confidence"][i])

    def faces(self, item_key: str) -> list[str]:
        return list(self._by_item.get(item_key, []))

    def failure(self, key: str) -> dict | None:
        return self._failures.get(key)

    def failures(self) -> dict[str, dict]:
        return dict(self._failures)


_NPZ_ERRORS = (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error)


def _journal_keys(folder: Path, shard: int | None) -> list[str]:
    """Item keys a landmarks run journaled for `shard` (to name the items of a lost shard file)."""
    if shard is None:
        return []
    return list(runner.latest_records(runner.read_journal(folder / "shards" / f"{runner.shard_name(shard)}.journal.jsonl")))


def _load_npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        cols = {k: z[k] for k in COLUMNS if k in z.files}
    n = len(cols["key"])
    for k, v in _empty(n).items():  # shards written before the pose columns existed
        cols.setdefault(k, v)
    return cols


def _empty(n: int) -> dict[str, np.ndarray]:
    return {"pose": np.full((n, 3), np.nan, np.float32), "pose_confidence": np.full(n, np.nan, np.float32),
            "pose_source": np.array([""] * n, dtype=str), "predictor": np.array([""] * n, dtype=str),
            "visible": np.ones((n, N_POINTS), bool)}


def _concat(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    if not parts:
        return records_to_arrays([])
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _planned_shards(folder: Path) -> int | None:
    try:
        return int(json.loads((folder / "shards" / "plan.json").read_text())["num_shards"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _read_failures(folder: Path) -> dict[str, dict]:
    out: dict[str, dict] = {}
    for p in sorted((folder / "shards").glob("shard-*.done.json")):
        try:
            for f in json.loads(p.read_text()).get("failures", []):
                out[f["key"]] = {"code": f.get("code"), "message": f.get("message")}
        except (OSError, ValueError, KeyError, TypeError):
            continue
    return out


def _point_files(folder: Path) -> Iterator[tuple[str, Path]]:
    for p in sorted(folder.rglob("*")):
        if p.suffix.lower() in (".pts", ".txt", ".csv") and p.is_file():
            yield str(p.relative_to(folder).with_suffix("").as_posix()), p


def open_landmarks(path: str | os.PathLike, base: int | str = "auto") -> LandmarkStore:
    """Open landmarks for later stages, whatever their source.

    `path` may be:
    - a ``facesynth landmarks`` output folder: every finished shard's ``landmarks-XXXXX.npz``
      (shards beyond the folder's current plan are ignored; failures come from the done files);
    - one such ``.npz`` file;
    - a folder of point files (``.pts``/``.txt``/``.csv``, any `facesynth.pts` format, e.g. the
      ``pts/`` export or a 300-W tree): key = path relative to the folder without extension;
      `base` says how those files count pixels (auto: 1 for 300-W .pts, else 0).
    Raises:
        FileNotFoundError: `path` does not exist or holds no landmarks.
    """
    p = Path(path)
    if p.is_file():
        try:
            return LandmarkStore(_load_npz(p), [p])
        except _NPZ_ERRORS as e:
            raise ConfigError(f"landmarks {p}: not a facesynth landmarks file ({type(e).__name__})") from None
    if not p.is_dir():
        raise FileNotFoundError(f"landmarks {p}: no such file or folder")
    files = sorted(f for f in p.glob(SHARD_GLOB) if f.is_file())
    if files:
        planned = _planned_shards(p)
        if planned is not None:
            files = [f for f in files if _shard_index(f) is not None and _shard_index(f) < planned]
        parts, seen = [], set()
        failures = _read_failures(p)
        for f in files:
            try:
                cols = _load_npz(f)
            except _NPZ_ERRORS as e:  # its items fail as bad_landmarks; the other shards serve
                why = (f"{f.name} is unreadable ({type(e).__name__}): rerun `facesynth landmarks` for shard "
                       f"{_shard_index(f)} with --overwrite")
                for key in _journal_keys(p, _shard_index(f)):
                    failures[key] = {"code": "bad_landmarks", "message": why}
                continue
            keep = np.array([k not in seen for k in cols["key"].tolist()], bool)
            seen.update(cols["key"].tolist())
            parts.append({k: v[keep] for k, v in cols.items()} if not keep.all() else cols)
        return LandmarkStore(_concat(parts), files, failures)
    point_files = list(_point_files(p))
    if not point_files:
        raise FileNotFoundError(f"landmarks {p}: no {SHARD_GLOB} shard files and no .pts/.txt/.csv point files")
    keys, pts_list, boxes, bad = [], [], [], {}
    for key, f in point_files:
        try:
            pt = pts.read_points(f, base=base, n_points=N_POINTS)
        except ItemError as e:  # one bad file (a stray README.txt) fails its own key only
            bad[key] = {"code": "bad_landmarks", "message": e.message}
            continue
        keys.append(key)
        pts_list.append(pt)
        boxes.append(box_of_points(pt))
    point_files = [(k, f) for k, f in point_files if k not in bad]
    n = len(keys)
    if not n:
        return LandmarkStore(records_to_arrays([]), [], bad)
    cols = {"key": np.array(keys, dtype=str), "item_key": np.array(keys, dtype=str),
            "path": np.array([str(f) for _, f in point_files], dtype=str),
            "points": np.stack(pts_list), "box": np.stack(boxes),
            "score": np.full(n, np.nan, np.float32), "detector": np.array(["file"] * n, dtype=str),
            "image_size": np.zeros((n, 2), np.int32), "face_index": np.zeros(n, np.int16),
            "n_faces": np.ones(n, np.int16), **_empty(n)}
    return LandmarkStore(cols, [f for _, f in point_files], bad)


def _shard_index(f: Path) -> int | None:
    m = re.fullmatch(r"landmarks-(\d+)\.npz", f.name)
    return int(m.group(1)) if m else None


def _opt(v) -> float | None:
    v = float(v)
    return None if math.isnan(v) else round(v, 4)

"""The render's output format, written and read in one place.

Writers (``render.writer``), one per runner shard:
- ``files``: ``out/<subject>/<key>__<view>.jpg`` (an ImageFolder-style tree; the subject
  prefix of the key is not repeated), written atomically (`FilesWriter`);
- ``tar``: one WebDataset-style shard ``out/render-XXXXX.tar`` with members
  ``<key>.<view>.jpg`` and ``<key>.json``; written as ``.tar.partial``, the byte offset after
  each item journaled, truncated back to the last journaled item on resume, renamed when the
  shard closes (`TarWriter`).
Both write ``out/index-XXXXX.csv``: one row per output image (INDEX_COLUMNS), whose ``path`` is
the file below ``out`` or ``render-XXXXX.tar:<member>``, and whose ``landmarks`` / ``visible``
say where the view shows the 68 iBUG points (`format_points`, `format_visible`; in the tar's
JSON as lists: ``[x, y]`` or null per point, and booleans).

Readers: `read_index` (the rows of one output folder), `read_render_index` (the views of each
key over one or more output folders, for the feature extraction) and `OutputReader` (the bytes or
the image of one output, by its index path).
"""

from __future__ import annotations

import csv
import io as _io
import json
import os
import tarfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ConfigError, ItemError, JobError
from ..imageio import DEFAULT_MAX_PIXELS, decode_image, read_image
from ..io import atomic_write_bytes, atomic_write_text, fsync_dir
from ..manifest import Item
from ..paths import SafeRoot, safe_join, safe_relpath
from ..runner import Result, ShardWriter

VIEW_ALIGNED = "aligned"
INDEX_COLUMNS = ("key", "subject", "view", "shape", "target_yaw", "target_pitch", "target_roll",
                 "input_yaw", "input_pitch", "input_roll", "flipped", "reprojection_error", "path",
                 "landmarks", "visible", "context", "input_view_yaw")

TAR_SEP = ".tar:"  # an index path <tar>:<member> names a member of a tar shard


def output_relpath(item: Item, view: str, ext: str) -> list[str]:
    """Path parts (below out) of a files-writer output: ``<subject>/<key minus subject>__<view>.<ext>``."""
    rel = item.key
    if item.subject and rel.startswith(item.subject + "/"):
        rel = rel[len(item.subject) + 1:]
    return [item.subject or "_", f"{rel}__{view}.{ext}"]


def tar_member_key(key: str) -> str:
    """A WebDataset sample key from an item key: a safe relative path whose last component has
    no dots (WebDataset splits a member name at the first dot of its base name)."""
    rel = safe_relpath(key)
    head, _, base = rel.rpartition("/")
    base = base.replace(".", "_")
    return f"{head}/{base}" if head else base


def format_points(points: np.ndarray) -> str:
    """(N, 2) pixel (x, y) -> ``"x y;x y;;..."`` (0.1 px; an empty entry for a point not known:
    a coordinate NaN or inf)."""
    p = np.array(points, np.float64).reshape(-1, 2)
    if not len(p):
        return ""
    finite = np.isfinite(p).all(1)
    p[~finite] = np.nan  # a point with one coordinate unknown is unknown: both print as nan
    # one %-format over all points (half the time of a per-point f-string), then the unknown
    # points' "nan nan" emptied
    text = ("%.1f %.1f;" * len(p) % tuple(p.reshape(-1).tolist()))[:-1]
    return text if finite.all() else text.replace("nan nan", "")


def parse_points(text: str) -> np.ndarray | None:
    """`format_points`' text -> float32 (N, 2), NaN rows for empty entries; None for no text."""
    if not text:
        return None
    parts = text.split(";")
    out = np.full((len(parts), 2), np.nan, np.float32)
    for i, p in enumerate(parts):
        if p:
            x, y = p.split()
            out[i] = float(x), float(y)
    return out


def format_visible(visible: np.ndarray) -> str:
    """(N,) bool -> ``"0011..."``."""
    return np.where(np.asarray(visible, bool).reshape(-1), np.uint8(ord("1")), np.uint8(ord("0"))).tobytes().decode()


def parse_visible(text: str) -> np.ndarray | None:
    return np.frombuffer(text.encode(), np.uint8) == ord("1") if text else None


def write_index(path: Path, records: list[dict], fsync: bool = True) -> Path:
    """Write the per-shard index CSV (INDEX_COLUMNS, one row per output image) atomically."""
    buf = _io.StringIO()
    w = csv.writer(buf)
    w.writerow(INDEX_COLUMNS)
    for r in records:
        for v in r.get("views", []):
            w.writerow([r["key"], r.get("subject", ""), v["view"], "" if v.get("shape") is None else v["shape"],
                        _fmt(v.get("target_yaw")), _fmt(v.get("target_pitch")), _fmt(v.get("target_roll")),
                        _fmt(v.get("input_yaw")), _fmt(v.get("input_pitch")), _fmt(v.get("input_roll")),
                        int(bool(r.get("flipped"))), _fmt(v.get("reprojection_error")), v.get("path", ""),
                        v.get("landmarks", ""), v.get("visible", ""), v.get("context") or "",
                        _fmt(v.get("input_view_yaw"))])
    return atomic_write_text(path, buf.getvalue(), fsync=fsync)


def _fmt(v) -> str:
    return "" if v is None else (f"{v:g}" if isinstance(v, float) else str(v))


def read_index(out_dir: str | os.PathLike) -> list[dict]:
    """All rows of every ``index-XXXXX.csv`` of a render output folder."""
    rows = []
    for p in sorted(Path(out_dir).glob("index-*.csv")):
        with open(p, newline="", encoding="utf-8") as f:
            rows.extend(csv.DictReader(f))
    return rows


class FilesWriter(ShardWriter):
    """``out/<subject>/<key>__<view>.<ext>`` per view (atomic renames) + ``index-XXXXX.csv``."""

    def __init__(self, out_dir: Path, shard: int, fsync: bool = False):
        self.out = Path(out_dir)
        self.shard = shard
        self.fsync = fsync
        self.root = SafeRoot(self.out)

    def write(self, item: Item, result: Result) -> dict:
        views = []
        start = len(self.root.root) + 1
        for v in result.record["views"]:
            path = self.root.join(*output_relpath(item, v["view"], v["file"].rsplit(".", 1)[1]))
            atomic_write_bytes(path, result.blobs[v["file"]], fsync=self.fsync)
            views.append({**v, "path": path[start:].replace(os.sep, "/")})
        return {"views": views}

    def close(self, records: list[dict]) -> None:
        write_index(self.out / f"index-{self.shard:05d}.csv", records)


class TarWriter(ShardWriter):
    """One WebDataset-style tar per shard, resumable: members are appended to
    ``render-XXXXX.tar.partial``, each item's end offset is journaled (the returned
    ``tar_offset``), `resume` truncates to the last journaled offset (dropping a half-written
    item), `close` ends the archive and renames it to ``render-XXXXX.tar``."""

    def __init__(self, out_dir: Path, shard: int, fsync: bool = False):
        self.out = Path(out_dir)
        self.shard = shard
        self.fsync = fsync
        self.final = self.out / f"render-{shard:05d}.tar"
        self.partial = self.out / f"render-{shard:05d}.tar.partial"
        self.f = None
        self.n = 0

    def _open(self, offset: int) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        if not self.partial.exists() and self.final.exists():
            os.replace(self.final, self.partial)  # killed after the rename but before done.json
        mode = "r+b" if self.partial.exists() else "w+b"
        self.f = open(self.partial, mode)
        size = self.f.seek(0, os.SEEK_END)
        if size < offset:
            self.f.close()
            raise JobError(f"{self.partial} is shorter ({size} bytes) than its journal says ({offset}): its "
                           "last writes were lost (power cut?); rerun with --overwrite to redo this shard")
        self.f.truncate(offset)
        self.f.seek(offset)

    def resume(self, records: list[dict]) -> None:
        offsets = [int(r["tar_offset"]) for r in records if "tar_offset" in r]
        self._open(max(offsets) if offsets else 0)

    def _member(self, name: str, data: bytes, mtime: float) -> None:
        info = tarfile.TarInfo(name)
        info.size = len(data)
        info.mtime = int(mtime)
        info.mode = 0o644
        self.f.write(info.tobuf(format=tarfile.GNU_FORMAT))
        self.f.write(data)
        pad = (-len(data)) % tarfile.BLOCKSIZE
        if pad:
            self.f.write(b"\0" * pad)

    def write(self, item: Item, result: Result) -> dict:
        if self.f is None:
            self._open(0)
        key = tar_member_key(item.key)
        now = time.time()
        views = []
        for v in result.record["views"]:
            name = f"{key}.{v['file']}"
            self._member(name, result.blobs[v["file"]], now)
            views.append({**v, "path": f"{self.final.name}:{name}"})
        meta = {k: v for k, v in result.record.items() if k != "views"}
        meta.update(key=item.key, views=[_json_view(v) for v in views])
        self._member(f"{key}.json", json.dumps(meta, sort_keys=True).encode(), now)
        self.f.flush()
        self.n += 1
        if self.fsync:
            os.fsync(self.f.fileno())
        return {"views": views, "tar_offset": self.f.tell()}

    def close(self, records: list[dict]) -> None:
        if self.f is None:
            self._open(max([int(r["tar_offset"]) for r in records if "tar_offset" in r] or [0]))
        self.f.write(b"\0" * (2 * tarfile.BLOCKSIZE))  # end-of-archive marker
        self.f.flush()
        os.fsync(self.f.fileno())
        self.f.close()
        self.f = None
        os.replace(self.partial, self.final)
        fsync_dir(self.out)
        write_index(self.out / f"index-{self.shard:05d}.csv", records)


def _json_view(v: dict) -> dict:
    """A view's record as the tar's JSON member holds it: landmarks and visibility as lists."""
    out = dict(v)
    pts, vis = parse_points(v.get("landmarks", "")), parse_visible(v.get("visible", ""))
    if pts is not None:
        out["landmarks"] = [None if np.isnan(p).any() else [round(float(p[0]), 1), round(float(p[1]), 1)]
                            for p in pts]
    if vis is not None:
        out["visible"] = vis.tolist()
    return out


class OutputReader:
    """Reads render outputs by the path an index row gives them: a file, or
    ``render-XXXXX.tar:<member>`` of the tar writer (each tar is opened and its members indexed
    once). Paths lie below `root`, an output folder (a path that would leave it is refused), or,
    with `root` None, are used as given (the locations `read_render_index` returns)."""

    def __init__(self, root: str | os.PathLike | None = None):
        self.root = None if root is None else Path(root)
        self._tars: dict[str, tuple] = {}

    def _path(self, path: str) -> Path:
        return Path(path) if self.root is None else safe_join(self.root, path)

    def _member(self, path: str) -> tuple[str, bytes]:
        """(name for messages, bytes) of a tar member. Raises ItemError ``missing_file``."""
        tar, member = path.split(TAR_SEP, 1)
        tar += ".tar"
        if tar not in self._tars:
            p = self._path(tar)
            try:
                tf = tarfile.open(p)
            except (OSError, tarfile.TarError) as e:
                raise ItemError("missing_file", f"{p}: cannot open ({e})") from None
            self._tars[tar] = (p, tf, {m.name: m for m in tf.getmembers()})
        p, tf, members = self._tars[tar]
        m = members.get(member)
        f = tf.extractfile(m) if m is not None else None
        if f is None:
            raise ItemError("missing_file", f"{p}: no member {member}")
        return f"{p}:{member}", f.read()

    def read(self, path: str) -> bytes:
        """The bytes of one output. Raises OSError (a file) or ItemError ``missing_file`` (a tar
        or its member)."""
        if TAR_SEP not in path:
            return self._path(path).read_bytes()
        return self._member(path)[1]

    def read_image(self, path: str, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
        """One output decoded: uint8 BGR (H, W, 3). Raises ItemError (``missing_file`` & co)."""
        if TAR_SEP not in path:
            return read_image(self._path(path), max_pixels)
        name, data = self._member(path)
        return decode_image(data, name, max_pixels)

    def close(self) -> None:
        for _, tf, _ in self._tars.values():
            tf.close()
        self._tars.clear()

    def __enter__(self) -> OutputReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass
class RenderIndex:
    """Rendered views per key over one or more output folders (`read_render_index`):
    ``by_key[key] = [(view, location), ...]``; what the index says about each view in
    ``rows[key][view]`` (the CSV row's fields, read through `landmarks` and `yaw`).

    A location is an absolute file path (``files`` writer) or ``<absolute tar path>:<member>``
    (``tar`` writer, as the render index writes it: ``render-XXXXX.tar:<member>``); an
    `OutputReader` without a root reads it.
    """

    by_key: dict = field(default_factory=dict)
    files: list = field(default_factory=list)
    rows: dict = field(default_factory=dict)

    def landmarks(self, key: str, view: str) -> tuple[np.ndarray | None, np.ndarray | None]:
        """(float32 (68, 2) px or None, bool (68,) or None): where the view shows the landmarks
        (None for render outputs written before views recorded them)."""
        row = self.rows.get(key, {}).get(view) or {}
        return parse_points(row.get("landmarks", "")), parse_visible(row.get("visible", ""))

    def yaw(self, key: str, view: str | None = None) -> float:
        """|yaw| in degrees a view shows: its target pose; the input photo's (view None, or a
        view without a target, such as the aligned view); NaN when the index does not say."""
        views = self.rows.get(key, {})
        row = views.get(view) if view is not None else None
        if row is not None and row.get("target_yaw"):
            return abs(float(row["target_yaw"]))
        # the photo's own pose, as one figure for every view showing it: the aligned view's row
        # carries the item's main fit (each rendered view's row the fit of its shape)
        own = views.get(VIEW_ALIGNED) or next(iter(views.values()), {})
        # (its viewing yaw where recorded: how far round the camera sees the face; older indexes: R's)
        seen = own.get("input_view_yaw") or own.get("input_yaw")
        return abs(float(seen)) if seen else float("nan")

    @property
    def views(self) -> list[str]:
        return sorted({v for rows in self.by_key.values() for v, _ in rows})

    def __len__(self) -> int:
        return sum(len(v) for v in self.by_key.values())


PATH_COLUMNS = ("path", "output", "output_path", "file")


def _index_csvs(folder: Path) -> list[Path]:
    """The render index CSVs of a render folder: ``index-*.csv`` (what `facesynth render`
    writes per shard), else any CSV below it whose header has key, view and a path column."""
    top = sorted(folder.glob("index-*.csv"))
    if top:
        return top
    out = []
    for p in sorted(folder.rglob("*.csv")):
        try:
            with open(p, newline="", encoding="utf-8") as f:
                header = next(csv.reader(f), [])
        except (OSError, UnicodeDecodeError):
            continue
        cols = {h.strip().lower() for h in header}
        if {"key", "view"} <= cols and cols & set(PATH_COLUMNS):
            out.append(p)
    return out


def read_render_index(folders: str | os.PathLike | Sequence[str | os.PathLike] | None) -> RenderIndex:
    """Read every index CSV of one or more render output folders.

    Each row names a key, a view and the output (a path relative to the render folder, or a
    ``render-XXXXX.tar:member`` of the tar writer). Raises ConfigError when a folder is missing
    or holds no index, or when a path would leave its folder.
    """
    index = RenderIndex()
    if folders is None:
        return index
    if isinstance(folders, (str, os.PathLike)):
        folders = [folders]
    for folder in folders:
        root = Path(folder).absolute()
        if not root.is_dir():
            raise ConfigError(f"render folder {root} does not exist")
        files = _index_csvs(root)
        if not files:
            raise ConfigError(f"render folder {root}: no index-XXXXX.csv (columns key, view, path) found; "
                              "run `facesynth render --out` there first")
        for p in files:
            with open(p, newline="", encoding="utf-8") as f:
                reader = csv.DictReader(f)
                names = {n.strip().lower(): n for n in reader.fieldnames or []}
                if not ({"key", "view"} <= set(names) and set(names) & set(PATH_COLUMNS)):
                    raise ConfigError(f"{p}: not a render index (needs columns key, view, path)")
                pcol = next(names[c] for c in PATH_COLUMNS if c in names)
                kcol, vcol = names["key"], names["view"]
                for row in reader:
                    rel = (row.get(pcol) or "").strip()
                    if not rel:
                        continue
                    try:
                        if TAR_SEP in rel:
                            tar, member = rel.split(TAR_SEP, 1)
                            loc = f"{safe_join(root, tar + '.tar')}:{member}"
                        else:
                            loc = rel if os.path.isabs(rel) else str(safe_join(root, rel))
                    except ValueError as e:
                        raise ConfigError(f"{p}: {e}") from None
                    index.by_key.setdefault(row[kcol], []).append((row[vcol], loc))
                    index.rows.setdefault(row[kcol], {})[row[vcol]] = {
                        c: row.get(c) or "" for c in ("target_yaw", "input_yaw", "input_view_yaw", "landmarks", "visible")}
            index.files.append(str(p))
    for key, rows in index.by_key.items():  # deterministic order, one location per view
        index.by_key[key] = sorted(dict(rows).items())
    return index

"""Manifests: the list of items a job works on.

Three formats are read, detected from the first line:
- CSV/TSV with a header and a ``path`` column (optional ``key``, ``subject``, ``landmarks``,
  ``face_x, face_y, face_w, face_h``; other columns are kept in `Item.extra`);
- IJB-A / Janus metadata CSV as-is (``TEMPLATE_ID, SUBJECT_ID, FILE, MEDIA_ID, ..., FACE_X,
  FACE_Y, FACE_WIDTH, FACE_HEIGHT``);
- a plain list, one image path per line, ``#`` comments.
"""

from __future__ import annotations

import csv
import io
import os
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Iterator

from .config import Field
from .errors import ConfigError, excerpt

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".ppm", ".pgm", ".tif", ".tiff", ".webp")


# The ``io`` keys of every stage that reads a manifest of images.
MANIFEST_FIELDS = {
    "manifest": Field(None, str, "manifest of input images (CSV/TSV with header, plain list, or IJB-A CSV)",
                      required=True),
    "root": Field(None, str, "folder relative manifest paths resolve against (default: the manifest's folder)",
                  nullable=True),
}


@dataclass(frozen=True)
class Item:
    """One input image.

    Attributes:
        key: unique id, e.g. ``Aaron_Eckhart/Aaron_Eckhart_0001`` (path relative to root without
            extension by default). Never trusted as a path: see `facesynth.paths`.
        path: absolute image path.
        subject: identity label; default the parent folder name.
        landmarks: per-item landmark file (manifest column ``landmarks``), or None.
        box: face box (x, y, w, h) in pixels, or None.
        extra: every other manifest column, as strings (e.g. TEMPLATE_ID, MEDIA_ID).
        row: where the item is in its manifest (line number of a list, row number of a table,
            counting the header), for messages; None when not from a file.
    """

    key: str
    path: Path
    subject: str
    landmarks: Path | None = None
    box: tuple[float, float, float, float] | None = None
    extra: dict = field(default_factory=dict, compare=False, hash=False)
    row: int | None = field(default=None, compare=False, hash=False)


def default_key(path: str, root: str | os.PathLike) -> str:
    """Key of a manifest path: the path as written when relative (so it does not depend on how
    `root` is spelled), else relative to `root` (POSIX, without extension).

    An absolute path is compared with `root` as written and with `root` and the path's folder
    resolved (symlinked roots; the file itself is not resolved: a symlinked image keeps its own
    name); outside root it is the path without its leading ``/``.
    """
    p = os.path.normpath(os.path.expanduser(path))
    if not os.path.isabs(p):
        rel = p
    else:
        rel = None
        root_abs = os.path.abspath(root)
        candidates = [(p, root_abs)]
        try:
            root_real = os.path.realpath(root_abs)
            candidates += [(p, root_real), (os.path.join(os.path.realpath(os.path.dirname(p)), os.path.basename(p)),
                                            root_real)]
        except OSError:
            pass
        for q, r in candidates:
            if q == r or q.startswith(r.rstrip(os.sep) + os.sep):
                rel = os.path.relpath(q, r)
                break
        if rel is None:
            rel = p.lstrip(os.sep)
    return str(PurePosixPath(*Path(rel).parts).with_suffix("")) if rel not in ("", ".") else "_"


def ijba_key(file: str, sighting_id: str | None) -> str:
    """Key of an IJB-A row: the file without extension, ``#<SIGHTING_ID>`` when given (a file
    can hold several faces; the same sighting in several templates is one item)."""
    stem = str(PurePosixPath(file.replace("\\", "/")).with_suffix(""))
    return f"{stem}#{sighting_id}" if sighting_id not in (None, "") else stem


def _resolve(path: str, root: Path) -> Path:
    p = Path(os.path.expanduser(path))
    return p if p.is_absolute() else (root / p)


def _check_text(value: str, where: str) -> str:
    if "\x00" in value:
        raise ConfigError(f"{where}: NUL byte in value {excerpt(value)}")
    return value


def _box(row: dict, names: tuple[str, str, str, str], where: str) -> tuple[float, float, float, float] | None:
    vals = [row.get(n) for n in names]
    if all(v in (None, "") for v in vals):
        return None
    try:
        x, y, w, h = (float(v) for v in vals)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: face box columns {', '.join(names)} must be numbers, got "
                          f"{', '.join(excerpt(v or '', 20) for v in vals)}") from None
    return (x, y, w, h)


def read_manifest(path: str | os.PathLike, root: str | os.PathLike | None = None) -> list[Item]:
    """Read a manifest in any of the three formats.

    Args:
        path: the manifest file.
        root: folder relative paths resolve against (default: the manifest's folder).
    Returns:
        Items in manifest order.
    Raises:
        ConfigError: unreadable file, missing ``path`` column, bad box values, duplicate keys
            (all listed).
    """
    mpath = Path(path)
    root_p = Path(os.path.abspath(root)) if root is not None else mpath.resolve().parent
    try:
        text = mpath.read_text(encoding="utf-8-sig")
    except OSError as e:
        raise ConfigError(f"manifest {mpath}: cannot read ({e.strerror or e})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"manifest {mpath}: not UTF-8 text") from None
    # lines end at \n (or \r\n) only: str.splitlines() would also split file names holding
    # U+0085, U+2028, form feeds, ... into bogus items
    numbered = [(n, ln[:-1] if ln.endswith("\r") else ln) for n, ln in enumerate(text.split("\n"), 1)]
    numbered = [(n, ln) for n, ln in numbered if ln.strip() and not ln.lstrip().startswith("#")]
    if not numbered:
        return []
    first = numbered[0][1]
    delim = "\t" if "\t" in first else ","
    header = [h.strip() for h in first.split(delim)]
    upper = [h.upper() for h in header]
    if "FILE" in upper and "TEMPLATE_ID" in upper:
        items = _read_ijba(numbered, root_p, mpath)
    elif "path" in [h.lower() for h in header]:
        items = _read_table(numbered, delim, root_p, mpath)
    elif delim == "," and len(header) > 1 and not Path(first).suffix.lower() in IMAGE_EXTENSIONS:
        raise ConfigError(f"manifest {mpath}: header {[excerpt(h) for h in header[:10]]} has no 'path' column "
                          "(CSV/TSV manifests need a header with a 'path' column)")
    else:
        items = []
        for n, ln in numbered:
            p = _check_text(ln.strip(), f"manifest {mpath} line {n}")
            full = _resolve(p, root_p)
            items.append(Item(key=default_key(p, root_p), path=full.absolute(), subject=full.parent.name, row=n))
    _check_duplicates(items, mpath)
    return items


def _rows(numbered: list[tuple[int, str]], **kw) -> Iterator[tuple[int, dict]]:
    """csv.DictReader over the kept lines, each row with its line number in the file."""
    reader = csv.DictReader((ln for _, ln in numbered), **kw)
    reader.fieldnames = [f.strip() for f in reader.fieldnames or []]
    for raw in reader:  # line_num: lines consumed so far (a quoted field may span several)
        yield numbered[min(reader.line_num, len(numbered)) - 1][0], raw


def _read_table(numbered: list[tuple[int, str]], delim: str, root: Path, mpath: Path) -> list[Item]:
    lower = {f.strip().lower(): f.strip() for f in numbered[0][1].split(delim)}
    known = {"path", "key", "subject", "landmarks", "face_x", "face_y", "face_w", "face_h"}
    items = []
    for n, raw in _rows(numbered, delimiter=delim):
        row = {k.lower(): (v or "").strip() for k, v in raw.items() if k is not None}
        where = f"manifest {mpath} line {n}"
        if not row.get("path"):
            raise ConfigError(f"{where}: empty 'path'")
        p = _check_text(row["path"], where)
        full = _resolve(p, root)
        key = _check_text(row.get("key") or default_key(p, root), where)
        subject = _check_text(row.get("subject") or full.parent.name, where)
        lm = row.get("landmarks")
        items.append(Item(
            key=key, path=full.absolute(), subject=subject,
            landmarks=_resolve(_check_text(lm, where), root).absolute() if lm else None,
            box=_box(row, ("face_x", "face_y", "face_w", "face_h"), where),
            extra={lower[k]: v for k, v in row.items() if k not in known and k in lower}, row=n,
        ))
    return items


def _read_ijba(numbered: list[tuple[int, str]], root: Path, mpath: Path) -> list[Item]:
    items: dict[str, Item] = {}
    for n, raw in _rows(numbered):
        row = {k.upper(): (v or "").strip() for k, v in raw.items() if k is not None}
        where = f"manifest {mpath} line {n}"
        file = _check_text(row.get("FILE", ""), where)
        if not file:
            raise ConfigError(f"{where}: empty FILE")
        key = ijba_key(file, row.get("SIGHTING_ID"))
        if key in items:  # the same face in another template: one item, templates listed
            prev = items[key]
            tids = prev.extra.get("TEMPLATE_IDS", "").split(";")
            if row.get("TEMPLATE_ID") and row["TEMPLATE_ID"] not in tids:
                prev.extra["TEMPLATE_IDS"] = ";".join(tids + [row["TEMPLATE_ID"]])
            continue
        full = _resolve(file, root)
        extra = {k: v for k, v in row.items() if k not in ("FILE",)}
        extra["TEMPLATE_IDS"] = row.get("TEMPLATE_ID", "")
        items[key] = Item(key=key, path=full.absolute(), subject=row.get("SUBJECT_ID") or full.parent.name,
                          box=_box(row, ("FACE_X", "FACE_Y", "FACE_WIDTH", "FACE_HEIGHT"), where), extra=extra,
                          row=n)
    return list(items.values())


def _check_duplicates(items: list[Item], mpath: Path) -> None:
    rows: dict[str, list] = {}
    for it in items:
        rows.setdefault(it.key, []).append(it.row)
    dups = [(k, r) for k, r in rows.items() if len(r) > 1]
    if dups:
        shown = "; ".join(f"{excerpt(k, 60)} (lines {', '.join(map(str, r[:5]))})" for k, r in dups[:10])
        more = f"; ... ({len(dups)} keys in all)" if len(dups) > 10 else ""
        raise ConfigError(f"manifest {mpath}: duplicate keys: {shown}{more} (give a 'key' column to disambiguate)")


def write_manifest(items_or_paths, path: str | os.PathLike) -> Path:
    """Write a CSV manifest with a ``path`` column (and key, subject -- and landmarks and the
    face box where any item has them -- for Items): `read_manifest` gives the items back.
    Relative paths (to the working folder) are written relative to the manifest's folder, which
    `read_manifest` resolves them against (absolute when they lie outside it); absolute ones as
    they are."""
    from .io import atomic_write_text

    folder = os.path.abspath(os.path.dirname(os.fspath(path)) or ".")

    def as_written(p) -> str:
        p = os.fspath(p)
        if os.path.isabs(p):
            return p
        rel = os.path.relpath(os.path.abspath(p), folder)
        return os.path.abspath(p) if rel.split(os.sep)[0] == os.pardir else Path(rel).as_posix()

    rows = list(items_or_paths)
    items = [it for it in rows if isinstance(it, Item)]
    with_lm = any(it.landmarks is not None for it in items)
    with_box = any(it.box is not None for it in items)
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["path", "key", "subject"] + ["landmarks"] * with_lm + ["face_x", "face_y", "face_w", "face_h"] * with_box)
    for it in rows:
        if not isinstance(it, Item):
            w.writerow([as_written(it), "", ""] + [""] * (with_lm + 4 * with_box))
            continue
        row = [as_written(it.path), it.key, it.subject]
        if with_lm:
            row.append("" if it.landmarks is None else as_written(it.landmarks))
        if with_box:
            row += ["", "", "", ""] if it.box is None else [repr(float(v)) for v in it.box]
        w.writerow(row)
    return atomic_write_text(path, buf.getvalue())

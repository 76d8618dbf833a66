"""Benchmark protocol files: LFW pairs, IJB-A / Janus CS2 splits, generic pair lists.

Only parsing lives here (files -> keys, labels, templates); scoring is in `evaluate`.

- LFW ``pairs.txt`` format. View 1 (``pairsDevTrain.txt`` / ``pairsDevTest.txt``): first line
  ``N``, then N matched lines ``name<TAB>i<TAB>j`` and N mismatched lines
  ``name1<TAB>i<TAB>name2<TAB>j``. View 2 (``pairs.txt``): first line ``10<TAB>300``, then 10
  folds of 300 matched + 300 mismatched lines. Image ``i`` of ``name`` is
  ``<images>/<name>/<name>_<iiii>.jpg`` and has the key ``<name>/<name>_<iiii>``.
- IJB-A / CS2: per split N, ``train_N.csv``, ``verify_metadata_N.csv`` (TEMPLATE_ID,
  SUBJECT_ID, FILE, MEDIA_ID, SIGHTING_ID, ..., FACE_X, FACE_Y, FACE_WIDTH, FACE_HEIGHT),
  ``verify_comparisons_N.csv`` (``template_a,template_b`` rows, no header),
  ``search_gallery_N.csv`` + ``search_probe_N.csv`` (CS2: ``gallery_N.csv`` + ``probe_N.csv``),
  found anywhere below the protocol folder (e.g. ``IJB-A_11_sets/split1/``,
  ``IJB-A_1N_sets/split1/``). Keys are those of `manifest.read_manifest` for the same CSV, so
  renders of an IJB-A manifest join by key.
- Generic pairs CSV: rows ``a,b,same`` (an optional header is recognised), ``a``/``b`` item keys
  or template ids, ``same`` one of 1/0, true/false, yes/no, same/different.
"""

from __future__ import annotations

import csv
import io
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import read_text
from .errors import ConfigError
from .manifest import Item, ijba_key, read_manifest


@dataclass
class PairSet:
    """Pairs of keys (or template ids) with their labels."""

    a: list
    b: list
    same: np.ndarray  # (N,) bool

    def __len__(self) -> int:
        return len(self.a)

    def keys(self) -> set:
        return set(self.a) | set(self.b)

    @staticmethod
    def concat(sets: list[PairSet]) -> PairSet:
        return PairSet([k for s in sets for k in s.a], [k for s in sets for k in s.b],
                       np.concatenate([s.same for s in sets]) if sets else np.zeros(0, bool))


# --------------------------------------------------------------------------------------------
# LFW


def lfw_key(name: str, index: int | str) -> str:
    """Key of image `index` (1-based) of `name`: ``Name/Name_0001``."""
    return f"{name}/{name}_{int(index):04d}"


def read_lfw_pairs(path: str | os.PathLike) -> list[PairSet]:
    """Folds of an LFW pairs file: one PairSet for View 1 files, ten for View 2 ``pairs.txt``.

    Raises ConfigError on a malformed file (naming the line).
    """
    p = Path(path)
    lines = [ln.rstrip("\r\n") for ln in read_text(p, "LFW pairs file").splitlines()]
    lines = [ln for ln in lines if ln.strip()]
    if not lines:
        raise ConfigError(f"LFW pairs file {p}: empty")
    head = lines[0].split()
    try:
        if len(head) == 2:
            n_folds, n = int(head[0]), int(head[1])
        elif len(head) == 1:
            n_folds, n = 1, int(head[0])
        else:
            raise ValueError
    except ValueError:
        raise ConfigError(f"LFW pairs file {p} line 1: expected 'N' or 'folds<TAB>N', got {lines[0]!r}") from None
    body = lines[1:]
    if len(body) != n_folds * 2 * n:
        raise ConfigError(f"LFW pairs file {p}: header promises {n_folds} x (2 x {n}) pairs, "
                          f"found {len(body)} lines")
    folds = []
    for f in range(n_folds):
        a, b, same = [], [], []
        for i, ln in enumerate(body[f * 2 * n:(f + 1) * 2 * n]):
            lineno = 2 + f * 2 * n + i
            parts = ln.split("\t") if "\t" in ln else ln.split()
            try:
                if i < n:
                    if len(parts) != 3:
                        raise ValueError
                    a.append(lfw_key(parts[0], parts[1]))
                    b.append(lfw_key(parts[0], parts[2]))
                    same.append(True)
                else:
                    if len(parts) != 4:
                        raise ValueError
                    a.append(lfw_key(parts[0], parts[1]))
                    b.append(lfw_key(parts[2], parts[3]))
                    same.append(False)
            except ValueError:
                kind = "name i j" if i < n else "name1 i name2 j"
                raise ConfigError(f"LFW pairs file {p} line {lineno}: expected '{kind}', got {ln!r}") from None
        folds.append(PairSet(a, b, np.array(same, bool)))
    return folds


def lfw_items(keys, images: str | os.PathLike) -> list[Item]:
    """Items for LFW keys under an image folder (``<images>/<name>/<name>_NNNN.jpg``)."""
    root = Path(images)
    out = []
    for k in sorted(keys):
        name = k.split("/", 1)[0]
        out.append(Item(key=k, path=(root / f"{k}.jpg").absolute(), subject=name))
    return out


def lfw_image_folder(pairs_path: str | os.PathLike, images: str | os.PathLike | None) -> Path:
    """The LFW image folder: `images` if given, else ``images/`` beside the pairs file (if it
    exists), else the pairs file's own folder."""
    if images:
        return Path(images)
    here = Path(pairs_path).resolve().parent
    return here / "images" if (here / "images").is_dir() else here


def cv_folds(pairs: PairSet, k: int = 10) -> list[PairSet]:
    """Split one pair set into `k` folds, each with an equal share of matched and mismatched
    pairs in file order (for 10-fold cross validation inside a View 1 set)."""
    folds = []
    idx_g = np.nonzero(pairs.same)[0]
    idx_i = np.nonzero(~pairs.same)[0]
    for f in range(k):
        sel = np.r_[np.array_split(idx_g, k)[f], np.array_split(idx_i, k)[f]]
        folds.append(PairSet([pairs.a[i] for i in sel], [pairs.b[i] for i in sel], pairs.same[sel]))
    return folds


# --------------------------------------------------------------------------------------------
# IJB-A / CS2


@dataclass
class TemplateSet:
    """Templates of one metadata CSV.

    Attributes:
        template: (N,) template id of each row (one row per template member).
        key: (N,) item key of each row.
        media: (N,) MEDIA_ID of each row (frames of one video share it).
        subject: template id -> subject id.
        items: key -> Item (unique images of the file).
    """

    template: np.ndarray
    key: np.ndarray
    media: np.ndarray
    subject: dict
    items: dict = field(default_factory=dict)

    @property
    def template_ids(self) -> list[str]:
        return sorted(set(self.template.tolist()))


def read_ijba_metadata(path: str | os.PathLike, root: str | os.PathLike) -> TemplateSet:
    """Template membership and items of an IJB-A/CS2 metadata CSV (images under `root`)."""
    p = Path(path)
    items = {it.key: it for it in read_manifest(p, root)}
    text = read_text(p, "IJB-A metadata", "utf-8-sig")
    reader = csv.DictReader(io.StringIO(text))
    reader.fieldnames = [f.strip().upper() for f in reader.fieldnames or []]
    missing = {"TEMPLATE_ID", "SUBJECT_ID", "FILE"} - set(reader.fieldnames)
    if missing:
        raise ConfigError(f"IJB-A metadata {p}: missing columns {', '.join(sorted(missing))}")
    t, k, m, subj = [], [], [], {}
    for n, row in enumerate(reader, 2):
        row = {a: (b or "").strip() for a, b in row.items() if a is not None}
        if not row.get("FILE"):
            continue
        tid = row["TEMPLATE_ID"]
        key = ijba_key(row["FILE"], row.get("SIGHTING_ID"))
        t.append(tid)
        k.append(key)
        m.append(row.get("MEDIA_ID") or f"{key}")  # no media id: the image is its own media
        prev = subj.setdefault(tid, row["SUBJECT_ID"])
        if prev != row["SUBJECT_ID"]:
            raise ConfigError(f"IJB-A metadata {p} row {n}: template {tid} has subjects {prev} and "
                              f"{row['SUBJECT_ID']}")
    return TemplateSet(np.array(t, dtype=str), np.array(k, dtype=str), np.array(m, dtype=str), subj, items)


def read_ijba_comparisons(path: str | os.PathLike) -> list[tuple[str, str]]:
    """``template_a,template_b`` rows (no header) of a verify_comparisons file."""
    p = Path(path)
    text = read_text(p, "IJB-A comparisons", "utf-8-sig")
    out = []
    for n, row in enumerate(csv.reader(io.StringIO(text)), 1):
        row = [c.strip() for c in row if c.strip()]
        if not row:
            continue
        if len(row) != 2:
            raise ConfigError(f"IJB-A comparisons {p} line {n}: expected 'template_a,template_b', got {row}")
        if n == 1 and not row[0].lstrip("-").isdigit() and "TEMPLATE" in row[0].upper():
            continue  # tolerate a header
        out.append((row[0], row[1]))
    return out


@dataclass
class IjbaSplit:
    """Files of one split (None where the protocol folder has no such file)."""

    n: int
    train: Path | None = None
    verify_metadata: Path | None = None
    verify_comparisons: Path | None = None
    search_gallery: Path | None = None
    search_probe: Path | None = None
    train_search: Path | None = None  # the 1:N sets' own train_N.csv, when it differs

    def files(self) -> list[Path]:
        return [p for p in (self.train, self.verify_metadata, self.search_gallery, self.search_probe,
                            self.train_search) if p is not None]


def _beside(candidates: list[Path], other: Path | None) -> Path | None:
    """The candidate in the same folder as `other`, if any."""
    return next((c for c in candidates if other is not None and c.parent == other.parent), None)


_SPLIT_FILE = re.compile(r"^(train|verify_metadata|verify_comparisons|search_gallery|search_probe|gallery|probe)"
                         r"_(\d+)\.csv$", re.IGNORECASE)


def find_ijba_splits(protocol_dir: str | os.PathLike, splits: list[int] | None = None) -> list[IjbaSplit]:
    """Every split below `protocol_dir` (or the ones listed), with its files.

    The 1:1 and 1:N sets each ship a ``train_N.csv``; the one beside the verification files is
    used for verification, the one beside the search files for identification.
    """
    root = Path(protocol_dir)
    if not root.is_dir():
        raise ConfigError(f"IJB-A protocol folder {root} does not exist")
    found: dict[int, dict[str, list[Path]]] = {}
    for p in sorted(root.rglob("*.csv")):
        m = _SPLIT_FILE.match(p.name)
        if m:
            kind = m.group(1).lower()
            kind = {"gallery": "search_gallery", "probe": "search_probe"}.get(kind, kind)
            found.setdefault(int(m.group(2)), {}).setdefault(kind, []).append(p)
    if not found:
        raise ConfigError(f"IJB-A protocol folder {root}: no train_N / verify_* / search_* CSV files found")
    out = []
    for n in sorted(found):
        if splits is not None and n not in splits:
            continue
        f = found[n]
        s = IjbaSplit(n, **{k: (f.get(k) or [None])[0] for k in ("verify_metadata", "verify_comparisons",
                                                                 "search_gallery", "search_probe")})
        trains = f.get("train", [])
        s.train = (_beside(trains, s.verify_metadata) or _beside(trains, s.search_gallery)
                   or (trains[0] if trains else None))
        ts = _beside(trains, s.search_gallery)
        s.train_search = ts if ts is not None and ts != s.train else None
        if s.train is None:
            raise ConfigError(f"IJB-A split {n} under {root}: no train_{n}.csv (PCA is fitted on it)")
        if (s.verify_metadata is None) != (s.verify_comparisons is None):
            raise ConfigError(f"IJB-A split {n}: verify_metadata_{n}.csv and verify_comparisons_{n}.csv "
                              "must both be present")
        if (s.search_gallery is None) != (s.search_probe is None):
            raise ConfigError(f"IJB-A split {n}: search_gallery_{n}.csv and search_probe_{n}.csv must both "
                              "be present")
        out.append(s)
    if splits is not None:
        missing = sorted(set(splits) - {s.n for s in out})
        if missing:
            raise ConfigError(f"IJB-A protocol folder {root}: splits {missing} not found "
                              f"(found {sorted(found)})")
    return out


# --------------------------------------------------------------------------------------------
# generic pairs

_TRUE = {"1", "true", "yes", "same", "genuine", "match", "y", "t"}
_FALSE = {"0", "false", "no", "different", "diff", "impostor", "mismatch", "n", "f", "-1"}
_HEADER_NAMES = {"a", "b", "key_a", "key_b", "a_key", "b_key", "template_a", "template_b", "key1", "key2",
                 "id1", "id2", "left", "right", "first", "second", "item1", "item2", "image1", "image2"}


def read_pairs_csv(path: str | os.PathLike) -> PairSet:
    """A generic ``a,b,same`` CSV (or TSV); a header line is recognised and skipped."""
    p = Path(path)
    text = read_text(p, "pairs file", "utf-8-sig")
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    delim = "\t" if lines and "\t" in lines[0] else ","
    a, b, same = [], [], []
    for n, row in enumerate(csv.reader(lines, delimiter=delim), 1):
        row = [c.strip() for c in row]
        if len(row) < 3:
            raise ConfigError(f"pairs file {p} line {n}: expected 'a,b,same', got {row}")
        lab = row[2].lower()
        if n == 1 and row[0].lower() in _HEADER_NAMES and row[1].lower() in _HEADER_NAMES:
            continue  # header
        if lab in _TRUE:
            same.append(True)
        elif lab in _FALSE:
            same.append(False)
        elif n == 1:
            continue  # header
        else:
            raise ConfigError(f"pairs file {p} line {n}: 'same' must be 1/0 (or true/false), got {row[2]!r}")
        a.append(row[0])
        b.append(row[1])
    if not a:
        raise ConfigError(f"pairs file {p}: no pairs")
    return PairSet(a, b, np.array(same, bool))

"""Feature extraction on the runner, view and template pooling, PCA + power normalization.

Extraction (`FeatureStage`, `extract_features`): one item is one real image; the stage embeds
the image itself (view ``real``) and every rendered view of the same key found in the render
index (views named by the render stage, e.g. ``aligned``, ``s00_y40_p00``). Results are cached
per shard as ``<cache>/vectors/shard-XXXXX.npz`` (no pickle): arrays ``keys`` (R,), ``views``
(R,), ``faces`` (R,) and ``X`` (R, D) float32, one row per (key, view). While a shard runs its
rows are appended to ``shard-XXXXX.part.f32`` (fsynced before the journal line is written), so
a killed shard resumes without redoing or losing items.

Pooling (paper Sec. V-B): a *view spec* such as ``real+aligned`` or ``renders`` selects rows per
image, pooled by element-wise mean (`FeatureSet.pool`). Tokens:
``real`` (the input image), ``aligned`` (the in-plane aligned view), ``renders`` (every rendered
pose, i.e. all views but real and aligned), ``all``, or an fnmatch pattern over view names
(``*y40*``). Templates (IJB-A) are *flattened* by `pool_templates`: mean over the frames of each
video (rows sharing MEDIA_ID), then mean over the template's media.

Projection (`Projection`): PCA fitted on training features (optionally whitened), signed power
normalization ``sign(x)|x|^alpha`` and L2 normalization, saved as a small npz without pickle.
Because PCA is affine, pooling raw features and then projecting equals projecting and then
pooling before the power step; we pool raw features and project the pooled vector.
"""

from __future__ import annotations

import fnmatch
import io
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import __version__
from .config import config_hash
from .digest import file_sha256, keys_sha256
from .errors import ConfigError, ItemError, JobError
from .imageio import read_image
from .io import atomic_write_bytes
from .manifest import Item
from .render.outputs import VIEW_ALIGNED, OutputReader, read_render_index
from .runner import Result, ShardWriter, Stage, run_job, shard_name

REAL = "real"
ALIGNED = VIEW_ALIGNED
SPECIAL_TOKENS = ("real", "aligned", "renders", "all")


# --------------------------------------------------------------------------------------------
# view specs


def parse_views(spec: str | Sequence[str]) -> tuple[str, ...]:
    """``"real+aligned"`` or ``["real", "aligned"]`` -> ("real", "aligned"); validated."""
    tokens = spec.split("+") if isinstance(spec, str) else list(spec)
    tokens = tuple(t.strip() for t in tokens if str(t).strip())
    if not tokens:
        raise ConfigError(f"empty view spec {spec!r} (use e.g. real, real+aligned, renders)")
    return tokens


def view_matches(view: str, tokens: Sequence[str]) -> bool:
    """Whether a row of view name `view` belongs to the spec `tokens`."""
    for t in tokens:
        if t == "all" or t == view:
            return True
        if t == "renders" and view not in (REAL, ALIGNED):
            return True
        if t not in SPECIAL_TOKENS and fnmatch.fnmatchcase(view, t):
            return True
    return False


def needs_renders(tokens: Sequence[str]) -> bool:
    return any(t != REAL for t in tokens)


# --------------------------------------------------------------------------------------------
# the stage


class FeatureStage(Stage):
    """Embeds each item's real image and its rendered views.

    config keys: ``embed`` (the embed section), ``real`` (bool: embed the real image),
    ``render_dirs`` (list of render folders or []), ``render_views`` (view spec tokens that
    select which rendered views to embed).
    """

    name = "features"

    def setup_worker(self) -> None:
        from .embed import make_embedder

        self._embedder = make_embedder(self.config["embed"])
        self._renders = read_render_index(self.config.get("render_dirs") or None)
        self._reader = OutputReader()

    def process(self, item: Item) -> Result:
        ecfg = self.config["embed"]
        max_px = int(ecfg.get("max_pixels", 100_000_000))
        names: list[str] = []
        imgs, boxes, modes, centers = [], [], [], []  # every view of the item: one network batch
        failed: dict[str, str] = {}
        if self.config.get("real", True):
            imgs.append(read_image(item.path, max_px))  # a bad real image fails the item
            names.append(REAL)
            boxes.append(item.box)
            modes.append(ecfg.get("face", "auto"))
            centers.append(None)
        tokens = self.config.get("render_views") or ()
        for v, p in self._renders.by_key.get(item.key, []):
            if not view_matches(v, tokens):
                continue
            try:
                imgs.append(self._reader.read_image(p, max_px))
            except ItemError as e:  # a missing render only loses that view
                failed[v] = e.code
                continue
            names.append(v)
            boxes.append(None)
            modes.append(ecfg.get("render_face", "auto"))
            centers.append(ecfg.get("render_center_box"))
        if not names:
            raise ItemError("no_views", f"{item.key}: no real image requested and no rendered view found "
                            "in the render index")
        x, faces = self._embedder.embed(imgs, boxes, modes, centers)
        X = np.ascontiguousarray(x, dtype=np.float32)
        rec = {"views": names, "faces": faces, "rows": int(X.shape[0]), "dim": int(X.shape[1])}
        if failed:
            rec["failed_views"] = failed
        return Result(record=rec, blobs={"features": X.tobytes()})

    def make_writer(self, out_dir: Path, shard: int) -> ShardWriter:
        return FeatureWriter(Path(out_dir) / "vectors", shard, self.versions())

    def versions(self) -> dict:
        return embedder_versions(self.config["embed"])


def embedder_versions(ecfg: dict) -> dict:
    """Model file checksums without loading the model (cached per process)."""
    key = json.dumps(ecfg, sort_keys=True, default=str)
    if key not in _VERSIONS:
        if ecfg.get("embedder", "dlib-resnet") == "dlib-resnet":
            import face_recognition_models as frm

            from .embed import engine_versions

            v = {"embedder": "dlib-resnet",
                 "model_sha256": file_sha256(frm.face_recognition_model_location()),
                 "shape_predictor_sha256": file_sha256(frm.pose_predictor_five_point_model_location()),
                 **engine_versions(ecfg)}
        else:
            p = ecfg.get("onnx_model")
            v = {"embedder": "onnx", "model_sha256": file_sha256(p) if p and Path(p).is_file() else None}
        _VERSIONS[key] = v
    return dict(_VERSIONS[key])


_VERSIONS: dict[str, dict] = {}


class FeatureWriter(ShardWriter):
    """Appends each item's rows to a part file; on close writes the shard's npz atomically."""

    def __init__(self, folder: Path, shard: int, meta: dict | None = None):
        self.folder = folder
        self.folder.mkdir(parents=True, exist_ok=True)
        self.npz = folder / f"{shard_name(shard)}.npz"
        self.part = folder / f"{shard_name(shard)}.part.f32"
        self.meta = dict(meta or {})
        self.where: dict[str, tuple[int, int, int]] = {}  # key -> (byte offset, rows, dim)
        self._f = None

    def resume(self, records: list[dict]) -> None:
        if not records:
            self.part.unlink(missing_ok=True)
            return
        need = max(int(r["offset"]) + int(r["rows"]) * int(r["dim"]) * 4 for r in records)
        if self.part.exists() and self.part.stat().st_size >= need:
            with open(self.part, "r+b") as f:  # drop rows of items that never reached the journal
                f.truncate(need)
            self.where = {r["key"]: (int(r["offset"]), int(r["rows"]), int(r["dim"])) for r in records}
            return
        if self.npz.exists():  # killed after close() but before done.json: rebuild the part
            fs = load_feature_npz(self.npz)
            order = np.argsort(fs.keys, kind="stable")
            keys_sorted = fs.keys[order]
            buf = io.BytesIO()
            for r in records:
                lo, hi = np.searchsorted(keys_sorted, r["key"]), np.searchsorted(keys_sorted, r["key"], "right")
                rows = fs.X[np.sort(order[lo:hi])]
                if len(rows) != int(r["rows"]):
                    break
                self.where[r["key"]] = (buf.tell(), len(rows), rows.shape[1])
                buf.write(np.ascontiguousarray(rows, np.float32).tobytes())
            else:
                atomic_write_bytes(self.part, buf.getvalue())
                return
        raise JobError(f"feature cache of {self.part.name} is incomplete (journal and vectors disagree); "
                       "rerun with --overwrite to redo this shard")

    def write(self, item: Item, result: Result) -> dict:
        data = result.blobs["features"]
        if self._f is None:
            self._f = open(self.part, "ab")
        off = self._f.tell()
        self._f.write(data)
        self._f.flush()
        os.fsync(self._f.fileno())  # before the runner journals the item
        rows, dim = int(result.record["rows"]), int(result.record["dim"])
        self.where[item.key] = (off, rows, dim)
        return {"offset": off}

    def close(self, records: list[dict]) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None
        raw = self.part.read_bytes() if self.part.exists() else b""
        keys, views, faces, blocks = [], [], [], []
        dims = set()
        for r in records:
            off, rows, dim = self.where.get(r["key"], (int(r["offset"]), int(r["rows"]), int(r["dim"])))
            block = np.frombuffer(raw, np.float32, rows * dim, off).reshape(rows, dim)
            blocks.append(block)
            dims.add(dim)
            keys += [r["key"]] * rows
            views += list(r["views"])
            faces += list(r.get("faces") or [""] * rows)
        if len(dims) > 1:
            raise JobError(f"{self.npz.name}: features of different lengths {sorted(dims)} in one shard")
        dim = dims.pop() if dims else 0
        X = np.concatenate(blocks) if blocks else np.zeros((0, dim), np.float32)
        buf = io.BytesIO()
        np.savez(buf, keys=np.array(keys, dtype=str), views=np.array(views, dtype=str),
                 faces=np.array(faces, dtype=str), X=X.astype(np.float32),
                 meta=np.array(json.dumps({"facesynth": __version__, **self.meta})))
        atomic_write_bytes(self.npz, buf.getvalue())
        self.part.unlink(missing_ok=True)


# --------------------------------------------------------------------------------------------
# loading and pooling


@dataclass
class FeatureSet:
    """Rows of (key, view) features: keys (R,), views (R,), X (R, D) float32, faces (R,)."""

    keys: np.ndarray
    views: np.ndarray
    X: np.ndarray
    faces: np.ndarray | None = None

    @property
    def dim(self) -> int:
        return int(self.X.shape[1]) if self.X.ndim == 2 else 0

    def view_counts(self) -> dict[str, int]:
        u, c = np.unique(self.views, return_counts=True)
        return {str(a): int(b) for a, b in zip(u, c)}

    def pool(self, tokens: Sequence[str], keys: Sequence[str], fallback: bool = True) -> Pooled:
        """Element-wise mean of each key's rows whose view matches `tokens`.

        Args:
            tokens: parsed view spec (`parse_views`).
            keys: the keys wanted, in output order.
            fallback: a key with none of the wanted views takes the mean of all its rows (e.g.
                ``renders`` for an image whose pose fit failed falls back to its real view);
                otherwise it is missing.
        Returns:
            Pooled with X (K, D) (zeros where missing), ok (K,), n_views (K,), fallback (K,).
        """
        keys = np.asarray(list(keys), dtype=str)
        k = len(keys)
        d = self.dim
        uv, vinv = np.unique(self.views, return_inverse=True)
        vmask = np.array([view_matches(str(v), tokens) for v in uv], bool)[vinv] if len(uv) else np.zeros(0, bool)
        # map each row's key to its position in `keys` (-1: not wanted)
        order = np.argsort(keys, kind="stable")
        pos = np.searchsorted(keys[order], self.keys)
        pos = np.clip(pos, 0, max(k - 1, 0))
        hit = (keys[order][pos] == self.keys) if k else np.zeros(len(self.keys), bool)
        row_key = np.where(hit, order[pos] if k else 0, -1)

        def mean_rows(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            m = mask & (row_key >= 0)
            sums = np.zeros((k, d), np.float64)
            np.add.at(sums, row_key[m], self.X[m].astype(np.float64))
            cnt = np.bincount(row_key[m], minlength=k)
            return sums, cnt

        sums, cnt = mean_rows(vmask)
        used_fallback = np.zeros(k, bool)
        if fallback and np.any(cnt == 0):
            s_all, c_all = mean_rows(np.ones(len(self.keys), bool))
            fb = (cnt == 0) & (c_all > 0)
            sums[fb], cnt[fb], used_fallback = s_all[fb], c_all[fb], fb
        ok = cnt > 0
        X = np.zeros((k, d), np.float32)
        X[ok] = (sums[ok] / cnt[ok, None]).astype(np.float32)
        return Pooled(list(keys), X, ok, cnt.astype(int), used_fallback)


@dataclass
class Pooled:
    """Per-key pooled features (see `FeatureSet.pool`)."""

    keys: list
    X: np.ndarray
    ok: np.ndarray
    n_views: np.ndarray
    fallback: np.ndarray

    def summary(self) -> dict:
        ok = self.ok
        return {"images": len(self.keys), "missing": int((~ok).sum()), "fallback": int(self.fallback.sum()),
                "mean_views": float(self.n_views[ok].mean()) if ok.any() else 0.0}


def load_feature_npz(path: str | os.PathLike) -> FeatureSet:
    with np.load(path, allow_pickle=False) as z:
        return FeatureSet(z["keys"], z["views"], z["X"], z["faces"] if "faces" in z.files else None)


def load_features(cache_dir: str | os.PathLike) -> FeatureSet:
    """All shard npz files of a feature cache folder, concatenated (shard order)."""
    files = sorted((Path(cache_dir) / "vectors").glob("shard-*.npz"))
    sets = [load_feature_npz(p) for p in files]
    sets = [s for s in sets if len(s.keys)]
    if not sets:
        return FeatureSet(np.zeros(0, str), np.zeros(0, str), np.zeros((0, 0), np.float32), np.zeros(0, str))
    return FeatureSet(np.concatenate([s.keys for s in sets]), np.concatenate([s.views for s in sets]),
                      np.concatenate([s.X for s in sets]),
                      np.concatenate([s.faces if s.faces is not None else np.full(len(s.keys), "")
                                      for s in sets]))


def cache_folder(base: str | os.PathLike, embed_cfg: dict, items: Sequence[Item],
                 render_dirs: Sequence[str]) -> Path:
    """Feature cache folder for one (embedder config, render folders, item set).

    A different embedder setting, render folder or item list gets its own folder, so cached
    features are never mixed across configurations; rerunning a command with other pooling
    variants reuses it (every view is cached, see `extract_features`).
    """
    tag = config_hash({"embed": embed_cfg, "render_dirs": [str(Path(d).resolve()) for d in render_dirs],
                       "items": keys_sha256(it.key for it in items)[:12]})
    return Path(base) / f"{embed_cfg.get('embedder', 'dlib-resnet')}-{tag}"


@dataclass
class Extraction:
    """Outcome of `extract_features`: the feature rows (None until every shard is done)."""

    cache: Path
    features: FeatureSet | None
    summary: dict
    complete: bool


def extract_features(items: Sequence[Item], embed_cfg: dict, cache_base: str | os.PathLike,
                     run_cfg: dict | None = None, views: Sequence[str] = (REAL,),
                     render_dirs: Sequence[str] | None = None, progress: bool = True) -> Extraction:
    """Embed `items` (real image and/or rendered views selected by `views`) on the runner.

    Args:
        items: the real images (keys join them to the render index).
        embed_cfg: the ``embed`` config section.
        cache_base: folder under which the cache folder (`cache_folder`) lives.
        run_cfg: the ``run`` section (workers, shards, overwrite, ...).
        views: view spec tokens of every variant; rendered views are embedded (all of them) only
            when some token asks for them.
        render_dirs: render output folders whose index CSVs list the rendered views.
    Returns:
        Extraction; `complete` is False when other shards (array jobs) are still unfinished.
    """
    render_dirs = list(render_dirs or [])
    if needs_renders(views) and not render_dirs:
        raise ConfigError(f"view spec {'+'.join(views)} needs rendered views: set io.renders to the "
                          "render output folder of these images")
    if not needs_renders(views):
        render_dirs = []  # real images only: the render folders play no part (nor in the cache key)
    from .embed import check_embed_config, resolved_embed_config

    check_embed_config(embed_cfg)
    embed_cfg = resolved_embed_config(embed_cfg)  # engine auto -> the one running here (cache key)
    items = sorted(items, key=lambda it: it.key)
    cache = cache_folder(cache_base, embed_cfg, items, render_dirs)
    # the real image and every rendered view are embedded, whichever the variants ask for, so one
    # cache serves every pooling variant (the real view costs 1 of ~6 embeddings per image)
    stage = FeatureStage({"embed": dict(embed_cfg), "real": True, "render_dirs": render_dirs,
                          "render_views": ["all"] if render_dirs else []})
    summary = run_job(stage, list(items), cache, run_cfg, progress=progress)
    plan = json.loads((cache / "shards" / "plan.json").read_text())
    done = sorted((cache / "shards").glob("shard-*.done.json"))
    complete = len(done) >= int(plan["num_shards"])
    info = summary.to_dict()
    info.update({"cache": str(cache), "shards_done": len(done), "num_shards": int(plan["num_shards"])})
    return Extraction(cache, load_features(cache) if complete else None, info, complete)


# --------------------------------------------------------------------------------------------
# templates


def pool_templates(X: np.ndarray, template_ids: Sequence, media_ids: Sequence | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Flatten templates: video pooling (mean over rows of one media) then media pooling.

    Args:
        X: (N, D) features, one row per (template, image) membership.
        template_ids: (N,) template of each row.
        media_ids: (N,) media (video or still) of each row; None: every row its own media.
    Returns:
        (template ids (T,) sorted as strings, (T, D) float64 pooled features).
    """
    X = np.asarray(X, dtype=np.float64)
    t = np.asarray([str(v) for v in template_ids])
    if media_ids is None:
        m = np.arange(len(t)).astype(str)
    else:
        m = np.asarray([str(v) for v in media_ids])
    tids, tinv = np.unique(t, return_inverse=True)
    mids, mcode = np.unique(m, return_inverse=True)
    # media groups are (template, media) pairs: a video in two templates is pooled per template
    pair = tinv.astype(np.int64) * max(len(mids), 1) + mcode
    _, first, minv = np.unique(pair, return_index=True, return_inverse=True)
    msum = np.zeros((len(first), X.shape[1]))
    np.add.at(msum, minv, X)
    mmean = msum / np.bincount(minv, minlength=len(first))[:, None]
    mt = tinv[first]  # template of each media group
    tsum = np.zeros((len(tids), X.shape[1]))
    np.add.at(tsum, mt, mmean)
    return tids, tsum / np.bincount(mt, minlength=len(tids))[:, None]


# --------------------------------------------------------------------------------------------
# projection


def signed_power(x: np.ndarray, alpha: float) -> np.ndarray:
    """``sign(x) * |x| ** alpha`` element-wise (alpha = 1: identity)."""
    return np.sign(x) * np.abs(x) ** alpha


@dataclass
class Projection:
    """x -> L2(signed_power((x - mean) @ components.T * scale, alpha)).

    Attributes:
        mean: (D,) training mean (zeros when PCA is off).
        components: (K, D) principal axes as rows, by decreasing variance (identity when off).
        scale: (K,) 1/sqrt(variance) when whitened, else ones.
        explained_variance: (K,) variance along each axis on the training set.
        alpha: power normalization exponent.
        config: the settings that produced it (JSON-able), plus training counts.
    """

    mean: np.ndarray
    components: np.ndarray
    scale: np.ndarray
    explained_variance: np.ndarray
    alpha: float = 0.5
    config: dict = field(default_factory=dict)

    @property
    def in_dim(self) -> int:
        return int(self.components.shape[1])

    @property
    def out_dim(self) -> int:
        return int(self.components.shape[0])

    @classmethod
    def fit(cls, X: np.ndarray, pca: bool = True, dims: int | None = None, whiten: bool = False,
            alpha: float = 0.5, config: dict | None = None, eps: float = 1e-10) -> Projection:
        """Fit on training features X (N, D).

        `dims` None keeps every axis with non-negligible variance (at most min(D, N - 1)).
        Axis signs are fixed (largest-magnitude loading positive) so fits are reproducible.
        """
        X = np.asarray(X, dtype=np.float64)
        n, d = X.shape
        cfg = dict(config or {})
        cfg.update({"pca": pca, "dims": dims, "whiten": whiten, "alpha": alpha, "n_train": int(n)})
        if not pca:
            return cls(np.zeros(d), np.eye(d), np.ones(d), X.var(axis=0) if n else np.ones(d), alpha, cfg)
        if n < 2:
            raise ConfigError(f"PCA needs at least 2 training features, got {n}")
        mean = X.mean(axis=0)
        Xc = X - mean
        cov = Xc.T @ Xc / (n - 1)
        w, V = np.linalg.eigh(cov)
        w, V = w[::-1], V[:, ::-1]
        keep = int(np.sum(w > eps * max(w[0], eps)))
        keep = min(keep, n - 1, d)
        if dims is not None:
            if dims < 1:
                raise ConfigError(f"PCA dims must be >= 1, got {dims}")
            keep = min(keep, int(dims))
        w, V = w[:keep], V[:, :keep]
        sign = np.sign(V[np.argmax(np.abs(V), axis=0), np.arange(keep)])
        V = V * np.where(sign == 0, 1.0, sign)
        scale = 1.0 / np.sqrt(w) if whiten else np.ones(keep)
        cfg["dims_kept"] = keep
        return cls(mean, V.T.copy(), scale, w, alpha, cfg)

    def project(self, X: np.ndarray) -> np.ndarray:
        """(N, D) raw features -> (N, K) float64 normalized features."""
        X = np.atleast_2d(np.asarray(X, dtype=np.float64))
        if X.shape[1] != self.in_dim:
            raise ConfigError(f"features have {X.shape[1]} dimensions but the projection expects "
                              f"{self.in_dim} (trained with another embedder?)")
        Y = (X - self.mean) @ self.components.T * self.scale
        Y = signed_power(Y, self.alpha)
        n = np.linalg.norm(Y, axis=1, keepdims=True)
        return Y / np.maximum(n, 1e-12)

    def save(self, path: str | os.PathLike) -> Path:
        """Atomic npz without pickle: arrays plus the config as a JSON string."""
        buf = io.BytesIO()
        np.savez(buf, mean=self.mean, components=self.components, scale=self.scale,
                 explained_variance=self.explained_variance, alpha=np.array(float(self.alpha)),
                 config=np.array(json.dumps(self.config, sort_keys=True, default=str)),
                 format=np.array("facesynth-projection-v1"))
        return atomic_write_bytes(Path(path), buf.getvalue())

    @classmethod
    def load(cls, path: str | os.PathLike) -> Projection:
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z.get("format", "")) != "facesynth-projection-v1":
                    raise ConfigError(f"{path}: not a facesynth projection file (train-features output)")
                return cls(z["mean"], z["components"], z["scale"], z["explained_variance"],
                           float(z["alpha"]), json.loads(str(z["config"])))
        except (OSError, ValueError, KeyError) as e:
            raise ConfigError(f"{path}: cannot read the projection ({e})") from None

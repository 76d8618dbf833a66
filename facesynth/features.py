"""Feature extraction on the runner (`FeatureStage`, `extract_features`) and its cache.

One item is one real image; the stage embeds the image itself (view ``real``) and every
rendered view of the same key found in the render index (views named by the render stage, e.g.
``aligned``, ``yaw40_s03``). Results are cached per shard as ``<cache>/vectors/shard-XXXXX.npz``
(no pickle): arrays ``keys`` (R,), ``views`` (R,), ``faces`` (R,) and ``X`` (R, D) float32, one
row per (key, view). While a shard runs its rows are appended to ``shard-XXXXX.part.f32``
(fsynced before the journal line is written), so a killed shard resumes without redoing or
losing items. Pooling the rows is `pooling`'s job, projecting them `projection`'s.
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from . import __version__
from .config import Field, config_hash
from .digest import file_sha256, keys_sha256
from .embed import EmbedSettings, check_embed_config, engine_versions, make_embedder, resolved_embed_config
from .errors import ConfigError, ItemError, JobError
from .imageio import read_image
from .io import atomic_write_bytes
from .manifest import Item
from .landmarks import DetectorSpec, FaceLandmarker
from .pooling import REAL, FeatureSet, needs_renders, view_matches
from .render.landmark_index import LandmarkIndex, item_landmarks
from .render.outputs import VIEW_ALIGNED, OutputReader, read_render_index
from .runner import Result, ShardWriter, Stage, run_job, shard_name

# io.renders of train-features and evaluate
RENDERS_FIELD = Field(None, (str, list), "render output folder(s) whose index CSVs list the rendered "
                      "views (joined by key); a list via --set io.renders='[a, b]'", nullable=True)


LARGE_POSE_ALIGN_YAW = 45.0  # |yaw| from which the landmarks stage writes its large-pose layout (landmarks.frontal_max_yaw)
# io.landmarks of train-features and evaluate
LANDMARKS_FIELD = Field(None, str, "landmarks of the real images: a `facesynth landmarks` output folder, one "
                        "of its .npz files, or a folder of .pts files; faces are aligned from them (images "
                        "without: the landmarks stage's detector chain)", nullable=True)


def render_dirs(value: str | list | None) -> list[str]:
    """The render folders of an ``io.renders`` value (None, a folder, or a list)."""
    if value is None:
        return []
    return [str(v) for v in (value if isinstance(value, list) else [value])]


class FeatureStage(Stage):
    """Embeds each item's real image and its rendered views.

    config keys: ``embed`` (the embed section), ``real`` (bool: embed the real image),
    ``render_dirs`` (list of render folders or []), ``render_views`` (view spec tokens that
    select which rendered views to embed), ``landmarks`` (``io.landmarks``: the real images'
    landmarks, looked up through a `LandmarkIndex` built in `prepare`, or None).

    Where the face is: a real image is aligned from its 68 landmarks (the manifest's
    ``landmarks`` file or `landmark_index`; with ``embed.face: auto``), else (no landmarks, or
    the landmarks run refused them as ``unreliable_landmarks``) from the points the
    ``facesynth landmarks`` detector chain finds without its pose gate (the manifest box first
    when there is one), else (no face) from a centred box; a rendered view from the landmarks its render index records
    (``embed.render_face: auto``; by dlib's 68-point chip of them, ``embed.render_points``, the
    aligned view by 5 of them like the photo), else as `embed.faces.FaceFinder` finds it (older
    renders).
    """

    name = "features"

    def __init__(self, config: dict):
        super().__init__(config)
        self.embed = EmbedSettings.from_config(config["embed"])
        self.landmark_index: LandmarkIndex | None = None

    def prepare(self, items: list[Item], scratch: Path) -> None:
        if self.config.get("landmarks") and self.landmark_index is None:
            self.landmark_index = LandmarkIndex.build(items, self.config["landmarks"], scratch)

    def setup_worker(self) -> None:
        self._embedder = make_embedder(self.config["embed"])
        self._renders = read_render_index(self.config.get("render_dirs") or None)
        self._reader = OutputReader()
        self._landmarker = None

    def _detect(self, item: Item, image: np.ndarray) -> tuple[np.ndarray | None, str]:
        """68 points found by the landmarks stage's default detector chain (the manifest box
        first when there is one), and the detector that found them; (None, "") when none did.

        Without the pose model and its gate: a chip needs only the eyes and nose that dlib's
        points place on any face the chain finds; whether the points are good enough to render
        from does not matter here (refused profiles aligned so: UMIST cross-pose 64.3 % against
        60.0 % from the centred box)."""
        if self._landmarker is None:
            self._landmarker = FaceLandmarker.from_config({"pose_model": "none"})
        chain = self._landmarker.chain
        if item.box is not None:
            chain = [DetectorSpec("boxes")] + chain
        finder = FaceLandmarker(chain, models=self._landmarker.models, rules=self._landmarker.rules)
        try:
            found = finder.find(cv2.cvtColor(image, cv2.COLOR_BGR2RGB), box=item.box)
        except ItemError:
            return None, ""
        return found[0].points, found[0].detector

    def _large_pose(self, item: Item) -> bool:
        """Whether the landmarks run put this face at |yaw| >= `LARGE_POSE_ALIGN_YAW`: its points
        are then the large-pose layout (the reference at the pose, far eye behind the nose), and a
        chip aligned on them zooms onto the near eye — such a face is aligned like a refused one."""
        pose = self.landmark_index.pose(item.key) if self.landmark_index is not None else None
        return pose is not None and abs(pose.yaw) >= LARGE_POSE_ALIGN_YAW

    def real_points(self, item: Item, image: np.ndarray) -> tuple[np.ndarray | None, str]:
        """The real image's 68 points and where they come from ("landmarks" or a detector's
        label), or (None, "") to let the embedder's face finder place the face."""
        mode = self.embed.face
        if mode == "auto" and (item.landmarks is not None or self.landmark_index is not None):
            try:
                points = item_landmarks(item, self.landmark_index)
                if item.landmarks is not None or not self._large_pose(item):
                    return points, "landmarks"
            except ItemError:
                failure = self.landmark_index.failure(item.key) if self.landmark_index is not None else None
                if failure is not None and failure != "unreliable_landmarks":
                    return None, ""  # the detector chain already found no usable face in the landmarks run
        if mode in ("auto", "detect") and not (self.embed.embedder == "onnx" and self.embed.onnx_align == "none"):
            return self._detect(item, image)
        return None, ""

    def process(self, item: Item) -> Result:
        emb = self.embed
        max_px = emb.max_pixels
        names: list[str] = []
        imgs, boxes, modes, centers, points, layouts, found, yaws = [], [], [], [], [], [], [], []
        failed: dict[str, str] = {}
        if self.config.get("real", True):
            img = read_image(item.path, max_px)  # a bad real image fails the item
            pts, how = self.real_points(item, img)
            imgs.append(img)
            names.append(REAL)
            boxes.append(item.box)
            # found no landmarks: the detector chain has failed too, so the centred box
            modes.append("center" if emb.face in ("auto", "detect") else emb.face)
            centers.append(None)
            points.append(pts)
            layouts.append(5)
            found.append(how)
            yaws.append(self._renders.yaw(item.key))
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
            modes.append(emb.render_face)
            centers.append(emb.render_center_box)
            points.append(self._renders.landmarks(item.key, v)[0] if emb.render_face == "auto" else None)
            layouts.append(5 if v == VIEW_ALIGNED else emb.render_points)  # the aligned view: the photo's own points
            found.append("")
            yaws.append(self._renders.yaw(item.key, v))
        if not names:
            raise ItemError("no_views", f"{item.key}: no real image requested and no rendered view found "
                            "in the render index")
        x, hows = self._embedder.embed(imgs, boxes, modes, centers, points, layouts)
        X = np.ascontiguousarray(x, dtype=np.float32)
        faces = [f if f and h == "landmarks" else h for f, h in zip(found, hows)]
        rec = {"views": names, "faces": faces, "yaws": [None if not np.isfinite(y) else round(float(y), 2)
                                                        for y in yaws],
               "rows": int(X.shape[0]), "dim": int(X.shape[1])}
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
        e = EmbedSettings.from_config(ecfg)
        if e.embedder == "dlib-resnet":
            import face_recognition_models as frm  # here, not at the top: it loads pkg_resources (slow)

            v = {"embedder": "dlib-resnet",
                 "model_sha256": file_sha256(frm.face_recognition_model_location()),
                 "shape_predictor_sha256": file_sha256(frm.pose_predictor_five_point_model_location()),
                 **engine_versions(ecfg)}
        else:
            p = e.onnx_model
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
        keys, views, faces, yaws, blocks = [], [], [], [], []
        dims = set()
        for r in records:
            off, rows, dim = self.where.get(r["key"], (int(r["offset"]), int(r["rows"]), int(r["dim"])))
            block = np.frombuffer(raw, np.float32, rows * dim, off).reshape(rows, dim)
            blocks.append(block)
            dims.add(dim)
            keys += [r["key"]] * rows
            views += list(r["views"])
            faces += list(r.get("faces") or [""] * rows)
            yaws += [np.nan if y is None else y for y in (r.get("yaws") or [None] * rows)]
        if len(dims) > 1:
            raise JobError(f"{self.npz.name}: features of different lengths {sorted(dims)} in one shard")
        dim = dims.pop() if dims else 0
        X = np.concatenate(blocks) if blocks else np.zeros((0, dim), np.float32)
        buf = io.BytesIO()
        np.savez(buf, keys=np.array(keys, dtype=str), views=np.array(views, dtype=str),
                 faces=np.array(faces, dtype=str), yaws=np.array(yaws, np.float32).reshape(-1),
                 X=X.astype(np.float32),
                 meta=np.array(json.dumps({"facesynth": __version__, **self.meta})))
        atomic_write_bytes(self.npz, buf.getvalue())
        self.part.unlink(missing_ok=True)


def load_feature_npz(path: str | os.PathLike) -> FeatureSet:
    with np.load(path, allow_pickle=False) as z:
        n = len(z["keys"])
        return FeatureSet(z["keys"], z["views"], z["X"], z["faces"] if "faces" in z.files else np.full(n, ""),
                          z["yaws"] if "yaws" in z.files else np.full(n, np.nan, np.float32))


def load_features(cache_dir: str | os.PathLike) -> FeatureSet:
    """All shard npz files of a feature cache folder, concatenated (shard order)."""
    files = sorted((Path(cache_dir) / "vectors").glob("shard-*.npz"))
    sets = [load_feature_npz(p) for p in files]
    sets = [s for s in sets if len(s.keys)]
    if not sets:
        return FeatureSet(np.zeros(0, str), np.zeros(0, str), np.zeros((0, 0), np.float32), np.zeros(0, str),
                          np.zeros(0, np.float32))
    return FeatureSet(*(np.concatenate([getattr(s, a) for s in sets])
                        for a in ("keys", "views", "X", "faces", "yaws")))


# what the features of an item are made of beyond the embed settings: bump when that changes
# (2: faces aligned from landmarks, per-row yaw)
FEATURES_FORMAT = 5  # 3: photos the landmarks gate refused are aligned by the detector chain, not a centred box;
# 4: so are faces the landmarks put at |yaw| >= LARGE_POSE_ALIGN_YAW (their points are the large-pose layout)
# 5: rendered views aligned by dlib's 68-point chip of their recorded landmarks (embed.render_points)


def cache_folder(base: str | os.PathLike, embed_cfg: dict, items: Sequence[Item],
                 render_dirs: Sequence[str], landmarks: str | None = None) -> Path:
    """Feature cache folder for one (embedder config, render folders, landmarks, item set).

    A different embedder setting, render folder, landmarks source or item list gets its own
    folder, and so do the same folders written again (`written_stamp`: renders made again with
    other tables or code), so cached features are never mixed across configurations or stale;
    rerunning a command with other pooling variants reuses it (every view is cached, see
    `extract_features`), and so does resuming it.
    """
    tag = config_hash({"embed": embed_cfg, "render_dirs": [str(Path(d).resolve()) for d in render_dirs],
                       "landmarks": str(Path(landmarks).resolve()) if landmarks else None,
                       "written": [written_stamp(d) for d in render_dirs] + ([written_stamp(landmarks)] if landmarks
                                                                            else []),
                       "items": keys_sha256(it.key for it in items)[:12], "format": FEATURES_FORMAT})
    return Path(base) / f"{EmbedSettings.from_config(embed_cfg).embedder}-{tag}"


STAMPED = ("index-*.csv", "landmarks-*.npz", "config.resolved.yaml")  # what a render / landmarks run rewrites


def written_stamp(path: str | os.PathLike) -> list:
    """[(name, size, mtime ns)] of the files a render or landmarks run (re)writes in the output
    folder `path` (or of the file itself): they change whenever the folder is written again."""
    p = Path(path)
    files = [p] if p.is_file() else sorted(f for pat in STAMPED for f in p.glob(pat)) if p.is_dir() else []
    out = []
    for f in files:
        st = f.stat()
        out.append((f.name, st.st_size, st.st_mtime_ns))
    return out


@dataclass
class Extraction:
    """Outcome of `extract_features`: the feature rows (None until every shard is done)."""

    cache: Path
    features: FeatureSet | None
    summary: dict
    complete: bool


def extract_features(items: Sequence[Item], embed_cfg: dict, cache_base: str | os.PathLike,
                     run_cfg: dict | None = None, views: Sequence[str] = (REAL,),
                     render_dirs: Sequence[str] | None = None, progress: bool = True,
                     landmarks: str | None = None) -> Extraction:
    """Embed `items` (real image and/or rendered views selected by `views`) on the runner.

    Args:
        items: the real images (keys join them to the render index).
        embed_cfg: the ``embed`` config section.
        cache_base: folder under which the cache folder (`cache_folder`) lives.
        run_cfg: the ``run`` section (workers, shards, overwrite, ...).
        views: view spec tokens of every variant; rendered views are embedded (all of them) only
            when some token asks for them.
        render_dirs: render output folders whose index CSVs list the rendered views.
        landmarks: ``io.landmarks``: a ``facesynth landmarks`` output (or a folder of point
            files) holding the real images' 68 points, or None.
    Returns:
        Extraction; `complete` is False when other shards (array jobs) are still unfinished.
    """
    render_dirs = list(render_dirs or [])
    if needs_renders(views) and not render_dirs:
        raise ConfigError(f"view spec {'+'.join(views)} needs rendered views: set io.renders to the "
                          "render output folder of these images")
    if not needs_renders(views):
        render_dirs = []  # real images only: the render folders play no part (nor in the cache key)
    check_embed_config(embed_cfg)
    embed_cfg = resolved_embed_config(embed_cfg)  # engine auto -> the one running here (cache key)
    items = sorted(items, key=lambda it: it.key)
    cache = cache_folder(cache_base, embed_cfg, items, render_dirs, landmarks)
    # the real image and every rendered view are embedded, whichever the variants ask for, so one
    # cache serves every pooling variant (the real view costs 1 of ~6 embeddings per image)
    stage = FeatureStage({"embed": dict(embed_cfg), "real": True, "render_dirs": render_dirs,
                          "render_views": ["all"] if render_dirs else [], "landmarks": landmarks})
    summary = run_job(stage, list(items), cache, run_cfg, progress=progress)
    plan = json.loads((cache / "shards" / "plan.json").read_text())
    done = sorted((cache / "shards").glob("shard-*.done.json"))
    complete = len(done) >= int(plan["num_shards"])
    info = summary.to_dict()
    info.update({"cache": str(cache), "shards_done": len(done), "num_shards": int(plan["num_shards"])})
    return Extraction(cache, load_features(cache) if complete else None, info, complete)



"""The ``facesynth landmarks`` stage on the job runner: `LandmarkStage` (one item -> its faces'
68 points, box, detector, pose, confidence, visibility), `LandmarkWriter` (one
``landmarks-XXXXX.npz`` per shard and, with ``--export pts``, ``<out>/pts/<key>.pts``) and `run`.
"""

from __future__ import annotations

import dataclasses
import io as _io
import json
import time
from pathlib import Path

import cv2
import numpy as np

from .. import imageio, pts, runner
from ..errors import ItemError
from ..manifest import Item, read_manifest
from ..digest import file_sha256
from ..paths import safe_join, safe_relpath
from ..runner import Result, ShardWriter, Stage
from .detectors import parse_chain
from .landmarker import FaceLandmarker, FaceLandmarks, uses_blazeface
from .models import model_paths
from .schema import FACE_SEP, N_POINTS, LandmarksSettings
from .store import _b64, _num, _unb64, records_to_arrays, visible_text


def face_key(item_key: str, face_index: int, select: str) -> str:
    """Key of a face entry: the item key, or ``<key>#face<i>`` with select=all."""
    return f"{item_key}{FACE_SEP}{face_index}" if select == "all" else item_key


class LandmarkStage(Stage):
    """Runner stage: one item -> its face(s) with 68 points, box, score, detector, image size.

    The journal record holds everything the shard file needs (points as base64 float32), so a
    killed shard resumes without redoing finished items.
    """

    name = "landmarks"

    def __init__(self, config: dict):
        super().__init__(config)
        self.settings = LandmarksSettings.from_config(config.get("landmarks"))
        self.limits = imageio.ImageSettings.from_config(config.get("image"))
        self.export = (config.get("io", {}).get("export") or "none")
        FaceLandmarker.from_config(self.settings)  # reject a bad chain before any work starts
        self._landmarker: FaceLandmarker | None = None
        self._versions: dict | None = None

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_landmarker"] = None  # each worker loads its own models (setup_worker)
        return d

    def setup_worker(self) -> None:
        self._landmarker = FaceLandmarker.from_config(self.settings)
        self._landmarker.load_models()  # once per worker, before the first item

    def process(self, item: Item) -> Result:
        if self._landmarker is None:
            self.setup_worker()
        lm = self._landmarker
        if lm.needs_pixels:
            photo = imageio.read_image_scaled(item.path, self.limits)
            rgb = cv2.cvtColor(photo.image, cv2.COLOR_BGR2RGB)
            size = photo.size
            if photo.reduced:  # decoded reduced (image.max_decode_pixels): map in and out of it
                box = None if item.box is None else tuple(photo.box_to_decoded(item.box))
                faces = [_face_to_full(f, photo) for f in lm.find(rgb, None, box, item.landmarks)]
            else:
                faces = lm.find(rgb, size, item.box, item.landmarks)
        else:  # file-only chain: the header gives the size, no decoding needed
            size = _header_size(item.path, self.limits)
            faces = lm.find(None, size, item.box, item.landmarks)
        sel = self.settings.select
        record = {
            "path": str(item.path),
            "image_size": [int(size[0]), int(size[1])],
            "faces": [{"key": face_key(item.key, f.face_index, sel), "face_index": f.face_index,
                       "n_faces": f.n_faces, "detector": f.detector, "score": _num(f.score, 4),
                       "box": [round(float(v), 3) for v in f.box], "points": _b64(f.points),
                       **pose_fields(f)}
                      for f in faces],
        }
        return Result(record)

    def output_key(self, item: Item) -> str | None:
        return safe_relpath(item.key) if self.export == "pts" else None  # only --export pts writes per item

    def make_writer(self, out_dir: Path, shard: int) -> "LandmarkWriter":
        return LandmarkWriter(Path(out_dir), shard, export_pts=self.export == "pts")

    def versions(self) -> dict:
        if self._versions is None:
            import dlib

            from ..model import BLAZEFACE, FACEMESH

            paths = model_paths()
            self._versions = {"dlib": dlib.__version__,
                              **{f"{k}_sha256": file_sha256(p) for k, p in paths.items() if p.is_file()}}
            if self.settings.pose_model == "facemesh":
                self._versions["facemesh_sha256"] = FACEMESH.sha256
            if uses_blazeface(parse_chain(self.settings), self.settings):
                self._versions["blazeface_sha256"] = BLAZEFACE.sha256
        return self._versions


def pose_fields(f: FaceLandmarks) -> dict:
    """The journal's pose fields of one face."""
    p = f.pose
    return {"pose": None if p is None else [round(float(a), 3) for a in p.angles],
            "pose_confidence": None if p is None else _num(p.confidence, 4),
            "pose_source": None if p is None else p.source, "predictor": f.predictor,
            "visible": visible_text(f.visible)}


def _face_to_full(face: FaceLandmarks, photo: imageio.DecodedImage) -> FaceLandmarks:
    """A face found on a reduced decode, in full-image pixels (``file`` points already are)."""
    if face.detector == "file":
        return face
    return dataclasses.replace(face, points=photo.to_full(face.points), box=photo.box_to_full(face.box))


def _header_size(path: Path, limits: imageio.ImageSettings) -> tuple[int, int]:
    data = imageio.read_regular_file(path, limits.max_bytes, "image")
    if not data:
        raise ItemError("empty_file", f"{path}: file is empty (0 bytes)")
    size = imageio.image_size(data)
    if size is None:  # no size in the header: decode_image says why
        img = imageio.decode_image(data, str(path), limits.max_pixels)
        return img.shape[1], img.shape[0]
    if size[0] * size[1] > limits.max_pixels:
        raise ItemError("too_large", f"{path}: {size[0]}x{size[1]} pixels exceeds the limit of {limits.max_pixels} "
                        "(image.max_pixels)")
    return size


def shard_file(out_dir: Path, shard: int) -> Path:
    return Path(out_dir) / f"landmarks-{shard:05d}.npz"


class LandmarkWriter(ShardWriter):
    """Writes ``landmarks-XXXXX.npz`` at shard close and, with export_pts, one .pts per face."""

    def __init__(self, out_dir: Path, shard: int, export_pts: bool = False):
        self.out_dir = out_dir
        self.shard = shard
        self.export_pts = export_pts

    def write(self, item: Item, result: Result) -> dict:
        if self.export_pts:
            for f in result.record["faces"]:
                p = safe_join(self.out_dir / "pts", f["key"] + ".pts")
                pts.write_points(p, _unb64(f["points"], (N_POINTS, 2)), "pts", base=1)
        return {}

    def close(self, records: list[dict]) -> None:
        from ..io import atomic_write_bytes

        arrays = records_to_arrays(records)
        arrays["meta"] = np.array(json.dumps({"format": "facesynth-landmarks", "version": 2, "shard": self.shard,
                                              "written_at": time.strftime("%Y-%m-%dT%H:%M:%S%z")}))
        buf = _io.BytesIO()
        np.savez_compressed(buf, **arrays)
        atomic_write_bytes(shard_file(self.out_dir, self.shard), buf.getvalue())


def run(cfg: dict, progress: bool = True) -> dict:
    """`facesynth landmarks`: the whole command on an effective config; returns a summary dict."""
    items = read_manifest(cfg["io"]["manifest"], cfg["io"].get("root"))
    stage = LandmarkStage(cfg)
    out = Path(cfg["io"]["out"])
    summary = runner.run_job(stage, items, out, cfg.get("run", {}), progress=progress)
    detectors: dict[str, int] = {}
    for r in summary.records:
        for f in r.get("faces", []):
            detectors[f["detector"]] = detectors.get(f["detector"], 0) + 1
    return {**summary.to_dict(), "out": str(out), "faces_by_detector": detectors,
            "text": summary.text() + ("\nfaces by detector: " + ", ".join(f"{k} ({v})" for k, v in
                                                                          sorted(detectors.items()))
                                      if detectors else "")}

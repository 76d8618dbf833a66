"""``facesynth render`` on the job runner: `RenderStage` (per worker: load the tables once; per
item: read the photo and its landmarks, render, encode), `write_preview` (the contact sheet of the
first items) and `run` (the whole command)."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import cv2
import numpy as np

from .. import imageio
from ..config import config_hash
from ..errors import ConfigError, ItemError
from ..io import atomic_write_bytes
from ..manifest import Item, read_manifest
from ..paths import safe_relpath
from ..runner import Result, ShardWriter, Stage, run_job
from . import native
from .landmark_index import LandmarkIndex, item_landmarks
from .outputs import (VIEW_ALIGNED, FilesWriter, OutputReader, TarWriter, format_points, format_visible,
                      output_relpath, tar_member_key)
from .renderer import ItemRender, Renderer, check_tables
from .settings import RenderSettings


class RenderStage(Stage):
    """Runner stage: per worker loads all tables once; per item reads image + landmarks,
    renders and encodes its views."""

    name = "render"
    resume_neutral = ("io.preview", "render.fsync")

    def __init__(self, config: dict, landmark_index: LandmarkIndex | None = None):
        super().__init__(config)
        self.landmark_index = landmark_index
        self.settings = RenderSettings.from_config(config.get("render"))
        self.limits = imageio.ImageSettings.from_config(config.get("image"))
        self.renderer: Renderer | None = None

    def __getstate__(self):
        d = dict(self.__dict__)
        d["renderer"] = None  # built in each worker (setup_worker)
        return d

    def prepare(self, items: list[Item], scratch: Path) -> None:
        landmarks = self.config.get("io", {}).get("landmarks")
        if landmarks and self.landmark_index is None:
            self.landmark_index = LandmarkIndex.build(items, landmarks, scratch)

    def setup_worker(self) -> None:
        self.renderer = Renderer.from_folder(self.config["io"]["tables"], self.settings)

    def process(self, item: Item) -> Result:
        if self.renderer is None:
            self.setup_worker()
        s = self.settings
        photo = imageio.read_image_scaled(item.path, self.limits)
        lm = item_landmarks(item, self.landmark_index)
        pose = self.landmark_index.pose(item.key) if item.landmarks is None and self.landmark_index else None
        # a photo decoded reduced (image.max_decode_pixels): its landmarks too (the pose holds)
        r = self.renderer.render(photo.image, photo.to_decoded(lm) if photo.reduced else lm, item.key, pose)
        ext = s.format
        blobs = {f"{v.view}.{ext}": imageio.encode_image(v.image, ext, s.quality) for v in r.views}
        c = r.camera
        record = {"subject": item.subject, "path": str(item.path), "flipped": bool(r.flipped),
                  "mirrored_back": bool(r.mirrored_back),
                  "image_size": list(photo.size), "input_yaw": round(c.yaw, 3), "input_pitch": round(c.pitch, 3),
                  "input_roll": round(c.roll, 3), "input_view_yaw": round(c.viewing_yaw(r.view_center), 3),
                  "reprojection_error": round(float(c.error), 5),
                  "views": view_records(item, r, ext)}
        if r.skipped:  # target views not written: the photo does not show what they need
            record["skipped_views"] = r.skipped
        if r.face_only:  # ... written as the face alone (render.unseen_views face)
            record["face_only_views"] = r.face_only
        if r.input_scale < 1.0:  # a photo finer than the views, reduced before sampling (render.max_input_scale)
            record["input_reduced"] = round(r.input_scale, 4)
        return Result(record=record, blobs=blobs)

    def output_settings(self) -> dict:
        # tables baked again in place (other shapes or poses) change the outputs as much as settings
        return {**super().output_settings(), "tables.index_sha256": self.versions()["tables_index_sha256"]}

    def output_key(self, item: Item) -> str:
        if self.settings.writer == "tar":
            return tar_member_key(item.key)
        return "/".join(safe_relpath(p) for p in output_relpath(item, "", ""))

    def make_writer(self, out_dir: Path, shard: int) -> ShardWriter:
        if self.settings.writer == "tar":
            return TarWriter(out_dir, shard, self.settings.fsync)
        return FilesWriter(out_dir, shard, self.settings.fsync)

    def versions(self) -> dict:
        idx = Path(self.config["io"]["tables"]) / "index.json"
        try:
            tables_sha = hashlib.sha256(idx.read_bytes()).hexdigest()[:16]
        except OSError:
            tables_sha = None
        s = self.settings
        fused = native.use(s.kernel, "sampling") and s.interpolation == "cubic"
        sampling = f"fused-{native.sampler_isas()[-1]}" if fused else "opencv"
        pose, symmetry, prep = ("native" if native.use(s.kernel, part) else "opencv"
                                for part in ("pose", "symmetry", "prep"))
        return {"tables_index_sha256": tables_sha, "render_config_hash": config_hash(self.config.get("render", {})),
                "render_sampling": sampling, "render_pose_refinement": pose, "render_soft_symmetry": symmetry,
                "render_input_prep": prep}


def view_records(item: Item, r: ItemRender, ext: str) -> list[dict]:
    """JSON-able description of each output view (one index row each)."""
    out = []
    for v in r.views:
        c = v.camera or r.camera
        out.append({
            "view": v.view, "file": f"{v.view}.{ext}", "shape": v.shape,
            "target_yaw": v.pose[0] if v.pose else None, "target_pitch": v.pose[1] if v.pose else None,
            "target_roll": v.pose[2] if v.pose else None,
            "input_yaw": round(c.yaw, 3), "input_pitch": round(c.pitch, 3), "input_roll": round(c.roll, 3),
            "input_view_yaw": round(c.viewing_yaw(r.view_center), 3),
            "reprojection_error": round(float(c.error), 5),
            "landmarks": format_points(v.landmarks) if v.landmarks is not None else "",
            "visible": format_visible(v.visible) if v.visible is not None else "",
            "context": v.context,
        })
    return out


def write_preview(out_dir: Path, records: list[dict], n: int, cell: int = 128) -> Path | None:
    """``out/preview.png``: one row per item (input as its views show it — mirrored when flipped
    and not mirrored back — | aligned | each view) for the first `n` OK records."""
    rows, labels = [], []
    reader = OutputReader(out_dir)
    for r in records[:n]:
        try:
            img = imageio.read_image(r["path"])
        except ItemError:
            continue
        if r.get("flipped") and not r.get("mirrored_back"):
            img = cv2.flip(img, 1)
        row = [img]
        lab = [f"{'flipped ' if r.get('flipped') else ''}yaw {r.get('input_view_yaw', r.get('input_yaw', 0)):.0f}"]
        # by |yaw|: a mirrored photo's views mirrored back (negative yaws) in the same order as the others
        views = sorted(r.get("views", []), key=lambda v: (v["view"] != VIEW_ALIGNED, abs(v.get("target_yaw") or 0)))
        for v in views:
            try:
                row.append(reader.read_image(v["path"]))
                lab.append(v["view"])
            except (OSError, ItemError, KeyError):
                continue
        rows.append(row)
        labels.append(lab)
    reader.close()
    if not rows:
        return None
    sheet = contact_sheet(rows, labels, cell=cell)
    return atomic_write_bytes(Path(out_dir) / "preview.png", imageio.encode_image(sheet, "png"))


def contact_sheet(rows: list[list[np.ndarray]], labels: list[list[str]] | None = None,
                  cell: int = 160, gap: int = 4) -> np.ndarray:
    """uint8 BGR image with one row per item, each image scaled to `cell` px height and
    labelled below (e.g. input | aligned | each view)."""
    label_h = 16 if labels else 0
    scaled_rows = []
    for r in rows:
        scaled_rows.append([cv2.resize(im, (max(1, round(im.shape[1] * cell / im.shape[0])), cell),
                                       interpolation=cv2.INTER_AREA if im.shape[0] > cell else cv2.INTER_CUBIC)
                            for im in r])
    width = max(sum(im.shape[1] + gap for im in r) + gap for r in scaled_rows) if scaled_rows else cell
    height = len(rows) * (cell + label_h + gap) + gap
    sheet = np.full((height, width, 3), 255, np.uint8)
    y = gap
    for ri, r in enumerate(scaled_rows):
        x = gap
        for ci, im in enumerate(r):
            sheet[y:y + cell, x:x + im.shape[1]] = im
            if labels:
                text = labels[ri][ci] if ci < len(labels[ri]) else ""
                cv2.putText(sheet, text[:max(4, im.shape[1] // 7)], (x + 2, y + cell + 12),
                            cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
            x += im.shape[1] + gap
        y += cell + label_h + gap
    return sheet


def unseen_views_summary(records: list[dict], result: dict, max_unseen: float) -> None:
    """Count the target views over ``render.max_unseen`` in the job's journal `records` into
    `result` (``skipped_views`` / ``face_only_views``: views, and a line of its ``text`` each)."""
    for field, done in (("skipped_views", "not written"), ("face_only_views", "rendered as the face alone")):
        n = sum(len(r.get(field, {})) for r in records)
        if n:
            n_items = sum(1 for r in records if r.get(field))
            result[field] = n
            result["text"] += (f"\n{n} target views of {n_items} items {done}: the photo does not show the part "
                               f"of the face they need (render.max_unseen {max_unseen}; each item's {field} in "
                               "shards/*.journal.jsonl)")


def run(cfg: dict, progress: bool = True) -> dict:
    """``facesynth render``: the whole command on a `load_config` result (settings.SCHEMA plus the
    runner's RUN_SCHEMA)."""
    io_cfg = cfg["io"]
    out = Path(io_cfg["out"])
    settings = RenderSettings.from_config(cfg["render"])
    items = read_manifest(io_cfg["manifest"], io_cfg["root"])
    check_tables(io_cfg["tables"], settings)  # before any work; each worker loads them itself
    if io_cfg["landmarks"]:
        if not os.path.exists(io_cfg["landmarks"]):
            raise ConfigError(f"io.landmarks: {io_cfg['landmarks']}: no such file or folder")
    elif not any(it.landmarks is not None for it in items):
        raise ConfigError("no landmarks: give io.landmarks (--landmarks: a `facesynth landmarks` output or a "
                          "folder of .pts files) or a landmarks column in the manifest")
    stage = RenderStage(cfg)  # its landmark lookup is built by the runner's call of `prepare`
    summary = run_job(stage, items, out, cfg["run"], progress=progress)
    result = summary.to_dict()
    unseen_views_summary(summary.records, result, settings.max_unseen)
    n_reduced = sum(1 for r in summary.records if "input_reduced" in r)
    if n_reduced:
        result["input_reduced"] = n_reduced
        result["text"] += (f"\n{n_reduced} photos finer than the views were reduced before sampling (render."
                           f"max_input_scale {settings.max_input_scale}; each item's input_reduced in shards/*.journal.jsonl)")
    n_prev = io_cfg["preview"]
    if n_prev:
        p = write_preview(out, summary.records, n_prev)
        if p is not None:
            result["preview"] = str(p)
            result["text"] += f"\ncontact sheet of the first {n_prev} items: {p}"
    return result

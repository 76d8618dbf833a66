"""`facesynth render` on the runner: writers, index, hostile keys, failures, flips, resume.

Tables are baked from the synthetic head (no download). Inputs are photos of the textured
synthetic head from known cameras (exact landmarks) and, where ../shared is present, real LFW
images with dlib landmarks.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from facesynth import pts, render
from facesynth.config import load_config
from facesynth.imageio import decode_image
from facesynth.render import camera, native, targets
from facesynth.runner import RUN_SCHEMA
from facesynth.manifest import Item
from facesynth.render.stage import view_records
from facesynth.tables import REGION_FACE, LookupTable

ROOT = Path(__file__).resolve().parents[1]
POSES = (0.0, 22.0, 40.0, 55.0, 75.0)


def texture(U: np.ndarray) -> np.ndarray:
    x, y, z = U[..., 0], U[..., 1], U[..., 2]
    img = np.stack([128 + 90 * np.sin(x / 9.0 + 0.3 * z / 9.0), 128 + 90 * np.cos(y / 11.0 - x / 23.0),
                    128 + 90 * np.sin((x + y + z) / 13.0)], -1)
    return np.clip(np.where(np.isfinite(img), img, 100.0) + 0.5, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def scene():
    from synthetic import synthetic_scene

    return synthetic_scene()


@pytest.fixture(scope="module")
def tables_dir(tmp_path_factory, scene):
    """Synthetic tables: 2 shapes x the default yaws, with an index.json like `facesynth bake`."""
    return bake_folder(tmp_path_factory.mktemp("tables"), scene, [(y, 0.0) for y in POSES], shapes=(0, 1))


def bake_folder(d: Path, scene, poses, shapes=(0,)) -> Path:
    """Tables of `scene` at each (yaw, pitch) of `poses` for each shape index, and their index.json."""
    from dataclasses import replace

    from facesynth.bake import bake_view

    entries = []
    for s in shapes:
        sc = replace(scene, shape_index=s)
        for y, pitch in poses:
            t = bake_view(sc, y, pitch, 0.0)
            t.save(d / f"{t.name}.npz")
            entries.append({"file": f"{t.name}.npz", "shape_index": s, "yaw": y, "pitch": pitch, "roll": 0.0})
    (d / "index.json").write_text(json.dumps({"tables": entries}))
    return d


def photo(scene, yaw: float, pitch: float = 0.0, size: int = 240):
    """A synthetic photo (uint8 BGR) and its 68 landmarks."""
    from facesynth.bake import ViewSpec, bake_view

    t = bake_view(scene, yaw, pitch, 0.0, ViewSpec(size=(size, size), focal=camera.DEFAULT_FOCAL * size,
                                                   distance=1000.0))
    L3 = np.array(scene.landmarks3d, np.float64)
    L3[60], L3[64] = L3[48], L3[54]  # inner mouth corners have no vertex: use the outer ones
    lm = camera.Camera(K=t.K, R=t.R, t=t.t).project(np.nan_to_num(L3)).astype(np.float32)
    return texture(t.U), lm


@pytest.fixture(scope="module")
def photos(tmp_path_factory, scene):
    """A folder of synthetic photos (and .pts landmarks) at several poses, both sides."""
    d = tmp_path_factory.mktemp("photos")
    out = {}
    for name, yaw in [("frontal", 3.0), ("right30", 30.0), ("left30", -30.0), ("right60", 60.0), ("left10", -10.0)]:
        img, lm = photo(scene, yaw)
        p = d / "images" / "synth" / f"{name}.png"
        p.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(p), img)
        pts.write_points(d / "lm" / "synth" / f"{name}.pts", lm, "pts", base=1)
        out[name] = (p, lm, yaw)
    return d, out


def config(manifest: Path, tables: Path, out: Path, landmarks: Path | None, root: Path | None = None,
           overrides=(), run=None, preview=0) -> dict:
    extra = {"io": {"manifest": str(manifest), "tables": str(tables), "out": str(out), "preview": preview,
                    "landmarks": str(landmarks) if landmarks else None, "root": str(root) if root else None},
             "run": {"workers": 1, "quiet": True, **(run or {})}}
    return load_config({**RUN_SCHEMA, **render.SCHEMA}, overrides=list(overrides), extra=extra)


def write_manifest(path: Path, rows: list[dict]) -> Path:
    cols = sorted({k for r in rows for k in r}, key=lambda c: (c != "path", c))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, cols)
        w.writeheader()
        w.writerows(rows)
    return path


def check_outputs(out: Path, n_items: int, views_per_item: int | None = None) -> list[dict]:
    rows = render.read_index(out)
    keys = {r["key"] for r in rows}
    assert len(keys) == n_items
    if views_per_item is not None:
        assert len(rows) == n_items * views_per_item
    assert len({(r["key"], r["view"]) for r in rows}) == len(rows)
    with render.OutputReader(out) as reader:
        for r in rows:
            assert decode_image(reader.read(r["path"])).shape == (224, 224, 3)
    return rows


# --------------------------------------------------------------------------- renderer logic

def test_views_of_a_mirrored_photo_are_mirrored_back_to_the_person_as_they_are(scene, tables_dir):
    """A photo showing the other side than the tables is mirrored for the warp; its views are
    mirrored back (render.mirror_back, default): the same pixels as the paper's way, left-right
    mirrored, at the mirrored pose, with their landmarks mirrored and permuted — so a mark on the
    subject's cheek stays on the same side of the nose as in the photo (their own left and right)."""
    from facesynth import ibug

    img, lm = photo(scene, -30.0)
    img = img.copy()
    nose = lm[30]
    cheek = (int(round(nose[0] + 0.6 * (lm[2, 0] - nose[0]))), int(round(nose[1])))  # the cheek the photo shows
    cv2.circle(img, cheek, 4, (255, 0, 0), -1)
    side = np.sign(cheek[0] - nose[0])
    kw = dict(targets=[40], aligned=False, shapes={"random": 1})
    back = render.Renderer.from_folder(tables_dir, render.RenderSettings(**kw)).render(img, lm, "k")
    paper = render.Renderer.from_folder(tables_dir, render.RenderSettings(mirror_back=False, **kw)).render(img, lm, "k")
    (vb,), (vp,) = back.views, paper.views
    assert back.flipped and back.mirrored_back and paper.flipped and not paper.mirrored_back
    assert vb.view == vp.view.replace("yaw40", "yawm40") and vb.pose == (-40.0, 0.0, 0.0) and vp.pose == (40.0, 0.0, 0.0)
    assert vb.table_pose == vp.table_pose == (40.0, 0.0, 0.0) and vb.shape == vp.shape
    np.testing.assert_array_equal(vb.image, cv2.flip(vp.image, 1))
    np.testing.assert_allclose(vb.landmarks, ibug.flip_landmarks(vp.landmarks, vp.image.shape[1]), equal_nan=True)
    np.testing.assert_array_equal(vb.visible, vp.visible[ibug.FLIP_PERMUTATION])
    for v, want in ((vb, side), (vp, -side)):
        blue = (v.image[:, :, 0] > 200) & (v.image[:, :, 1] < 80) & (v.image[:, :, 2] < 80)
        assert blue.sum() > 5
        assert np.sign(np.nonzero(blue)[1].mean() - v.landmarks[30, 0]) == want


def test_flip_near_view_and_pose(scene, tables_dir):
    r = render.Renderer.from_folder(tables_dir)
    assert r.baked_side == 1 and len(r.poses) == 5 and r.shapes == [0, 1]
    img, lm = photo(scene, -30.0)
    out = r.render(img, lm, "k")
    assert out.flipped and abs(out.camera.yaw - 30.0) < 2.0
    names = [v.view for v in out.views]
    # near_view 15-40; the views of the mirrored photo mirrored back (render.mirror_back): turned its way
    assert [n.split("_")[0] for n in names] == ["yawm40", "yawm55", "yawm75", "aligned"]
    assert out.mirrored_back and [v.table_pose[0] for v in out.views[:3]] == [40.0, 55.0, 75.0]
    assert [v.pose[0] for v in out.views[:3]] == [-40.0, -55.0, -75.0]
    img, lm = photo(scene, 5.0)
    out = r.render(img, lm, "k")
    assert not out.flipped and len(out.views) == 6  # |yaw| < 15: all five poses + aligned
    fixed = render.Renderer.from_folder(tables_dir, render.RenderSettings(targets=[0, 75], aligned=False))
    assert [v.pose[0] for v in fixed.render(img, lm, "k").views] == [0.0, 75.0]
    with pytest.raises(Exception, match="not among the baked"):
        render.Renderer.from_folder(tables_dir, render.RenderSettings(targets=[30]))


@pytest.fixture(scope="module")
def pitched_tables_dir(tmp_path_factory, scene):
    """Synthetic tables of one shape: 0 and 22 degrees at pitch -12, 0 and +12, 40 level only."""
    return bake_folder(tmp_path_factory.mktemp("pitched"), scene,
                       [(0.0, -12.0), (0.0, 0.0), (0.0, 12.0), (22.0, -12.0), (22.0, 0.0), (22.0, 12.0), (40.0, 0.0)])


def test_views_keep_the_photos_tilt_from_the_nearest_baked_pitch(scene, pitched_tables_dir):
    """A photo looking 12 degrees down turns its head and keeps the tilt (render.pitch: nearest),
    and its view shows the head's own texture there; 40 degrees, baked level only, is level;
    `level` levels every view, `all` (the default) writes every baked pitch."""
    img, lm = photo(scene, 5.0, 12.0)
    r = render.Renderer.from_folder(pitched_tables_dir, render.RenderSettings(aligned=False, pitch="nearest"))
    assert r.poses[0] == (0.0, 0.0, 0.0)  # the PnP's first fit: the frontal-most, level table
    out = r.render(img, lm, "k")
    assert abs(out.camera.pitch - 12.0) < 2.0
    assert [v.view.rsplit("_", 1)[0] for v in out.views] == ["yaw00_pitch12", "yaw22_pitch12", "yaw40"]
    level = render.Renderer.from_folder(pitched_tables_dir, render.RenderSettings(aligned=False, pitch="level"))
    assert [v.pose for v in level.render(img, lm, "k").views] == [(0.0, 0.0, 0.0), (22.0, 0.0, 0.0), (40.0, 0.0, 0.0)]
    table = LookupTable.load(pitched_tables_dir / "shape00_yaw00_pitch12.npz")
    face = np.asarray(table.region) == 1
    err = np.abs(out.views[0].image.astype(np.float32) - texture(np.asarray(table.U)))[face]
    assert np.median(err) < 6.0, np.median(err)
    every = render.Renderer.from_folder(pitched_tables_dir, render.RenderSettings(aligned=False))  # the default
    assert len(every.render(img, lm, "k").views) == 7
    fixed = render.Renderer.from_folder(pitched_tables_dir, render.RenderSettings(aligned=False, pitch="nearest",
                                                                                  targets=[0, [22, 0, 0]]))
    assert [v.pose for v in fixed.render(img, lm, "k").views] == [(0.0, 12.0, 0.0), (22.0, 0.0, 0.0)]


def test_views_level_a_share_of_the_photos_tilt(scene, tables_dir):
    """render.tilt_levelled: the warp re-poses that share of the photo's pitch through the generic
    shape (1: all of it); the view's own camera stays the fit (the index's input pose)."""
    img, lm = photo(scene, 5.0, 14.0)
    full = render.Renderer.from_folder(tables_dir, render.RenderSettings(aligned=False, tilt_levelled=1.0,
                                                                         targets=[0, 40]))
    half = render.Renderer.from_folder(tables_dir, render.RenderSettings(aligned=False, tilt_levelled=0.5,
                                                                         targets=[0, 40]))
    a, b = full.render(img, lm, "k"), half.render(img, lm, "k")
    for va, vb in zip(a.views, b.views):
        assert va.warp_camera is va.camera and abs(va.camera.pitch - 14.0) < 2.0
        assert abs(vb.camera.pitch - va.camera.pitch) < 1e-6  # the fit is the same
        seen = vb.camera.viewing_angles(half.view_center)[1]
        assert abs(vb.warp_camera.viewing_angles(half.view_center)[1] - 0.5 * seen) < 0.5
        assert abs(vb.warp_camera.yaw - vb.camera.yaw) < 1e-6
        assert np.abs(va.image.astype(int) - vb.image).mean() > 1.0  # the texture moved
    level = render.Renderer.from_folder(tables_dir, render.RenderSettings(aligned=False, targets=[0]))
    flat, flat_lm = photo(scene, 5.0, 0.0)
    v = level.render(flat, flat_lm, "k").views[0]
    assert abs(v.warp_camera.pitch - v.camera.pitch) < 0.5  # a level photo: nothing to level


@pytest.mark.parametrize("yaw, n_views", [(12.0, 6), (18.0, 4), (37.0, 4), (43.0, 3)])
def test_near_view_choice_next_to_a_rule_bound(scene, tables_dir, yaw, n_views):
    """Inputs a few degrees from the 15 / 40 degree bounds get the targets of their refined
    yaw (the unrefined SQPnP pose alone decides only far from a bound)."""
    r = render.Renderer.from_folder(tables_dir)
    img, lm = photo(scene, yaw)
    out = r.render(img, lm, "k")
    want = targets.near_view_targets(abs(out.camera.yaw), [p[0] for p in r.poses])
    assert [v.pose[0] for v in out.views if v.pose] == want and len(out.views) == n_views


def off_centre_photo(scene, yaw: float, pan: float, size: int = 240):
    """`photo` taken by the camera turned `pan` degrees in place about its vertical axis (the
    homography K Ry(pan) K^-1): the face off the image centre, still seen at `yaw`."""
    img, lm = photo(scene, yaw, size=size)
    K = camera.intrinsics(size, size)
    from synthetic import pan_rotation

    H = K @ pan_rotation(pan) @ np.linalg.inv(K)
    moved = cv2.perspectiveTransform(lm.reshape(-1, 1, 2).astype(np.float64), H).reshape(-1, 2)
    return cv2.warpPerspective(img, H, (size, size), borderMode=cv2.BORDER_REPLICATE), moved.astype(np.float32)


@pytest.mark.parametrize("pan", [-6.0, 6.0])
def test_near_view_choice_reads_the_viewing_yaw_of_an_off_centre_face(scene, tables_dir, pan):
    """A face seen at 36 degrees near the image border: R's yaw says ~30 or ~42 (by the side of
    the pan), the viewing yaw 36, and the views are those of 36 (near_view 15-40: 40/55/75);
    the index records both yaws."""
    r = render.Renderer.from_folder(tables_dir)
    img, lm = off_centre_photo(scene, 36.0, pan)
    out = r.render(img, lm, "k")
    seen = r.view_yaw(out.camera)
    assert abs(seen - 36.0) < 2.0 and abs(abs(out.camera.yaw - seen) - 6.0) < 2.0
    assert [v.pose[0] for v in out.views if v.pose] == [40.0, 55.0, 75.0]
    rec = view_records(Item(key="k", path=Path("k.png"), subject="s"), out, "png")[0]
    assert abs(rec["input_view_yaw"] - seen) < 1e-3 and abs(rec["input_yaw"] - out.camera.yaw) < 1e-3


def test_opencv_kernels_render_the_same_views(scene, tables_dir):
    """render.kernel: opencv (cv2.remap, cv2.solvePnPRefineLM) and the default native kernels
    give the same views, to rounding."""
    img, lm = photo(scene, 28.0)
    a = render.Renderer.from_folder(tables_dir).render(img, lm, "k")
    b = render.Renderer.from_folder(tables_dir, render.RenderSettings(kernel="opencv")).render(img, lm, "k")
    assert [v.view for v in a.views] == [v.view for v in b.views]
    assert abs(a.camera.yaw - b.camera.yaw) < 0.05
    for va, vb in zip(a.views, b.views):
        d = np.abs(va.image.astype(int) - vb.image)
        assert d.mean() < 0.5 and np.percentile(d, 99) <= 3


def test_versions_record_which_kernels_render(tables_dir):
    """done.json says which path made the pixels: the C kernels by default, OpenCV on request."""
    auto = render.RenderStage({"io": {"tables": str(tables_dir)}, "render": {}}).versions()
    ocv = render.RenderStage({"io": {"tables": str(tables_dir)}, "render": {"kernel": "opencv"}}).versions()
    keys = ("render_sampling", "render_pose_refinement", "render_soft_symmetry", "render_input_prep")
    assert all(ocv[k] == "opencv" for k in keys)
    assert auto["render_input_prep"] == ("native" if native.available("prep") else "opencv")
    assert auto["render_soft_symmetry"] == ("native" if native.available("symmetry") else "opencv")
    assert auto["render_pose_refinement"] == ("native" if native.available("pose") else "opencv")
    assert auto["render_sampling"].startswith("fused-") == native.available("sampling")
    assert auto["tables_index_sha256"] and auto["render_config_hash"] != ocv["render_config_hash"]


def test_shape_choice_is_deterministic(tables_dir):
    a = targets.choose_shapes("Aaron/0001", "yaw40", list(range(10)), {"random": 1}, 0)
    assert a == targets.choose_shapes("Aaron/0001", "yaw40", list(range(10)), {"random": 1}, 0)
    picks = {tuple(targets.choose_shapes(f"k{i}", "yaw40", list(range(10)), {"random": 1}, 0)) for i in range(60)}
    assert len(picks) >= 6  # spread over the shapes
    assert targets.choose_shapes("k", "v", [0, 1, 2], "all", 0) == [0, 1, 2]
    two = targets.choose_shapes("k", "v", list(range(10)), {"random": 2}, 5)
    assert len(set(two)) == 2
    r = render.Renderer.from_folder(tables_dir, render.RenderSettings(targets=[0, 40], shapes="all",
                                                                       aligned=False))
    assert r.shapes == [0, 1]


@pytest.mark.parametrize("widened", [0, 1])
def test_best_fitting_shape_renders_every_view(scene, tables_dir, widened):
    """shapes: {best: 1} renders every view of an item with the one shape whose camera fits its
    landmarks best: here the shape whose landmarks are not widened by 25 %."""
    tables = render.load_tables(tables_dir)
    for t in tables:
        if t.shape_index == widened:
            t.landmarks3d = t.landmarks3d * np.array([1.25, 1.0, 1.0], np.float32)
    r = render.Renderer(tables, render.RenderSettings(targets=[0, 22, 40], shapes={"best": 1}, aligned=False))
    img, lm = photo(scene, 10.0)
    out = r.render(img, lm, "k")
    assert [v.shape for v in out.views] == [1 - widened] * 3
    picked = render.renderer.best_fitting_shapes([0, 1], lambda s: r.fitter.fit(lm, s, r.intrinsics(240, 240)), 1)
    assert picked == [1 - widened]


def test_best_fitting_shapes_skips_refused_fits():
    from facesynth.errors import ConfigError, ItemError

    errors = {0: 0.05, 1: None, 2: 0.02, 3: 0.08}

    def fit(s):
        if errors[s] is None:
            raise ItemError("bad_pose_fit", "too far off")
        return camera.Camera(K=np.eye(3), R=np.eye(3), t=np.zeros(3), error=errors[s])

    assert render.renderer.best_fitting_shapes([0, 1, 2, 3], fit, 2) == [0, 2]
    with pytest.raises(ItemError):
        render.renderer.best_fitting_shapes([1], fit, 1)
    assert render.RenderSettings(shapes={"best": 2}).shapes == {"best": 2}
    for bad in ({"best": 0}, {"best": 1, "random": 1}, {"worst": 1}):
        with pytest.raises(ConfigError):
            render.RenderSettings(shapes=bad)


def test_output_size_crop_and_aligned(scene, tables_dir):
    s = render.RenderSettings(targets=[0], size=160, crop=0.8, aligned_size=112, symmetry=False)
    r = render.Renderer.from_folder(tables_dir, s)
    img, lm = photo(scene, 0.0)
    out = r.render(img, lm, "k")
    assert [v.image.shape for v in out.views] == [(160, 160, 3), (112, 112, 3)]


def _grainy_photo(scene, size: int, seed: int = 0):
    """`photo` with sensor grain (per-pixel noise, sigma 40 grey levels)."""
    img, lm = photo(scene, 10.0, size=size)
    noise = np.random.default_rng(seed).normal(0.0, 40.0, img.shape)
    return np.clip(img + noise, 0, 255).astype(np.uint8), lm


def _grain(view: np.ndarray, region: np.ndarray) -> float:
    """std of the view's detail finer than 2 px over the pixels of `region` (bool (H, W))."""
    v = view.astype(np.float32)
    return float((v - cv2.GaussianBlur(v, (0, 0), 2.0))[region].std())


def test_a_photo_finer_than_the_views_is_reduced_once_before_sampling(scene, tables_dir):
    """A 720 px photo shows the head at ~2.9 photo px per view px: it is averaged down to one
    (render.max_input_scale), so the views carry its colours but not its grain as speckle; the
    views are those of the same photo reduced beforehand; a photo at the views' scale is untouched."""
    s = dict(targets=[0, 40], aligned=False, symmetry=False)
    as_is = render.Renderer.from_folder(tables_dir, render.RenderSettings(**s, max_input_scale=None))
    default = render.Renderer.from_folder(tables_dir, render.RenderSettings(**s))
    img, lm = _grainy_photo(scene, 720)
    out = default.render(img, lm, "fine")
    assert 0.3 < out.input_scale < 0.4 and out.image_size[0] == round(720 * out.input_scale)
    small, lm_small = render.source.reduce_photo(img, lm, out.input_scale)
    before = as_is.render(small, lm_small, "fine")
    assert before.input_scale == 1.0
    for a, b in zip(out.views, before.views):
        assert a.view == b.view and np.array_equal(a.image, b.image)
    sharp = as_is.render(img, lm, "fine")
    for a, b in zip(out.views, sharp.views):
        face = default.tables[a.table_pose][a.shape].region == REGION_FACE
        assert _grain(a.image, face) < 0.5 * _grain(b.image, face), a.view
        assert abs(float(a.image[face].mean()) - float(b.image[face].mean())) < 3.0  # the same colours
    assert abs(out.camera.yaw - sharp.camera.yaw) < 0.5
    # an absolute focal length is reduced with the photo: the same pose
    fixed = render.Renderer.from_folder(tables_dir, render.RenderSettings(**s, focal_px=3.0 * 720))
    fo = fixed.render(img, lm, "fine")
    assert fo.input_scale < 0.4 and abs(fo.camera.yaw - sharp.camera.yaw) < 0.5
    img, lm = _grainy_photo(scene, 240)
    a, b = default.render(img, lm, "k"), as_is.render(img, lm, "k")
    assert a.input_scale == 1.0 and all(np.array_equal(x.image, y.image) for x, y in zip(a.views, b.views))


# --------------------------------------------------------------------------- the job

def test_files_writer_index_and_preview(photos, tables_dir, tmp_path):
    d, ph = photos
    man = write_manifest(tmp_path / "m.csv", [{"path": f"synth/{n}.png"} for n in ph])
    out = tmp_path / "out"
    cfg = config(man, tables_dir, out, d / "lm", root=d / "images",
                 overrides=["render.targets=[0, 40]", "render.shapes=all"], preview=3)
    res = render.run(cfg, progress=False)
    assert res["done"] == 5 and res["failed"] == 0
    rows = check_outputs(out, 5, views_per_item=2 * 2 + 1)
    for r in rows:
        p = out / r["path"]
        assert p.is_file() and p.parent == out / "synth" and p.name == f"{r['key'].split('/')[-1]}__{r['view']}.jpg"
    by_key = {r["key"]: r for r in rows}
    assert by_key["synth/left30"]["flipped"] == "1" and by_key["synth/right30"]["flipped"] == "0"
    assert abs(float(by_key["synth/left30"]["input_yaw"]) - 30) < 3  # after the flip
    assert {r["view"] for r in rows if r["key"] == "synth/right30"} == \
        {"yaw00_s00", "yaw00_s01", "yaw40_s00", "yaw40_s01", "aligned"}
    assert {r["view"] for r in rows if r["key"] == "synth/left30"} == \
        {"yaw00_s00", "yaw00_s01", "yawm40_s00", "yawm40_s01", "aligned"}  # mirrored back: turned its way
    assert {float(r["target_yaw"]) for r in rows if r["key"] == "synth/left30" and r["target_yaw"]} == {0.0, -40.0}
    assert set(rows[0]) == set(render.INDEX_COLUMNS)
    assert {r["context"] for r in rows if r["view"] != "aligned"} == {"head+background"}
    assert {r["context"] for r in rows if r["view"] == "aligned"} == {""}
    sheet = cv2.imread(str(out / "preview.png"))
    assert sheet is not None and sheet.shape[0] > 3 * 128
    assert (out / "index-00000.csv").exists() and not list(out.rglob(".tmp-*"))


def test_the_job_records_which_photos_it_reduced(scene, tables_dir, tmp_path):
    img, lm = _grainy_photo(scene, 720)
    (tmp_path / "images").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "fine.png"), img)
    pts.write_points(tmp_path / "lm" / "fine.pts", lm, "pts", base=1)
    small, lm_small = _grainy_photo(scene, 240)
    cv2.imwrite(str(tmp_path / "images" / "plain.png"), small)
    pts.write_points(tmp_path / "lm" / "plain.pts", lm_small, "pts", base=1)
    man = write_manifest(tmp_path / "m.csv", [{"path": "fine.png"}, {"path": "plain.png"}])
    out = tmp_path / "out"
    res = render.run(config(man, tables_dir, out, tmp_path / "lm", root=tmp_path / "images",
                            overrides=["render.targets=[0]"]), progress=False)
    assert res["done"] == 2 and res["input_reduced"] == 1 and "1 photos finer than the views" in res["text"]
    records = {r["key"]: r for r in map(json.loads, (out / "shards" / "shard-00000.journal.jsonl").read_text().splitlines())}
    assert 0.3 < records["fine"]["input_reduced"] < 0.4 and "input_reduced" not in records["plain"]
    assert records["fine"]["image_size"] == [720, 720]  # the photo's own size


def test_tar_writer_members_decode_and_match_index(photos, tables_dir, tmp_path):
    d, ph = photos
    man = write_manifest(tmp_path / "m.csv", [{"path": f"synth/{n}.png"} for n in ph])
    out = tmp_path / "out"
    cfg = config(man, tables_dir, out, d / "lm", root=d / "images",
                 overrides=["render.writer=tar", "render.format=png"])
    res = render.run(cfg, progress=False)
    assert res["done"] == 5
    tars = sorted(out.glob("render-*.tar"))
    assert [t.name for t in tars] == ["render-00000.tar"] and not list(out.glob("*.partial"))
    with tarfile.open(tars[0]) as tf:
        names = tf.getnames()
        samples = {}
        for m in tf.getmembers():
            key, ext = m.name.split(".", 1)  # WebDataset grouping: key up to the first dot
            samples.setdefault(key, {})[ext] = tf.extractfile(m).read()
    assert len(samples) == 5
    for key, s in samples.items():
        meta = json.loads(s.pop("json"))
        assert meta["key"] == key and {v["file"] for v in meta["views"]} == set(s)
        for blob in s.values():
            assert decode_image(blob).shape == (224, 224, 3)
    rows = check_outputs(out, 5)
    assert {r["path"].split(":", 1)[1] for r in rows} == {n for n in names if not n.endswith(".json")}


@pytest.mark.parametrize("writer", ["files", "tar"])
def test_one_reader_for_every_output(photos, tables_dir, tmp_path, writer):
    """render.outputs is the one reader of the format: an output folder's rows (read_index), the
    views by key over folders (read_render_index, what the features stage reads), and the bytes
    or image of any row's path (OutputReader, relative to the folder, which it never leaves, or
    absolute); a missing tar member is an ItemError the features stage counts per view."""
    from facesynth.errors import ItemError
    from facesynth.render.outputs import OutputReader, read_index, read_render_index

    d, ph = photos
    man = write_manifest(tmp_path / "m.csv", [{"path": f"synth/{n}.png"} for n in ph])
    out = tmp_path / "out"
    render.run(config(man, tables_dir, out, d / "lm", root=d / "images",
                      overrides=[f"render.writer={writer}", "render.targets=[0, 40]"]), progress=False)
    rows = read_index(out)
    index = read_render_index(out)
    assert sum(len(v) for v in index.by_key.values()) == len(rows) == len(index)
    with OutputReader(out) as rel, OutputReader() as absolute:
        for r in rows:
            loc = dict(index.by_key[r["key"]])[r["view"]]
            assert rel.read(r["path"]) == absolute.read(loc)
            assert np.array_equal(rel.read_image(r["path"]), decode_image(rel.read(r["path"])))
        if writer == "tar":
            with pytest.raises(ItemError) as e:
                absolute.read_image(loc.rsplit(":", 1)[0] + ":no/such__member.jpg")
            assert e.value.code == "missing_file"
        with pytest.raises(FileNotFoundError):  # ../ is neutralised: never the manifest beside out/
            rel.read("../m.csv")


@pytest.mark.parametrize("writer", ["files", "tar"])
def test_hostile_keys_stay_inside_out(photos, tables_dir, tmp_path, writer):
    d, ph = photos
    img = str(ph["frontal"][0])
    lm_file = str(d / "lm" / "synth" / "frontal.pts")
    hostile = ["../../escaped", "/etc/evil", "a/../../../b", "..", "x\\..\\..\\y", "ok/normal"]
    rows = [{"path": img, "key": k, "subject": s, "landmarks": lm_file}
            for k, s in zip(hostile, ["../up", "/abs", "..", "", "..\\..", "fine"])]
    box = tmp_path / "box"
    box.mkdir()
    man = write_manifest(box / "m.csv", rows)
    out = box / "out"
    cfg = config(man, tables_dir, out, None, overrides=[f"render.writer={writer}", "render.targets=[0]"])
    res = render.run(cfg, progress=False)
    assert res["done"] == len(hostile)
    outside = [p for p in box.rglob("*") if p != out and out not in p.parents and p.name != "m.csv"]
    assert outside == []
    assert not list(Path("/etc").glob("evil*"))
    rows = check_outputs(out, len(hostile))
    for r in rows:
        if writer == "files":
            assert out.resolve() in (out / r["path"]).resolve().parents


def test_bad_items_are_recorded_and_the_rest_render(photos, tables_dir, tmp_path):
    d, ph = photos
    (tmp_path / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 this is not a jpeg")
    (tmp_path / "empty.png").write_bytes(b"")
    scrambled = ph["right30"][1][np.random.default_rng(0).permutation(68)]
    pts.write_points(tmp_path / "scrambled.pts", scrambled, "pts", base=1)
    good = [{"path": str(ph[n][0]), "key": f"good/{n}", "landmarks": str(d / "lm" / "synth" / f"{n}.pts")}
            for n in ("frontal", "right30", "left30")]
    rows = good + [
        {"path": str(ph["frontal"][0]), "key": "bad/no_landmarks", "landmarks": ""},
        {"path": str(ph["right30"][0]), "key": "bad/bad_fit", "landmarks": str(tmp_path / "scrambled.pts")},
        {"path": str(tmp_path / "broken.jpg"), "key": "bad/unreadable", "landmarks": str(d / "lm" / "synth" / "frontal.pts")},
        {"path": str(tmp_path / "empty.png"), "key": "bad/empty", "landmarks": str(d / "lm" / "synth" / "frontal.pts")},
        {"path": str(tmp_path / "missing.jpg"), "key": "bad/missing", "landmarks": str(d / "lm" / "synth" / "frontal.pts")},
    ]
    man = write_manifest(tmp_path / "m.csv", rows)
    out = tmp_path / "out"
    res = render.run(config(man, tables_dir, out, None, overrides=["render.targets=[0]"],
                            run={"max_failure_rate": 1.0}), progress=False)
    assert res["done"] == 3 and res["failed"] == 5
    assert res["failure_counts"] == {"no_landmarks": 1, "bad_pose_fit": 1, "unreadable_image": 1,
                                     "empty_file": 1, "missing_file": 1}
    done = json.loads((out / "shards" / "shard-00000.done.json").read_text())
    codes = {f["key"]: f["code"] for f in done["failures"]}
    assert codes["bad/bad_fit"] == "bad_pose_fit" and codes["bad/no_landmarks"] == "no_landmarks"
    check_outputs(out, 3)


def test_landmarks_folder_lookup_and_missing_keys(photos, tables_dir, tmp_path):
    """io.landmarks resolves keys through the memory-mapped index; a key it lacks fails as
    no_landmarks."""
    d, ph = photos
    extra = tmp_path / "images" / "synth" / "nolm.png"
    extra.parent.mkdir(parents=True)
    extra.write_bytes(ph["frontal"][0].read_bytes())
    man = write_manifest(tmp_path / "m.csv", [{"path": str(ph["frontal"][0]), "key": "synth/frontal"},
                                              {"path": str(extra), "key": "synth/nolm"}])
    out = tmp_path / "out"
    res = render.run(config(man, tables_dir, out, d / "lm", overrides=["render.targets=[0]"],
                            run={"max_failure_rate": 1.0}), progress=False)
    assert res["done"] == 1 and res["failure_counts"] == {"no_landmarks": 1}


# --------------------------------------------------------------------------- real photos

@pytest.fixture(scope="module")
def lfw_job(tmp_path_factory):
    """12 LFW View 1 images with dlib landmarks (.pts), or skip."""
    lfw = Path(os.environ.get("FACESYNTH_SHARED", ROOT.parent / "shared")) / "faces" / "lfw-view1" / "images"
    if not lfw.exists():
        pytest.skip(f"LFW View 1 not found at {lfw}")
    import dlib
    import face_recognition_models as frm

    det = dlib.get_frontal_face_detector()
    pred = dlib.shape_predictor(frm.pose_predictor_model_location())
    d = tmp_path_factory.mktemp("lfw")
    found = []
    for p in sorted(lfw.glob("*/*.jpg"))[::40]:
        rgb = cv2.imread(str(p))[:, :, ::-1].copy()
        faces = det(rgb, 1)
        if not faces:
            continue
        s = pred(rgb, max(faces, key=lambda r: r.area()))
        lm = np.array([(q.x, q.y) for q in s.parts()], np.float32)
        key = f"{p.parent.name}/{p.stem}"
        pts.write_points(d / "lm" / f"{key}.pts", lm, "pts", base=1)
        found.append((p, key))
        if len(found) == 12:
            break
    return d, found


def _resume_job(lfw_job, tables_dir, tmp_path, writer: str, copies: int):
    d, found = lfw_job
    rows = [{"path": str(p), "key": f"{k}#{c}", "subject": k.split("/")[0],
             "landmarks": str(d / "lm" / f"{k}.pts")} for c in range(copies) for p, k in found]
    man = write_manifest(tmp_path / "m.csv", rows)
    out = tmp_path / "out"
    cfg = config(man, tables_dir, out, None, overrides=[f"render.writer={writer}", "render.targets=[0, 40, 75]"])
    cfg_path = tmp_path / "cfg.json"
    cfg_path.write_text(json.dumps(cfg))
    code = ("import json, sys; from facesynth import render; "
            f"render.run(json.load(open({str(cfg_path)!r})), progress=False)")
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen([sys.executable, "-c", code], env=env, cwd=str(tmp_path))
    journal = out / "shards" / "shard-00000.journal.jsonl"
    t0 = time.time()
    n = 0
    while time.time() - t0 < 90 and proc.poll() is None:
        n = len(journal.read_bytes().splitlines()) if journal.exists() else 0
        if n >= 25:
            break
        time.sleep(0.02)
    assert proc.poll() is None, "the job finished before it could be killed: make it longer"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert n >= 25 and not (out / "shards" / "shard-00000.done.json").exists()
    res = render.run(cfg, progress=False)
    assert res["skipped"] >= 25 and res["done"] + res["skipped"] == len(rows) and res["failed"] == 0
    rows_out = check_outputs(out, len(rows), views_per_item=4)
    keys = [json.loads(line)["key"] for line in journal.read_text().splitlines()]
    assert sorted(set(keys)) == sorted(keys)  # no item done twice
    return out, rows_out


def test_kill_and_resume_tar(lfw_job, tables_dir, tmp_path):
    out, rows = _resume_job(lfw_job, tables_dir, tmp_path, "tar", copies=15)
    assert not list(out.glob("*.partial"))
    with tarfile.open(out / "render-00000.tar") as tf:
        names = tf.getnames()
    assert len(names) == len(set(names)) == len(rows) + 180  # every view + one json per item


def test_kill_and_resume_files(lfw_job, tables_dir, tmp_path):
    out, rows = _resume_job(lfw_job, tables_dir, tmp_path, "files", copies=15)
    files = [p for p in out.rglob("*.jpg")]
    assert len(files) == len(rows) and not list(out.rglob(".tmp-*"))


def test_real_photos_render_sensibly(lfw_job, tables_dir):
    """On real faces the pose fit is good and the frontal view keeps the face where the table
    puts it (the eye regions are darker than the cheeks below them)."""
    d, found = lfw_job
    r = render.Renderer.from_folder(tables_dir, render.RenderSettings(targets=[0], aligned=False, symmetry=False))
    errors = []
    for p, k in found:
        lm = pts.read_points(d / "lm" / f"{k}.pts")
        img = cv2.imread(str(p))
        out = r.render(img, lm, k)
        errors.append(out.camera.error)
        assert out.views[0].image.shape == (224, 224, 3)
    assert np.median(errors) < 0.08


def test_config_errors_before_any_work(photos, tables_dir, tmp_path):
    from facesynth.errors import ConfigError

    d, ph = photos
    man = write_manifest(tmp_path / "m.csv", [{"path": str(ph["frontal"][0]), "key": "synth/frontal"}])
    out = tmp_path / "out"
    with pytest.raises(ConfigError, match="not among the baked"):
        render.run(config(man, tables_dir, out, d / "lm", overrides=["render.targets=[30]"]), progress=False)
    with pytest.raises(ConfigError, match="no such folder"):
        render.run(config(man, tmp_path / "nope", out, d / "lm"), progress=False)
    with pytest.raises(ConfigError, match="no landmarks"):
        render.run(config(man, tables_dir, out, None), progress=False)
    with pytest.raises(ConfigError):
        config(man, tables_dir, out, d / "lm", overrides=["render.shapes={random: 0}"])
    assert not (out / "shards").exists()


def test_index_point_columns_format_and_parse_back():
    """The index's landmark column: 0.1 px per point, an empty entry for a point with any
    coordinate unknown (NaN or inf), read back to the same points; the visibility column one
    0/1 character a point."""
    from facesynth.render.outputs import format_points, format_visible, parse_points, parse_visible

    p = np.array([[1.04, 2.06], [np.nan, 3.0], [-0.04, 1e4 + 0.25], [np.inf, np.nan], [5.0, -7.5]], np.float32)
    text = format_points(p)
    assert text == "1.0 2.1;;-0.0 10000.2;;5.0 -7.5"
    back = parse_points(text)
    assert np.isnan(back[[1, 3]]).all()
    np.testing.assert_allclose(back[[0, 2, 4]], np.round(p[[0, 2, 4]], 1), atol=0.051)
    assert format_points(p[[0, 4]]) == "1.0 2.1;5.0 -7.5" and format_points(np.zeros((0, 2))) == ""
    vis = np.array([True, False, False, True])
    assert format_visible(vis) == "1001" and (parse_visible("1001") == vis).all()


@pytest.mark.parametrize("writer", ["files", "tar"])
def test_views_record_their_landmarks(photos, tables_dir, tmp_path, writer):
    """Every view's index row (and, with tar, its JSON) says where it shows the 68 points: a
    rendered view the table's 3D landmarks projected with the table's camera (resized and
    cropped as the view is), visible as the table says; the aligned view the photo's landmarks
    moved by its in-plane transform (un-mirrored with the photo)."""
    from facesynth import ibug
    from facesynth.render.aligned import reference_points, similarity_transform
    from facesynth.render.outputs import parse_points, parse_visible, read_render_index
    from facesynth.tables import REGION_FACE, LookupTable

    d, ph = photos
    man = write_manifest(tmp_path / "m.csv", [{"path": f"synth/{n}.png"} for n in ph])
    out = tmp_path / "out"
    size, crop = 160, 0.9
    cfg = config(man, tables_dir, out, d / "lm", root=d / "images",
                 overrides=["render.targets=[0, 40]", f"render.size={size}", f"render.crop={crop}",
                            f"render.writer={writer}", "render.aligned_size=112"])
    assert render.run(cfg, progress=False)["done"] == 5
    tables = {(t.shape_index, round(t.yaw)): t for t in map(LookupTable.load, tables_dir.glob("*.npz"))}
    rows = render.read_index(out)
    for r in rows:
        pts_, vis = parse_points(r["landmarks"]), parse_visible(r["visible"])
        assert pts_.shape == (68, 2) and vis.shape == (68,)
        if r["view"] == "aligned":
            # the photo's points moved by the view's similarity (fitted on the flipped photo's points
            # when the item was flipped, the view then mirrored back)
            lm = ph[r["key"].split("/")[-1]][1]
            flipped = r["flipped"] == "1"
            src = ibug.flip_landmarks(lm, 240) if flipped else lm.astype(np.float64)
            ok = np.asarray(ibug.INNER_FACE)
            A = similarity_transform(src[ok].astype(np.float64), reference_points(112)[ok])
            want = src.astype(np.float64) @ A[:, :2].T + A[:, 2]
            want = ibug.flip_landmarks(want, 112) if flipped else want
            np.testing.assert_allclose(pts_, want, atol=0.06)
            assert vis.all()
            continue
        yaw = float(r["target_yaw"])
        t = tables[(int(r["shape"]), abs(round(yaw)))]
        p = camera.Camera(K=t.K, R=t.R, t=t.t).project(t.landmarks3d.astype(np.float64))
        h, w = t.U.shape[:2]
        cw, ch = int(round(w * crop)), int(round(h * crop))
        p = (p - ((w - cw) // 2, (h - ch) // 2) + 0.5) * (size / cw) - 0.5
        known = np.isfinite(t.landmarks3d).all(1)
        want_vis = t.landmarks_visible & known
        if r["flipped"] == "1":  # the view mirrored back (render.mirror_back): its points are mirrored too
            assert yaw <= 0
            p, known, want_vis = ibug.flip_landmarks(p, size), known[ibug.FLIP_PERMUTATION], want_vis[ibug.FLIP_PERMUTATION]
        np.testing.assert_allclose(pts_[known], p[known], atol=0.06)  # index rounds to 0.1 px
        assert np.isnan(pts_[~known]).all()
        np.testing.assert_array_equal(vis, want_vis)
    if writer == "tar":
        with tarfile.open(next(out.glob("render-*.tar"))) as tf:
            metas = [json.loads(tf.extractfile(m).read()) for m in tf.getmembers() if m.name.endswith(".json")]
        by_row = {(r["key"], r["view"]): r for r in rows}
        for meta in metas:
            for v in meta["views"]:
                row = by_row[(meta["key"], v["view"])]
                assert len(v["landmarks"]) == 68 and v["visible"] == parse_visible(row["visible"]).tolist()
                got = np.array([[np.nan, np.nan] if q is None else q for q in v["landmarks"]], np.float64)
                np.testing.assert_allclose(got, parse_points(row["landmarks"]), atol=1e-4)
    idx = read_render_index(out)
    key = rows[0]["key"]
    pts_, vis = idx.landmarks(key, "yaw40_s00")
    assert pts_.shape == (68, 2) and vis.dtype == bool
    assert abs(idx.yaw(key, "yaw40_s00") - 40.0) < 1e-6 and np.isfinite(idx.yaw(key))


def test_bench_render_runs_every_variant_on_synthetic_tables(photos, tables_dir, capsys):
    """scripts/bench_render.py's render-only pass (every variant, the occlusion fill as the
    renderer's defaults have it) runs against the library's current signatures and reports a
    time for each; the figures themselves are the bench's, not a test's."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_render", ROOT / "scripts" / "bench_render.py")
    bench = importlib.util.module_from_spec(spec)
    sys.modules["bench_render"] = bench  # its dataclasses look their module up
    try:
        spec.loader.exec_module(bench)
    finally:
        sys.modules.pop("bench_render", None)
    _, out = photos
    data = [(name, p, lm) for name, (p, lm, _) in out.items()]
    bench.render_only(tables_dir, data, passes=2)
    text = capsys.readouterr().out
    for label in ("head+background, bicubic", "face only, bicubic", "frontal + soft symmetry, bicubic",
                  "head+background + destreak, bicubic"):
        assert f"{label}" in text and "per view: first pass median" in text, text
    assert text.count("per view: first pass median") >= 7 and text.count("best of 2: median") >= 7, text
    bench.large_photos(tables_dir, data, n=2, factors=(3,), rounds=1)
    text = capsys.readouterr().out
    assert "720x720: reduced" in text and "as is" in text, text

"""The feature stage on real LFW photos: one face geometry for every stage.

Real photos are aligned from the `facesynth landmarks` output (``io.landmarks``), photos it has
no landmarks for are found by the landmarks stage's detector chain, and rendered views are
aligned from the landmarks their render index records, with no detection.
"""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from facesynth import landmarks as L
from facesynth.config import defaults, load_config
from facesynth.embed import EMBED_SCHEMA, make_embedder
from facesynth.features import extract_features, load_features
from facesynth.imageio import read_image
from facesynth.manifest import read_manifest
from facesynth.render.outputs import INDEX_COLUMNS, format_points, format_visible
from facesynth.runner import RUN_SCHEMA

RUN = {"workers": 1, "quiet": True}


@pytest.fixture
def lfw_photos(lfw_dir, tmp_path) -> tuple[Path, list[str]]:
    """Four LFW photos and a blank image in a manifest; the landmarks stage run on three photos
    and the blank one (which it fails on)."""
    names = ["Abdullah_Gul/Abdullah_Gul_0013", "Abdullah_Gul/Abdullah_Gul_0014", "Zach_Safrin/Zach_Safrin_0001",
             "Aaron_Sorkin/Aaron_Sorkin_0001"]
    root = tmp_path / "photos"
    for n in names:
        (root / n).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(lfw_dir / "images" / f"{n}.jpg", root / f"{n}.jpg")
    (root / "blank").mkdir()
    cv2.imwrite(str(root / "blank" / "blank_0001.jpg"), np.full((250, 250, 3), 120, np.uint8))
    keys = names + ["blank/blank_0001"]
    (root / "all.csv").write_text("path\n" + "".join(f"{k}.jpg\n" for k in keys))
    (root / "some.csv").write_text("path\n" + "".join(f"{k}.jpg\n" for k in keys[:3] + keys[4:]))
    cfg = load_config({**RUN_SCHEMA, **L.SCHEMA}, overrides=[
        f"io.manifest={root / 'some.csv'}", f"io.out={tmp_path / 'lm'}", "run.workers=1", "run.quiet=true"])
    res = L.run(cfg, progress=False)
    assert res["done"] == 3 and res["failure_counts"] == {"no_face": 1}
    return root, keys


def _embed_cfg(**kw) -> dict:
    cfg = defaults(EMBED_SCHEMA)["embed"]
    cfg.update(kw)
    return cfg


def test_real_photos_align_from_landmarks_else_the_detector_chain(lfw_photos, tmp_path):
    root, keys = lfw_photos
    items = read_manifest(root / "all.csv")
    ext = extract_features(items, _embed_cfg(), tmp_path / "cache", RUN, landmarks=str(tmp_path / "lm"),
                           progress=False)
    fs = load_features(ext.cache)
    faces = dict(zip(fs.keys.tolist(), fs.faces.tolist()))
    # the three from the landmarks output; the one it never saw through the same detector chain;
    # the one it failed on is not detected again (the centred box)
    assert faces == {keys[0]: "landmarks", keys[1]: "landmarks", keys[2]: "landmarks", keys[3]: "dlib-hog",
                     keys[4]: "center"}
    store = L.open_landmarks(tmp_path / "lm")
    e = make_embedder(_embed_cfg())
    by_key = dict(zip(fs.keys.tolist(), fs.X))
    x, how = e.embed([read_image(root / f"{keys[0]}.jpg")], points=[store.get(keys[0])])
    np.testing.assert_allclose(by_key[keys[0]], x[0], atol=1e-5)
    # another landmarks source is another cache
    other = extract_features(items, _embed_cfg(), tmp_path / "cache", RUN, progress=False)
    assert other.cache != ext.cache
    assert dict(zip(*(load_features(other.cache).keys.tolist(), load_features(other.cache).faces.tolist())))[
        keys[0]] == "dlib-hog"


def test_rendered_views_align_from_their_recorded_landmarks(lfw_photos, tmp_path):
    """A "rendered view" that is the photo itself, with the photo's landmarks recorded in the index,
    embeds exactly as the photo aligned from those landmarks by dlib's 68-point chip (the default
    ``render_points: 68``), or with ``render_points: 5`` by the same 5 points as the photo; a view
    whose row records no landmarks (renders written before views recorded them) is searched for
    with HOG."""
    root, keys = lfw_photos
    store = L.open_landmarks(tmp_path / "lm")
    rdir = tmp_path / "renders"
    rows = []
    for k in keys[:2]:
        for view in ("yaw40_s00", "yaw75_s00"):
            rel = f"{k}__{view}.jpg"
            (rdir / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(root / f"{k}.jpg", rdir / rel)
            p = store.get(k)
            known = view == "yaw40_s00"
            rows.append({"key": k, "subject": k.split("/")[0], "view": view, "shape": 0,
                         "target_yaw": view[3:5], "target_pitch": 0, "target_roll": 0, "input_yaw": 3.0,
                         "input_pitch": 0, "input_roll": 0, "flipped": 0, "reprojection_error": 0.01,
                         "path": rel, "landmarks": format_points(p) if known else "",
                         "visible": format_visible(np.ones(68, bool)) if known else ""})
    with open(rdir / "index-00000.csv", "w", newline="") as f:
        w = csv.DictWriter(f, INDEX_COLUMNS)
        w.writeheader()
        w.writerows(rows)
    items = [it for it in read_manifest(root / "all.csv") if it.key in keys[:2]]
    e = make_embedder(_embed_cfg())
    for layout in (68, 5):
        ext = extract_features(items, _embed_cfg(render_points=layout), tmp_path / "cache", RUN,
                               views=("real", "renders"), render_dirs=[str(rdir)], landmarks=str(tmp_path / "lm"),
                               progress=False)
        fs = load_features(ext.cache)
        got = {(k, v): (f, x, y) for k, v, f, x, y in zip(fs.keys.tolist(), fs.views.tolist(), fs.faces.tolist(),
                                                          fs.X, fs.yaws.tolist())}
        for k in keys[:2]:
            assert got[(k, "yaw40_s00")][0] == "landmarks" and got[(k, "yaw75_s00")][0] == "hog"
            # the index holds the points to 0.1 px: the same chip as the photo's own points give
            photo = e.embed([read_image(root / f"{k}.jpg")], points=[store.get(k)], layout=layout)[0][0]
            np.testing.assert_allclose(got[(k, "yaw40_s00")][1], photo, atol=0.02)
            if layout == 5:
                np.testing.assert_allclose(got[(k, "yaw40_s00")][1], got[(k, "real")][1], atol=0.02)
            else:  # another chip than the photo's own (5 points), but the same face
                assert 0.0 < np.linalg.norm(got[(k, "yaw40_s00")][1] - got[(k, "real")][1]) < 0.3
            assert got[(k, "yaw40_s00")][2] == 40.0 and got[(k, "yaw75_s00")][2] == 75.0
            assert got[(k, "real")][2] == 3.0  # the photo's own pose, from the index


def test_a_face_the_gate_refused_is_aligned_by_the_detector_chain(umist_dir, tmp_path):
    """A profile the landmarks run refuses as unreliable_landmarks (its points cannot be rendered
    from: here dlib's frontal layout with ``predictor: dlib``) is still a face its detector chain
    found: the features align it from dlib's points on that face, not from the centred box; a
    photo the chain found no face in keeps the centred box."""
    root = tmp_path / "u"
    (root / "subject_01").mkdir(parents=True)
    shutil.copy(umist_dir / "subject_01" / "05.png", root / "subject_01" / "05.png")
    (root / "blank").mkdir()
    cv2.imwrite(str(root / "blank" / "blank_0001.png"), np.full((112, 92, 3), 120, np.uint8))
    (root / "m.csv").write_text("path\nsubject_01/05.png\nblank/blank_0001.png\n")
    cfg = load_config({**RUN_SCHEMA, **L.SCHEMA}, overrides=[
        f"io.manifest={root / 'm.csv'}", f"io.out={tmp_path / 'lm'}", "run.workers=1", "run.quiet=true",
        "landmarks.predictor=dlib", "run.max_failure_rate=1.0"])  # every item fails, as meant
    res = L.run(cfg, progress=False)
    assert res["done"] == 0 and res["failure_counts"] == {"unreliable_landmarks": 1, "no_face": 1}
    ext = extract_features(read_manifest(root / "m.csv"), _embed_cfg(), tmp_path / "cache", RUN,
                           landmarks=str(tmp_path / "lm"), progress=False)
    faces = dict(zip(*(load_features(ext.cache).keys.tolist(), load_features(ext.cache).faces.tolist())))
    assert faces["subject_01/05"].startswith("dlib-") and faces["blank/blank_0001"] == "center"


def test_a_profile_with_large_pose_landmarks_is_aligned_by_the_detector_chain(umist_dir, tmp_path):
    """The default landmarks run keeps a UMIST profile (its pose from BlazeFace's keypoints, its
    points the reference placed at that pose): a chip aligned on those points would zoom onto the
    near eye, so the features align it from dlib's points on the face the chain finds, like a
    refused face; a near-frontal face keeps its landmarks."""
    root = tmp_path / "u"
    (root / "subject_01").mkdir(parents=True)
    (root / "subject_08").mkdir(parents=True)
    shutil.copy(umist_dir / "subject_01" / "05.png", root / "subject_01" / "05.png")
    shutil.copy(umist_dir / "subject_08" / "19.png", root / "subject_08" / "19.png")
    (root / "m.csv").write_text("path\nsubject_01/05.png\nsubject_08/19.png\n")
    cfg = load_config({**RUN_SCHEMA, **L.SCHEMA}, overrides=[
        f"io.manifest={root / 'm.csv'}", f"io.out={tmp_path / 'lm'}", "run.workers=1", "run.quiet=true"])
    assert L.run(cfg, progress=False)["done"] == 2
    ext = extract_features(read_manifest(root / "m.csv"), _embed_cfg(), tmp_path / "cache", RUN,
                           landmarks=str(tmp_path / "lm"), progress=False)
    faces = dict(zip(*(load_features(ext.cache).keys.tolist(), load_features(ext.cache).faces.tolist())))
    assert faces["subject_01/05"].startswith("dlib-") and faces["subject_08/19"] == "landmarks"


def test_feature_cache_is_not_reused_for_renders_made_again(tmp_path):
    """The same render and landmarks folders written again (other tables or code) get a fresh
    feature cache; unchanged ones (a rerun with other variants, a resumed run) the same one."""
    import os

    from facesynth.features import cache_folder
    from facesynth.manifest import Item

    renders, lm = tmp_path / "renders", tmp_path / "lm"
    renders.mkdir()
    lm.mkdir()
    (renders / "index-00000.csv").write_text("key,view\na/a_1,yaw40_s00\n")
    (lm / "landmarks-00000.npz").write_bytes(b"x" * 10)
    items = [Item(key="a/a_1", path=tmp_path / "a.jpg", subject="a")]
    cfg = {"embedder": "dlib-resnet"}
    first = cache_folder(tmp_path / "c", cfg, items, [str(renders)], str(lm))
    assert cache_folder(tmp_path / "c", cfg, items, [str(renders)], str(lm)) == first
    st = (renders / "index-00000.csv").stat()
    os.utime(renders / "index-00000.csv", ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # rendered again
    again = cache_folder(tmp_path / "c", cfg, items, [str(renders)], str(lm))
    assert again != first
    st = (lm / "landmarks-00000.npz").stat()
    os.utime(lm / "landmarks-00000.npz", ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert cache_folder(tmp_path / "c", cfg, items, [str(renders)], str(lm)) not in (first, again)

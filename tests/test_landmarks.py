"""`facesynth landmarks`: accuracy on ground truth, detector chain, failures, odd inputs, resume."""

from __future__ import annotations

import csv
import json
import os
import signal
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from facesynth import imageio, pts, runner
from facesynth import landmarks as L
from facesynth.config import load_config
from facesynth.errors import ConfigError, ItemError
from facesynth.manifest import Item

ROOT = Path(__file__).resolve().parents[1]
GT_IMAGES = ("breakingbad.jpg", "einstein.jpg", "fsa_input_1.jpg", "lfpw_image_0010.png", "takeo.ppm")


@pytest.fixture(scope="module")
def models() -> L.Models:
    return L.Models()  # load the 100 MB predictor once for the whole module


def _rgb(path: Path) -> np.ndarray:
    return cv2.cvtColor(imageio.read_image(path), cv2.COLOR_BGR2RGB)


def _default(models, **section) -> L.FaceLandmarker:
    return L.FaceLandmarker.from_config(section, models=models)


def _lfw_images(lfw_dir: Path, n: int) -> list[Path]:
    return sorted((lfw_dir / "images").glob("*/*.jpg"))[:n]


# --------------------------------------------------------------------------- accuracy

def test_nme_on_ground_truth_with_default_chain(gt_dir, models):
    lm = _default(models)
    errs = {}
    for name in GT_IMAGES:
        truth = pts.read_points((gt_dir / name).with_suffix(".pts"), n_points=68)
        (face,) = lm.find(_rgb(gt_dir / name))  # select: largest
        assert face.points.shape == (68, 2) and face.points.dtype == np.float32
        errs[name] = L.nme(face.points, truth)
    assert max(errs.values()) < 0.1, errs
    assert np.mean(list(errs.values())) <= 0.06, errs


def test_face_selection_largest_center_all(gt_dir, models):
    rgb = _rgb(gt_dir / "breakingbad.jpg")  # two faces: Walter (right, larger box) and Jesse (centre)
    truth = pts.read_points(gt_dir / "breakingbad.pts")  # Walter
    everyone = _default(models, select="all").find(rgb)
    assert len(everyone) >= 2
    assert [f.face_index for f in everyone] == list(range(len(everyone)))
    areas = [f.box[2] * f.box[3] for f in everyone]
    assert areas == sorted(areas, reverse=True)
    (largest,) = _default(models, select="largest").find(rgb)
    (center,) = _default(models, select="center").find(rgb)
    assert L.nme(largest.points, truth) < 0.1
    assert L.nme(center.points, truth) > 1.0  # Jesse is nearer the image centre
    assert np.isfinite(largest.score) and largest.detector == "dlib-hog"
    assert L.face_key("a/b", 1, "all") == "a/b#face1" and L.face_key("a/b", 0, "largest") == "a/b"


def test_large_image_is_detected_downscaled_and_box_mapped_back(gt_dir, models):
    rgb = _rgb(gt_dir / "fsa_input_1.jpg")  # 230 x 230
    (small,) = L.detect_faces(rgb, L.DetectorSpec("dlib-hog", max_side=0), models)
    big = cv2.resize(rgb, None, fx=4, fy=4, interpolation=cv2.INTER_CUBIC)  # 920 x 920
    (mapped,) = L.detect_faces(big, L.DetectorSpec("dlib-hog", max_side=230), models)
    np.testing.assert_allclose(mapped.box, small.box * 4 + [1.5, 1.5, 0, 0], atol=4.0)
    lm = L.FaceLandmarker([L.DetectorSpec("dlib-hog", max_side=230)], models=models)
    (face,) = lm.find(big)
    truth = pts.read_points(gt_dir / "fsa_input_1.pts") * 4 + 1.5  # pixel centres scale about -0.5
    assert L.nme(face.points, truth) < 0.03


# --------------------------------------------------------------------------- detectors

def test_boxes_mode_uses_the_given_box(gt_dir, models):
    rgb = _rgb(gt_dir / "fsa_input_1.jpg")
    truth = pts.read_points(gt_dir / "fsa_input_1.pts")
    (hog,) = L.detect_faces(rgb, L.DetectorSpec("dlib-hog"), models)
    box = tuple(float(v) for v in hog.box)
    lm = L.FaceLandmarker([L.DetectorSpec("boxes")], models=models)
    (face,) = lm.find(rgb, box=box)
    np.testing.assert_allclose(face.box, box, atol=1e-3)
    assert face.detector == "boxes" and np.isnan(face.score)
    assert L.nme(face.points, truth) < 0.03
    shifted = (box[0] + 40, box[1] + 30, box[2], box[3])  # the predictor starts where it is told
    (moved,) = lm.find(rgb, box=shifted)
    np.testing.assert_allclose(moved.box, shifted, atol=1e-3)
    assert np.mean(moved.points - face.points, axis=0)[0] > 10
    scaled = L.FaceLandmarker([L.DetectorSpec("boxes")], box_scale=1.5, models=models).find(rgb, box=box)[0]
    np.testing.assert_allclose(scaled.box[2:], np.array(box[2:]) * 1.5, atol=1e-3)
    with pytest.raises(ItemError) as e:
        lm.find(rgb, box=None)  # no manifest box and no fallback
    assert e.value.code == "no_face"
    with pytest.raises(ItemError) as e:
        lm.find(rgb, box=(0, 0, 0, 10))
    assert e.value.code == "bad_box"
    chained = L.FaceLandmarker([L.DetectorSpec("boxes"), L.DetectorSpec("dlib-hog")], models=models)
    assert chained.find(rgb, box=None)[0].detector == "dlib-hog"


def test_umist_profile_falls_back_to_cnn_or_records_no_face(umist_dir, models):
    rgb = _rgb(umist_dir / "subject_01" / "03.png")  # 92 x 112 gray profile: HOG finds nothing
    hog_only = L.FaceLandmarker([L.DetectorSpec("dlib-hog"), L.DetectorSpec("dlib-hog", upsample=1)],
                                models=models)
    with pytest.raises(ItemError) as e:
        hog_only.find(rgb)
    assert e.value.code == "no_face" and "dlib-hog, dlib-hog+up1" in e.value.message
    (face,) = _default(models, pose_model="none").find(rgb)
    assert face.detector == "dlib-cnn"
    x, y, w, h = face.box
    assert 0 <= x + w / 2 <= 92 and 0 <= y + h / 2 <= 112
    assert (np.abs(face.points - [x + w / 2, y + h / 2]) < max(w, h)).all()  # points around the box
    try:  # with the pose model: a turned pose, or refused with the reason (never dlib's frontal layout)
        (face,) = _default(models).find(rgb)
        assert abs(face.pose.yaw) >= 45 and face.predictor in ("facemesh", "blazeface")
    except ItemError as e:
        assert e.code == "unreliable_landmarks" and "yaw" in e.message


def test_blazeface_step_finds_a_profile_every_dlib_detector_misses(umist_dir, models, facemesh_mirror):
    """UMIST subject 19, image 1 (a full profile filling the 92 x 112 photo): dlib's HOG and CNN
    at the photo's size find nothing; a chain's last step, BlazeFace on the padded photo, finds
    it, and its keypoints read the face turned (the default chain's upsampled CNN step finds it
    before)."""
    rgb = _rgb(umist_dir / "subject_19" / "01.png")
    dlib_only = L.FaceLandmarker(L.parse_chain({"fallback": [{"detector": "dlib-hog", "upsample": 1},
                                                             {"detector": "dlib-cnn", "max_side": 640}]}),
                                 models=models, rules=L.LandmarksSettings(pose_model="none"))
    with pytest.raises(ItemError, match="no_face"):
        dlib_only.find(rgb)
    (face,) = _default(models, fallback=[{"detector": "dlib-hog", "upsample": 1}, {"detector": "dlib-cnn", "max_side": 640},
                                         {"detector": "blazeface", "threshold": 0.6}]).find(rgb)
    assert face.detector == "blazeface" and face.pose.source == "keypoints" and abs(face.pose.yaw) >= 60
    assert face.predictor == "blazeface" and 20 <= face.box[2] <= 92
    (face,) = _default(models).find(rgb)  # the default chain's upsampled CNN step finds it first
    assert face.detector == "dlib-cnn+up1" and abs(face.pose.yaw) >= 60


def test_small_faces_are_found_by_the_upsampled_cnn_step(umist_dir, models, facemesh_mirror):
    """UMIST's full profiles at the start of a sweep (faces of 60-80 px in 92 x 112 photos): dlib's
    CNN at the photo's size and BlazeFace find nothing; the chain's CNN step upsampled once finds
    them. Subject 14's reads its turn and is kept; subject 1's, whose pose nothing can measure,
    fails with that reason instead of `no_face`."""
    without = [{"detector": "dlib-hog", "upsample": 1}, {"detector": "dlib-cnn", "max_side": 640},
               {"detector": "blazeface", "threshold": 0.6}]
    for s in (1, 14):
        rgb = _rgb(umist_dir / f"subject_{s:02d}" / "01.png")
        with pytest.raises(ItemError, match="no_face"):
            _default(models, fallback=without).find(rgb)
    (face,) = _default(models).find(_rgb(umist_dir / "subject_14" / "01.png"))
    assert face.detector == "dlib-cnn+up1" and abs(face.pose.yaw) >= 60
    with pytest.raises(ItemError) as e:
        _default(models).find(_rgb(umist_dir / "subject_01" / "01.png"))
    assert e.value.code == "unreliable_landmarks" and "dlib-cnn+up1" in e.value.message


def test_center_box_is_an_honest_last_resort(umist_dir, models):
    rgb = _rgb(umist_dir / "subject_01" / "01.png")  # full profile: no detector of this chain
    with pytest.raises(ItemError) as e:
        _default(models, fallback=["dlib-cnn"]).find(rgb)
    assert e.value.code == "no_face"
    lm = _default(models, fallback=["dlib-cnn", "center-box"], center_box_size=0.5, pose_model="none")
    (face,) = lm.find(rgb)
    assert face.detector == "center-box" and np.isnan(face.score)
    np.testing.assert_allclose(face.box, [23, 33, 46, 46])


def test_file_mode_imports_points(tmp_path, gt_dir, models):
    lm = L.FaceLandmarker([L.DetectorSpec("file")], models=models)
    truth = pts.read_points(gt_dir / "einstein.pts")
    (face,) = lm.find(None, image_size=(817, 1024), landmarks_file=gt_dir / "einstein.pts")
    np.testing.assert_array_equal(face.points, truth)
    assert face.detector == "file"
    np.testing.assert_allclose(face.box[:2], truth.min(0))
    f = pts.write_points(tmp_path / "one.txt", truth, "xy", base=1)  # x y rows, but 1-based
    zero = L.FaceLandmarker([L.DetectorSpec("file")], file_base=0, models=models)
    one = L.FaceLandmarker([L.DetectorSpec("file")], file_base=1, models=models)
    np.testing.assert_allclose(zero.find(None, (817, 1024), landmarks_file=f)[0].points, truth + 1, atol=1e-5)
    np.testing.assert_allclose(one.find(None, (817, 1024), landmarks_file=f)[0].points, truth, atol=1e-5)
    with pytest.raises(ItemError) as e:
        lm.find(None, (817, 1024), landmarks_file=None)
    assert e.value.code == "no_landmarks"
    with pytest.raises(ItemError) as e:
        lm.find(None, (817, 1024), landmarks_file=tmp_path / "missing.pts")
    assert e.value.code == "missing_file"


def test_too_small_images_and_faces(lfw_dir, models):
    with pytest.raises(ItemError) as e:
        _default(models).find(np.zeros((20, 30, 3), np.uint8))
    assert e.value.code == "too_small" and "20" in e.value.message
    rgb = _rgb(_lfw_images(lfw_dir, 1)[0])
    with pytest.raises(ItemError) as e:
        _default(models, min_face_size=200, fallback=[]).find(rgb)
    assert e.value.code == "too_small"


def test_chain_config_is_validated_before_work():
    chain = L.parse_chain({"detector": "dlib-hog", "upsample": 1, "detect_max_side": 500,
                           "fallback": ["dlib-cnn", {"detector": "dlib-hog", "upsample": 2, "threshold": -0.2}]})
    assert [s.label for s in chain] == ["dlib-hog+up1", "dlib-cnn", "dlib-hog+up2"]
    assert chain[1].max_side == 500 and chain[2].threshold == -0.2
    for bad, needle in ((["haar"], "unknown detector"), ([{"detector": "dlib-cnn", "size": 3}], "unknown keys"),
                        ([{"upsample": 1}], "'detector'"), ([{"detector": "dlib-hog", "upsample": 9}], "0..4")):
        with pytest.raises(ConfigError) as e:
            L.parse_chain({"fallback": bad})
        assert needle in str(e.value)
    schema = {**runner.RUN_SCHEMA, **L.SCHEMA}
    cfg = load_config(schema, overrides=["io.manifest=m.csv", "io.out=o", "landmarks.fallback=[dlib-cnn]"])
    assert cfg["landmarks"]["fallback"] == ["dlib-cnn"] and cfg["landmarks"]["detector"] == "dlib-hog"
    with pytest.raises(ConfigError) as e:
        load_config(schema, overrides=["io.manifest=m.csv", "io.out=o", "landmarks.fallback=[nope]"])
    assert "landmarks.fallback" in str(e.value) and "unknown detector 'nope'" in str(e.value)


def test_default_config_file_matches_schema():
    cfg = load_config({**runner.RUN_SCHEMA, **L.SCHEMA}, ROOT / "configs" / "landmarks.yaml",
                      overrides=["io.manifest=m.csv", "io.out=o"])
    defaults = {k: f.default for k, f in L.SCHEMA["landmarks"].items()}
    assert cfg["landmarks"] == defaults
    text = (ROOT / "configs" / "landmarks.yaml").read_text()
    assert all(f"  {k}:" in text for k in defaults)


# --------------------------------------------------------------------------- the stage on odd inputs

def _huge_png(path: Path, side: int = 30000) -> Path:
    """A valid side x side 1-bit black PNG (~100 KB on disk, 900 Mpixel decoded)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    row = b"\x00" * (1 + (side + 7) // 8)
    z = zlib.compressobj(9)
    body = b"".join(z.compress(row) for _ in range(side)) + z.flush()
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", side, side, 1, 0, 0, 0, 0))
                     + chunk(b"IDAT", body) + chunk(b"IEND", b""))
    return path


def _odd_inputs(folder: Path, src: Path) -> dict[str, Path]:
    """Variants of one LFW face (gray, RGBA, 16-bit, CMYK, EXIF-rotated) and broken files."""
    folder.mkdir(parents=True, exist_ok=True)
    im = Image.open(src).convert("RGB")
    out = {}
    out["gray"] = folder / "gray.png"
    im.convert("L").save(out["gray"])
    out["rgba"] = folder / "rgba.png"
    rgba = im.convert("RGBA")
    rgba.putalpha(255)
    rgba.save(out["rgba"])
    out["sixteen"] = folder / "sixteen.png"
    cv2.imwrite(str(out["sixteen"]), np.asarray(im)[:, :, ::-1].astype(np.uint16) * 257)
    out["cmyk"] = folder / "cmyk.jpg"
    im.convert("CMYK").save(out["cmyk"])
    out["exif"] = folder / "exif.jpg"  # stored turned 90 deg, EXIF orientation 6 turns it upright, 250 x 200
    exif = Image.Exif()
    exif[0x0112] = 6
    im.crop((0, 25, 250, 225)).transpose(Image.Transpose.ROTATE_90).save(out["exif"], exif=exif, quality=95)
    out["corrupt"] = folder / "corrupt.jpg"
    out["corrupt"].write_bytes(src.read_bytes()[:400] + os.urandom(3000))
    out["empty"] = folder / "empty.jpg"
    out["empty"].write_bytes(b"")
    out["text"] = folder / "notes.png"
    out["text"].write_text("this is not an image\n")
    out["huge"] = _huge_png(folder / "huge.png")
    out["missing"] = folder / "missing.jpg"
    return out


def _items(paths: dict[str, Path]) -> list[Item]:
    return [Item(key=k, path=p, subject="s") for k, p in paths.items()]


def test_stage_converts_odd_inputs_and_records_failures(tmp_path, lfw_dir):
    src = _lfw_images(lfw_dir, 1)[0]
    paths = {"lfw/a": src, **{f"lfw/b{i}": p for i, p in enumerate(_lfw_images(lfw_dir, 4)[1:])},
             **_odd_inputs(tmp_path / "in", src)}
    cfg = {"io": {"export": "pts"}, "landmarks": {}}
    out = tmp_path / "out"
    summary = runner.run_job(L.LandmarkStage(cfg), _items(paths), out, {"workers": 1, "quiet": True}, progress=False)
    failures = {f["key"]: f["code"] for f in summary.failures}
    assert failures == {"corrupt": "unreadable_image", "empty": "empty_file", "text": "unreadable_image",
                        "huge": "too_large", "missing": "missing_file"}
    assert summary.done == len(paths) - len(failures)
    store = L.open_landmarks(out)
    assert len(store) == summary.done and sorted(store.keys()) == sorted(set(paths) - set(failures))
    ref = store.get("lfw/a")
    for k in ("gray", "rgba", "sixteen", "cmyk"):
        assert np.abs(store.get(k) - ref).mean() < 2.0, k
        assert store.record(k)["image_size"] == [250, 250]
    rec = store.record("exif")
    assert rec["image_size"] == [250, 200]  # upright after EXIF orientation
    assert np.abs(store.get("exif") - (ref - [0, 25])).mean() < 2.5
    assert store.failure("huge")["code"] == "too_large" and "image.max_pixels" in store.failure("huge")["message"]
    assert store.failure("lfw/a") is None
    r = store.record("lfw/a")
    assert r["detector"] == "dlib-hog" and r["score"] > 0 and r["path"] == str(src) and len(r["box"]) == 4
    exported = L.open_landmarks(out / "pts")  # <out>/pts/<key>.pts, 1-based 300-W
    assert sorted(exported.keys()) == sorted(store.keys())
    np.testing.assert_allclose(exported.get("lfw/a"), ref, atol=1e-5)
    assert (out / "pts" / "lfw" / "a.pts").read_text().startswith("version: 1\nn_points: 68\n{\n")
    with np.load(out / "landmarks-00000.npz", allow_pickle=False) as z:  # no pickle needed
        assert z["points"].shape == (summary.done, 68, 2) and z["points"].dtype == np.float32
        assert set(z.files) >= {"key", "points", "box", "score", "detector", "image_size"}


def test_select_all_entries_keys_and_hostile_keys(tmp_path, gt_dir):
    items = [Item("../../escape/bb", gt_dir / "breakingbad.jpg", "s"), Item("/etc/takeo", gt_dir / "takeo.ppm", "s")]
    out = tmp_path / "out"
    cfg = {"io": {"export": "pts"}, "landmarks": {"select": "all"}}
    summary = runner.run_job(L.LandmarkStage(cfg), items, out, {"workers": 1, "quiet": True}, progress=False)
    assert summary.done == 2
    store = L.open_landmarks(out)
    faces = store.faces("../../escape/bb")
    assert len(faces) >= 2 and faces[0] == "../../escape/bb#face0"
    assert store.record(faces[1])["face_index"] == 1 and store.record(faces[1])["n_faces"] == len(faces)
    written = [p for p in tmp_path.rglob("*.pts")]
    assert written and all(out / "pts" in p.parents for p in written)
    assert len(written) == len(store)


def test_file_stage_reads_manifest_landmarks_without_decoding(tmp_path, gt_dir):
    manifest = tmp_path / "m.csv"
    with open(manifest, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["path", "key", "landmarks"])
        w.writerow([gt_dir / "einstein.jpg", "e", gt_dir / "einstein.pts"])
        w.writerow([gt_dir / "fsa_input_1.jpg", "f", gt_dir / "fsa_input_1.pts"])
        w.writerow([gt_dir / "takeo.ppm", "t", ""])
    cfg = load_config({**runner.RUN_SCHEMA, **L.SCHEMA}, overrides=[
        f"io.manifest={manifest}", f"io.out={tmp_path / 'out'}", "landmarks.detector=file",
        "landmarks.fallback=[]", "run.workers=1", "run.quiet=true"])
    res = L.run(cfg, progress=False)
    assert res["done"] == 2 and res["failure_counts"] == {"no_landmarks": 1}
    store = L.open_landmarks(tmp_path / "out")
    np.testing.assert_array_equal(store.get("e"), pts.read_points(gt_dir / "einstein.pts"))
    assert store.record("e")["image_size"] == [817, 1024] and store.record("e")["detector"] == "file"
    np.testing.assert_array_equal(store.get("f")[0], [59, 104])


# --------------------------------------------------------------------------- kill and resume

def _journal_lines(out: Path) -> int:
    return sum(len(p.read_bytes().splitlines()) for p in (out / "shards").glob("*.journal.jsonl"))


def test_killed_cli_run_resumes(tmp_path, lfw_dir):
    images = _lfw_images(lfw_dir, 120)
    manifest = tmp_path / "m.txt"
    manifest.write_text("\n".join(str(p) for p in images) + "\n")
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "facesynth.cli", "landmarks", "--manifest", str(manifest),
           "--root", str(lfw_dir / "images"), "--out", str(out), "--workers", "2", "--shard-size", "30",
           "--export", "pts", "--quiet"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.time() + 90
        while _journal_lines(out) < 40 and time.time() < deadline and proc.poll() is None:
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the CLI and its worker processes, mid-run
        proc.wait()
    before = _journal_lines(out)
    done_before = sorted(p.name for p in (out / "shards").glob("*.done.json"))
    assert 0 < before < len(images), "the run was not killed mid-way"
    assert len(done_before) < 4
    first_done = {p: (out / "shards" / p).stat().st_mtime_ns for p in done_before}

    again = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=180)
    assert again.returncode == 0, again.stderr
    skipped = int(again.stdout.split(" skipped")[0].split(",")[-1].split()[0])
    assert skipped >= before - 3  # journaled items (and finished shards) were not redone
    for p, mtime in first_done.items():
        assert (out / "shards" / p).stat().st_mtime_ns == mtime
    store = L.open_landmarks(out)
    want = {str(p.relative_to(lfw_dir / "images").with_suffix("")) for p in images}
    fails = store.failures()
    assert set(store.keys()) | set(fails) == want and len(store) + len(fails) == len(want)
    assert len(store) >= 118
    for sh in (out / "shards").glob("*.journal.jsonl"):
        keys = [json.loads(line)["key"] for line in sh.read_text().splitlines()]
        assert len(keys) == len(set(keys))  # every item journaled exactly once
    assert not list(out.rglob(".tmp-*")) and not list((out / "shards").glob("tmp-*"))
    exported = L.open_landmarks(out / "pts")
    assert sorted(exported.keys()) == sorted(store.keys())


def test_weak_false_positive_is_not_selected(models):
    """Mirrored astronaut (the demo sample): HOG also fires weakly on the shoulder patch, which is
    larger than the face; `largest` must still pick the face."""
    from facesynth.demo import sample_images
    from facesynth.imageio import decode_image, encode_image

    bgr = decode_image(encode_image(sample_images()["astronaut_mirrored"], "jpg", 95))  # as the demo writes it
    rgb = np.ascontiguousarray(bgr[:, :, ::-1])
    everyone = _default(models, select="all", pose_model="none").find(rgb)
    (face,) = _default(models, select="largest").find(rgb)
    assert len(everyone) >= 2
    assert len(_default(models, select="all").find(rgb)) < len(everyone)  # the pose model refuses the patch
    best = max(everyone, key=lambda f: f.score)
    assert face.score == best.score
    cx = face.box[0] + face.box[2] / 2
    assert 200 < cx < 350 and face.box[1] < 200  # the face, up near the top, not the patch below

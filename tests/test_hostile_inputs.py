"""Inputs a hostile run found (issue 16): FIFOs, devices, huge headers, odd file names, root
spellings, bad landmark files, colliding keys, degenerate points, file contents in messages."""

from __future__ import annotations

import io
import json
import os
import pickle
import subprocess
import sys
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

import realjob
from facesynth import imageio, pts
from facesynth.cli import main
from facesynth.errors import ItemError
from facesynth.manifest import Item, read_manifest, write_manifest


def _code(fn, *a, **k) -> str:
    with pytest.raises(ItemError) as e:
        fn(*a, **k)
    return e.value.code


# --------------------------------------------------------------------------- files that are not files

def test_a_fifo_is_refused_without_waiting_for_a_writer(tmp_path):
    fifo = tmp_path / "photo.jpg"
    os.mkfifo(fifo)
    got = {}
    t = threading.Thread(target=lambda: got.update(code=_code(imageio.read_image, fifo)), daemon=True)
    t.start()
    t.join(10)
    if t.is_alive():  # unblock the reader (the old behaviour) before failing
        fd = os.open(fifo, os.O_WRONLY | os.O_NONBLOCK)
        os.close(fd)
        t.join(5)
    assert got.get("code") == "not_a_file"


def test_a_symlink_to_a_device_is_refused_before_reading(tmp_path):
    """A symlink to /dev/zero was read until memory ran out: here in a child with 1 GB of
    address space, so the old behaviour fails the test instead of the machine."""
    link = tmp_path / "endless.jpg"
    link.symlink_to("/dev/zero")
    code = ("import resource, sys; resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30));"
            "from facesynth.imageio import read_image; from facesynth.errors import ItemError\n"
            "try:\n read_image(sys.argv[1])\nexcept ItemError as e:\n print(e.code)")
    r = subprocess.run([sys.executable, "-c", code, str(link)], capture_output=True, text=True, timeout=60,
                       env=realjob.env(tmp_path / "cache"))
    assert r.stdout.strip() == "not_a_file", r.stderr[-500:]
    assert _code(imageio.read_image, tmp_path) == "not_a_file"  # a folder


def test_symlink_loops_and_missing_files_have_their_own_codes(tmp_path):
    (tmp_path / "a.jpg").symlink_to(tmp_path / "b.jpg")
    (tmp_path / "b.jpg").symlink_to(tmp_path / "a.jpg")
    assert _code(imageio.read_image, tmp_path / "a.jpg") == "symlink_loop"
    assert _code(imageio.read_image, tmp_path / "none" / "x.jpg") == "missing_file"


def test_file_size_is_checked_before_reading(tmp_path):
    p = tmp_path / "big.png"
    p.write_bytes(imageio.encode_image(np.zeros((600, 600, 3), np.uint8), "png") + b"\0" * (2 << 20))
    with pytest.raises(ItemError) as e:
        imageio.read_image(p, max_bytes=1 << 20)
    assert e.value.code == "too_large" and "bytes" in e.value.message


def _hdr(width: int, height: int) -> bytes:
    # a valid Radiance header declaring width x height, and a few bytes of pixel data
    return b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n" + f"-Y {height} +X {width}\n".encode() + b"\x02\x02" * 64


@pytest.mark.parametrize("fmt", ["hdr", "pam", "pfm"])
def test_pixel_count_is_checked_before_decoding_for_formats_pillow_cannot_size(fmt):
    """A 7.7 MB HDR declaring 121 MP decoded to 1.8 GB: its header is read like any other."""
    data = {"hdr": _hdr(3000, 3000),
            "pam": b"P7\nWIDTH 3000\nHEIGHT 3000\nDEPTH 3\nMAXVAL 255\nTUPLTYPE RGB\nENDHDR\n" + b"\0" * 1000,
            "pfm": b"PF\n3000 3000\n-1.0\n" + b"\0" * 1000}[fmt]
    with pytest.raises(ItemError) as e:
        imageio.decode_image(data, f"x.{fmt}", max_pixels=1_000_000)
    assert e.value.code == "too_large" and "3000x3000" in e.value.message
    for ext in (".hdr", ".pam", ".pfm"):  # real files of these formats still decode
        img = np.random.default_rng(0).random((30, 40, 3), np.float32) if ext != ".pam" else \
            np.full((30, 40, 3), 90, np.uint8)
        ok, buf = cv2.imencode(ext, img)
        assert ok and imageio.decode_image(buf.tobytes(), ext).shape == (30, 40, 3)


@pytest.mark.parametrize("ext", [".jpg", ".png"])
def test_huge_photos_are_decoded_reduced_in_full_image_coordinates(ext):
    """A 99 MP photo took 2.95 GB: above image.max_decode_pixels it is decoded at 1/2, 1/4 or
    1/8 size (JPEG: while decoding), and coordinates map back to the full image."""
    w, h = 4800, 3600  # 17.3 MP
    img = np.full((h, w, 3), 40, np.uint8)
    dots = np.array([[1000.0, 700.0], [3333.0, 2500.0], [4500.5, 3100.5]])
    for x, y in dots:
        cv2.circle(img, (int(round(x)), int(round(y))), 24, (255, 255, 255), -1, cv2.LINE_AA)
    ok, buf = cv2.imencode(ext, img, [cv2.IMWRITE_JPEG_QUALITY, 95] if ext == ".jpg" else [])
    photo = imageio.decode_image_scaled(buf.tobytes(), "big" + ext, max_decode_pixels=6_000_000)
    assert photo.size == (w, h) and photo.image.shape == (h // 2, w // 2, 3) and photo.reduced
    gray = photo.image[:, :, 0].astype(np.float64)
    for x, y in dots:  # each dot's centroid in the reduced image, mapped back
        cx, cy = photo.to_decoded(np.array([[x, y]]))[0]
        y0, x0 = int(cy) - 20, int(cx) - 20
        win = gray[y0:y0 + 41, x0:x0 + 41] - 40
        yy, xx = np.mgrid[y0:y0 + 41, x0:x0 + 41]
        found = photo.to_full(np.array([[(win * xx).sum() / win.sum(), (win * yy).sum() / win.sum()]]))[0]
        assert np.abs(found - (x, y)).max() < 1.0
    full = imageio.decode_image_scaled(buf.tobytes(), "big" + ext, max_decode_pixels=None)
    assert full.image.shape == (h, w, 3) and not full.reduced


# --------------------------------------------------------------------------- manifests

def test_file_names_holding_unicode_line_breaks_stay_one_item(tmp_path):
    names = ["a\u2028b.jpg", "c\x0cd.jpg", "e\x85f.jpg", "g\x1dh.jpg"]
    (tmp_path / "m.txt").write_text("".join(f"s/{n}\r\n" for n in names), encoding="utf-8")
    items = read_manifest(tmp_path / "m.txt")
    assert [it.path.name for it in items] == names and [it.row for it in items] == [1, 2, 3, 4]
    (tmp_path / "m.csv").write_text("path,subject\n" + "".join(f"s/{n},x\n" for n in names), encoding="utf-8")
    assert [it.path.name for it in read_manifest(tmp_path / "m.csv")] == names


def test_keys_do_not_depend_on_how_the_root_is_spelled(tmp_path, monkeypatch):
    data = tmp_path / "data"
    (data / "A").mkdir(parents=True)
    (tmp_path / "other").mkdir()
    (data / "A" / "1.jpg").write_bytes(b"x")
    (tmp_path / "other" / "x.jpg").write_bytes(b"x")
    (data / "A" / "2.jpg").symlink_to(tmp_path / "other" / "x.jpg")  # a symlinked image keeps its name
    (tmp_path / "link").symlink_to(data)
    (tmp_path / "rel.txt").write_text("A/1.jpg\nA/2.jpg\n")
    monkeypatch.chdir(tmp_path)
    for root in ("data", "./data", str(data), "link", str(tmp_path / "link") + "/"):
        assert [it.key for it in read_manifest(tmp_path / "rel.txt", root)] == ["A/1", "A/2"], root
    for spelled in (data, tmp_path / "link"):  # absolute paths under either spelling of the root
        (tmp_path / "abs.txt").write_text(f"{spelled}/A/1.jpg\n{spelled}/A/2.jpg\n")
        for root in ("data", "link", str(data)):
            assert [it.key for it in read_manifest(tmp_path / "abs.txt", root)] == ["A/1", "A/2"], (spelled, root)


# --------------------------------------------------------------------------- stages on real data

@pytest.fixture(scope="module")
def small_job(tmp_path_factory):
    """12 LFW images, their landmarks (a real landmarks run, exported as .pts) and small tables."""
    d = tmp_path_factory.mktemp("small")
    cache = d / "cache"
    paths = realjob.lfw_images(12)
    manifest = realjob.write_list(paths, d / "images.txt")
    tables = realjob.bake_small(d / "tables", cache)
    lm = d / "lm"
    realjob.facesynth(["landmarks", "--manifest", str(manifest), "--out", str(lm), "--export", "pts",
                       "--workers", "1", "--quiet", "--num-shards", "3"], cache)
    return {"dir": d, "cache": cache, "paths": paths, "manifest": manifest, "tables": tables, "lm": lm,
            "keys": [it.key for it in read_manifest(manifest)]}


def _render(job, out, *args, check=True):
    return realjob.facesynth(["render", "--tables", str(job["tables"]), "--out", str(out), "--workers", "1",
                              "--quiet", *args], job["cache"], check=check)


def test_a_stray_file_in_a_landmarks_folder_fails_its_own_key_only(small_job, tmp_path):
    """One bad file in a --landmarks folder (a README.txt) refused the whole render (exit 2)."""
    lm = tmp_path / "pts"
    import shutil

    shutil.copytree(small_job["lm"] / "pts", lm)
    (lm / "README.txt").write_text("These landmarks were made by facesynth.\n")
    bad_key = small_job["keys"][3]
    (lm / f"{bad_key}.pts").write_text("version: 1\nn_points: 68\n{\n1 2\n}\n")
    r = _render(small_job, tmp_path / "out", "--manifest", str(small_job["manifest"]), "--landmarks", str(lm))
    fails = realjob.done_failures(tmp_path / "out")
    assert fails == {bad_key: "bad_landmarks"}, r.stdout
    assert len({k for k, _ in realjob.render_outputs(tmp_path / "out")}) == 11


def test_a_corrupt_landmarks_shard_fails_its_items_and_a_corrupt_file_is_exit_2(small_job, tmp_path):
    import shutil

    lm = tmp_path / "lm"
    shutil.copytree(small_job["lm"], lm)
    data = (lm / "landmarks-00001.npz").read_bytes()
    (lm / "landmarks-00001.npz").write_bytes(data[: len(data) // 2])  # truncated by a full disk, say
    r = _render(small_job, tmp_path / "out", "--manifest", str(small_job["manifest"]), "--landmarks", str(lm))
    fails = realjob.done_failures(tmp_path / "out")
    assert sorted(fails) == small_job["keys"][4:8] and set(fails.values()) == {"bad_landmarks"}, r.stdout
    r = _render(small_job, tmp_path / "out2", "--manifest", str(small_job["manifest"]), "--landmarks",
                str(lm / "landmarks-00001.npz"), check=False)
    assert r.returncode == 2 and "not a facesynth landmarks file" in r.stderr and "Traceback" not in r.stderr


def test_degenerate_points_and_file_contents_in_messages(small_job, tmp_path):
    """Degenerate points got the generic code `error`; the first line of /etc/passwd (given as
    a landmark file) was copied into done.json."""
    secret = tmp_path / "passwd"
    secret.write_text("root:x:0:0:root:/root:/bin/bash\ndaemon:x:1:1:daemon:/usr/sbin:/usr/sbin/nologin\n")
    flat = tmp_path / "flat.pts"
    pts.write_points(flat, np.full((68, 2), 100.0, np.float32))
    line = tmp_path / "line.pts"
    pts.write_points(line, np.stack([np.linspace(50, 150, 68), np.full(68, 120.0)], 1).astype(np.float32))
    items = [Item(k, small_job["paths"][i], "s", landmarks=f)
             for i, (k, f) in enumerate([("secret", secret), ("flat", flat), ("line", line)])]
    m = write_manifest(items, tmp_path / "m.csv")
    r = _render(small_job, tmp_path / "out", "--manifest", str(m), check=False)
    assert r.returncode == 3 and "all 3 items tried failed; most common: bad_landmarks (3)" in r.stderr, r.stderr
    assert realjob.done_failures(tmp_path / "out") == {"secret": "bad_landmarks", "flat": "bad_landmarks",
                                                       "line": "bad_landmarks"}
    text = (tmp_path / "out" / "shards" / "shard-00000.done.json").read_text()
    assert "root:x:0:0:root:/" not in text and "/bin/bash" not in text


def test_keys_that_collide_once_made_paths_are_refused_naming_the_rows(small_job, tmp_path):
    """`x` with subject Coll and `Coll/x` (and a:b with a_b) wrote the same files."""
    p = small_job["paths"]
    m = write_manifest([Item("x", p[0], "Coll"), Item("ok", p[1], "s"), Item("Coll/x", p[2], "Coll")], tmp_path / "m.csv")
    r = _render(small_job, tmp_path / "out", "--manifest", str(m), "--landmarks", str(small_job["lm"]), check=False)
    assert r.returncode == 2 and "'x' (line 2) and 'Coll/x' (line 4)" in r.stderr, r.stderr
    m = write_manifest([Item("a:b", p[0], "s"), Item("a_b", p[1], "s")], tmp_path / "m2.csv")
    r = realjob.facesynth(["landmarks", "--manifest", str(m), "--out", str(tmp_path / "lm"), "--export", "pts",
                           "--quiet", "--workers", "1"], small_job["cache"], check=False)
    assert r.returncode == 2 and "'a:b' (line 2) and 'a_b' (line 3)" in r.stderr, r.stderr


def test_a_refused_resume_leaves_the_recorded_config(small_job, tmp_path):
    """Resumed with --set render.size=128 --set render.format=png, a job mixed JPEGs at 224 px
    and PNGs at 128 px (exit 0); a refused run must not overwrite config.resolved.yaml."""
    out = tmp_path / "out"
    args = ["--manifest", str(small_job["manifest"]), "--landmarks", str(small_job["lm"]), "--num-shards", "2"]
    _render(small_job, out, *args, "--shard-index", "0")
    before = (out / "config.resolved.yaml").read_bytes()
    r = _render(small_job, out, *args, "--shard-index", "1", "--set", "render.size=128", "--set",
                "render.format=png", check=False)
    assert r.returncode == 2 and "render.format \"jpg\" -> \"png\"" in r.stderr and "render.size null -> 128" in r.stderr
    assert (out / "config.resolved.yaml").read_bytes() == before
    import shutil

    tables = tmp_path / "tables"  # the tables baked again in place, with other settings
    shutil.copytree(small_job["tables"], tables)
    index = json.loads((tables / "index.json").read_text())
    (tables / "index.json").write_text(json.dumps({**index, "config_hash": "another bake"}))
    r = realjob.facesynth(["render", "--tables", str(tables), "--out", str(out), "--workers", "1", "--quiet", *args,
                           "--shard-index", "1"], small_job["cache"], check=False)
    assert r.returncode == 2 and "tables.index_sha256" in r.stderr and "io.tables" in r.stderr
    _render(small_job, out, *args, "--shard-index", "1", "--preview", "2")  # io.preview changes no output
    outputs = realjob.render_outputs(out)
    assert len({k for k, _ in outputs}) == 12 and all(k[1] and v[:3] == b"\xff\xd8\xff" for k, v in outputs.items())


def test_landmark_stage_reaches_workers_without_its_models():
    """The stage with its loaded dlib models (95 MB) was pickled down the spawn pipe."""
    from facesynth import landmarks as L

    stage = L.LandmarkStage({"landmarks": {}, "io": {}})
    stage.setup_worker()
    assert stage._landmarker is not None
    assert len(pickle.dumps(stage)) < 64 << 10


def test_bake_takes_the_run_options_of_every_command(tmp_path, sfm_env):
    out = tmp_path / "tables"
    args = ["bake", "--out", str(out), *realjob.SMALL_BAKE]
    r = CliRunner().invoke(main, [*args, "--quiet", "--log-json"])
    assert r.exit_code == 0, r.output
    mtimes = {p.name: p.stat().st_mtime_ns for p in out.glob("*.npz")}
    r = CliRunner().invoke(main, [*args, "--workers", "2", "--overwrite", "--quiet", "--shard-size", "5"])
    assert r.exit_code == 0, r.output
    assert "run.workers, run.shard_size has no effect here" in r.output
    assert all(p.stat().st_mtime_ns != mtimes[p.name] for p in out.glob("*.npz"))  # --overwrite baked again


def test_retry_failed_after_done_appends_to_a_finished_tar_shard(small_job, tmp_path):
    """--retry-failed once a shard has its done.json (it did nothing): the retried item lands in
    the shard's finished tar, every member once, the archive still valid."""
    import shutil
    import tarfile

    lm = tmp_path / "pts"
    shutil.copytree(small_job["lm"] / "pts", lm)
    late = small_job["keys"][5]
    (lm / f"{late}.pts").rename(tmp_path / "late.pts")  # its landmarks come later
    out = tmp_path / "out"
    args = ["--manifest", str(small_job["manifest"]), "--landmarks", str(lm), "--set", "render.writer=tar"]
    _render(small_job, out, *args)
    assert realjob.done_failures(out) == {late: "no_landmarks"}
    (tmp_path / "late.pts").rename(lm / f"{late}.pts")
    r = _render(small_job, out, *args, "--retry-failed")
    assert "1 done, 11 skipped" in r.stdout and realjob.done_failures(out) == {}
    outputs = realjob.render_outputs(out)
    assert len({k for k, _ in outputs}) == 12
    with tarfile.open(out / "render-00000.tar") as tf:
        names = tf.getnames()
    assert len(names) == len(set(names)) == len(outputs) + 12  # every view and one json per item


def test_both_stages_work_on_a_reduced_decode_in_full_image_coordinates(small_job, tmp_path):
    """A photo over image.max_decode_pixels is decoded reduced by `landmarks` and `render`: the
    landmarks found stay in full-image pixels, and render maps given full-image points onto the
    reduced decode (an LFW photo enlarged 2x and decoded at 1/2 renders like the photo itself)."""
    key = small_job["keys"][0]
    photo = cv2.imread(str(small_job["paths"][0]))
    h, w = photo.shape[:2]
    big = tmp_path / "big.jpg"
    cv2.imwrite(str(big), cv2.resize(photo, (2 * w, 2 * h), interpolation=cv2.INTER_CUBIC),
                [cv2.IMWRITE_JPEG_QUALITY, 98])
    small_pts = np.asarray(realjob.landmark_points(small_job["lm"])[key], np.float32)
    big_pts = tmp_path / "big.pts"
    pts.write_points(big_pts, (small_pts + 0.5) * 2 - 0.5)
    reduce = ["--set", f"image.max_decode_pixels={max(65536, w * h)}"]  # the 2x photo decodes at 1/2
    m = write_manifest([Item("big", big, "s", landmarks=big_pts)], tmp_path / "big.csv")
    realjob.facesynth(["landmarks", "--manifest", str(m), "--out", str(tmp_path / "lm"), "--quiet",
                       "--workers", "1", *reduce], small_job["cache"])
    found = realjob.landmark_points(tmp_path / "lm")["big"]
    assert np.abs(found - ((small_pts + 0.5) * 2 - 0.5)).mean() < 3.0  # full-image pixels, not decoded ones

    small_lm = small_job["lm"] / "pts" / f"{key}.pts"
    m_small = write_manifest([Item("small", small_job["paths"][0], "s", landmarks=small_lm)], tmp_path / "small.csv")
    _render(small_job, tmp_path / "r-big", "--manifest", str(m), *reduce, "--set", "render.targets=[0,22]")
    _render(small_job, tmp_path / "r-small", "--manifest", str(m_small), "--set", "render.targets=[0,22]")
    record = json.loads((tmp_path / "r-big" / "shards" / "shard-00000.journal.jsonl").read_text().splitlines()[0])
    assert record["image_size"] == [2 * w, 2 * h]
    from facesynth.render import read_index

    rows = {r["view"]: r for r in read_index(tmp_path / "r-big")}
    rows_small = {r["view"]: r for r in read_index(tmp_path / "r-small")}
    assert rows.keys() == rows_small.keys() and len(rows) == 3
    for view, r in rows.items():
        assert abs(float(r["input_yaw"]) - float(rows_small[view]["input_yaw"])) < 1.0
    outs = {k[1]: imageio.decode_image(v) for k, v in realjob.render_outputs(tmp_path / "r-big").items()}
    outs_small = {k[1]: imageio.decode_image(v) for k, v in realjob.render_outputs(tmp_path / "r-small").items()}
    for view, img in outs.items():
        assert np.abs(img.astype(np.float64) - outs_small[view]).mean() < 6.0, view

"""Real jobs for the cluster, chaos and hostile-input tests: LFW images, small SFM tables, the
command line run as users run it (a subprocess), and checks of a finished output folder."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from conftest import FACES, ROOT, SFM_MIRROR, need

# one generic shape, three yaws: a real bake in ~4 s
SMALL_BAKE = ["--set", "bake.shapes=1", "--set", "bake.poses=[[0,0,0],[22,0,0],[40,0,0]]",
              "--set", "bake.previews=false"]


def env(cache: Path) -> dict:
    """Environment of a facesynth subprocess: this tree first, the SFM mirror, a private cache."""
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT) + (os.pathsep + e["PYTHONPATH"] if e.get("PYTHONPATH") else "")
    e["FACESYNTH_MIRROR"] = str(SFM_MIRROR)
    e["FACESYNTH_CACHE"] = str(cache)
    e.pop("SLURM_ARRAY_TASK_ID", None)
    return e


def facesynth(args: list[str], cache: Path, timeout: float = 600, check: bool = True,
              **kw) -> subprocess.CompletedProcess:
    r = subprocess.run([sys.executable, "-m", "facesynth.cli", *args], capture_output=True, text=True,
                       timeout=timeout, env=env(cache), **kw)
    if check and r.returncode != 0:
        raise AssertionError(f"facesynth {' '.join(args[:1])} exited {r.returncode}:\n{r.stderr[-3000:]}")
    return r


def lfw_images(n: int) -> list[Path]:
    """The first `n` LFW View 1 images in name order (skips the test without ../shared)."""
    images = need(FACES / "lfw-view1" / "images", "LFW View 1")
    need(SFM_MIRROR / "sfm_shape_3448.bin", "Surrey Face Model mirror")
    paths = sorted(images.rglob("*.jpg"))[:n]
    assert len(paths) == n, f"LFW View 1 holds only {len(paths)} images"
    return paths


def write_list(paths: list[Path], manifest: Path) -> Path:
    manifest.write_text("".join(f"{p}\n" for p in paths))
    return manifest


_BAKED: dict[str, Path] = {}


def bake_small(out: Path, cache: Path) -> Path:
    """Small real tables in `out` (baked once per test session, then copied)."""
    if "tables" not in _BAKED:
        facesynth(["bake", "--out", str(out), *SMALL_BAKE], cache, timeout=300)
        _BAKED["tables"] = out
    elif _BAKED["tables"] != out:
        shutil.copytree(_BAKED["tables"], out)
    return out


def landmark_points(folder: Path) -> dict[str, np.ndarray]:
    """key -> (68, 2) points of a landmarks output folder."""
    from facesynth.landmarks import open_landmarks

    store = open_landmarks(folder)
    return {k: np.asarray(store.get(k)) for k in store.keys()}


def render_outputs(out: Path) -> dict[tuple[str, str], bytes]:
    """(key, view) -> bytes of every output a render folder's index lists; asserts each is listed
    once and decodes."""
    from facesynth import render
    from facesynth.imageio import decode_image

    rows = render.read_index(out)
    outputs = {}
    with render.OutputReader(out) as reader:
        for r in rows:
            k = (r["key"], r["view"])
            assert k not in outputs, f"{k} is listed twice"
            data = reader.read(r["path"])
            decode_image(data)
            outputs[k] = data
    return outputs


def done_failures(out: Path) -> dict[str, str]:
    """key -> failure code over every done.json of a job folder."""
    fails = {}
    for p in sorted((out / "shards").glob("shard-*.done.json")):
        for f in json.loads(p.read_text())["failures"]:
            fails[f["key"]] = f["code"]
    return fails


def journal_keys(out: Path) -> list[str]:
    keys = []
    for j in sorted((out / "shards").glob("shard-*.journal.jsonl")):
        keys += [json.loads(line)["key"] for line in j.read_text().splitlines() if line.strip()]
    return keys

"""scripts/pipeline.mk as the README shows it: no PAIRS needed, a relative DATA, any working
folder, and a manifest rebuilt (and the steps redone) when the image folder changes."""

from __future__ import annotations

import shutil
import subprocess
import sys

import pytest

import realjob
from conftest import ROOT

MAKEFILE = ROOT / "scripts" / "pipeline.mk"


@pytest.mark.skipif(shutil.which("make") is None, reason="GNU make is not installed")
def test_pipeline_runs_as_written_and_follows_the_image_folder(tmp_path):
    images = realjob.lfw_images(6)
    data = tmp_path / "faces"
    for p in images[:5]:
        (data / p.parent.name).mkdir(parents=True, exist_ok=True)
        shutil.copy(p, data / p.parent.name / p.name)
    small_bake = " ".join(f"'{a}'" if a.startswith("bake.") else a for a in realjob.SMALL_BAKE)
    cmd = ["make", "-f", str(MAKEFILE), "DATA=faces", "WORKERS=1", f"FACESYNTH={sys.executable} -m facesynth.cli",
           f"BAKE_ARGS={small_bake}"]
    env = realjob.env(tmp_path / "cache")

    def make() -> subprocess.CompletedProcess:
        r = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600, env=env)
        assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
        return r

    make()
    out = tmp_path / "pipeline-out"
    keys = {k for k, _ in realjob.render_outputs(out / "renders")} | set(realjob.done_failures(out / "renders"))
    assert keys == {f"{p.parent.name}/{p.stem}" for p in images[:5]}  # keys relative to DATA

    r = make()  # nothing changed: nothing redone
    assert "facesynth" not in r.stdout.replace(str(MAKEFILE), "")

    new = images[5]  # an image added to a folder (the top folder's mtime does not change)
    assert (data / new.parent.name).is_dir()
    shutil.copy(new, data / new.parent.name / new.name)
    r = make()
    assert "manifest: 6 images" in r.stdout
    keys = {k for k, _ in realjob.render_outputs(out / "renders")} | set(realjob.done_failures(out / "renders"))
    assert keys == {f"{p.parent.name}/{p.stem}" for p in images}
    assert len(realjob.journal_keys(out / "renders")) == 6

"""The README's first command: `facesynth demo` on the built-in sample (no photo in the repo)."""

from __future__ import annotations

import csv

import cv2
from click.testing import CliRunner

from facesynth.cli import main


def test_demo_runs_the_whole_pipeline(tmp_path, sfm_env, monkeypatch):
    """As the README runs it: a relative --out (the sample manifest's paths are relative to its
    own folder, which is where they resolve)."""
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "sample-out"
    r = CliRunner().invoke(main, ["demo", "--out", "sample-out", "--workers", "1"])
    assert r.exit_code == 0, r.output
    assert "4 done" in r.output and "0 failed" in r.output
    sheet = cv2.imread(str(out / "renders" / "preview.png"))
    assert sheet is not None and sheet.shape[0] > 200
    rows = []
    for p in sorted((out / "renders").glob("index-*.csv")):
        with open(p, newline="") as f:
            rows += list(csv.DictReader(f))
    assert {r["key"] for r in rows} == {"images/sample/astronaut", "images/sample/astronaut_mirrored",
                                       "images/sample/astronaut_rotated", "images/sample/astronaut_gray_small"}
    flipped = {r["key"]: r["flipped"] for r in rows}
    # the mirrored sample shows the other side of the same face as the original
    assert flipped["images/sample/astronaut"] != flipped["images/sample/astronaut_mirrored"]
    assert len(list((out / "tables").glob("*.npz"))) == 50


def test_a_demo_whose_samples_fail_says_so(tmp_path, sfm_env, monkeypatch):
    """A demo that renders nothing exits non-zero naming the reason, instead of pointing at a
    contact sheet that was never written."""
    import facesynth.demo as demo

    monkeypatch.setattr(demo.render, "run", lambda cfg: {"failed": 4, "total": 4,
                                                         "failure_counts": {"missing_file": 4}, "text": ""})
    monkeypatch.setattr(demo.bake, "run", lambda cfg: None)
    monkeypatch.setattr(demo.landmarks, "run", lambda cfg: None)
    r = CliRunner().invoke(main, ["demo", "--out", str(tmp_path / "o")])
    assert r.exit_code == 3, r.output
    assert "4 of the 4 sample photos failed" in r.output and "missing_file" in r.output

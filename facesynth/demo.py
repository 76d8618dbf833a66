"""``facesynth demo``: the whole pipeline on a built-in sample face.

The sample is not a photo stored in this repo: it is scikit-image's ``data.astronaut()``
(a public-domain NASA portrait shipped with that PyPI package), written out at run time with
a few variations (mirrored, rotated in-plane, grayscale, smaller) so flips and pose choice show.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from . import bake, landmarks, render
from .config import load_config
from .errors import JobError
from .io import atomic_write_bytes
from .imageio import encode_image
from .manifest import write_manifest
from .runner import RUN_SCHEMA


def sample_images() -> dict[str, np.ndarray]:
    """Name -> uint8 BGR image of the built-in sample set."""
    from skimage import data

    rgb = data.astronaut()
    bgr = np.ascontiguousarray(rgb[:, :, ::-1])
    h, w = bgr.shape[:2]
    rot = cv2.warpAffine(bgr, cv2.getRotationMatrix2D((w / 2, h / 2), 12, 1.0), (w, h),
                         borderMode=cv2.BORDER_REFLECT)
    gray = cv2.cvtColor(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)
    return {"astronaut": bgr, "astronaut_mirrored": bgr[:, ::-1].copy(), "astronaut_rotated": rot,
            "astronaut_gray_small": cv2.resize(gray, (w // 2, h // 2), interpolation=cv2.INTER_AREA)}


def write_sample(folder: Path) -> Path:
    """Write the sample images under ``folder/images/sample/`` and a manifest; returns its path."""
    paths = []
    for name, img in sample_images().items():
        p = folder / "images" / "sample" / f"{name}.jpg"
        atomic_write_bytes(p, encode_image(img, "jpg", 95))
        paths.append(p)
    return write_manifest(paths, folder / "manifest.csv")


def run_demo(out: Path, workers: int | None = None) -> dict:
    """Bake default tables, detect landmarks, render and write a contact sheet under `out`."""
    out = Path(out)
    manifest = write_sample(out)
    run = {"workers": workers, "quiet": False} if workers else {"quiet": False}
    tables = out / "tables"
    bake.run(load_config(bake.SCHEMA, extra={"io": {"out": str(tables)}}))
    lm_out = out / "landmarks"
    landmarks.run(load_config({**RUN_SCHEMA, **landmarks.SCHEMA},
                              extra={"io": {"manifest": str(manifest), "out": str(lm_out)}, "run": run}))
    r_out = out / "renders"
    res = render.run(load_config({**RUN_SCHEMA, **render.SCHEMA}, extra={
        "io": {"manifest": str(manifest), "landmarks": str(lm_out), "tables": str(tables),
               "out": str(r_out), "preview": 4}, "run": run}))
    failed = res.get("failed", 0)
    if failed:  # a demo that renders nothing must not look like one that worked
        reasons = ", ".join(f"{c} ({k})" for c, k in (res.get("failure_counts") or {}).items())
        raise JobError(f"demo: {failed} of the {res.get('total', failed)} sample photos failed to render "
                       f"({reasons}); see {r_out}/shards/*.journal.jsonl")
    sheet = r_out / "preview.png"
    text = (f"{res.get('text', '')}\n\nsample inputs: {manifest.parent / 'images'}\n"
            f"tables: {tables}\nlandmarks: {lm_out}\nrenders: {r_out}\n"
            f"contact sheet: {sheet}")
    return {"text": text, "out": str(out)}

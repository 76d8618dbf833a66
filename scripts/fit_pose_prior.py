#!/usr/bin/env python
"""Fit facesynth/landmarks/data/pose_prior.npz: the image-based yaw prior of the landmarks stage.

Training data are facesynth's own renders: LFW View 1 photos of the DevTrain people (the
renders-as-ground-truth bench uses DevTest people) rendered by facesynth to yaws 0..90 (tables
baked by this script unless --tables is given), each view's face box found by the default
detector chain (dlib-hog, dlib-hog+up1, dlib-cnn) as at run time, crops jittered in position,
scale and roll, and mirrored (negated yaw). Ridge regression from HOG features to yaw; prints
the held-out (by person) error per yaw.

    FACESYNTH_MIRROR=../shared/models-src python scripts/fit_pose_prior.py [--photos 300] [--tables T]
"""

from __future__ import annotations

import argparse
import os
import random
import subprocess
import sys
import tempfile
import zlib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from facesynth import imageio  # noqa: E402
from facesynth.errors import ItemError  # noqa: E402
from facesynth.landmarks import prior as PR  # noqa: E402
from facesynth.landmarks.detectors import detect_faces, parse_chain  # noqa: E402
from facesynth.landmarks.models import Models, predict_landmarks  # noqa: E402
from facesynth.landmarks.schema import LandmarksSettings  # noqa: E402

YAWS = (0, 15, 30, 45, 60, 75, 90)
JITTER = 6       # jittered crops per view (plus the plain one), each also mirrored
RIDGE = 3.0


def bake_tables(out: Path) -> None:
    poses = "[" + ",".join(f"[{y},0,0]" for y in YAWS) + "]"
    subprocess.run([sys.executable, "-m", "facesynth.cli", "bake", "--config", str(ROOT / "configs" / "bake.yaml"),
                    "--out", str(out), "--set", "bake.shapes=5", "--set", f"bake.poses={poses}",
                    "--set", "bake.previews=false"], check=True)


def people(lfw: Path, split: str) -> list[str]:
    return [line.split("\t")[0] for line in (lfw / f"people{split}.txt").read_text().splitlines()[1:]]


def chain_box(rgb: np.ndarray, chain, models: Models):
    for spec in chain:
        faces = detect_faces(rgb, spec, models)
        if faces:
            return max(faces, key=lambda f: float(f.box[2] * f.box[3])).box
    return None


def rendered_views(files: list[Path], tables: Path, models: Models):
    """(person, yaw, rgb view, box) for every view of every photo with a detectable face."""
    from facesynth import render as R

    chain = parse_chain(LandmarksSettings())
    rend = R.Renderer.from_folder(tables, R.RenderSettings.from_config({"targets": list(YAWS), "aligned": False}))
    for i, f in enumerate(files):
        bgr = imageio.read_image(f)
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        box = chain_box(rgb, chain[:2], models)
        if box is None:
            continue
        try:
            views = rend.render(bgr, predict_landmarks(rgb, box, models.predictor), str(f)).views
        except ItemError:
            continue
        for v in views:
            img = cv2.cvtColor(v.image, cv2.COLOR_BGR2RGB)
            vb = chain_box(img, chain, models)
            if vb is not None:
                yield f.parent.name, float(v.pose[0]), img, vb
        if i % 20 == 0:
            print(f"  {i}/{len(files)} photos", flush=True)


def samples(view_rgb: np.ndarray, box, yaw: float, rng: random.Random):
    """(features, yaw) of the plain crop, `JITTER` jittered ones, and all their mirrors."""
    crops = [PR.face_crop(view_rgb, box)]
    for _ in range(JITTER):
        crops.append(PR.face_crop(view_rgb, box, PR.CROP_SCALE * rng.uniform(0.88, 1.12),
                                  (rng.uniform(-0.08, 0.08), rng.uniform(-0.08, 0.08)), rng.uniform(-10, 10)))
    for c in crops:
        yield PR.features(c), yaw
        yield PR.features(np.ascontiguousarray(c[:, ::-1])), -yaw


def fit(X: np.ndarray, y: np.ndarray, ridge: float = RIDGE) -> np.ndarray:
    A = X.T @ X + ridge * len(X) / 1000.0 * np.eye(X.shape[1])
    return np.linalg.solve(A, X.T @ y)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shared", type=Path, default=Path(os.environ.get("FACESYNTH_SHARED", ROOT.parent / "shared")))
    ap.add_argument("--tables", type=Path, help="tables baked at yaws 0..90 (default: bake them to a temp folder)")
    ap.add_argument("--photos", type=int, default=300, help="DevTrain photos rendered (one per person)")
    ap.add_argument("--out", type=Path, default=PR.DATA)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    lfw = args.shared / "faces" / "lfw-view1"
    names = people(lfw, "DevTrain")
    random.Random(0).shuffle(names)
    files = [sorted((lfw / "images" / n).glob("*.jpg"))[0] for n in names[:args.photos]]
    tmp = None
    if args.tables is None:
        tmp = tempfile.TemporaryDirectory(prefix="facesynth-prior-")
        args.tables = Path(tmp.name) / "tables"
        bake_tables(args.tables)
    rng = random.Random(0)
    X, y, who = [], [], []
    for person, yaw, img, box in rendered_views(files, args.tables, Models()):
        for f, t in samples(img, box, yaw, rng):
            X.append(f)
            y.append(t)
            who.append(person)
    X, y = np.asarray(X, np.float64), np.asarray(y, np.float64)
    held = np.array([zlib.crc32(p.encode()) % 5 == 0 for p in who])
    w = fit(X[~held], y[~held])
    pred = X[held] @ w
    for t in YAWS:
        m = np.abs(y[held]) == t
        print(f"held out |yaw| {t:2d}: median |error| {np.median(np.abs(pred[m] - y[held][m])):5.1f} deg (n={m.sum()})")
    w = fit(X, y)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, weights=w.astype(np.float32), bias=np.float32(0.0),
                        meta=np.array(f"{len(X)} crops of {len(set(who))} DevTrain people, yaws {YAWS}"))
    print(f"wrote {args.out} ({len(X)} samples)")


if __name__ == "__main__":
    main()

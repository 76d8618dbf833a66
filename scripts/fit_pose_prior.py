#!/usr/bin/env python
"""Fit facesynth/landmarks/data/pose_prior.npz: the image-based yaw prior of the landmarks stage.

Training data are facesynth's own renders: LFW View 1 photos of the DevTrain people (the
renders-as-ground-truth bench uses DevTest people) rendered by facesynth to yaws 0..90 (tables
baked by this script unless --tables is given), each view's face box where dlib-cnn puts it (mapped
to a HOG-like box as the chain does; predicted from the view's known points by a per-yaw linear
model calibrated on the first --calibrate photos' views, with its residual as jitter), crops jittered in position, scale, roll, resolution
(faces 35-110 px wide), contrast and image borders (faces cut off by the frame), all mirrored
(negated yaw). A softmax classifier over yaw bins -90..90 (step 15) on HOG features, fitted
with Adam; prints the held-out (by person) error per yaw.

    FACESYNTH_MIRROR=../shared/models-src python scripts/fit_pose_prior.py [--photos 300] [--tables T]
"""

from __future__ import annotations

import argparse
import math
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
from facesynth.landmarks.detectors import DetectorSpec, detect_faces  # noqa: E402
from facesynth.landmarks.models import Models, predict_landmarks  # noqa: E402

YAWS = (0, 15, 30, 45, 60, 75, 90)
BINS = np.arange(-90.0, 91.0, 15.0)
AUGMENTED = 6    # augmented crops per view (plus the plain one), each also mirrored
L2 = 1e-3
ITERATIONS = 300


def bake_tables(out: Path) -> None:
    poses = "[" + ",".join(f"[{y},0,0]" for y in YAWS) + "]"
    subprocess.run([sys.executable, "-m", "facesynth.cli", "bake", "--config", str(ROOT / "configs" / "bake.yaml"),
                    "--out", str(out), "--set", "bake.shapes=5", "--set", f"bake.poses={poses}",
                    "--set", "bake.previews=false"], check=True)


def people(lfw: Path, split: str) -> list[str]:
    return [line.split("\t")[0] for line in (lfw / f"people{split}.txt").read_text().splitlines()[1:]]


def cnn_box(rgb: np.ndarray, models: Models):
    faces = detect_faces(rgb, DetectorSpec("dlib-cnn", max_side=640), models)
    return max(faces, key=lambda f: f.score).box if faces else None


def rendered_views(files: list[Path], tables: Path, models: Models):
    """(person, yaw, rgb view, the view's 68 points) for every view of every photo dlib-hog finds."""
    from facesynth import render as R

    rend = R.Renderer.from_folder(tables, R.RenderSettings.from_config({"targets": list(YAWS), "aligned": False}))
    for i, f in enumerate(files):
        bgr = imageio.read_image(f)
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        faces = detect_faces(rgb, DetectorSpec("dlib-hog"), models)
        if not faces:
            continue
        box = max(faces, key=lambda f: float(f.box[2] * f.box[3])).box
        try:
            views = rend.render(bgr, predict_landmarks(rgb, box, models.predictor), str(f)).views
        except ItemError:
            continue
        for v in views:
            yield f.parent.name, float(v.pose[0]), cv2.cvtColor(v.image, cv2.COLOR_BGR2RGB), \
                rend.tables[v.pose][v.shape].landmarks2d
        if i % 50 == 0:
            print(f"  {i}/{len(files)} photos", flush=True)


def _points_extent(points: np.ndarray) -> np.ndarray:
    p = points[np.isfinite(points).all(1)]
    return np.array([*p.min(0), *p.max(0), 1.0])


class BoxModel:
    """Where dlib-cnn (HOG-like mapped) puts its box on a view, from the view's known points:
    per yaw a linear map from their extent to (centre x, centre y, width), fitted on views
    the CNN was run on, and its residual spread (used as jitter)."""

    def __init__(self, samples: list[tuple[float, np.ndarray, np.ndarray]]):
        self.maps, self.spread = {}, {}
        for yaw in sorted({s[0] for s in samples}):
            F = np.stack([_points_extent(p) for y, p, _ in samples if y == yaw])
            B = np.stack([b for y, _, b in samples if y == yaw])
            T = np.column_stack([B[:, 0] + B[:, 2] / 2, B[:, 1] + B[:, 3] / 2, B[:, 2]])
            self.maps[yaw] = np.linalg.lstsq(F, T, rcond=None)[0]
            res = (F @ self.maps[yaw] - T) / T[:, 2:3]
            self.spread[yaw] = np.sqrt((res ** 2).mean(0))
            print(f"  box model yaw {yaw:2.0f}: residual centre {100 * self.spread[yaw][0]:.1f} / "
                  f"{100 * self.spread[yaw][1]:.1f} %, width {100 * self.spread[yaw][2]:.1f} % (n={len(F)})")

    def box(self, yaw: float, points: np.ndarray, rng: random.Random) -> np.ndarray:
        cx, cy, w = _points_extent(points) @ self.maps[yaw]
        sx, sy, sw = self.spread[yaw]
        cx, cy, w = cx + rng.gauss(0, sx * w), cy + rng.gauss(0, sy * w), w * math.exp(rng.gauss(0, sw))
        return np.array([cx - w / 2, cy - w / 2, w, w])


def augment(img: np.ndarray, box, rng: random.Random) -> np.ndarray:
    """A copy at a lower resolution, another contrast and, sometimes, cut off by the frame."""
    img = img.copy()
    target = rng.uniform(35, 110)  # face width in pixels
    if target < box[2]:
        k = target / box[2]
        small = cv2.resize(img, None, fx=k, fy=k, interpolation=cv2.INTER_AREA)
        img = cv2.resize(small, (img.shape[1], img.shape[0]), interpolation=cv2.INTER_LINEAR)
    img = np.clip(255 * (img / 255.0) ** rng.uniform(0.6, 1.6) * rng.uniform(0.7, 1.2), 0, 255).astype(np.uint8)
    if rng.random() < 0.3:
        x0, _, bw, _ = box
        right = rng.random() < 0.5
        cut = int(x0 + bw * (rng.uniform(0.7, 1.1) if right else rng.uniform(-0.1, 0.3)))
        cut = min(max(cut, 1), img.shape[1] - 2)
        if right:
            img[:, cut:] = img[:, cut - 1:cut]
        else:
            img[:, :cut] = img[:, cut:cut + 1]
    return img


def samples(view_rgb: np.ndarray, box, yaw: float, rng: random.Random):
    """(features, yaw) of the plain crop, `AUGMENTED` augmented ones (the box further jittered),
    and all their mirrors."""
    for j in range(AUGMENTED + 1):
        if j == 0:
            c = PR.face_crop(view_rgb, box)
        else:
            c = PR.face_crop(augment(view_rgb, box, rng), box, PR.CROP_SCALE * rng.uniform(0.88, 1.12),
                             (rng.uniform(-0.08, 0.08), rng.uniform(-0.08, 0.08)), rng.uniform(-10, 10))
        yield PR.features(c), yaw
        yield PR.features(np.ascontiguousarray(c[:, ::-1])), -yaw


def fit(X: np.ndarray, y: np.ndarray, l2: float = L2, iterations: int = ITERATIONS) -> PR.PosePrior:
    """Softmax regression on standardized features (labels smoothed over neighbouring bins),
    folded back into weights on the raw features."""
    n, k = len(X), len(BINS)
    Y = np.zeros((n, k))
    Y[np.arange(n), np.searchsorted(BINS, y)] = 1.0
    Y = 0.6 * Y + 0.2 * np.roll(Y, 1, 1) + 0.2 * np.roll(Y, -1, 1)
    mu, sd = X.mean(0, dtype=np.float64), X.std(0, dtype=np.float64) + 1e-3
    Z = ((X - mu) / sd).astype(np.float32)
    Y = Y.astype(np.float32)
    W, b = np.zeros((X.shape[1], k), np.float32), np.zeros(k, np.float32)
    m, v = np.zeros_like(W), np.zeros_like(W)
    for _ in range(iterations):
        logits = Z @ W + b
        logits -= logits.max(1, keepdims=True)
        P = np.exp(logits)
        P /= P.sum(1, keepdims=True)
        G = Z.T @ (P - Y) / n + l2 * W
        m, v = 0.9 * m + 0.1 * G, 0.999 * v + 0.001 * G * G
        W -= 0.005 * m / (np.sqrt(v) + 1e-8)
        b -= 0.05 * (P - Y).mean(0)
    Wr = W / sd[:, None]
    return PR.PosePrior(Wr, b - mu @ Wr, BINS)


def make_samples(files: list[Path], tables: Path, calibrate: int) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Features (N, F) float32, yaws (N,) and the person of each sample."""
    models = Models()
    print(f"calibrating the box model on {calibrate} photos (dlib-cnn on every view)")
    cal = [(yaw, pts, box) for _, yaw, img, pts in rendered_views(files[:calibrate], tables, models)
           if (box := cnn_box(img, models)) is not None]
    boxes = BoxModel(cal)
    rng = random.Random(0)
    X, y, who = [], [], []
    for person, yaw, img, pts in rendered_views(files, tables, models):
        for f, t in samples(img, boxes.box(yaw, pts, rng), yaw, rng):
            X.append(f)
            y.append(t)
            who.append(person)
    return np.asarray(X, np.float32), np.asarray(y, np.float64), who


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shared", type=Path, default=Path(os.environ.get("FACESYNTH_SHARED", ROOT.parent / "shared")))
    ap.add_argument("--tables", type=Path, help="tables baked at yaws 0..90 (default: bake them to a temp folder)")
    ap.add_argument("--photos", type=int, default=800, help="DevTrain photos rendered (one per person)")
    ap.add_argument("--calibrate", type=int, default=60, help="of which the box model is calibrated on")
    ap.add_argument("--features", type=Path, help="cache of the training features (.npz): read if it exists, "
                    "else written")
    ap.add_argument("--out", type=Path, default=PR.DATA)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    lfw = args.shared / "faces" / "lfw-view1"
    names = people(lfw, "DevTrain")
    random.Random(0).shuffle(names)
    files = [g[0] for g in (sorted((lfw / "images" / n).glob("*.jpg")) for n in names) if g][:args.photos]
    if args.features and args.features.is_file():
        with np.load(args.features) as z:
            X, y, who = z["X"], z["y"], z["who"].tolist()
    else:
        tmp = None
        if args.tables is None:
            tmp = tempfile.TemporaryDirectory(prefix="facesynth-prior-")
            args.tables = Path(tmp.name) / "tables"
            bake_tables(args.tables)
        X, y, who = make_samples(files, args.tables, args.calibrate)
        if args.features:
            np.savez(args.features, X=X, y=y, who=np.array(who))
    held = np.array([zlib.crc32(p.encode()) % 5 == 0 for p in who])  # a fifth of the people held out
    model = fit(X[~held], y[~held])
    pred = model.expected_yaw(X[held])
    for t in YAWS:
        m = np.abs(y[held]) == t
        print(f"held out |yaw| {t:2d}: median |error| {np.median(np.abs(pred[m] - y[held][m])):5.1f} deg (n={m.sum()})")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, weights=model.weights.astype(np.float32), bias=model.bias.astype(np.float32),
                        yaws=model.yaws, meta=np.array(f"{int((~held).sum())} crops of "
                                                       f"{len(set(np.array(who)[~held]))} DevTrain people, yaws {YAWS}"))
    print(f"wrote {args.out} ({int((~held).sum())} training samples)")


if __name__ == "__main__":
    main()

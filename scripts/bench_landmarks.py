#!/usr/bin/env python
"""Benchmark of `facesynth landmarks`: speed per worker, detection rate, landmark accuracy.

Prints measured figures:
1. images/s of one worker (one process, one thread) on 250x250 LFW View 1 images with
   ``dlib-hog`` and with ``dlib-cnn``: read + decode + detect + 68-point predictor + (default)
   the pose model (FaceMesh + BlazeFace + gate) per image; and, paired image by image in the
   same process, the default against ``yaw_cue: hog`` and ``pose_model: none`` (the cost of the
   pose model and of its image cue on a noisy machine). Wall-clock and CPU-time rates; on a shared machine the CPU-time rate is the
   per-core figure.
2. Detection rate of the default chain (configs/landmarks.yaml) over all LFW View 1 images
   (faces failed as unreliable_landmarks count as lost), with the detector that found each face,
   the points written (dlib / facemesh) and the share with |yaw| <= 20 degrees.
3. Mean NME (point-to-point error / outer-eye-corner distance, 68 points) on the
   landmarks-gt images with the default chain: with the default face selection (largest)
   and with the detected face that overlaps the ground truth most (the usual protocol for
   images with several faces).
4. Faces turned in the image plane (``landmarks.upright``): LFW photos turned by 0-180 degrees,
   with the turn search on and off: faces whose 68 points land on the face (NME <= 0.1 against
   the upright photo's points, turned), faces written with points off the face, faces refused or
   not found, and the CPU time per image.

    python scripts/bench_landmarks.py [--shared ../shared] [--n-hog 500] [--n-cnn 40] [--limit N]
                                      [--n-turned 48] [--skip-turned]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from facesynth import imageio, pts  # noqa: E402
from facesynth import landmarks as L  # noqa: E402
from facesynth.config import load_config  # noqa: E402
from facesynth.errors import ItemError  # noqa: E402
from facesynth.runner import RUN_SCHEMA  # noqa: E402

GT_IMAGES = ("breakingbad.jpg", "einstein.jpg", "fsa_input_1.jpg", "lfpw_image_0010.png", "takeo.ppm")


def default_section() -> dict:
    cfg = load_config({**RUN_SCHEMA, **L.SCHEMA}, ROOT / "configs" / "landmarks.yaml",
                      overrides=["io.manifest=unused.csv", "io.out=unused"])
    return cfg["landmarks"]


def one_item(path: Path, lm: L.FaceLandmarker) -> list[L.FaceLandmarks]:
    rgb = cv2.cvtColor(imageio.read_image(path), cv2.COLOR_BGR2RGB)
    return lm.find(rgb)


def throughput(files: list[Path], spec: L.DetectorSpec, models: L.Models) -> tuple[float, float, int]:
    """(wall img/s, CPU img/s, faces found) of one process running `spec` + predictor + pose model."""
    lm = L.FaceLandmarker.from_config({"detector": spec.name, "fallback": []}, models=models)
    one_item(files[0], lm)  # warm up: model loading is once per worker, not per image
    found = 0
    w0, c0 = time.perf_counter(), time.process_time()
    for f in files:
        try:
            one_item(f, lm)
            found += 1
        except ItemError:
            pass
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    return len(files) / wall, len(files) / cpu, found


PAIRED = ({}, {"yaw_cue": "hog"}, {"pose_model": "none"})  # the default chain, then the cheaper ones


def paired_pose_cost(files: list[Path], models: L.Models) -> list[float]:
    """CPU img/s of each chain of `PAIRED`, alternating image by image in this process."""
    chains = [L.FaceLandmarker.from_config(c, models=models) for c in PAIRED]
    for lm in chains:
        lm.load_models()
    rgbs = [cv2.cvtColor(imageio.read_image(f), cv2.COLOR_BGR2RGB) for f in files]
    t = [0.0] * len(chains)
    for rgb in rgbs:
        for k, lm in enumerate(chains):
            c0 = time.process_time()
            try:
                lm.find(rgb)
            except ItemError:
                pass
            t[k] += time.process_time() - c0
    return [len(rgbs) / v for v in t]


def iou(a: np.ndarray, b: np.ndarray) -> float:
    x1, y1 = max(a[0], b[0]), max(a[1], b[1])
    x2, y2 = min(a[0] + a[2], b[0] + b[2]), min(a[1] + a[3], b[1] + b[3])
    inter = max(0.0, x2 - x1) * max(0.0, y2 - y1)
    return float(inter / (a[2] * a[3] + b[2] * b[3] - inter))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shared", type=Path, default=Path(os.environ.get("FACESYNTH_SHARED", ROOT.parent / "shared")))
    ap.add_argument("--n-hog", type=int, default=500, help="LFW images timed with dlib-hog")
    ap.add_argument("--n-cnn", type=int, default=40, help="LFW images timed with dlib-cnn")
    ap.add_argument("--limit", type=int, default=0, help="detection rate on the first N images only (0: all)")
    ap.add_argument("--n-turned", type=int, default=48, help="LFW photos turned in the image plane (section 4)")
    ap.add_argument("--skip-turned", action="store_true", help="skip section 4")
    args = ap.parse_args()
    faces = args.shared / "faces"
    lfw = sorted((faces / "lfw-view1" / "images").glob("*/*.jpg"))
    gt_dir = faces / "landmarks-gt"
    if not lfw or not gt_dir.is_dir():
        sys.exit(f"shared face data not found under {faces}")
    cv2.setNumThreads(1)
    models = L.Models()
    section = default_section()
    chain = L.parse_chain(section)
    print(f"default chain: {' -> '.join(f'{s.label}(max_side={s.max_side})' for s in chain)}, "
          f"select={section['select']}")

    # 1. speed per worker
    step = max(1, len(lfw) // args.n_hog)
    hog_files = lfw[::step][:args.n_hog]
    wall, cpu, found = throughput(hog_files, L.DetectorSpec("dlib-hog"), models)
    print(f"dlib-hog : {wall:6.1f} img/s wall, {cpu:6.1f} img/s per CPU core "
          f"({len(hog_files)} LFW images 250x250, decode+detect+68 points; {found} with a face)")
    one_item(hog_files[0], L.FaceLandmarker.from_config({}, models=models))
    a, b, c = paired_pose_cost(hog_files, models)
    print(f"paired, default chain vs yaw_cue hog vs pose_model none: {a:6.1f} vs {b:6.1f} vs {c:6.1f} img/s per CPU "
          f"core (default / hog x{a / b:.2f}, pose model x{c / a:.2f})")
    step = max(1, len(lfw) // args.n_cnn)
    cnn_files = lfw[::step][:args.n_cnn]
    wall, cpu, found = throughput(cnn_files, L.DetectorSpec("dlib-cnn"), models)
    print(f"dlib-cnn : {wall:6.2f} img/s wall, {cpu:6.2f} img/s per CPU core "
          f"({len(cnn_files)} LFW images; {found} with a face)")

    # 2. detection rate of the default chain
    lm = L.FaceLandmarker.from_config(section, models=models)
    files = lfw[:args.limit] if args.limit else lfw
    by_detector: Counter = Counter()
    by_predictor: Counter = Counter()
    failures: Counter = Counter()
    yaws = []
    t0 = time.perf_counter()
    for f in files:
        try:
            face = one_item(f, lm)[0]
            by_detector[face.detector] += 1
            by_predictor[face.predictor] += 1
            yaws.append(abs(face.pose.yaw) if face.pose else np.nan)
        except ItemError as e:
            failures[e.code] += 1
    dt = time.perf_counter() - t0
    n_found = sum(by_detector.values())
    real = sum(v for k, v in by_detector.items() if k != "center-box")
    print(f"detection rate (default chain): {n_found}/{len(files)} = {100.0 * n_found / len(files):.2f} % "
          f"of LFW View 1 ({100.0 * real / len(files):.2f} % by a real detector) in {dt:.0f} s; "
          f"by detector: {dict(by_detector)}; points: {dict(by_predictor)}; failures: {dict(failures) or 'none'}")
    yaws = np.array(yaws)
    print(f"  |yaw| of LFW's faces: median {np.nanmedian(yaws):.1f} deg, <= 20 deg for {100 * np.mean(yaws <= 20):.1f} %, "
          f"<= 30 for {100 * np.mean(yaws <= 30):.1f} %")

    # 3. accuracy on ground truth
    largest, matched = [], []
    for name in GT_IMAGES:
        truth = pts.read_points((gt_dir / name).with_suffix(".pts"), n_points=68)
        rgb = cv2.cvtColor(imageio.read_image(gt_dir / name), cv2.COLOR_BGR2RGB)
        t0 = time.perf_counter()
        try:
            (face,) = lm.find(rgb)
            e_l = L.nme(face.points, truth)
        except ItemError as e:
            face, e_l = None, float("nan")
            print(f"  {name}: {e.code}")
        ms = 1000 * (time.perf_counter() - t0)
        all_faces = L.FaceLandmarker.from_config({**section, "select": "all"}, models=models).find(rgb)
        gt_box = L.box_of_points(truth)
        best = max(all_faces, key=lambda f: iou(f.box, gt_box))
        e_m = L.nme(best.points, truth) if iou(best.box, gt_box) > 0.3 else float("nan")
        largest.append(e_l)
        matched.append(e_m)
        print(f"  {name:20s} {rgb.shape[1]}x{rgb.shape[0]}: NME largest {e_l:.4f}, GT-matched {e_m:.4f} "
              f"({face.detector if face else '-'}, {len(all_faces)} face(s), {ms:.0f} ms)")
    print(f"mean NME on landmarks-gt (default chain, {len(GT_IMAGES)} images): largest face {np.mean(largest):.4f}, "
          f"GT-matched face {np.mean(matched):.4f} (target <= 0.045)")

    # 4. faces turned in the image plane
    if not args.skip_turned:
        turned_faces(lfw[::max(1, len(lfw) // args.n_turned)][:args.n_turned], section, models)


TURN_DEGREES = (0.0, 30.0, 45.0, 60.0, 90.0, 135.0, 180.0, -90.0, -120.0)


def turned_faces(files: list[Path], section: dict, models: L.Models) -> None:
    """Section 4: each photo turned by `TURN_DEGREES`, read with ``upright`` on and off."""
    from facesynth.landmarks import upright

    readers = {"on": L.FaceLandmarker.from_config({**section, "upright": True}, models=models),
               "off": L.FaceLandmarker.from_config({**section, "upright": False}, models=models)}
    truths = []
    for f in files:  # the upright photo's own points: the reference its turned copies are read against
        rgb = np.ascontiguousarray(cv2.cvtColor(imageio.read_image(f), cv2.COLOR_BGR2RGB))
        try:
            truths.append((rgb, readers["on"].find(rgb)[0].points))
        except ItemError:
            pass
    print(f"faces turned in the image plane ({len(truths)} LFW photos, every one of them turned by each angle; "
          "on the face: NME <= 0.1 against the upright photo's points turned):")
    print("  turn | upright on: on the face / off the face / refused or none, ms an image | upright off: the same")
    for degrees in TURN_DEGREES:
        row = []
        for name, reader in readers.items():
            on, off, none, cpu = 0, 0, 0, 0.0
            for rgb, points in truths:
                t = upright.turn_image(rgb, degrees)
                t0 = time.process_time()
                try:
                    face = reader.find(np.ascontiguousarray(t.image))[0]
                except ItemError:
                    face = None
                cpu += time.process_time() - t0
                if face is None:
                    none += 1
                elif L.nme(face.points, t.points(points)) <= 0.1:
                    on += 1
                else:
                    off += 1
            row.append(f"{on:3d} / {off:3d} / {none:3d}, {1000 * cpu / max(len(truths), 1):5.1f} ms")
        print(f"  {degrees:+5.0f} | {row[0]} | {row[1]}")


if __name__ == "__main__":
    main()

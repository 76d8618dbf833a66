#!/usr/bin/env python
"""Measure the yaw calibration of the landmarks' pose readings on facesynth's own renders.

LFW View 1 DevTrain photos (never the DevTest ones `bench_pose` feeds back) are rendered by
facesynth to 22 / 40 / 55 / 75 degrees of yaw (exact: the tables' poses), each view also
mirrored, and fed to the landmarks chain. Per target |yaw| it prints the median reading of
BlazeFace's keypoint pose (`pose.keypoint_pose`, uncalibrated) and of FaceMesh's pose
(`gate.mesh_pose`, the more turned of photo and mirror), signed towards the target, each reading's spread (1.4826 x the median
absolute deviation), and its error: the root of bias^2 + spread^2, the keypoints' after their
calibration. These are `pose.KEYPOINT_YAW_KNOTS` (median keypoint reading -> true yaw) and
`pose.YAW_ERROR` (the weights of `pose.blend_yaw`); the DevTest renders and UMIST stay for
measuring them (`bench_pose`).

    FACESYNTH_MIRROR=../shared/models-src python scripts/fit_yaw_calibration.py --tables T [--n-lfw 300]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from facesynth import imageio  # noqa: E402
from facesynth import landmarks as L  # noqa: E402
from facesynth import render as R  # noqa: E402
from facesynth.errors import ItemError  # noqa: E402
from facesynth.landmarks import gate, pose  # noqa: E402
from facesynth.landmarks.detectors import detect_faces, select_faces  # noqa: E402

TARGETS = (22.0, 40.0, 55.0, 75.0)


def readings(lm: L.FaceLandmarker, rgb: np.ndarray) -> tuple[float, float]:
    """(keypoint yaw, FaceMesh yaw) of the largest face the chain finds (NaN where none)."""
    size = (rgb.shape[1], rgb.shape[0])
    for spec in lm.chain:
        faces = [f for f in detect_faces(rgb, spec, lm.models, None, lm.box_scale, lm.center_box_size)
                 if f.box[2] >= lm.min_face_size]
        chosen = select_faces(faces, size, "largest")
        if chosen:
            ev = lm.evidence(rgb, chosen[0])
            kp = ev.keypoint_pose.yaw if ev.keypoint_pose is not None else np.nan
            mesh = gate.mesh_pose(ev.mesh, ev.mesh.ibug(), ev.mirror_mesh, more_turned=True).yaw
            return kp, (mesh if ev.mesh.score >= gate.MESH_MIN_SCORE else np.nan)
    return np.nan, np.nan


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shared", type=Path, default=Path(os.environ.get("FACESYNTH_SHARED", ROOT.parent / "shared")))
    ap.add_argument("--tables", type=Path, required=True, help="default tables (with 22/40/55/75 degrees)")
    ap.add_argument("--n-lfw", type=int, default=300, help="LFW DevTrain photos rendered")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    lfw = args.shared / "faces" / "lfw-view1"
    names = [line.split("\t")[0] for line in (lfw / "peopleDevTrain.txt").read_text().splitlines()[1:]]
    files = [g[0] for g in (sorted((lfw / "images" / nm).glob("*.jpg")) for nm in names) if g]
    files = files[:: max(1, len(files) // args.n_lfw)][:args.n_lfw]
    lm = L.FaceLandmarker.from_config({})
    rend = R.Renderer.from_folder(args.tables, R.RenderSettings.from_config({"targets": list(TARGETS), "aligned": False}))
    got: dict[float, list[tuple[float, float]]] = {t: [] for t in TARGETS}
    for f in files:
        bgr = imageio.read_image(f)
        try:
            (face,) = lm.find(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
            views = rend.render(bgr, face.points, str(f)).views
        except ItemError:
            continue
        for v in views:
            for sign, img in ((1.0, v.image), (-1.0, cv2.flip(v.image, 1))):
                kp, mesh = readings(lm, np.ascontiguousarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB)))
                got[abs(v.pose[0])].append((sign * kp, sign * mesh))  # signed towards the target
    print(f"{len(files)} LFW DevTrain photos rendered, each view and its mirror read; per target |yaw|: "
          "median reading +- spread (1.4826 x MAD), error (root of bias^2 + spread^2; keypoints calibrated)")
    for t in TARGETS:
        a = np.array(got[t], np.float64).reshape(-1, 2)
        cells = []
        for k, col in enumerate(a.T):
            col = col[np.isfinite(col)]
            if not len(col):
                cells.append("none")
                continue
            med = float(np.median(col))
            spread = 1.4826 * float(np.median(np.abs(col - med)))
            bias = (float(np.median([pose.calibrated_yaw(v) for v in col])) if k == 0 else med) - t
            cells.append(f"{med:5.1f} +- {spread:4.1f}, error {math.hypot(bias, spread):4.1f} (n={len(col)})")
        print(f"  {t:4.0f}: keypoints {cells[0]}   FaceMesh {cells[1]}")


if __name__ == "__main__":
    main()

#!/usr/bin/env python
"""Measure facesynth/landmarks/data/facemesh_ibug.npz: how MediaPipe FaceMesh's 468 points map
to the 68 iBUG points, and the 68 points' 3D reference shape for the pose fit.

1. FaceMesh (two passes) and dlib's 68 points on every second LFW View 1 image where dlib-hog
   finds a face.
2. Mapping: each iBUG point = a weighted sum (weights add up to 1) of its K nearest FaceMesh
   vertices, least squares against dlib's points on frontal faces (dlib-hog's frontal filter,
   FaceMesh score > 0.9); prints the held-out NME (every 4th face held out).
3. Reference: the generalized-Procrustes mean of the mapped 3D points (FaceMesh's depth), put
   into the tables' model frame (mm, y up, face towards +z) by a similarity fit to the Surrey
   Face Model mean's 50 fixed landmarks, then made left/right symmetric.
4. Normals at the reference points (for `visible_landmarks`): the SFM mean mesh's vertex normals
   at its landmark vertices; jaw contour points: outwards and forwards.

    FACESYNTH_MIRROR=../shared/models-src python scripts/fit_facemesh_ibug.py [--shared ../shared]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from facesynth import ibug, imageio, model  # noqa: E402
from facesynth.landmarks import facemesh as FM  # noqa: E402
from facesynth.landmarks.detectors import _rect_to_box  # noqa: E402
from facesynth.landmarks.models import Models, predict_landmarks  # noqa: E402
from facesynth.landmarks.pose import umeyama  # noqa: E402

K_NEAREST = 8


def collect(files: list[Path], models: Models, mesh: FM.FaceMesh) -> list[dict]:
    out = []
    for i, f in enumerate(files):
        rgb = cv2.cvtColor(imageio.read_image(f), cv2.COLOR_BGR2RGB)
        rects, _, idx = models.hog.run(rgb, 0, 0.0)
        if not len(rects):
            continue
        j = int(np.argmax([r.area() for r in rects]))
        r = rects[j]
        box = _rect_to_box(r.left(), r.top(), r.right(), r.bottom(), 1.0)
        fit = mesh.fit(rgb, box)
        out.append({"dlib": predict_landmarks(rgb, box, models.predictor).astype(np.float64), "mesh": fit.points,
                    "score": fit.score, "frontal_filter": int(idx[j]) == 0})
        if i % 500 == 0:
            print(f"  {i}/{len(files)} images", flush=True)
    return out


def fit_mapping(faces: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    P = np.stack([f["mesh"] for f in faces])
    D = np.stack([f["dlib"] for f in faces])
    iod = np.linalg.norm(D[:, 36] - D[:, 45], axis=1)
    train = np.arange(len(faces)) % 4 != 0
    dist = (np.linalg.norm(P[:, None, :, :2] - D[:, :, None, :], axis=-1) / iod[:, None, None]).mean(0)
    vertex = np.argsort(dist, axis=1)[:, :K_NEAREST]
    weight = np.zeros((68, K_NEAREST))
    for k in range(68):
        A = (P[train][:, vertex[k], :2] / iod[train, None, None]).transpose(0, 2, 1).reshape(-1, K_NEAREST)
        b = (D[train][:, k] / iod[train, None]).reshape(-1)
        lam = 1e-3 * len(b) / 2  # a little ridge: neighbouring vertices are nearly collinear
        M = np.zeros((K_NEAREST + 1, K_NEAREST + 1))
        M[:K_NEAREST, :K_NEAREST] = A.T @ A + lam * np.eye(K_NEAREST)
        M[:K_NEAREST, K_NEAREST] = M[K_NEAREST, :K_NEAREST] = 1.0
        weight[k] = np.linalg.solve(M, np.concatenate([A.T @ b, [1.0]]))[:K_NEAREST]
    pred = np.einsum("kj,nkjc->nkc", weight, P[:, vertex, :2])
    err = np.linalg.norm(pred - D, axis=-1) / iod[:, None]
    print(f"mapping: NME against dlib {err[train].mean():.4f} (fit), {err[~train].mean():.4f} (held out; "
          f"inner points {err[~train][:, 17:].mean():.4f}, jaw {err[~train][:, :17].mean():.4f}) on "
          f"{len(faces)} frontal faces")
    return vertex, weight


def procrustes_mean(shapes: list[np.ndarray], iterations: int = 10) -> np.ndarray:
    ref = shapes[0] - shapes[0].mean(0)
    for _ in range(iterations):
        aligned = []
        for X in shapes:
            s, R, t = umeyama(X, ref)
            aligned.append(s * X @ R.T + t)
        new = np.mean(aligned, 0)
        new -= new.mean(0)
        ref = new * math.sqrt((ref ** 2).sum() / (new ** 2).sum())
    return ref


def jaw_normals(ref: np.ndarray) -> np.ndarray:
    n = np.column_stack([ref[ibug.JAW, 0] / np.abs(ref[ibug.JAW, 0]).max(), np.zeros(len(ibug.JAW)),
                         np.full(len(ibug.JAW), 0.45)])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shared", type=Path, default=Path(os.environ.get("FACESYNTH_SHARED", ROOT.parent / "shared")))
    ap.add_argument("--out", type=Path, default=FM.DATA)
    args = ap.parse_args()
    files = sorted((args.shared / "faces" / "lfw-view1" / "images").glob("*/*.jpg"))[::2]
    cv2.setNumThreads(1)
    faces = collect(files, Models(), FM.FaceMesh.load())
    good = [f for f in faces if f["score"] > 0.9]
    vertex, weight = fit_mapping([f for f in good if f["frontal_filter"]])
    mapped = [np.einsum("kj,kjc->kc", weight, f["mesh"][vertex]) for f in good]
    mean_cam = procrustes_mean(mapped)
    mean = mean_cam * [1.0, -1.0, -1.0]  # camera axes (x right, y down, z far) -> model axes
    sfm = model.load_sfm()
    fixed = sfm.landmark_vertices >= 0
    s, R, t = umeyama(mean[fixed], sfm.mean[sfm.landmark_vertices[fixed]])
    ref = s * mean @ R.T + t
    ref = 0.5 * (ref + (ref * [-1.0, 1.0, 1.0])[ibug.FLIP_PERMUTATION])
    res = ref[fixed] - sfm.mean[sfm.landmark_vertices[fixed]]
    print(f"reference vs SFM mean landmarks: RMS {np.sqrt((res ** 2).sum(1).mean()):.2f} mm "
          f"(per axis {np.sqrt((res ** 2).mean(0)).round(2).tolist()})")
    import trimesh

    vn = trimesh.Trimesh(sfm.mean, sfm.faces, process=False).vertex_normals
    normal = np.zeros((68, 3))
    lv = sfm.landmark_vertices.copy()
    lv[60], lv[64] = lv[48], lv[54]  # inner mouth corners: no vertex; the outer corners' normals
    ok = lv >= 0
    normal[ok] = vn[lv[ok]]
    normal[ibug.JAW] = jaw_normals(ref)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, vertex=vertex.astype(np.int16), weight=weight.astype(np.float32),
                        reference=ref.astype(np.float32), normal=normal.astype(np.float32),
                        meta=np.array(f"FaceMesh {model.FACEMESH.sha256[:16]}; {len(good)} LFW View 1 faces"))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

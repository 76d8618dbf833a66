#!/usr/bin/env python
"""Quality of `facesynth render` on LFW View 1, the numbers every future change is held to:

(a) landmark consistency: dlib's 68-point predictor on the rendered frontal and 22 deg views vs
    where the table says those landmarks are (NME: mean point-to-point error over the landmarks
    with a fixed 3D point that the view sees, / the table's outer-eye-corner distance);
(b) identity preservation: dlib ResNet embedding distance between each real image and its
    rendered frontal view (lower is better; dlib's same-person threshold is 0.6), next to the
    distance between real images of different people for scale;
(c) --focal-sweep: the same measures (and PnP reprojection error, yaw stability under 1.5 px
    landmark noise) for several input focal lengths K^I — how the default was chosen.

    python scripts/bench_render_quality.py [--tables ../tables] [--landmarks ../lfw-landmarks]
                                           [--images 300] [--focal-sweep]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "scripts"))

from facesynth import ibug, imageio, render
from facesynth.render import camera


class Dlib:
    """dlib's HOG detector, 68-point predictor and ResNet face descriptor (offline models)."""

    def __init__(self):
        import dlib
        import face_recognition_models as frm

        self.dlib = dlib
        self.det = dlib.get_frontal_face_detector()
        self.pred = dlib.shape_predictor(frm.pose_predictor_model_location())
        self.rec = dlib.face_recognition_model_v1(frm.face_recognition_model_location())

    def shape(self, bgr: np.ndarray, box_hint: np.ndarray | None = None):
        """Predictor shape on the largest detected face; if none, on the box of `box_hint`
        ((N, 2) points) like the landmarks stage's `boxes` mode. Returns (shape, detected)."""
        rgb = np.ascontiguousarray(bgr[:, :, ::-1])
        faces = self.det(rgb, 1)
        if faces:
            r = max(faces, key=lambda f: f.area())
            return self.pred(rgb, r), True
        if box_hint is None:
            return None, False
        lo, hi = np.nanmin(box_hint, 0), np.nanmax(box_hint, 0)
        r = self.dlib.rectangle(int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1]))
        return self.pred(rgb, r), False

    def points(self, shape) -> np.ndarray:
        return np.array([(p.x, p.y) for p in shape.parts()], np.float64)

    def embedding(self, bgr: np.ndarray, shape) -> np.ndarray:
        rgb = np.ascontiguousarray(bgr[:, :, ::-1])
        return np.asarray(self.rec.compute_face_descriptor(rgb, shape), np.float64)


def nme_view(pred: np.ndarray, table) -> float:
    """NME of predicted (68, 2) points vs the table's landmarks (fixed and visible only)."""
    ref = table.landmarks2d.astype(np.float64)
    ok = table.landmarks_visible & np.isfinite(ref).all(1)
    iod = float(np.hypot(*(ref[ibug.LEFT_EYE_OUTER] - ref[ibug.RIGHT_EYE_OUTER])))
    return float(np.mean(np.hypot(*(pred[ok] - ref[ok]).T)) / iod)


def evaluate(tables: Path, data, dl: Dlib, settings: render.RenderSettings, shape: int | None = 0) -> dict:
    """NME on the frontal and 22 deg views and identity distance real <-> frontal."""
    r = render.Renderer.from_folder(tables, settings)
    poses = {p[0]: p for p in r.poses if p[1] == 0 and p[2] == 0}
    res = {"nme0": [], "nme22": [], "det0": 0, "det22": 0, "dist": [], "n": 0, "err": []}
    for key, path, lm in data:
        img = imageio.read_image(path)
        s_real, found = dl.shape(img, lm)
        if s_real is None:
            continue
        try:
            out = r.render(img, lm, key)
        except Exception:
            continue
        res["n"] += 1
        res["err"].append(out.camera.error)
        views = {v.pose[0]: v for v in out.views if v.pose is not None}
        for yaw, name in ((0.0, "0"), (22.0, "22")):
            v = views.get(yaw)
            if v is None:
                continue
            t = r.tables[poses[yaw]][v.shape]
            s_v, det = dl.shape(v.image, t.landmarks2d[np.isfinite(t.landmarks2d).all(1)])
            res["det" + name] += int(det)
            res["nme" + name].append(nme_view(dl.points(s_v), t))
            if yaw == 0.0:
                e_real = dl.embedding(img, s_real)
                res["dist"].append(float(np.linalg.norm(dl.embedding(v.image, s_v) - e_real)))
                res.setdefault("real_emb", []).append((key.split("/")[0], e_real))
    return res


def impostor_distances(embs: list[tuple[str, np.ndarray]], n: int = 2000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n * 3):
        i, j = rng.integers(0, len(embs), 2)
        if embs[i][0] != embs[j][0]:
            out.append(np.linalg.norm(embs[i][1] - embs[j][1]))
        if len(out) >= n:
            break
    return np.asarray(out)


def report(label: str, res: dict) -> None:
    n = res["n"]
    d = np.asarray(res["dist"])
    print(f"{label}: {n} images")
    for name in ("0", "22"):
        a = np.asarray(res["nme" + name])
        if len(a):
            print(f"  landmark NME, {name:>2s} deg view: mean {a.mean():.4f}, median {np.median(a):.4f} "
                  f"(dlib HOG found the face in {res['det' + name]}/{len(a)}; else predictor on the table's box)")
    if len(d):
        print(f"  identity distance real <-> frontal render: mean {d.mean():.4f}, median {np.median(d):.4f}, "
              f"{(d < 0.6).mean() * 100:.1f} % below dlib's 0.6 same-person threshold")
    print(f"  input PnP reprojection error / inter-ocular: median {np.median(res['err']):.4f}")


def pose_stability(data, L3: np.ndarray, focal: float, n: int = 200, seed: int = 1) -> tuple[float, float]:
    """(median reprojection error, mean std of yaw under 1.5 px landmark noise) at a focal."""
    rng = np.random.default_rng(seed)
    errs, stds = [], []
    for _, path, lm in data[:n]:
        h, w = 250, 250
        K = camera.intrinsics(w, h, focal=focal)
        try:
            errs.append(camera.estimate_camera(lm, L3, K).error)
            stds.append(np.std([camera.estimate_camera(lm + rng.normal(0, 1.5, lm.shape), L3, K).yaw
                                for _ in range(5)]))
        except Exception:
            continue
    return float(np.median(errs)), float(np.mean(stds))


def main() -> None:
    from bench_render import load_landmarks

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tables", type=Path, default=REPO.parent / "tables")
    ap.add_argument("--lfw", type=Path, default=REPO.parent / "shared" / "faces" / "lfw-view1")
    ap.add_argument("--landmarks", type=Path, default=REPO.parent / "lfw-landmarks")
    ap.add_argument("--images", type=int, default=300)
    ap.add_argument("--focal-sweep", action="store_true", help="also compare input focal lengths K^I")
    ap.add_argument("--sweep-images", type=int, default=60)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    t0 = time.time()
    print(f"uptime: {os.popen('uptime').read().strip()}")
    data = load_landmarks(args.lfw, args.landmarks, args.images)
    # spread over the set (the first images are few people)
    dl = Dlib()
    base = dict(targets=[0, 22], shapes={"random": 1}, aligned=False)
    res = evaluate(args.tables, data, dl, render.RenderSettings(**base))
    report(f"default render (head+background, cubic, soft symmetry, focal {camera.DEFAULT_FOCAL:g})", res)
    imp = impostor_distances(res.pop("real_emb"))
    print(f"  for scale: real images of different people: mean distance {imp.mean():.4f} "
          f"({(imp < 0.6).mean() * 100:.1f} % below 0.6), n = {len(imp)}")
    res_ns = evaluate(args.tables, data, dl, render.RenderSettings(**base, symmetry=False))
    res_ns.pop("real_emb", None)
    report("without soft symmetry", res_ns)
    if args.focal_sweep:
        sub = data[:args.sweep_images]
        tabs = render.load_tables(args.tables)
        L3 = next(t for t in tabs if t.shape_index == 0 and t.yaw == 0).landmarks3d
        print(f"\n== input focal K^I sweep ({len(sub)} images; focal x the image's longer side) ==")
        print("focal  pnp_err  yaw_std  |yaw|med  nme0    nme22   id_dist  id<0.6")
        for f in (1.0, 1.5, 2.0, 3.0, 5.0, 10.0):
            e, sd = pose_stability(sub, L3, f)
            r = evaluate(args.tables, sub, dl, render.RenderSettings(**base, focal=f))
            d = np.asarray(r["dist"])
            K = camera.intrinsics(250, 250, focal=f)
            yaws = [abs(camera.estimate_camera(lm, L3, K).yaw) for _, _, lm in sub]
            print(f"{f:5.1f}  {e:.4f}   {sd:.2f}     {np.median(yaws):5.1f}    {np.mean(r['nme0']):.4f}  "
                  f"{np.mean(r['nme22']):.4f}  {d.mean():.4f}   {(d < 0.6).mean() * 100:5.1f} %")
    print(f"\n{time.time() - t0:.0f} s; uptime: {os.popen('uptime').read().strip()}")


if __name__ == "__main__":
    main()

#!/usr/bin/env python
"""Benchmark of the recognition side: embedding throughput and LFW View 1 accuracy.

Prints measured figures:
1. dlib-resnet throughput on one core (HOG detection, 5-point chip, ResNet descriptor, and the
   whole `Embedder.embed` call) over `--n` LFW images;
2. LFW View 1 ``pairsDevTest.txt`` with ``dlib-resnet``: accuracy with the threshold chosen and
   PCA fitted on ``pairsDevTrain.txt`` (never View 2), TAR@FAR, EER, AUC, for the real images and,
   with ``--renders DIR`` (a `facesynth render` output of the View 1 images), for pooled renders.

    python scripts/bench_evaluate.py                        # throughput + real-only accuracy
    python scripts/bench_evaluate.py --renders R --out O    # + real+aligned, real+renders, all, renders
    python scripts/bench_evaluate.py --renders R --cv       # only DevTest rendered: CV inside it

Features are cached under ``--out`` (rerunning is instant). Uses ../shared/faces/lfw-view1.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import cv2

from facesynth import evaluate as E
from facesynth.config import defaults, load_config
from facesynth.embed import EMBED_SCHEMA, make_embedder
from facesynth.imageio import read_image
from facesynth.runner import RUN_SCHEMA

LFW = ROOT.parent / "shared" / "faces" / "lfw-view1"


def bench_throughput(n: int) -> None:
    cv2.setNumThreads(1)
    paths = sorted((LFW / "images").glob("*/*.jpg"))[:: max(1, 4992 // n)][:n]
    imgs = [read_image(p) for p in paths]
    e = make_embedder(defaults(EMBED_SCHEMA)["embed"])
    e.embed(imgs[:2])  # warm up
    rgbs = [cv2.cvtColor(im, cv2.COLOR_BGR2RGB) for im in imgs]
    t = time.perf_counter()
    boxes = [e.finder.find(r, None, "auto")[0] for r in rgbs]
    t_det = time.perf_counter() - t
    t = time.perf_counter()
    chips = e.chips(rgbs, boxes)
    t_chip = time.perf_counter() - t
    t = time.perf_counter()
    e._net.compute_face_descriptor(chips, 0)
    t_net = time.perf_counter() - t
    t = time.perf_counter()
    e.embed(imgs)
    t_all = time.perf_counter() - t
    e.flip = False
    t = time.perf_counter()
    e.embed(imgs)
    t_noflip = time.perf_counter() - t
    print(f"dlib-resnet on {len(imgs)} LFW images (250x250), one process, cv2 threads 1:")
    print(f"  HOG detection (plain, then upsampled if nothing found): {1000 * t_det / len(imgs):6.1f} ms/image")
    print(f"  5-point shape + chip:    {1000 * t_chip / len(imgs):6.1f} ms/image")
    print(f"  ResNet descriptor:       {1000 * t_net / len(imgs):6.1f} ms/image")
    print(f"  embed() end to end, flip on (default): {1000 * t_all / len(imgs):6.1f} ms/image = "
          f"{len(imgs) / t_all:.1f} images/s per core")
    print(f"  embed() end to end, flip off:          {1000 * t_noflip / len(imgs):6.1f} ms/image = "
          f"{len(imgs) / t_noflip:.1f} images/s per core")


def bench_lfw(out: Path, renders: str | None, workers: int | None, cv: bool) -> None:
    variants = ["real"] + (["real+aligned", "real+renders", "all", "renders"] if renders else [])
    sets = [f"evaluate.pairs={LFW / 'pairsDevTest.txt'}", f"io.out={out}", "run.quiet=true",
            f"evaluate.variants=[{', '.join(variants)}]"]
    if cv:
        sets.append("evaluate.train_pairs=cv")
    if renders:
        sets.append(f"io.renders={renders}")
    if workers:
        sets.append(f"run.workers={workers}")
    cfg = load_config({**RUN_SCHEMA, **E.SCHEMA}, None, sets)
    t = time.time()
    res = E.run(cfg, progress=True)
    how = "10-fold cross validation inside it" if cv else "threshold and PCA on pairsDevTrain.txt"
    print(f"\nLFW View 1 pairsDevTest.txt, dlib-resnet, {how} ({time.time() - t:.0f} s incl. feature extraction):")
    print(res["table"])
    for v in res["report"]["variants"]:
        a = v["accuracy"]
        spread = f"+- {a['std']:.4f} std over folds" if a.get("std") is not None else f"+- {a['sem']:.4f} s.e."
        print(f"  {v['name']:>14}: accuracy {a['mean']:.4f} ({spread}), "
              f"EER {v['verification']['eer']:.4f}, AUC {v['verification']['auc']:.4f}, "
              f"pooled views/image {v['pooling']['mean_views']:.2f}, fallbacks {v['pooling']['fallback']}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=100, help="images for the throughput figure")
    ap.add_argument("--out", type=Path, default=Path("/tmp/facesynth-bench-evaluate"))
    ap.add_argument("--renders", default=None, help="render output folder of the LFW View 1 images")
    ap.add_argument("--cv", action="store_true", help="threshold and PCA by 10-fold cross validation inside "
                    "pairsDevTest.txt (when only its images were rendered) instead of pairsDevTrain.txt")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--skip-throughput", action="store_true")
    ap.add_argument("--skip-lfw", action="store_true")
    args = ap.parse_args()
    if not LFW.is_dir():
        sys.exit(f"LFW View 1 not found at {LFW}")
    if not args.skip_throughput:
        bench_throughput(args.n)
    if not args.skip_lfw:
        bench_lfw(args.out, args.renders, args.workers, args.cv)


if __name__ == "__main__":
    main()

"""Benchmark of `facesynth bake`: wall-clock seconds of the default bake (10 SFM shapes x 5
poses at 224x224, head+background) and the size of the tables on disk.

    FACESYNTH_MIRROR=../shared/models-src/sfm python scripts/bench_bake.py [--out DIR] [--size 224]

Prints measured figures: total seconds, a breakdown (scene assembly / ray casting / writing),
per-view milliseconds, MB on disk for the tables and for the previews. Runs in a temporary
folder (and a temporary model cache seeded from $FACESYNTH_MIRROR) unless --out is given.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from facesynth import bake, config, model  # noqa: E402


def dir_mb(path: Path, pattern: str) -> float:
    return sum(p.stat().st_size for p in path.glob(pattern)) / 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None, help="keep the tables here (default: a temp dir)")
    ap.add_argument("--size", type=int, default=224, help="square output size (default 224)")
    ap.add_argument("--shapes", type=int, default=10)
    args = ap.parse_args()

    with tempfile.TemporaryDirectory(prefix="bench_bake-") as tmp:
        out = args.out or Path(tmp) / "tables"
        if args.out is None:
            os.environ["FACESYNTH_CACHE"] = str(Path(tmp) / "cache")
        cfg = config.load_config(bake.SCHEMA, None, [f"bake.size=[{args.size},{args.size}]",
                                                     f"bake.shapes={args.shapes}"], {"io": {"out": str(out)}})
        n_views = args.shapes * len(cfg["bake"]["poses"])
        t0 = time.perf_counter()
        model.sfm_shapes(1)  # fetch + load once, reported separately
        t_model = time.perf_counter() - t0

        # breakdown on the first two shapes, through the public functions
        view = bake.view_from_config(cfg["bake"])
        poses = bake.parse_poses(cfg["bake"]["poses"])
        t_scene = t_cast = t_save = 0.0
        with tempfile.TemporaryDirectory(prefix="bench_bake-parts-") as parts:
            for shape in model.sfm_shapes(args.shapes)[:2]:
                a = time.perf_counter()
                scene, _ = bake.scene_from_shape(shape)
                b = time.perf_counter()
                tables = [bake.bake_view(scene, *p, view=view) for p in poses]
                c = time.perf_counter()
                for t in tables:
                    t.save(Path(parts) / f"{t.name}.npz")
                t_scene, t_cast, t_save = t_scene + b - a, t_cast + c - b, t_save + time.perf_counter() - c

        t1 = time.perf_counter()
        result = bake.run(cfg, progress=False)
        total = time.perf_counter() - t1
        t2 = time.perf_counter()
        again = bake.run(cfg, progress=False)
        rerun = time.perf_counter() - t2

        mb_tables = dir_mb(out, "*.npz")
        mb_prev = dir_mb(out / "previews", "*.png") + dir_mb(out, "contact_sheet.png")
        print(f"bake: {result['tables']} tables ({args.shapes} shapes x {len(poses)} poses) at "
              f"{args.size}x{args.size}, context {cfg['bake']['context']}, {os.cpu_count()} cpus")
        print(f"  total            {total:7.2f} s   (target < 60 s on 2 cores)")
        print(f"  model load       {t_model:7.2f} s   (fetch from cache/mirror + eos load, once)")
        print(f"  per shape: scene {t_scene / 2:7.2f} s   (head fit, blending, cut, planes; 2-shape mean)")
        print(f"  per view: cast   {1000 * t_cast / (2 * len(poses)):7.1f} ms  (ray casting + normals + visibility)")
        print(f"  per view: save   {1000 * t_save / (2 * len(poses)):7.1f} ms  (compressed npz, fsync)")
        print(f"  re-run           {rerun:7.2f} s   ({again['skipped']} identical tables skipped)")
        print(f"  tables on disk   {mb_tables:7.1f} MB  ({mb_tables / max(n_views, 1):.2f} MB per table)")
        print(f"  previews         {mb_prev:7.1f} MB  (per-table PNGs + contact sheet)")


if __name__ == "__main__":
    main()

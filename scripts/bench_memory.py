#!/usr/bin/env python
"""Benchmark of memory: peak RSS of the main process and of the largest worker, as the runner
measures them (``peak_rss_mb`` in every done.json: the ``VmHWM`` high-water mark of each process).

Prints measured figures:
1. `facesynth landmarks` and `facesynth render` (default tables: 10 shapes x 5 poses) over
   N LFW View 1 images with ``--workers 2`` (the main process and one spawned worker).
2. The same for one 99 MP photo (an LFW face enlarged to 11480 x 8610, JPEG; PNG with
   ``--png``), with `image.max_decode_pixels` at its default (the photo is decoded at 1/4 size)
   and with the reduced decoding switched off (decoded whole); and for one 15.9 MP photo
   (4608 x 3456, just under the default limit: the most a photo costs with the defaults).

    python scripts/bench_memory.py [--shared ../shared] [--n 200] [--tables DIR] [--png]

The default tables are baked into a temp folder unless --tables names a bake output.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from facesynth import pts  # noqa: E402


def facesynth(args: list[str]) -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    r = subprocess.run([sys.executable, "-m", "facesynth.cli", *args], capture_output=True, text=True, env=env)
    if r.returncode != 0:
        sys.exit(f"facesynth {args[0]} failed ({r.returncode}):\n{r.stderr[-3000:]}")


def peak(out: Path) -> tuple[float, float]:
    """(main, largest worker) peak RSS in MB over the job's done.json files."""
    done = [json.loads(p.read_text()) for p in (out / "shards").glob("shard-*.done.json")]
    return (max(d["peak_rss_mb"]["main"] for d in done), max(d["peak_rss_mb"]["workers"] for d in done))


def big_photo(src: Path, landmarks: np.ndarray, folder: Path, png: bool, w: int, h: int) -> tuple[Path, Path]:
    """An LFW face enlarged to w x h pixels, and its landmarks scaled alike (.pts)."""
    img = cv2.imread(str(src))
    s = min(w / img.shape[1], h / img.shape[0])
    big = cv2.resize(img, (round(img.shape[1] * s), round(img.shape[0] * s)), interpolation=cv2.INTER_CUBIC)
    canvas = np.full((h, w, 3), 128, np.uint8)
    x0, y0 = (w - big.shape[1]) // 2, (h - big.shape[0]) // 2
    canvas[y0:y0 + big.shape[0], x0:x0 + big.shape[1]] = big
    path = folder / f"{w}x{h}" / ("photo.png" if png else "photo.jpg")
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), canvas, [cv2.IMWRITE_JPEG_QUALITY, 92] if not png else [cv2.IMWRITE_PNG_COMPRESSION, 1])
    lm = (landmarks + 0.5) * s - 0.5 + np.array([x0, y0], np.float32)
    lm_path = folder / f"{w}x{h}" / "photo.pts"
    pts.write_points(lm_path, lm.astype(np.float32))
    return path, lm_path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--shared", default=os.environ.get("FACESYNTH_SHARED", ROOT.parent / "shared"))
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--tables", default=None)
    ap.add_argument("--png", action="store_true", help="the 99 MP photo as PNG (decoded whole, then reduced)")
    a = ap.parse_args()
    images = sorted((Path(a.shared) / "faces" / "lfw-view1" / "images").rglob("*.jpg"))[: a.n]
    if len(images) < a.n:
        sys.exit(f"need {a.n} LFW View 1 images under {a.shared}/faces/lfw-view1/images")
    tmp = Path(tempfile.mkdtemp(prefix="facesynth-bench-memory-"))
    tables = Path(a.tables) if a.tables else tmp / "tables"
    if not a.tables:
        print("baking the default tables ...", flush=True)
        facesynth(["bake", "--config", str(ROOT / "configs" / "bake.yaml"), "--out", str(tables), "--quiet"])
    manifest = tmp / "images.txt"
    manifest.write_text("".join(f"{p}\n" for p in images))
    run = ["--workers", "2", "--quiet"]
    facesynth(["landmarks", "--manifest", str(manifest), "--out", str(tmp / "lm"), *run])
    facesynth(["render", "--manifest", str(manifest), "--landmarks", str(tmp / "lm"), "--tables", str(tables),
               "--out", str(tmp / "renders"), *run])
    rows = [(f"landmarks, {a.n} LFW images, --workers 2", *peak(tmp / "lm")),
            (f"render, {a.n} LFW images, --workers 2", *peak(tmp / "renders"))]

    from facesynth.landmarks import open_landmarks

    store = open_landmarks(tmp / "lm")
    key = next(k for k in store.keys())
    kind = "PNG" if a.png else "JPEG"
    cases = [(11480, 8610, "decoded reduced (default)", []),
             (11480, 8610, "decoded whole", ["--set", "image.max_decode_pixels=200000000"]),
             (4608, 3456, "decoded whole (under the default limit)", [])]
    for i, (w, h, label, extra) in enumerate(cases):
        photo, lm_file = big_photo(Path(store.record(key)["path"]), store.get(key), tmp, a.png, w, h)
        one = tmp / f"huge-{i}.csv"
        one.write_text(f"path,key,landmarks\n{photo},huge,{lm_file}\n")
        lm_out, r_out = tmp / f"lm-huge-{i}", tmp / f"r-huge-{i}"
        facesynth(["landmarks", "--manifest", str(one), "--out", str(lm_out), "--workers", "1", "--quiet", *extra])
        facesynth(["render", "--manifest", str(one), "--tables", str(tables), "--out", str(r_out), "--workers", "1",
                   "--quiet", *extra])
        mp = f"{w * h / 1e6:.1f} MP {kind}"
        rows.append((f"landmarks, one {mp}, {label}", peak(lm_out)[0], None))
        rows.append((f"render, one {mp} (.pts landmarks), {label}", peak(r_out)[0], None))
    print(f"\npeak RSS (MB) as the runner measures it, this machine ({os.cpu_count()} cores)")
    print(f"{'job':<75} {'main':>6} {'worker':>7}")
    for name, main_mb, worker_mb in rows:
        print(f"{name:<75} {main_mb:>6.0f} {'' if worker_mb is None else f'{worker_mb:7.0f}':>7}")
    print(f"\n(outputs in {tmp})")


if __name__ == "__main__":
    main()

#!/usr/bin/env python
"""Benchmark of the recognition side: the embedding engines, end-to-end extraction, LFW View 1.

Prints measured figures, one process, one thread per engine (cv2.setNumThreads(1),
onnxruntime intra_op_num_threads=1); every speed comparison runs dlib and the fast engines
interleaved in the same rounds, so the ratios hold on a shared machine:

1. engines: parity of the converted network with dlib's own (cosine and largest coordinate
   difference over ``--parity-chips`` LFW chips) and the ResNet pass in ms per chip (batches of
   12 and of 1) for dlib, onnxruntime and OpenCV DNN;
2. end to end: ``Embedder.embed`` per photo (JPEG decode, HOG, 5-point chips, network; flip
   on) over ``--n`` LFW images, dlib vs the fast engine, and where the fast path's time goes;
3. rendered views: one ``embed`` call per item of its 6 rendered views (batched, flip on), views/s,
   aligned from the landmarks the render index records (the default) and, for comparison, found
   by HOG (renders from ``--renders``, else made here once from LFW images under ``--out``);
4. LFW View 1 ``pairsDevTest.txt`` per engine (``--lfw-engines``): accuracy with threshold (and a
   fitted projection) from ``pairsDevTrain.txt``, and the feature extraction rate of the run per
   core (``--landmarks`` / ``--renders``: the LFW View 1 landmarks and renders, for the variants);
5. the defaults' choice: projection / similarity candidates (none, PCA + power, WCCN / LDA from
   photos or photos + renders) scored by a hold-out inside DevTrain only (its people in 5 folds),
   and the weight of the cross-pose comparison (``match: cross``) and the frontal pool
   (``{views: all, max_yaw: 30}``) on the same hold-out;
6. UMIST cross-pose verification (profile half vs frontal half of each sweep, 2 folds of 10 people,
   threshold from the other fold), projection none vs WCCN learned from the other fold's photos
   and renders, ``match: cross`` variants reading the yaw of photos without landmarks' pose with
   a yaw model learned from the other fold's renders (``--umist``: its manifest, landmarks and
   renders, else made once under ``--out``).

    python scripts/bench_evaluate.py                       # everything (dlib's LFW run is slow)
    python scripts/bench_evaluate.py --skip-lfw            # engines, end to end, renders
    python scripts/bench_evaluate.py --lfw-engines auto --renders R   # + pooled renders variants

Features are cached under ``--out`` (rerunning is instant). Uses $FACESYNTH_SHARED/faces/lfw-view1
(default ../shared).
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from facesynth import evaluate as E  # noqa: E402
from facesynth import metrics as M  # noqa: E402
from facesynth.config import defaults, load_config  # noqa: E402
from facesynth.embed import EMBED_SCHEMA, ResNetEngine, make_embedder  # noqa: E402
from facesynth.imageio import read_image  # noqa: E402
from facesynth.runner import RUN_SCHEMA  # noqa: E402

LFW = Path(os.environ.get("FACESYNTH_SHARED", ROOT.parent / "shared")) / "faces" / "lfw-view1"


def _cfg(**kw) -> dict:
    return {**defaults(EMBED_SCHEMA)["embed"], **kw}


def _lfw_paths(n: int) -> list[Path]:
    paths = sorted((LFW / "images").glob("*/*.jpg"))
    return paths[:: max(1, len(paths) // n)][:n]


class Clock:
    """Wall and CPU seconds of this process (every engine runs one thread: CPU time is the per-core
    cost even while other jobs share the cores; wall time is what a quiet machine would show)."""

    def __init__(self):
        self.wall = self.cpu = 0.0

    def __enter__(self):
        self._w, self._c = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall += time.perf_counter() - self._w
        self.cpu += time.process_time() - self._c


def _rounds(runs: dict, rounds: int) -> dict[str, np.ndarray]:
    """Interleaved timing: each round calls every fn once, in turn. name -> (rounds, 2) seconds
    per call, columns wall and CPU."""
    out: dict[str, list] = {k: [] for k in runs}
    for _ in range(rounds):
        for k, fn in runs.items():
            with Clock() as c:
                fn()
            out[k].append((c.wall, c.cpu))
    return {k: np.array(v) for k, v in out.items()}


def _rate(times: np.ndarray, n: int, unit: str) -> str:
    """Per-core rate from the median wall and CPU times of `n` units."""
    w, c = np.median(times, axis=0)
    return f"{n / c:6.1f} {unit}/s per core by CPU time ({n / w:.1f} by wall time)"


def _ratio(times: dict, a: str, b: str) -> str:
    """Median over rounds of time(a) / time(b), by CPU and by wall time."""
    r = np.median(times[a] / times[b], axis=0)
    return f"{r[1]:.1f}x by CPU time ({r[0]:.1f}x by wall time)"


def bench_engines(n_chips: int, rounds: int) -> None:
    dl = make_embedder(_cfg(engine="dlib"))
    rgbs = [cv2.cvtColor(read_image(p), cv2.COLOR_BGR2RGB) for p in _lfw_paths(n_chips)]
    chips = np.stack(dl.chips(rgbs, [dl.finder.find(r, None, "auto")[0] for r in rgbs]))
    engines = {b: ResNetEngine(b) for b in ("onnxruntime", "opencv")}
    print(f"1. engines: dlib {__import__('dlib').__version__} (BLAS {__import__('dlib').DLIB_USE_BLAS}), "
          f"the converted network on {', '.join(engines)}; {len(chips)} LFW chips")
    with Clock() as c:
        ref = dl.descriptors(list(chips))
    print(f"  dlib on all chips: {1000 * c.cpu / len(chips):.1f} CPU ms/chip ({1000 * c.wall / len(chips):.1f} wall)")
    for name, eng in engines.items():
        got = eng.embed_chips(chips)
        cos = (got * ref).sum(1) / np.linalg.norm(got, axis=1) / np.linalg.norm(ref, axis=1)
        norm = np.median(np.linalg.norm(ref, axis=1))
        print(f"  parity {name:>11}: cosine to dlib min {cos.min():.7f} median {np.median(cos):.7f}; "
              f"largest coordinate difference {np.abs(got - ref).max():.2e} (descriptor norm ~{norm:.2f})")
    b12 = chips[:12]
    runs = {"dlib": lambda: dl.descriptors(list(b12))}
    for name, eng in engines.items():
        runs[name] = lambda eng=eng: eng.embed_chips(b12)
        runs[f"{name} (batch 1)"] = lambda eng=eng: eng.embed_chips(b12[:1])
    for fn in runs.values():
        fn()  # warm up
    times = _rounds(runs, rounds)
    print(f"  ResNet pass, {rounds} interleaved rounds, median CPU (wall) ms per chip, batches of 12 unless said:")
    for k in times:
        times[k] = times[k] / (1 if "batch 1" in k else 12)
        w, c = 1000 * np.median(times[k], axis=0)
        extra = f"; dlib / this: {_ratio(times, 'dlib', k)}" if k != "dlib" else ""
        print(f"    {k:>23}: {c:6.1f} ms ({w:.1f}){extra}")


def bench_end_to_end(n: int, rounds: int) -> None:
    paths = _lfw_paths(n)
    fast, dl = make_embedder(_cfg()), make_embedder(_cfg(engine="dlib"))
    print(f"\n2. end to end: embed() per photo (read JPEG, HOG, 5-point chips, network, flip on) over {n} LFW "
          f"photos; fast engine = {fast.engine_name}")

    def per_photo(e):
        return lambda: [e.embed([read_image(p)]) for p in paths]
    fast.embed([read_image(paths[0])])
    times = _rounds({"dlib": per_photo(dl), "fast": per_photo(fast)}, rounds)
    for k, v in times.items():
        print(f"  {k:>5}: {_rate(v, n, 'photos')}")
    print(f"  fast / dlib: {_ratio(times, 'dlib', 'fast')}")
    # where the fast path's time goes (the same steps embed() runs, timed one by one)
    read, hog, chip, net, hows = Clock(), Clock(), Clock(), Clock(), []
    for p in paths:
        with read:
            rgb = cv2.cvtColor(read_image(p), cv2.COLOR_BGR2RGB)
        with hog:
            (x, y, w, h), how = fast.finder.find(rgb, None, "auto")
        hows.append(how)
        with chip:
            mir = np.ascontiguousarray(rgb[:, ::-1])
            chips = fast.chips([rgb, mir], [(x, y, w, h), (rgb.shape[1] - x - w, y, w, h)])
        with net:
            fast.descriptors(chips)
    parts = {"read+decode": read, "face finding (HOG)": hog, "5-point shape + chip, x2": chip,
             "network, 2 chips": net}
    total = sum(c.cpu for c in parts.values())
    print(f"  fast path per photo, CPU ms: {1000 * total / n:.1f} = " + " + ".join(
        f"{k} {1000 * c.cpu / n:.1f} ({100 * c.cpu / total:.0f} %)" for k, c in parts.items())
          + f"; {hows.count('center')} of {n} photos had no HOG face (those also ran the upsampled HOG)")


def _make_renders(out: Path, n: int) -> Path:
    """Render the first `n` LFW photos once (default bake, landmarks, render) under `out`."""
    from facesynth import bake, landmarks, render
    from facesynth.manifest import Item, write_manifest

    r_out = out / "renders"
    if (r_out / "index-00000.csv").exists():
        return r_out
    items = [Item(key=f"{p.parent.name}/{p.stem}", path=p, subject=p.parent.name) for p in _lfw_paths(n)]
    manifest = write_manifest(items, out / "render-manifest.csv")
    run = {"workers": 1, "quiet": True}
    bake.run(load_config(bake.SCHEMA, extra={"io": {"out": str(out / "tables")}}))
    landmarks.run(load_config({**RUN_SCHEMA, **landmarks.SCHEMA}, extra={
        "io": {"manifest": str(manifest), "out": str(out / "landmarks")}, "run": run}))
    render.run(load_config({**RUN_SCHEMA, **render.SCHEMA}, extra={
        "io": {"manifest": str(manifest), "landmarks": str(out / "landmarks"), "tables": str(out / "tables"),
               "out": str(r_out)}, "run": run}))
    return r_out


def bench_render_views(render_dir: Path, max_items: int, rounds: int) -> None:
    from facesynth.render.outputs import OutputReader, read_render_index

    index = read_render_index(render_dir)
    reader = OutputReader()
    rows = [(k, v, loc) for k, r in index.by_key.items() for v, loc in r][:6 * max_items]
    views = [reader.read_image(loc) for _, _, loc in rows]
    points = [index.landmarks(k, v)[0] for k, v, _ in rows]
    items = [(views[i:i + 6], points[i:i + 6]) for i in range(0, len(views) - 5, 6)]  # batches of 6
    if not items:
        print(f"\n3. rendered views: fewer than 6 views in {render_dir}")
        return
    with_points = sum(p is not None for p in points[:6 * len(items)])
    poses = sorted({v.split("_")[0] for _, v, _ in rows})
    fast, dl = make_embedder(_cfg()), make_embedder(_cfg(engine="dlib"))
    n = 6 * len(items)
    print(f"\n3. rendered views: {len(items)} batches of 6 views ({', '.join(poses)}; {render_dir}), one embed() "
          f"call per batch, flip on; {with_points} of {n} views have landmarks in the index")

    def per_item(e, face="auto", landmarks=True):
        return lambda: [e.embed(v, None, face, 0.49, p if landmarks else None) for v, p in items]
    fast.embed(items[0][0], None, "auto", 0.49, items[0][1])
    chips = np.stack(fast.chips([cv2.cvtColor(v, cv2.COLOR_BGR2RGB) for v in items[0][0]],
                                [(57.0, 57.0, 110.0, 110.0)] * 6) * 2)
    runs = {"fast, from index landmarks": per_item(fast), "dlib, from index landmarks": per_item(dl),
            "fast, HOG else centred box": per_item(fast, landmarks=False),
            "fast, render_face center": per_item(fast, "center", False),
            "fast, network only (12 chips)": lambda: [fast.descriptors(chips) for _ in items]}
    times = _rounds(runs, rounds)
    for k, v in times.items():
        print(f"  {k:>29}: {_rate(v, n, 'views')}")
    print(f"  fast / dlib (both from landmarks): {_ratio(times, 'dlib, from index landmarks', 'fast, from index landmarks')}")
    print(f"  landmarks / HOG (both fast): {_ratio(times, 'fast, HOG else centred box', 'fast, from index landmarks')}")
    hog, found = Clock(), 0
    for vs, _ in items:
        for v in vs:
            rgb = cv2.cvtColor(v, cv2.COLOR_BGR2RGB)
            with hog:
                found += fast.finder.find(rgb, None, "auto", 0.49)[1] == "hog"
    print(f"  HOG face finding alone (what landmarks save): {1000 * hog.cpu / n:.1f} CPU ms/view (HOG found "
          f"{found} of {n} views; the rest also ran the upsampled HOG before the centred box)")


def _cpu_seconds() -> float:
    import resource

    return sum(resource.getrusage(who).ru_utime + resource.getrusage(who).ru_stime
               for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))


def bench_lfw(out: Path, engine: str, renders: str | None, workers: int | None, cv: bool,
              landmarks: str | None = None) -> Path:
    variants = ["real"] + (["real+aligned", "real+renders", "all", "renders", "{views: all, match: pose}",
                            "{views: all, match: pose, fuse: max}", "{views: real+renders, match: cross}",
                            "{views: all, match: cross}", "{views: real+renders, match: cross, weight: 0.5}",
                            "{views: all, max_yaw: 30}"]
                           if renders else [])
    sets = [f"evaluate.pairs={LFW / 'pairsDevTest.txt'}", f"io.out={out / ('lfw-' + engine)}", "run.quiet=true",
            f"evaluate.variants=[{', '.join(variants)}]", f"embed.engine={engine}", f"io.cache={out / 'features'}"]
    if cv:
        sets.append("evaluate.train_pairs=cv")
    if renders:
        sets.append(f"io.renders={renders}")
    if landmarks:
        sets.append(f"io.landmarks={landmarks}")
    if workers:
        sets.append(f"run.workers={workers}")
    cfg = load_config({**RUN_SCHEMA, **E.SCHEMA}, None, sets)
    t = time.time()
    cpu0 = _cpu_seconds()
    res = E.run(cfg, progress=True)
    cpu = _cpu_seconds() - cpu0  # this process and its (finished) worker processes
    feats = res["report"]["features"]
    how = "10-fold cross validation inside it" if cv else "threshold and PCA on pairsDevTrain.txt"
    print(f"\n4. LFW View 1 pairsDevTest.txt, engine {engine} = {res['report']['embedder']['engine']}, {how} "
          f"({time.time() - t:.0f} s incl. feature extraction):")
    if feats["done"]:
        w = workers or len(os.sched_getaffinity(0))
        print(f"  feature extraction: {feats['done']} photos in {feats['seconds']:.0f} s with {w} workers = "
              f"{feats['done'] / feats['seconds'] / w:.1f} photos/s per core by wall time; {cpu:.0f} CPU s in all "
              f"= {feats['done'] / cpu:.1f} photos per CPU second (runner, decoding and evaluation included)")
    else:
        print("  (features from the cache: rerun with a fresh --out for the extraction rate)")
    print(res["table"])
    for v in res["report"]["variants"]:
        a = v["accuracy"]
        spread = f"+- {a['std']:.4f} std over folds" if a.get("std") is not None else f"+- {a['sem']:.4f} s.e."
        print(f"  {v['name']:>28}: accuracy {a['mean']:.4f} ({spread}), "
              f"EER {v['verification']['eer']:.4f}, AUC {v['verification']['auc']:.4f}, "
              f"pooled views/image {v['pooling']['mean_views']:.2f}, fallbacks {v['pooling']['fallback']}")
    return Path(feats["cache"])


# ------------------------------------------------------------------ 5. choosing defaults on DevTrain


def _devtrain_folds(keys: list[str], k: int = 5, seed: int = 0) -> list[tuple[list, list, list]]:
    """Hold-out inside LFW View 1 DevTrain only: its people split in `k` folds (by a hash of the
    name); per fold, training keys = the other folds' photos, genuine pairs = every pair of photos
    of one of the fold's people, impostors = 20x as many random pairs of two of its people."""
    import hashlib

    people = {ln.split("\t")[0] for ln in (LFW / "peopleDevTrain.txt").read_text().splitlines()[1:]}
    keys = [x for x in keys if x.split("/")[0] in people]
    fold = {x: int(hashlib.md5(x.split("/")[0].encode()).hexdigest(), 16) % k for x in keys}
    rng = np.random.default_rng(seed)
    out = []
    for f in range(k):
        ks = sorted(x for x in keys if fold[x] == f)
        by: dict[str, list] = {}
        for x in ks:
            by.setdefault(x.split("/")[0], []).append(x)
        gen = [(a, b) for p in by.values() for i, a in enumerate(p) for b in p[i + 1:]]
        ia, ib = rng.integers(0, len(ks), (2, 60 * len(gen)))
        imp = [(ks[i], ks[j]) for i, j in zip(ia, ib) if ks[i].split("/")[0] != ks[j].split("/")[0]][:20 * len(gen)]
        out.append(([x for x in keys if fold[x] != f], gen, imp))
    return out


def bench_choose_defaults(cache: Path) -> None:
    """Projection and similarity candidates scored on the DevTrain hold-out (`_devtrain_folds`)."""
    from facesynth.features import load_features
    from facesynth.pooling import view_matches
    from facesynth.projection import Projection

    fs = load_features(cache)
    keys = sorted(set(fs.keys.tolist()))
    folds = _devtrain_folds(keys)
    rows_of: dict[str, list[int]] = {}
    for i, k in enumerate(fs.keys.tolist()):
        rows_of.setdefault(k, []).append(i)
    variants = {"real": ("real",), "real+aligned": ("real", "aligned"), "real+renders": ("real", "renders"),
                "all": ("all",)}
    pooled = {n: dict(zip(keys, fs.pool(t, keys).X.astype(np.float64))) for n, t in variants.items()}

    def samples(train, tokens):
        idx = [i for k in train for i in rows_of[k] if view_matches(str(fs.views[i]), tokens)]
        return fs.X[idx].astype(np.float64), np.array([fs.keys[i].split("/")[0] for i in idx])

    candidates = {
        "none, cosine (new default)": (None, "cosine"),
        "none, correlation": (None, "correlation"),
        "PCA + power 0.5, correlation (paper)": (lambda F, t: Projection.fit(np.stack([F[k] for k in t])),
                                                 "correlation"),
        "PCA + power 0.5, cosine": (lambda F, t: Projection.fit(np.stack([F[k] for k in t])), "cosine"),
    }
    for sv, tok in (("real", ("real",)), ("real+renders", ("real", "renders"))):
        for method, shrink in (("wccn", 0.5), ("wccn", 0.8), ("lda", 0.5)):
            candidates[f"{method} shrink {shrink} from {sv} samples, cosine"] = (
                (lambda tok_, m_, s_: lambda F, t: Projection.fit(*samples(t, tok_)[:1], pca=False, alpha=1.0,
                                                                 labels=samples(t, tok_)[1], supervised=m_,
                                                                 shrink=s_))(tok, method, shrink), "cosine")
    print(f"\n5. defaults chosen on LFW View 1 DevTrain only: its people in 5 folds, projection fitted on the "
          f"other folds' photos, {sum(len(g) for _, g, _ in folds)} genuine + {sum(len(i) for _, _, i in folds)} "
          "impostor pairs; mean over folds of accuracy (best threshold per fold) / EER / TAR@FAR=0.1 %")
    for name, (fit, kind) in candidates.items():
        cells = []
        for vname in ("real", "real+aligned", "real+renders", "all"):
            F = pooled[vname]
            res = []
            for train, gen, imp in folds:
                P = fit(F, train) if fit else None
                pairs = gen + imp
                A = np.stack([F[a] for a, _ in pairs])
                B = np.stack([F[b] for _, b in pairs])
                if P is not None:
                    A, B = P.project(A), P.project(B)
                lab = np.r_[np.ones(len(gen), bool), np.zeros(len(imp), bool)]
                sc = M.similarity(A, B, kind)
                ver = M.verification(sc, lab, [1e-3])
                res.append((M.best_threshold(sc, lab)[1], ver.eer, ver.tar_at_far[0].tar))
            a, e, t = np.mean(res, axis=0)
            cells.append(f"{vname} {100 * a:.2f}/{100 * e:.2f}/{100 * t:.1f}")
        print(f"  {name:>44}: " + "  ".join(cells))


def _holdout(feats, folds) -> str:
    """accuracy (best threshold per fold) / EER / TAR@FAR=0.1 % of `feats` (a `scoring.KeyFeatures`) on
    the DevTrain hold-out folds, mean over folds (nothing is fitted: the folds only pool the pairs)."""
    res = []
    for _, gen, imp in folds:
        pairs = gen + imp
        lab = np.r_[np.ones(len(gen), bool), np.zeros(len(imp), bool)]
        sc = feats.score(None, [a for a, _ in pairs], [b for _, b in pairs], "cosine")
        ver = M.verification(sc, lab, [1e-3])
        res.append((M.best_threshold(sc, lab)[1], ver.eer, ver.tar_at_far[0].tar))
    a, e, t = np.mean(res, axis=0)
    return f"{100 * a:.2f}/{100 * e:.2f}/{100 * t:.1f}"


def bench_choose_cross_weight(cache: Path, weights: Sequence[float] = (0.0, 0.25, 0.5, 1.0)) -> None:
    """The weight of ``match: cross``, and the frontal pool (``{views: all, max_yaw: 30}``: the photo,
    its aligned view and its renders at most 30 degrees from frontal), scored on the DevTrain
    hold-out (`_devtrain_folds`) against the photos alone: accuracy / EER / TAR@FAR=0.1 %, mean
    over folds, per view spec."""
    from facesynth.evaluate import variant_list
    from facesynth.features import load_features
    from facesynth.scoring import CrossPoseFeatures

    fs = load_features(cache)
    keys = sorted(set(fs.keys.tolist()))
    folds = _devtrain_folds(keys)
    print("\n5b. match: cross weight on the same DevTrain hold-out (weight 0 = the photos alone, i.e. real or "
          "real+aligned); accuracy / EER / TAR@FAR=0.1 %, mean over folds")
    for spec in (("real", "renders"), ("all",)):
        cells = [f"w={w:g} {_holdout(CrossPoseFeatures(fs, spec, keys, True, w), folds)}" for w in weights]
        print(f"  {'+'.join(spec):>14}: " + "  ".join(cells))
    pooled = variant_list(["real", "real+aligned", {"views": "all", "max_yaw": 30}])
    print("  pooled: " + "  ".join(f"{v.name} {_holdout(v.features(fs, keys, True), folds)}" for v in pooled))


# ------------------------------------------------------------------ 6. UMIST cross-pose

# per person, the image the sweep is most frontal at (read off the contact sheets: most sweeps end
# frontal at image 19; these turn back or pass frontal earlier)
UMIST_FRONTAL = {6: 9, 7: 13, 18: 8, 20: 10}


def umist_pairs(people: Sequence[int]) -> tuple[list, list, list]:
    """Cross-pose pairs over UMIST `people`: per person its 19 images ranked by their distance along
    the sweep from the most frontal one; the 9 farthest are the profile half, the 9 nearest the
    frontal half. Genuine: every (profile, frontal) pair of a person (81); impostor: each profile
    image with the frontal-half image of the same rank of another person (81 per person)."""
    def halves(s):
        f = UMIST_FRONTAL.get(s, 19)
        order = sorted(range(1, 20), key=lambda i: (-abs(i - f), i))
        return order[:9], sorted(order[-9:], key=lambda i: abs(i - f))

    def key(s, i):
        return f"subject_{s:02d}/{i:02d}"
    a, b, same = [], [], []
    people = list(people)
    for j, s in enumerate(people):
        prof, front = halves(s)
        for n, p in enumerate(prof):
            for m, f in enumerate(front):
                a.append(key(s, p))
                b.append(key(s, f))
                same.append(1)
                t = people[(j + 1 + (n * 9 + m) % (len(people) - 1)) % len(people)]
                a.append(key(s, p))
                b.append(key(t, halves(t)[1][m]))
                same.append(0)
    return a, b, same


def _umist_prepare(out: Path) -> tuple[Path, Path, Path]:
    """A manifest of every UMIST image, its landmarks and renders (default bake), made once."""
    from facesynth import bake, landmarks, render
    from facesynth.manifest import Item, write_manifest

    umist = LFW.parent / "umist"
    manifest = out / "umist.csv"
    lm, r_out, tables = out / "landmarks", out / "renders", out / "tables"
    if (r_out / "index-00000.csv").exists():
        return manifest, lm, r_out
    items = [Item(key=f"{p.parent.name}/{p.stem}", path=p, subject=p.parent.name)
             for p in sorted(umist.glob("subject_*/*.png"))]
    write_manifest(items, manifest)
    run = {"quiet": True, "max_failure_rate": 1.0}
    bake.run(load_config(bake.SCHEMA, extra={"io": {"out": str(tables)}}))
    landmarks.run(load_config({**RUN_SCHEMA, **landmarks.SCHEMA}, extra={
        "io": {"manifest": str(manifest), "out": str(lm)}, "run": run}))
    render.run(load_config({**RUN_SCHEMA, **render.SCHEMA}, extra={
        "io": {"manifest": str(manifest), "landmarks": str(lm), "tables": str(tables), "out": str(r_out)},
        "run": run}))
    return manifest, lm, r_out


def bench_umist(out: Path, prepared: Path | None, variants: list[str]) -> None:
    """UMIST cross-pose verification, 2 folds of 10 people: threshold from the other fold's pairs;
    projection none, or wccn learned by train-features from the other fold's photos and renders."""
    from facesynth import train_features as T

    out.mkdir(parents=True, exist_ok=True)
    manifest, lm, renders = (prepared / "umist.csv", prepared / "landmarks", prepared / "renders") if prepared \
        else _umist_prepare(out / "data")
    folds = (range(1, 11), range(11, 21))
    for f, people in enumerate(folds):
        a, b, same = umist_pairs(people)
        (out / f"pairs-{f}.csv").write_text("a,b,same\n" + "".join(f"{x},{y},{z}\n" for x, y, z in zip(a, b, same)))
        keys = tuple(f"subject_{s:02d}/" for s in people)
        lines = manifest.read_text().splitlines()
        col = next(csv.reader(lines[:1])).index("key")  # the manifest's own column order (write_manifest: path first)
        rows = [ln for ln, rec in zip(lines[1:], csv.reader(lines[1:])) if rec and rec[col].startswith(keys)]
        (out / f"train-{f}.csv").write_text(lines[0] + "\n" + "\n".join(rows) + "\n")
    common = [f"io.manifest={manifest}", f"io.landmarks={lm}", f"io.renders={renders}", "run.quiet=true",
              f"io.cache={out / 'features'}", "evaluate.protocol=pairs", f"evaluate.variants=[{', '.join(variants)}]",
              "evaluate.fars=[0.01]", "evaluate.plots=false"]
    results: dict = {}
    for f in (0, 1):  # a yaw model per fold, from the other fold's rendered views (for match: cross)
        tres = T.run(load_config({**RUN_SCHEMA, **T.SCHEMA}, None, [
            f"io.manifest={out / f'train-{1 - f}.csv'}", f"io.landmarks={lm}", f"io.renders={renders}",
            f"io.out={out / f'model-yaw-{1 - f}'}", f"io.cache={out / 'features-train'}", "run.quiet=true",
            "pca.enabled=false", "pca.power_alpha=1.0", "train.yaw_model=true"]), progress=False)
        print(f"  fold {f}: {tres['text'].splitlines()[1]}")
    for proj in ("none", "wccn"):
        for f in (0, 1):
            sets = common + [f"evaluate.pairs={out / f'pairs-{f}.csv'}", f"evaluate.train_pairs={out / f'pairs-{1 - f}.csv'}",
                             f"io.out={out / f'eval-{proj}-{f}'}",
                             f"io.yaw_model={out / f'model-yaw-{1 - f}' / 'yaw_model.npz'}"]
            if proj != "none":
                model = out / f"model-{proj}-{1 - f}"
                tres = T.run(load_config({**RUN_SCHEMA, **T.SCHEMA}, None, [
                    f"io.manifest={out / f'train-{1 - f}.csv'}", f"io.landmarks={lm}", f"io.renders={renders}",
                    f"io.out={model}", f"io.cache={out / 'features-train'}", "run.quiet=true", "pca.enabled=false",
                    "pca.power_alpha=1.0", f"pca.supervised={proj}", "train.views=real+renders"]), progress=False)
                print(f"  fold {f}: {tres['text'].splitlines()[0]}")
                sets += ["evaluate.projection=model", f"io.model={model / 'projection.npz'}"]
            res = E.run(load_config({**RUN_SCHEMA, **E.SCHEMA}, None, sets), progress=False)
            for v in res["report"]["variants"]:
                results.setdefault((proj, v["name"]), []).append((v["accuracy"]["mean"], v["verification"]["eer"]))
    print("\n6. UMIST cross-pose (profile half vs frontal half of each sweep), 2 folds of 10 people, threshold "
          "from the other fold; accuracy / EER, mean of the folds:")
    for (proj, name), r in results.items():
        a, e = np.mean(r, axis=0)
        print(f"  projection {proj:>5}, {name:>28}: accuracy {100 * a:.2f} %  EER {100 * e:.2f} %  "
              f"(folds {', '.join(f'{100 * x[0]:.1f}' for x in r)})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--parity-chips", type=int, default=500, help="LFW chips compared with dlib")
    ap.add_argument("--n", type=int, default=60, help="LFW photos of the end-to-end figure")
    ap.add_argument("--rounds", type=int, default=5, help="interleaved timing rounds")
    ap.add_argument("--render-items", type=int, default=20, help="batches of 6 rendered views timed (and LFW "
                    "photos rendered when --renders is not given)")
    ap.add_argument("--out", type=Path, default=Path("/tmp/facesynth-bench-evaluate"))
    ap.add_argument("--renders", default=None, help="render output folder of the LFW View 1 images")
    ap.add_argument("--lfw-engines", default="auto,dlib", help="engines whose LFW View 1 accuracy is measured")
    ap.add_argument("--cv", action="store_true", help="threshold and PCA by 10-fold cross validation inside "
                    "pairsDevTest.txt (when only its images were rendered) instead of pairsDevTrain.txt")
    ap.add_argument("--landmarks", default=None, help="facesynth landmarks output of the LFW View 1 images")
    ap.add_argument("--umist", type=Path, default=None, help="folder with umist.csv, landmarks/ and renders/ of "
                    "UMIST (default: made once under --out)")
    ap.add_argument("--umist-variants", default="real; real+aligned; real+renders; all; real+yaw00*; "
                    "real+aligned+yaw00*; {views: all, match: pose}; {views: all, match: pose, fuse: max}; "
                    "{views: real+renders, match: cross}; {views: all, match: cross}; "
                    "{views: real+renders, match: cross, weight: 0.5}; {views: all, max_yaw: 30}",
                    help="pooling variants of the UMIST cross-pose figure, separated by ';'")
    ap.add_argument("--workers", type=int, default=None)
    for part in ("engines", "end-to-end", "renders", "lfw", "choice", "umist"):
        ap.add_argument(f"--skip-{part}", action="store_true")
    args = ap.parse_args()
    if not LFW.is_dir():
        sys.exit(f"LFW View 1 not found at {LFW}")
    cv2.setNumThreads(1)
    if not args.skip_engines:
        bench_engines(args.parity_chips, args.rounds)
    if not args.skip_end_to_end:
        bench_end_to_end(args.n, args.rounds)
    if not args.skip_renders:
        rdir = Path(args.renders) if args.renders else _make_renders(args.out / "render-sample", args.render_items)
        bench_render_views(rdir, args.render_items, args.rounds)
    if not args.skip_lfw:
        for engine in args.lfw_engines.split(","):
            cache = bench_lfw(args.out, engine.strip(), args.renders, args.workers, args.cv, args.landmarks)
        if not args.skip_choice:
            bench_choose_defaults(cache)
            if args.renders:
                bench_choose_cross_weight(cache)
    if not args.skip_umist:
        bench_umist(args.out / "umist", args.umist, [v.strip() for v in args.umist_variants.split(";")])


if __name__ == "__main__":
    main()

#!/usr/bin/env python
"""Speed of `facesynth render` on real LFW images: render-only per view, end-to-end images/s on
one and two workers, worker memory, large photos (LFW enlarged 3x and 6x: reduced before sampling
against sampled as they are) and the CASIA-WebFace projection. Prints measured figures.

    python scripts/bench_render.py [--tables ../tables] [--landmarks ../lfw-landmarks] [--images 700]

Render-only (paper Table I: pose estimation excluded) times `render.warp.render_view` per view
at 224x224 — projection of the table with K^I[R|t] + one cv2.remap + composition — on ~3 views
per image, over `--passes` passes: the first pass (which also makes what a worker makes once) and
each view's best (timeit's convention) are printed; the per-image input preparation (out-of-image
fill) is timed separately and also shown amortised per view. End to end runs in a fresh process,
as a worker starts. OpenCV runs single-threaded. The
machine is shared: the script prints `uptime` and the CPU time of each section, and should be
rerun when the load is low.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from facesynth import imageio, render
from facesynth.render import destreak, native, source, targets, warp
from facesynth.render.beyond_jaw import JawPhoto
from facesynth.render.renderer import photo_choices, sees_own_side

CASIA_IMAGES = 494_414
PAPER_CORE_HOURS = 384.0  # 4 h on 96 cores (paper Sec. VI-A)


def load_landmarks(lfw: Path, landmarks: Path | None, n: int) -> list[tuple[str, Path, np.ndarray]]:
    """(key, image path, (68, 2) landmarks) of the first `n` LFW View 1 images that have
    landmarks: from a `facesynth landmarks` output / .pts folder, else detected here with dlib."""
    images = sorted((lfw / "images").glob("*/*.jpg"))
    keys = [f"{p.parent.name}/{p.stem}" for p in images]
    if landmarks is not None and landmarks.exists():
        from facesynth.landmarks import open_landmarks

        store = open_landmarks(landmarks)
        out = []
        for k, p in zip(keys, images):
            lm = store.get(k)
            if lm is None:
                faces = store.faces(k)
                lm = store.get(faces[0]) if faces else None
            if lm is not None:
                out.append((k, p, np.asarray(lm, np.float32)))
            if len(out) >= n:
                break
        print(f"landmarks: {landmarks} ({len(out)} of the first images)")
        return out
    cache = Path(tempfile.gettempdir()) / f"facesynth-bench-lfw-landmarks-{n}.npz"
    if cache.exists():
        z = np.load(cache)
        print(f"landmarks: dlib (cached in {cache})")
        return [(str(k), lfw / "images" / f"{k}.jpg", p) for k, p in zip(z["keys"], z["points"])]
    import dlib
    import face_recognition_models as frm

    print(f"landmarks: none at {landmarks}; detecting with dlib HOG + 68-point predictor ...", flush=True)
    det = dlib.get_frontal_face_detector()
    pred = dlib.shape_predictor(frm.pose_predictor_model_location())
    out = []
    for k, p in zip(keys, images):
        rgb = cv2.imread(str(p))[:, :, ::-1].copy()
        faces = det(rgb, 1)
        if faces:
            s = pred(rgb, max(faces, key=lambda r: r.area()))
            out.append((k, p, np.array([(q.x, q.y) for q in s.parts()], np.float32)))
        if len(out) >= n:
            break
    np.savez(cache, keys=np.array([o[0] for o in out]), points=np.stack([o[2] for o in out]))
    return out


def stats(ms: list[float]) -> str:
    a = np.asarray(ms)
    return (f"median {np.median(a):.3f} ms, mean {a.mean():.3f} ms, p10 {np.percentile(a, 10):.3f}, "
            f"p90 {np.percentile(a, 90):.3f} (n = {len(a)})")


def render_only(tables_dir: Path, data, passes: int = 3) -> None:
    """Per view, over `passes` passes over the same views: the first pass's time (it also makes
    what a worker makes once: the fills worked out per table) and the best of the passes
    (timeit's convention: the least a view took, with the shared machine's slow moments left out)."""
    print(f"\n== render-only, 224x224, one core (pose estimation excluded; per view: first pass, and the best of "
          f"{passes} passes) ==")
    for _, path, _ in data[:40]:  # warm-up (allocator, caches): the first images are not timed
        src = source.prepare_source(imageio.read_image(path))
        src.image, src.base, src.base4, src.image4
    fused = native.available("sampling")
    print(f"fused cubic kernel (facesynth.render._kernels): "
          f"{'in use, ' + native.sampler_isas()[-1] if fused else 'not available: OpenCV'}")
    variants = [
        ("head+background, bicubic", dict(context="head+background", interpolation="cubic"), False),
        ("head+background, bicubic, OpenCV", dict(context="head+background", interpolation="cubic",
                                                  kernel="opencv"), False),
        ("head+background, bilinear", dict(context="head+background", interpolation="linear"), False),
        ("face only, bicubic", dict(context="face", interpolation="cubic"), False),
        ("frontal + soft symmetry, bicubic", dict(context="head+background", interpolation="cubic"), True),
        ("head+background + destreak, bicubic", dict(context="head+background", interpolation="cubic",
                                                     destreak=True), False),
    ]
    for label, kw, sym in variants:
        s = render.RenderSettings(targets=[0] if sym else [0, 40, 75], shapes={"random": 1}, aligned=False,
                                  symmetry=sym, **kw)
        r = render.Renderer.from_folder(tables_dir, s)
        jobs = []  # (source, camera P, centre, table, landmarks, viewing yaw) with pose and prep done beforehand
        prep = []
        for key, path, lm in data:
            img = imageio.read_image(path)
            try:
                cam0 = r.fitter.frontal(lm, r.shapes[0], r.intrinsics(img.shape[1], img.shape[0]))
                if source.should_flip(cam0.yaw, r.baked_side):
                    img, lm = source.flip_input(img, lm)
                K = r.intrinsics(img.shape[1], img.shape[0])
                t0 = time.perf_counter()
                src = r.source(img)
                # the sampling copies and the padded copy for samples outside the photo (built
                # lazily in a real run, when a view needs them)
                if warp.uses_fused_sampler(s.kernel, s.interpolation, src):
                    src.base4, src.image4
                else:
                    src.base, src.image
                prep.append((time.perf_counter() - t0) * 1e3)
                for pose in r.targets(0.0):
                    shape = targets.choose_shapes(key, targets.pose_name(*pose), r.shapes, s.shapes, s.seed)[0]
                    cam = r.fitter.fit(lm, shape, K)
                    photo_yaw = r.view_yaw(cam)  # the table the renderer takes: its true side for a turned photo
                    table = r.with_true_side(pose, shape) if sees_own_side(photo_yaw, s.true_side_from) \
                        else r.tables[pose][shape]
                    jobs.append((src, cam.P, cam.center, table, lm, photo_yaw))
            except Exception:
                continue
        sp = s.symmetry_params if sym else None
        if label == "head+background, bicubic":
            # the floor: one bare cv2.remap per view with the same (precomputed) maps and source
            floor = np.zeros((passes, len(jobs)))
            for k in range(passes):
                for j, (src, P, C, t, *_) in enumerate(jobs):
                    img, maps, border, value = warp.sampling_maps(src, t.warps[s.context], np.float32(P))
                    a = time.perf_counter()
                    cv2.remap(img, maps, None, cv2.INTER_CUBIC, borderMode=border, borderValue=value)
                    floor[k, j] = (time.perf_counter() - a) * 1e3
            print(f"{'bare cv2.remap (floor), bicubic':34s} per view: first pass {stats(floor[0])}")
            print(f"{'':34s} best of {passes}: {stats(floor.min(0))}")
        times = np.zeros((passes, len(jobs)))
        cpus = np.zeros((passes, len(jobs)))
        c0 = time.process_time()
        w0 = time.perf_counter()
        ds = destreak.DestreakParams(sigma=s.destreak_sigma) if s.destreak else None
        grow = s.occlusion_grow if s.occlusion_fill else None  # as the renderer does (render.occlusion_fill)
        for k in range(passes):
            choices = {}  # ... and render.jaw_side / hair_reach: one choice a photo, made on its first view, as
            # the renderer makes them; render.beyond_jaw's copy of the photo, made on its first view that needs it
            for j, (src, P, C, t, lm, photo_yaw) in enumerate(jobs):
                if id(src) not in choices:
                    choices[id(src)] = (*photo_choices(s), JawPhoto(src, lm) if s.beyond_jaw == "skin" else None)
                jaw, reach, jaw_photo = choices[id(src)]
                a, b = time.perf_counter(), time.thread_time()
                cheek = t.beyond_jaw
                jaw_src = jaw_photo.source(cheek.left) if jaw_photo is not None and cheek is not None and \
                    not sees_own_side(photo_yaw, s.true_side_from) else None
                warp.render_view(src, P, t, s.context, s.interpolation, s.background, symmetry=sp, cam_center=C,
                                 destreak_params=ds, kernel=s.kernel, occlusion_grow=grow, landmarks=lm,
                                 photo_yaw=photo_yaw, jaw_side=jaw, hair_reach=reach, jaw_source=jaw_src)
                cpus[k, j] = (time.thread_time() - b) * 1e3
                times[k, j] = (time.perf_counter() - a) * 1e3
        wall = time.perf_counter() - w0
        cpu = time.process_time() - c0
        per_item_views = len(jobs) / max(1, len(prep))
        print(f"{label:34s} per view: first pass {stats(times[0])}; CPU time median {np.median(cpus[0]):.3f} ms")
        print(f"{'':34s} best of {passes}: {stats(times.min(0))}; CPU time median {np.median(cpus.min(0)):.3f} ms")
        print(f"{'':34s} input prep per image (black-border fill + padded copy): median {np.median(prep):.3f} ms "
              f"-> +{np.median(prep) / per_item_views:.3f} ms per view amortised over {per_item_views:.1f} views; "
              f"cpu/wall {cpu / wall:.2f}")
        if label.startswith("head+background, bicubic"):
            print(f"{'':34s} vs the bare cv2.remap, best of {passes}: "
                  f"{np.median(times.min(0)) - np.median(floor.min(0)):+.3f} ms per view")


def end_to_end_in_process(tables_dir: Path, data, landmarks_dir: Path, symmetry: bool = True,
                          rounds: int = 3) -> float:
    """Stage.process (read file, landmarks, pose, 3 views + aligned, encode JPEG) on one core,
    `rounds` times over the same items (the machine is shared: rounds show its noise); returns
    the median rate."""
    from facesynth.manifest import Item

    label = "defaults: soft symmetry on the frontal view" if symmetry else "no soft symmetry"
    cfg = {"io": {"tables": str(tables_dir)}, "image": {},
           "render": {"targets": [0, 40, 75], "shapes": {"random": 1}, "symmetry": symmetry}}
    stage = render.RenderStage(cfg, None)
    stage.setup_worker()
    items = [Item(key=k, path=p, subject=k.split("/")[0], landmarks=landmarks_dir / f"{k}.pts")
             for k, p, _ in data]
    for it in items[:20]:  # warm-up
        try:
            stage.process(it)
        except Exception:
            pass
    print(f"\n== end-to-end, one core, in process (file + landmarks -> 3 views + aligned, JPEG q95, {label}) ==")
    rates = []
    for rnd in range(rounds):
        ok = 0
        st0 = steal_ticks()
        c0, w0 = time.process_time(), time.perf_counter()
        for it in items:
            try:
                stage.process(it)
                ok += 1
            except Exception:
                pass
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        stolen = (steal_ticks() - st0) / os.sysconf("SC_CLK_TCK") / wall / (os.cpu_count() or 1)
        rates.append(len(items) / wall)
        print(f"round {rnd + 1}: {rates[-1]:.1f} images/s wall ({1e3 / rates[-1]:.2f} ms per image; {ok} of "
              f"{len(items)} rendered); {len(items) / cpu:.1f} images/s of CPU time (cpu/wall {cpu / wall:.2f}); "
              f"hypervisor steal {100 * stolen:.0f} % of the machine")
    print(f"median of {rounds} rounds {np.median(rates):.1f} images/s, best {max(rates):.1f}")
    return float(np.median(rates))


def steal_ticks() -> int:
    """CPU time the hypervisor gave to other guests (clock ticks, all CPUs): /proc/stat 'steal'."""
    try:
        with open("/proc/stat") as f:
            return int(f.readline().split()[8])
    except (OSError, IndexError, ValueError):
        return 0


def job_rate(tables_dir: Path, data, landmarks_dir: Path, workers: int, n_small: int, n_large: int,
             keep: Path) -> "JobRate":
    """images/s of `facesynth render` jobs in steady state: the slope between a small and a
    large job (cancels pool start-up and table loading). Outputs go under `keep`, deleted by the
    caller only after every job: ext4 skips recently freed inodes when it creates a file, so a job
    right after thousands of deletions pays for file creation what no real run pays."""
    from facesynth.config import load_config
    from facesynth.runner import RUN_SCHEMA

    times, cpus, steals = {}, {}, {}
    for n in (n_small, n_large):
        d = Path(tempfile.mkdtemp(prefix=f"w{workers}-n{n}-", dir=keep))
        rows = ["path,key,subject,landmarks"]
        for i in range(n):
            k, p, _ = data[i % len(data)]
            rows.append(f"{p},{k}#{i},{k.split('/')[0]},{landmarks_dir / (k + '.pts')}")
        (d / "m.csv").write_text("\n".join(rows) + "\n")
        cfg = load_config({**RUN_SCHEMA, **render.SCHEMA}, overrides=["render.targets=[0, 40, 75]"], extra={
            "io": {"manifest": str(d / "m.csv"), "tables": str(tables_dir), "out": str(d / "out")},
            "run": {"workers": workers, "quiet": True, "shard_size": 100000}})
        t0, c0, s0 = time.perf_counter(), cpu_seconds(), steal_ticks()
        res = render.run(cfg, progress=False)
        times[n], cpus[n], steals[n] = time.perf_counter() - t0, cpu_seconds() - c0, steal_ticks() - s0
        assert res["done"] + res["failed"] == n
    wall, cpu = times[n_large] - times[n_small], cpus[n_large] - cpus[n_small]
    stolen = (steals[n_large] - steals[n_small]) / os.sysconf("SC_CLK_TCK") / wall / (os.cpu_count() or 1)
    return JobRate((n_large - n_small) / wall, 1e3 * cpu / (n_large - n_small), cpu / wall / workers, max(0.0, stolen))


@dataclass
class JobRate:
    rate: float  # images/s, steady state
    cpu_ms: float  # CPU time of all the job's processes per image
    busy: float  # CPU time / (wall time x workers): 1.0 = every worker's core busy all along
    steal: float  # share of the machine's CPU time the hypervisor gave to other guests meanwhile


def cpu_seconds() -> float:
    """CPU time of this process and of its finished children (the job's worker processes)."""
    import resource

    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def job_speedup(tables_dir: Path, data, landmarks_dir: Path, rounds: int = 5) -> float:
    """--workers 1 and --workers 2 jobs, interleaved over `rounds` rounds so that the machine's
    drift (it is shared) hits both alike; prints each round's rates and returns the median
    one-worker rate. The speed-up is the median of the rounds' ratios."""
    keep = Path(tempfile.mkdtemp(prefix="facesynth-bench-jobs-"))
    one, two, machine = [], [], []
    try:
        for rnd in range(rounds):
            one.append(job_rate(tables_dir, data, landmarks_dir, 1, 100, 500, keep))
            two.append(job_rate(tables_dir, data, landmarks_dir, 2, 100, 800, keep))
            machine.append(machine_scaling(tables_dir, data, landmarks_dir, verbose=False))
            a, b = one[-1], two[-1]
            print(f"round {rnd + 1}: --workers 1 {a.rate:.1f} images/s ({a.cpu_ms:.2f} ms CPU an image), "
                  f"--workers 2 {b.rate:.1f} images/s ({b.cpu_ms:.2f} ms CPU an image, cores busy "
                  f"{100 * b.busy:.0f} %, hypervisor steal {100 * b.steal:.0f} %): {b.rate / a.rate:.2f}x; "
                  "two independent renderers right after: "
                  f"{machine[-1]:.2f}x of one", flush=True)
    finally:
        shutil.rmtree(keep, ignore_errors=True)
    ratios = [b.rate / a.rate for a, b in zip(one, two)]
    cpu_growth = [b.cpu_ms / a.cpu_ms for a, b in zip(one, two)]
    print(f"median of {rounds} rounds: --workers 1 {np.median([a.rate for a in one]):.1f} images/s; --workers 2 "
          f"{np.median([b.rate for b in two]):.1f} images/s; speed-up {np.median(ratios):.2f}x (rounds: "
          f"{', '.join(f'{r:.2f}' for r in ratios)}); two independent renderers, median "
          f"{np.median(machine):.2f}x")
    print(f"  where the rest goes: with 2 workers the cores were busy {100 * np.median([b.busy for b in two]):.0f} % "
          f"of the time, and an image took {100 * (np.median(cpu_growth) - 1):+.0f} % CPU time (runner "
          "overhead plus the two cores slowing each other down)")
    return float(np.median([a.rate for a in one]))


def machine_scaling(tables_dir: Path, data, landmarks_dir: Path, seconds: float = 4.0, verbose: bool = True) -> float:
    """What two processes get from this machine right now for this very work: images/s of two
    concurrent processes each rendering in-process (no runner) over one (2.0 = two free cores;
    lower when the other core is busy with someone else's work or the cores share a physical one)."""
    items = json.dumps([(k, str(p)) for k, p, _ in data[:300]])
    code = f"""
import sys, json, time; sys.path.insert(0, {str(REPO)!r})
import cv2; cv2.setNumThreads(1)
from pathlib import Path
from facesynth import render
from facesynth.manifest import Item
stage = render.RenderStage({{"io": {{"tables": {str(tables_dir)!r}}}, "image": {{}},
                             "render": {{"targets": [0, 40, 75], "shapes": {{"random": 1}}}}}}, None)
stage.setup_worker()
items = [Item(key=k, path=Path(p), subject="s", landmarks=Path({str(landmarks_dir)!r}) / (k + ".pts"))
         for k, p in json.loads({items!r})]
for it in items[:20]:
    stage.process(it)
print("ready", flush=True)
sys.stdin.readline()
t = time.perf_counter(); n = 0
while time.perf_counter() - t < {seconds}:
    stage.process(items[n % len(items)]); n += 1
print(n / (time.perf_counter() - t))
"""

    def run(k: int) -> float:
        procs = [subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
                 for _ in range(k)]
        for p in procs:  # start timing together, after every process has loaded its tables
            p.stdout.readline()
        for p in procs:
            p.stdin.write("go\n")
            p.stdin.flush()
        return sum(float(p.communicate()[0].split()[-1]) for p in procs)

    one, two = run(1), run(2)
    if verbose:
        print(f"machine right now: {one:.1f} images/s rendering in one process, {two:.1f} in two ({two / one:.2f}x)")
    return two / one


def memory(tables_dir: Path, data, landmarks_dir: Path) -> None:
    code = f"""
import sys, json; sys.path.insert(0, {str(REPO)!r})
import cv2; cv2.setNumThreads(1)
from pathlib import Path
from facesynth import render
from facesynth.manifest import Item
stage = render.RenderStage({{"io": {{"tables": {str(tables_dir)!r}}}, "image": {{}},
                             "render": {{"targets": "near_view", "shapes": "all"}}}}, None)
stage.setup_worker()
n = sum(len(d) for d in stage.renderer.tables.values())
for k, p in json.loads({json.dumps([(k, str(p)) for k, p, _ in data[:40]])!r}):
    try:
        stage.process(Item(key=k, path=Path(p), subject="s", landmarks=Path({str(landmarks_dir)!r}) / (k + ".pts")))
    except Exception:
        pass
st = dict(l.split(":", 1) for l in open("/proc/self/status").read().splitlines() if ":" in l)
kb = lambda s: int(s.split()[0]) / 1024
print(json.dumps({{"tables": n, "rss": kb(st["VmRSS"]), "peak": kb(st["VmHWM"]),
                  "arrays": stage.renderer.nbytes / 2**20}}))
"""
    out = json.loads(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                    check=True).stdout.strip().splitlines()[-1])
    print(f"\n== memory of one worker ==\n{out['tables']} tables loaded and prepared ({out['arrays']:.0f} MiB of "
          f"arrays); after 40 images rendered (near_view, shapes=all): RSS {out['rss']:.0f} MiB, peak "
          f"{out['peak']:.0f} MiB")


def large_photos(tables_dir: Path, data, n: int = 40, factors=(3, 6), rounds: int = 3) -> None:
    """`Renderer.render` per photo (pose fit, preparation, every default view) on LFW photos
    enlarged 3x and 6x (Lanczos), as a camera's photo shows a face: reduced before sampling
    (`render.max_input_scale`, the default) against sampled as they are (null); CPU time, the
    best of `rounds` interleaved rounds per photo, median over the photos."""
    print(f"\n== large photos: Renderer.render per photo, {n} LFW photos enlarged, default views ==")
    as_is = render.Renderer.from_folder(tables_dir, render.RenderSettings(max_input_scale=None))
    reduced = render.Renderer.from_folder(tables_dir, render.RenderSettings())
    photos = [(k, imageio.read_image(p), lm) for k, p, lm in data[:: max(1, len(data) // n)][:n]]
    for f in (1, *factors):
        ms = {"reduced": [], "as is": []}
        for k, img, lm in photos:
            big = img if f == 1 else cv2.resize(img, None, fx=f, fy=f, interpolation=cv2.INTER_LANCZOS4)
            big_lm = ((np.asarray(lm, np.float64) + 0.5) * f - 0.5).astype(np.float32)
            best = {lab: np.inf for lab in ms}
            for _ in range(rounds):
                for lab, r in (("reduced", reduced), ("as is", as_is)):
                    t0 = time.process_time()
                    r.render(big, big_lm, k)
                    best[lab] = min(best[lab], time.process_time() - t0)
            for lab in ms:
                ms[lab].append(1000.0 * best[lab])
        h, w = photos[0][1].shape[:2]
        a, b = np.median(ms["reduced"]), np.median(ms["as is"])
        print(f"  {w * f}x{h * f}: reduced {a:.1f} ms, as is {b:.1f} ms a photo ({b / a:.2f}x)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tables", type=Path, default=REPO.parent / "tables")
    ap.add_argument("--lfw", type=Path, default=REPO.parent / "shared" / "faces" / "lfw-view1")
    ap.add_argument("--landmarks", type=Path, default=REPO.parent / "lfw-landmarks")
    ap.add_argument("--images", type=int, default=700, help="LFW images (3 views each) for render-only")
    ap.add_argument("--passes", type=int, default=3, help="passes over the render-only views (the best of them and "
                    "the first are printed)")
    ap.add_argument("--skip-jobs", action="store_true", help="skip the 1- and 2-worker job runs")
    ap.add_argument("--only-jobs", action="store_true", help="run only the job runs (and the projection)")
    ap.add_argument("--rounds", type=int, default=5, help="interleaved rounds of 1- and 2-worker jobs")
    ap.add_argument("--skip-large", action="store_true", help="skip the large photos' per-photo times")
    ap.add_argument("--end-to-end-in", type=Path, default=None, help=argparse.SUPPRESS)  # a fresh process's part
    args = ap.parse_args()
    if args.end_to_end_in is not None:  # the end-to-end figures, in the fresh process main() starts for them
        cv2.setNumThreads(1)
        data = load_landmarks(args.lfw, args.landmarks, min(400, args.images))
        end_to_end_in_process(args.tables, data, args.end_to_end_in)
        end_to_end_in_process(args.tables, data, args.end_to_end_in, symmetry=False)
        return
    cv2.setNumThreads(1)
    print(f"uptime: {os.popen('uptime').read().strip()}")
    print(f"OpenCV {cv2.__version__}, numpy {np.__version__}, tables {args.tables}")
    data = load_landmarks(args.lfw, args.landmarks, args.images)
    from facesynth import pts

    lm_dir = Path(tempfile.mkdtemp(prefix="facesynth-bench-lm-"))
    for k, _, lm in data:
        pts.write_points(lm_dir / f"{k}.pts", lm, "pts", base=1)
    rate1 = None
    try:
        if not args.only_jobs:
            render_only(args.tables, data, args.passes)
            # end to end in a fresh process, as a worker starts: after render-only's 700 photos' copies
            # were freed, the same loop ran 5-8 % slower (the allocator's state, not the render)
            sys.stdout.flush()
            subprocess.run([sys.executable, __file__, "--tables", str(args.tables), "--lfw", str(args.lfw),
                            "--landmarks", str(args.landmarks), "--images", str(args.images),
                            "--end-to-end-in", str(lm_dir)], check=True)
            memory(args.tables, data, lm_dir)
            if not args.skip_large:
                large_photos(args.tables, data)
        if args.only_jobs or not args.skip_jobs:
            print("\n== facesynth render jobs (manifest -> files on disk), steady-state rate ==")
            rate1 = job_speedup(args.tables, data, lm_dir, args.rounds)
        if rate1 is not None:  # (--skip-jobs: no job rate to project)
            hours = CASIA_IMAGES / rate1 / 3600.0
            print(f"\n== projection ==\nCASIA-WebFace, {CASIA_IMAGES:,} images x 3 views (+ aligned) at {rate1:.1f} "
                  f"images/s per core: {hours:.2f} core-hours (paper: {PAPER_CORE_HOURS:.0f} core-hours, "
                  f"{PAPER_CORE_HOURS / hours:.0f}x more)")
    finally:
        shutil.rmtree(lm_dir, ignore_errors=True)
    print(f"\nuptime: {os.popen('uptime').read().strip()}")


if __name__ == "__main__":
    main()

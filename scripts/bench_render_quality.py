#!/usr/bin/env python
"""Quality of `facesynth render` on LFW View 1, the numbers every future change is held to.

On `--images` photos spread evenly over LFW View 1's sorted file list (their landmarks from
dlib's HOG detector + 68-point predictor, cached), every baked yaw, defaults (head+background,
one random shape of ten per view; the views of a mirrored photo mirrored back, facing the photo's
way — `--set render.mirror_back=false` faces every view the tables' way, as the paper's code
does; dlib's detector and embedder do not read the two facings alike):

(a) face detection: the share of views in which dlib's HOG detector (upsample 1) finds the
    rendered face (a detection whose box holds the centre of the face's landmarks in the view;
    other people in the background do not count), per target yaw — a view that no longer looks
    like a face is not found;
(b) identity preservation: dlib ResNet embedding distance between each photo and each of its
    views, median per target yaw (lower is better; dlib's same-person threshold is 0.6), next to
    the distance between photos of different people for scale;
(c) landmark consistency at 0 and 22 deg: dlib's 68-point predictor on the view vs where the
    table says those landmarks are (NME: mean point-to-point error over the landmarks with a
    fixed 3D point that the view sees, / the table's outer-eye-corner distance);
(d) a contact sheet (photo | every view) of `--sheet-images` of the photos, for a person to
    look at (written to `--sheet`, never committed);
(e) --focal-sweep: (c) and (b) at 0 deg and the PnP reprojection error / yaw stability under
    1.5 px landmark noise for several input focal lengths K^I — how the default was chosen.

(f) --run (repeatable): several configurations on the same photos, each compared with the
    first photo by photo; --save / --against: the same across versions of the code; --offset:
    other photos of the same spread.
(g) per yaw, the share of the view whose 3D point lies outside the photo's frame (the
    out-of-image fill); --cnn N: dlib's CNN face detector (finds profiles HOG does not) on the
    views of N photos beside HOG; --umist: both detectors on the real UMIST pose sweeps (what a
    detection rate at a yaw means for real faces).
(h) --enlarge F: the photos enlarged F x with sensor grain (--grain), as a camera's photo
    shows a face: reduced before sampling (render.max_input_scale, the default) against
    sampled as they are, paired.

    python scripts/bench_render_quality.py [--tables DIR] [--images 300] [--offset K] [--sheet PATH]
                                           [--set render.KEY=VALUE ...] [--run SPEC ...]
                                           [--save F.npz] [--against F.npz] [--focal-sweep]
                                           [--cnn N] [--umist [DIR]] [--enlarge F [--grain S]]

Without --tables the default tables are baked into a cache folder first.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from facesynth import ibug, imageio, render
from facesynth.render import camera
from facesynth.render.stage import contact_sheet
from facesynth.render.source import reduce_photo


class Dlib:
    """dlib's HOG detector and 68-point predictor, and its ResNet face descriptor on the fast
    engine (`embed.engine`: the same network and chips, ~20x faster; dlib's own where the engine
    cannot load)."""

    def __init__(self):
        import dlib
        import face_recognition_models as frm

        from facesynth.embed.engine import EngineUnavailable, ResNetEngine

        self.dlib = dlib
        self.det = dlib.get_frontal_face_detector()
        self.pred = dlib.shape_predictor(frm.pose_predictor_model_location())
        self.cnn = None  # loaded on first use (`cnn_found`)
        try:
            self.engine, self.engine_name = ResNetEngine("auto"), ""
            self.engine_name = self.engine.backend
        except EngineUnavailable as e:
            print(f"fast engine unavailable ({e}): dlib's ResNet")
            self.engine, self.engine_name = None, "dlib"
            self.rec = dlib.face_recognition_model_v1(frm.face_recognition_model_location())

    def shape(self, bgr: np.ndarray, box_hint: np.ndarray | None = None):
        """Predictor shape on the face HOG finds (upsample 1): the largest one, or with `box_hint`
        ((N, 2) points where the rendered face is) the largest one whose box holds their centre —
        a view may also show other people of the photo's background, and finding one of them
        is not finding the rendered face. If there is none, the predictor runs on the box of
        `box_hint`, like the landmarks stage's `boxes` mode. Returns (shape, detected)."""
        rgb = np.ascontiguousarray(bgr[:, :, ::-1])
        faces = list(self.det(rgb, 1))
        if box_hint is not None:
            cx, cy = np.nanmean(box_hint, 0)
            faces = [f for f in faces if f.left() <= cx <= f.right() and f.top() <= cy <= f.bottom()]
        if faces:
            r = max(faces, key=lambda f: f.area())
            return self.pred(rgb, r), True
        if box_hint is None:
            return None, False
        lo, hi = np.nanmin(box_hint, 0), np.nanmax(box_hint, 0)
        r = self.dlib.rectangle(int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1]))
        return self.pred(rgb, r), False

    def cnn_found(self, bgr: np.ndarray, box_hint: np.ndarray | None = None, upsample: int = 0) -> bool:
        """Whether dlib's MMOD CNN face detector (``mmod_human_face_detector``, the landmarks
        stage's ``dlib-cnn``; finds profiles HOG does not) finds a face, with `box_hint` one
        whose box holds the hint points' centre (as `shape`)."""
        if self.cnn is None:
            import face_recognition_models as frm

            self.cnn = self.dlib.cnn_face_detection_model_v1(frm.cnn_face_detector_model_location())
        rects = [d.rect for d in self.cnn(np.ascontiguousarray(bgr[:, :, ::-1]), upsample)]
        if box_hint is not None:
            cx, cy = np.nanmean(box_hint, 0)
            rects = [f for f in rects if f.left() <= cx <= f.right() and f.top() <= cy <= f.bottom()]
        return bool(rects)

    def points(self, shape) -> np.ndarray:
        return np.array([(p.x, p.y) for p in shape.parts()], np.float64)

    def embeddings(self, images: list[np.ndarray], shapes: list) -> np.ndarray:
        """(N, 128) descriptors of BGR images on their 68-point shapes (dlib's 150 px chips with
        padding 0.25, as ``compute_face_descriptor`` makes them), in one batch."""
        rgbs = [np.ascontiguousarray(b[:, :, ::-1]) for b in images]
        if self.engine is None:
            return np.array([np.asarray(self.rec.compute_face_descriptor(r, s)) for r, s in zip(rgbs, shapes)])
        chips = [self.dlib.get_face_chip(r, s, size=150, padding=0.25) for r, s in zip(rgbs, shapes)]
        return self.engine.embed_chips(np.stack(chips)).astype(np.float64)

    def embedding(self, bgr: np.ndarray, shape) -> np.ndarray:
        return self.embeddings([bgr], [shape])[0]


def spread_photos(lfw: Path, n: int, offset: int = 0) -> list[Path]:
    """`n` photos spread evenly over LFW's sorted file list (every k-th file, from the
    `offset`-th): many people, hair styles, backgrounds; the first files alone are few people.
    Another `offset` gives other photos of the same spread (to look beyond the bench's own)."""
    images = sorted((lfw / "images").glob("*/*.jpg"))
    if not images:
        raise SystemExit(f"no LFW images under {lfw / 'images'}")
    step = max(1, len(images) // n)
    return images[offset % step::step][:n]


def load_photos(lfw: Path, n: int, dl: Dlib, offset: int = 0) -> list[dict]:
    """Per photo: key, path, (68, 2) landmarks and the photo's embedding (dlib on the photo;
    photos where HOG finds no face are left out). Cached in the temp folder."""
    photos = spread_photos(lfw, n, offset)
    tag = hashlib.sha1("\n".join([dl.engine_name, *map(str, photos)]).encode()).hexdigest()[:12]
    cache = Path(tempfile.gettempdir()) / f"facesynth-quality-lfw-{n}-{tag}.npz"
    if cache.exists():
        z = np.load(cache)
        print(f"photos: {len(z['keys'])} of {len(photos)} (dlib landmarks cached in {cache})")
        return [{"key": str(k), "path": lfw / "images" / f"{k}.jpg", "lm": p, "emb": e}
                for k, p, e in zip(z["keys"], z["points"], z["embeddings"])]
    out = []
    for p in photos:
        img = imageio.read_image(p)
        s, found = dl.shape(img)
        if not found:
            continue
        out.append({"key": f"{p.parent.name}/{p.stem}", "path": p, "lm": dl.points(s).astype(np.float32),
                    "emb": dl.embedding(img, s)})
    np.savez(cache, keys=np.array([o["key"] for o in out]), points=np.stack([o["lm"] for o in out]),
             embeddings=np.stack([o["emb"] for o in out]))
    print(f"photos: {len(out)} of {len(photos)} with a face found by dlib HOG (cached in {cache})")
    return out


def outside_share(table, cam, shape) -> float:
    """Share of a view's pixels whose 3D point the photo's camera projects outside the photo's
    frame: what the out-of-image fill (`render.fill`) paints."""
    w = next(iter(table.warps.values()))  # the one context the bench renders
    U = (w.U[w.hole == 0] if w.hole is not None else w.U.reshape(-1, 3)).astype(np.float64)
    q = U @ cam.P[:, :3].T + cam.P[:, 3]
    xy = q[:, :2] / q[:, 2:3]
    h, wd = shape[:2]
    out = (xy[:, 0] < 0) | (xy[:, 0] > wd - 1) | (xy[:, 1] < 0) | (xy[:, 1] > h - 1)
    return float(out.sum() / (table.size[0] * table.size[1]))


def ghost_shares(co, cam, out, img, lm, settings, view_pixels: int, table=None) -> tuple[float, float]:
    """(hidden, ghost) shares of a view (`occlusion.ghost_share`, `co` its table's
    `ContextOcclusion`): its background-plane pixels whose photo sample the face hides from the
    input camera, and those of them that still sample behind the face as rendered (all of them
    without `render.occlusion_fill`; less those that take their mirror image's colour in a frontal
    view, `render.symmetry_context`: `table` the view's prepared table)."""
    from facesynth.render import context_mirror
    from facesynth.render.occlusion import ghost_share

    if co is None:
        return np.nan, np.nan
    if out.flipped:
        img, lm = cv2.flip(img, 1), ibug.flip_landmarks(lm, img.shape[1])
    size = (img.shape[1], img.shape[0])
    far = settings.fill_fade * max(img.shape[:2]) if settings.fill in ("extend", "smooth") else 0.0
    grow = settings.occlusion_grow if settings.occlusion_fill else None
    yaw = cam.viewing_yaw(out.view_center)
    mirrored = None
    cm = getattr(table, "context_mirror", None)
    if cm is not None and settings.symmetry_context and settings.symmetry and context_mirror.mirrors(yaw):
        got = context_mirror.context_weights(cm, cam.center, yaw)
        if got is not None:
            (y0, y1, x0, x1), w = got
            full = np.zeros(table.size, np.float32)
            full[y0:y1, x0:x1] = w
            b0, b1, c0, c1 = table.warps["head+background"].box
            mirrored = full[b0:b1, c0:c1].reshape(-1)[co.idx] >= 0.5
    return ghost_share(co, cam.P, yaw, size, view_pixels, grow, far, lm, kernel=settings.kernel, mirrored=mirrored)


def context_occlusions(tables: Path) -> dict:
    """(yaw, shape) -> the `ContextOcclusion` of each table (for `ghost_shares`)."""
    from facesynth.render.occlusion import prepare_context_occlusion
    from facesynth.render.prepared import _warp
    from facesynth.tables import REGION_NONE

    out = {}
    for t in render.load_tables(tables):
        U = np.asarray(t.U, np.float32)
        w = _warp(U, np.isfinite(U).all(2) & (np.asarray(t.region) != REGION_NONE))
        co = None if w is None else prepare_context_occlusion(U, np.asarray(t.region), w.box, w.U, t.K, t.R, t.t, t.yaw)
        out[(float(t.yaw), int(t.shape_index))] = co
    return out


def nme_view(pred: np.ndarray, view) -> float:
    """NME of predicted (68, 2) points vs where the view shows the table's landmarks (fixed and
    visible only; a view mirrored back shows them mirrored)."""
    ref = view.landmarks.astype(np.float64)
    ok = view.visible & np.isfinite(ref).all(1)
    iod = float(np.hypot(*(ref[ibug.LEFT_EYE_OUTER] - ref[ibug.RIGHT_EYE_OUTER])))
    return float(np.mean(np.hypot(*(pred[ok] - ref[ok]).T)) / iod)


class Run:
    """One measured configuration: tables + render settings, and what it measured per photo.

    ``yaw[y]`` holds per-photo lists aligned on ``keys`` (NaN / -1 where the photo has no view
    of that yaw), so that two runs on the same photos compare photo by photo."""

    def __init__(self, label: str, tables: Path, settings: render.RenderSettings):
        self.label, self.tables, self.settings = label, tables, settings
        self.renderer = render.Renderer.from_folder(tables, settings)
        self.poses = {p[0]: p for p in self.renderer.poses}
        self.occlusion = context_occlusions(tables)
        self.keys: list[str] = []
        self.err: list[float] = []
        self.yaw = {y: {"det": [], "dist": [], "nme": [], "cnn": [], "fill": [], "hidden": [], "ghost": []}
                    for y in self.poses}
        self.rows: list[list[np.ndarray]] = []
        self.labels: list[list[str]] = []
        self.seconds = 0.0

    def measure(self, d: dict, img: np.ndarray, dl: Dlib, on_sheet: bool, cnn: bool = False) -> None:
        """Render photo `d` and measure each view (HOG, identity, NME at 0 and 22 deg; with
        `cnn` also whether the CNN detector finds the face)."""
        r = self.renderer
        t0 = time.process_time()
        try:
            out = r.render(img, d["lm"], d["key"])
        except Exception:
            return
        self.seconds += time.process_time() - t0
        photo, lm = img, d["lm"]
        if out.input_scale < 1.0:  # the cameras see the photo as reduced before sampling
            photo, lm = reduce_photo(img, lm, out.input_scale)
        self.keys.append(d["key"])
        self.err.append(out.camera.error)
        row, lab = [img], [f"yaw {out.camera.yaw:+.0f}{' flip' if out.flipped else ''}"]
        got = {}
        ims, shapes = [], []
        for v in sorted((v for v in out.views if v.pose is not None), key=lambda v: v.table_pose[0]):
            y = v.table_pose[0]  # the baked yaw (a mirrored photo's view mirrored back shows -y)
            t = r.tables[v.table_pose][v.shape]
            box = v.landmarks[np.isfinite(v.landmarks).all(1)]
            s_v, det = dl.shape(v.image, box)
            ims.append(v.image)
            shapes.append(s_v)
            nme = nme_view(dl.points(s_v), v) if y in (0.0, 22.0) else np.nan
            found_cnn = int(dl.cnn_found(v.image, box)) if cnn else -1
            got[y] = (det, nme, found_cnn, outside_share(t, v.warp_camera or v.camera, photo.shape),
                      ghost_shares(self.occlusion.get((float(y), v.shape)) if v.context == "head+background"
                                   else None, v.warp_camera or v.camera, out, photo, lm, r.settings,
                                   t.size[0] * t.size[1], table=t))
            row.append(v.image)
            lab.append(f"{v.view} {'' if det else 'no face'}")
        dist = np.linalg.norm(dl.embeddings(ims, shapes) - d["emb"], axis=1) if ims else []
        for (y, (det, nme, found_cnn, fill, (hidden, ghost))), dd in zip(got.items(), dist):
            m = self.yaw[y]
            m["hidden"].append(hidden)
            m["ghost"].append(ghost)
            m["det"].append(int(det))
            m["dist"].append(float(dd))
            m["nme"].append(nme)
            m["cnn"].append(found_cnn)
            m["fill"].append(fill)
        for y in self.yaw:
            if y not in got:
                m = self.yaw[y]
                m["det"].append(-1)
                m["dist"].append(np.nan)
                m["nme"].append(np.nan)
                m["cnn"].append(-1)
                m["fill"].append(np.nan)
                m["hidden"].append(np.nan)
                m["ghost"].append(np.nan)
        if on_sheet:
            self.rows.append(row)
            self.labels.append(lab)

    def save(self, path: Path) -> None:
        """The per-photo figures (to compare another version of the code with, `load`)."""
        arrays = {f"{k}_{y:g}": np.asarray(v) for y, m in self.yaw.items() for k, v in m.items()}
        np.savez(path, keys=np.array(self.keys), label=self.label, **arrays)

    @classmethod
    def load(cls, path: Path) -> "Run":
        """A saved run's figures (no renderer: only for `paired`)."""
        z = np.load(path)
        run = cls.__new__(cls)
        run.label, run.keys = f"{z['label']} ({Path(path).name})", [str(k) for k in z["keys"]]
        run.yaw = {}
        for name in z.files:
            if name.count("_") == 1 and name.split("_")[0] in ("det", "dist", "nme", "cnn", "fill", "hidden", "ghost"):
                k, y = name.split("_")
                run.yaw.setdefault(float(y), {})[k] = list(z[name])
        return run

    def arrays(self, yaw: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        m = self.yaw[yaw]
        return np.asarray(m["det"]), np.asarray(m["dist"]), np.asarray(m["nme"])


def impostor_distances(data: list[dict], n: int = 2000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n * 3):
        i, j = rng.integers(0, len(data), 2)
        if data[i]["key"].split("/")[0] != data[j]["key"].split("/")[0]:
            out.append(np.linalg.norm(data[i]["emb"] - data[j]["emb"]))
        if len(out) >= n:
            break
    return np.asarray(out)


def report(run: Run) -> None:
    print(f"{run.label}: {len(run.keys)} photos rendered ({run.tables}; render+finish CPU "
          f"{1000 * run.seconds / max(1, len(run.keys)):.1f} ms a photo)")
    print("  yaw  | HOG finds a face | identity distance median (mean, < 0.6) | landmark NME mean (median) "
          "| view outside the photo | hidden / ghost (mean % of the view)")
    for yaw in sorted(run.yaw):
        det, d, nme = run.arrays(yaw)
        ok = det >= 0
        if not ok.any():
            continue
        d, nme = d[ok], nme[ok & np.isfinite(nme)]
        nme_s = f"{nme.mean():.4f} ({np.median(nme):.4f})" if len(nme) else "-     "
        fill = np.asarray(run.yaw[yaw].get("fill", []), np.float64)
        fill_s = f"{100 * np.nanmean(fill):4.1f} %" if np.isfinite(fill).any() else "-"
        hid = np.asarray(run.yaw[yaw].get("hidden", []), np.float64)
        gh = np.asarray(run.yaw[yaw].get("ghost", []), np.float64)
        ghost_s = f"{100 * np.nanmean(hid):4.2f} / {100 * np.nanmean(gh):4.2f}" if np.isfinite(hid).any() else "-"
        print(f"  {yaw:4.0f} | {100 * det[ok].mean():5.1f} % of {ok.sum():<4d}  | {np.median(d):.3f} "
              f"({d.mean():.3f}, {100 * (d < 0.6).mean():5.1f} %)          | {nme_s:15s} | {fill_s:>6s}"
              f"                 | {ghost_s}")
    print("  the photo sample's own noise (95 %: bootstrap of the median over the photos; Wilson interval of "
          "the HOG share): " + "; ".join(_sample_noise(*run.arrays(y)[:2], y) for y in sorted(run.yaw)
                                          if (run.arrays(y)[0] >= 0).any()))
    cnn = {y: np.asarray(m.get("cnn", [])) for y, m in run.yaw.items()}
    if any((c >= 0).any() for c in cnn.values()):
        print("  detector calibration on the views both detectors saw: HOG (upsample 1) | dlib CNN MMOD (upsample 0)")
        for yaw in sorted(cnn):
            c, det = cnn[yaw], run.arrays(yaw)[0]
            ok = (c >= 0) & (det >= 0)
            if ok.any():
                print(f"  {yaw:4.0f} | HOG {100 * det[ok].mean():5.1f} % | CNN {100 * c[ok].mean():5.1f} % of {ok.sum()}")
    print(f"  input PnP reprojection error / inter-ocular: median {np.median(run.err):.4f}")


def median_interval(x: np.ndarray, rng: np.random.Generator, boot: int = 2000) -> tuple[float, float]:
    """95 % bootstrap interval of the median of `x` (resampled `boot` times with `rng`)."""
    meds = np.median(x[rng.integers(0, len(x), (boot, len(x)))], axis=1)
    lo, hi = np.percentile(meds, [2.5, 97.5])
    return float(lo), float(hi)


def _sample_noise(det: np.ndarray, dist: np.ndarray, yaw: float, boot: int = 2000, seed: int = 0) -> str:
    """``yaw: HOG [lo, hi] %, identity [lo, hi]``: how far another photo sample of the same size
    could put the two figures (so a target a figure misses by less is not told apart from it)."""
    ok = det >= 0
    k, n = float(det[ok].sum()), int(ok.sum())
    z, p = 1.96, k / n
    mid, half = (p + z * z / (2 * n)) / (1 + z * z / n), z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    lo, hi = median_interval(dist[ok], np.random.default_rng(seed), boot)
    return f"{yaw:.0f}: HOG [{100 * (mid - half):.1f}, {100 * (mid + half):.1f}] %, identity [{lo:.3f}, {hi:.3f}]"


def umist_baseline(folder: Path, dl: Dlib) -> None:
    """The same two detectors on REAL faces of known pose order: the UMIST sweeps (92 x 112
    grey, profile towards frontal; HOG and CNN both at upsample 1, which brings the faces to
    about the size of a view's), by position in the sweep and by the pose prior's yaw estimate
    of each image (`landmarks.prior`, an image-based yaw reader; box: the CNN's when it finds
    one, else a centred box) — what share of real faces at a yaw each detector finds, so that
    a view's detection rate reads against the detector's own range."""
    from facesynth.landmarks.prior import PosePrior

    prior = PosePrior.load()
    rows = []
    for sub in sorted(p for p in folder.glob("subject_*") if p.is_dir()):
        files = sorted(sub.glob("*.png"))
        for i, f in enumerate(files):
            bgr = cv2.imread(str(f))
            rgb = np.ascontiguousarray(bgr[:, :, ::-1])
            hog = bool(len(dl.det(rgb, 1)))
            dets = list(dl.cnn(rgb, 1)) if dl.cnn is not None else []
            h, w = bgr.shape[:2]
            if dets:
                r = max(dets, key=lambda d: d.confidence).rect
                box = (r.left(), r.top(), r.width(), r.height())
            else:
                box = (0.15 * w, 0.5 * h - 0.35 * w, 0.7 * w, 0.7 * w)
            rows.append((i / max(1, len(files) - 1), abs(prior.yaw(rgb, box)), hog, bool(dets)))
    if not rows:
        print(f"  no UMIST images under {folder}")
        return
    a = np.array(rows, np.float64)
    print(f"\n== detector calibration on real faces: UMIST, {len(a)} images of {len(set(map(str, folder.glob('subject_*'))))}"
          " sweeps ==")
    print("  sweep position (0 = profile end) | images | HOG (up 1) | CNN (up 1)")
    for lo in np.arange(0, 1, 0.2):
        m = (a[:, 0] >= lo) & ((a[:, 0] < lo + 0.2) | (lo >= 0.8))
        print(f"  {lo:.1f}-{lo + 0.2:.1f} | {m.sum():4d} | {100 * a[m, 2].mean():5.1f} % | {100 * a[m, 3].mean():5.1f} %")
    print("  |yaw| by the pose prior (deg) | images | HOG (up 1) | CNN (up 1)")
    for lo, hi in ((0, 15), (15, 30), (30, 45), (45, 60), (60, 75), (75, 91)):
        m = (a[:, 1] >= lo) & (a[:, 1] < hi)
        if m.any():
            print(f"  {lo:2d}-{hi:2d} | {m.sum():4d} | {100 * a[m, 2].mean():5.1f} % | {100 * a[m, 3].mean():5.1f} %")


def paired(run: Run, ref: Run, boot: int = 2000, seed: int = 0) -> None:
    """`run` against `ref` photo by photo: views found by one and not the other, and the
    median change of the identity distance with a bootstrap 95 % interval (the noise of a
    difference between two settings on the same photos is far below that of either figure),
    and the median change over the photos whose distance changed at all (a change that leaves
    most photos alone, e.g. one for mirrored photos only, has a median change of 0)."""
    common = sorted(set(run.keys) & set(ref.keys))
    ia = {k: i for i, k in enumerate(run.keys)}
    ib = {k: i for i, k in enumerate(ref.keys)}
    a_idx = np.array([ia[k] for k in common], int)
    b_idx = np.array([ib[k] for k in common], int)
    rng = np.random.default_rng(seed)
    print(f"  {run.label} vs {ref.label}, paired on {len(common)} photos:")
    print("  yaw  | found by both / only this / only that | identity change median [95 %]  | NME change mean "
          "| changed photos: n, median change [95 %]")
    for yaw in sorted(set(run.yaw) & set(ref.yaw)):
        da, xa, na = (v[a_idx] for v in run.arrays(yaw))
        db, xb, nb = (v[b_idx] for v in ref.arrays(yaw))
        ok = (da >= 0) & (db >= 0)
        if not ok.any():
            continue
        both, only_a, only_b = int(((da == 1) & (db == 1))[ok].sum()), int(((da == 1) & (db == 0))[ok].sum()), \
            int(((da == 0) & (db == 1))[ok].sum())
        diff = (xa - xb)[ok]
        lo, hi = median_interval(diff, rng, boot)
        nd = (na - nb)[ok]
        nd = nd[np.isfinite(nd)]
        nd_s = f"{nd.mean():+.4f}" if len(nd) else "-"
        moved = diff[diff != 0]
        if len(moved):
            mlo, mhi = median_interval(moved, rng, boot)
            moved_s = f"{len(moved)}, {np.median(moved):+.4f} [{mlo:+.4f}, {mhi:+.4f}]"
        else:
            moved_s = "0"
        print(f"  {yaw:4.0f} | {both:4d} / {only_a:3d} / {only_b:3d}                      | {np.median(diff):+.4f} "
              f"[{lo:+.4f}, {hi:+.4f}] | {nd_s} | {moved_s}")


def pose_stability(data: list[dict], L3: np.ndarray, focal: float, n: int = 200, seed: int = 1) -> tuple[float, float]:
    """(median reprojection error, mean std of yaw under 1.5 px landmark noise) at a focal."""
    rng = np.random.default_rng(seed)
    errs, stds = [], []
    for d in data[:n]:
        lm = d["lm"]
        K = camera.intrinsics(250, 250, focal=focal)
        try:
            errs.append(camera.estimate_camera(lm, L3, K).error)
            stds.append(np.std([camera.estimate_camera(lm + rng.normal(0, 1.5, lm.shape), L3, K).yaw
                                for _ in range(5)]))
        except Exception:
            continue
    return float(np.median(errs)), float(np.mean(stds))


def default_tables() -> Path:
    """The default tables, baked into the cache on first use (one folder per config hash)."""
    from facesynth import bake
    from facesynth.config import load_config
    from facesynth.model import cache_dir

    cfg = load_config(bake.SCHEMA, extra={"io": {"out": "-"}})
    out = cache_dir() / "bench-tables" / bake.bake_config_hash(cfg["bake"])
    cfg["io"]["out"] = str(out)
    cfg["bake"]["previews"] = True
    res = bake.run(cfg, progress=False)
    print(f"tables: default bake in {out} ({res['baked']} baked, {res['skipped']} kept)")
    return out


def parse_sets(sets: list[str]) -> dict:
    import yaml

    out = {}
    for s in sets:
        k, _, v = s.partition("=")
        k = k.removeprefix("render.")
        if k not in render.RenderSettings.__dataclass_fields__:
            raise SystemExit(f"--set {s}: not a render setting")
        out[k] = yaml.safe_load(v)
    return out


def parse_run(spec: str, tables: Path) -> tuple[str, Path, dict]:
    """``LABEL[=TABLES] [render.KEY=VALUE ...]`` -> (label, tables, render settings)."""
    import shlex

    head, *sets = shlex.split(spec)
    label, _, folder = head.partition("=")
    return label, Path(folder) if folder else tables, parse_sets(sets)


def enlarged(data: list[dict], dl: Dlib, tables: Path, base: dict, factor: float, grain: float) -> None:
    """(h) The photos enlarged `factor` x (Lanczos) with Gaussian grain of std `grain`, rendered
    with `base` settings (reduced before sampling) and sampled as they are; identity against the
    photo itself, paired."""
    runs = [Run("enlarged, reduced", tables, render.RenderSettings(**base)),
            Run("enlarged, as is", tables, render.RenderSettings(**{**base, "max_input_scale": None}))]
    rng = np.random.default_rng(0)
    for d in data:
        img = imageio.read_image(d["path"])
        big = cv2.resize(img, None, fx=factor, fy=factor, interpolation=cv2.INTER_LANCZOS4).astype(np.float32)
        big = np.clip(big + rng.normal(0.0, grain, big.shape), 0, 255).astype(np.uint8)
        scale = (big.shape[1] / img.shape[1], big.shape[0] / img.shape[0])
        dd = {**d, "lm": ((np.asarray(d["lm"], np.float64) + 0.5) * scale - 0.5).astype(np.float32)}
        for run in runs:
            run.measure(dd, big, dl, False)
    print(f"\n== the photos enlarged {factor:g}x with grain {grain:g} ==")
    for run in runs:
        report(run)
    paired(runs[0], runs[1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tables", type=Path, default=None, help="baked tables (default: bake the defaults)")
    shared = Path(os.environ.get("FACESYNTH_SHARED", REPO.parent / "shared"))
    ap.add_argument("--lfw", type=Path, default=shared / "faces" / "lfw-view1")
    ap.add_argument("--images", type=int, default=300)
    ap.add_argument("--offset", type=int, default=0, help="start of the spread in LFW's file list (other photos "
                    "of the same spread: look beyond the bench's own)")
    ap.add_argument("--subset", type=int, default=0, help="measure only this many of the photos, spread evenly "
                    "(quick looks; report figures on all)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="render.KEY=VALUE",
                    help="render setting to change in every run (repeatable)")
    ap.add_argument("--run", dest="runs", action="append", default=[], metavar="'LABEL[=TABLES] [render.KEY=VALUE ...]'",
                    help="a configuration to measure on the same photos in the same run (repeatable; e.g. "
                    "main's tables against yours); the first is the reference of the paired comparison. "
                    "Default: one run of --tables")
    ap.add_argument("--sheet", type=Path, default=Path(tempfile.gettempdir()) / "facesynth-quality-sheet.png",
                    help="contact sheet path (photo | every view); with several runs one per run, named "
                    "<stem>-<label>")
    ap.add_argument("--sheet-images", type=int, default=30, help="photos on the contact sheet (0: none)")
    ap.add_argument("--sheet-cell", type=int, default=128, help="height of a contact-sheet image in pixels")
    ap.add_argument("--save", type=Path, default=None, help="write the first run's per-photo figures here (.npz)")
    ap.add_argument("--against", type=Path, default=None, help="a --save file of another version of the code: "
                    "compare every run with it photo by photo")
    ap.add_argument("--cnn", type=int, default=0, metavar="N", help="also run dlib's CNN face detector (finds "
                    "profiles HOG does not; ~0.5 s a view) on every view of N of the photos, spread evenly")
    ap.add_argument("--umist", type=Path, nargs="?", const=shared / "faces" / "umist", default=None,
                    help="also measure both detectors on the real UMIST pose sweeps (default folder: "
                    "$FACESYNTH_SHARED/faces/umist)")
    ap.add_argument("--enlarge", type=float, default=0.0, metavar="F", help="also measure the photos enlarged F x "
                    "(Lanczos) with sensor grain (--grain), as a camera's photo shows a face: the defaults, which "
                    "reduce them before sampling (render.max_input_scale), against sampled as they are, paired")
    ap.add_argument("--grain", type=float, default=6.0, help="--enlarge: std of the Gaussian grain added to the "
                    "enlarged photos (grey levels)")
    ap.add_argument("--without-symmetry", action="store_true", help="also measure with soft symmetry off")
    ap.add_argument("--focal-sweep", action="store_true", help="also compare input focal lengths K^I")
    ap.add_argument("--sweep-images", type=int, default=60)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    t0 = time.time()
    print(f"uptime: {os.popen('uptime').read().strip()}")
    tables = args.tables or default_tables()
    dl = Dlib()
    print(f"identity: dlib ResNet on {dl.engine_name}")
    data = load_photos(args.lfw, args.images, dl, args.offset)
    if args.subset:
        data = data[::max(1, len(data) // args.subset)][:args.subset]
    sets = parse_sets(args.sets)
    base = dict(targets="near_view", near_view=[{"max_yaw": 181.0, "yaws": "all"}], shapes={"random": 1},
                aligned=False)
    base.update(sets)
    specs = [parse_run(r, tables) for r in args.runs] or [("defaults", tables, {})]
    if args.without_symmetry:
        specs.append(("without-symmetry", tables, {"symmetry": False}))
    runs = [Run(label, folder, render.RenderSettings(**{**base, **extra})) for label, folder, extra in specs]
    every = max(1, len(data) // args.sheet_images) if args.sheet_images else 0
    every_cnn = max(1, len(data) // args.cnn) if args.cnn else 0
    for i, d in enumerate(data):
        img = imageio.read_image(d["path"])
        for run in runs:  # interleaved: every run sees the same photo under the same load
            run.measure(d, img, dl, bool(every) and i % every == 0,
                        cnn=bool(every_cnn) and i % every_cnn == 0 and i // every_cnn < args.cnn)
    extra = ", ".join(f"{k}={v}" for k, v in sets.items())
    print(f"every baked yaw, one random shape a view{'; ' + extra if extra else ''}")
    for run, (_, _, over) in zip(runs, specs):
        report(run)
        if over:
            print(f"  settings: {', '.join(f'{k}={v}' for k, v in over.items())}")
    for run in runs[1:]:
        paired(run, runs[0])
    if args.against:
        ref = Run.load(args.against)
        for run in runs:
            paired(run, ref)
    if args.save:
        runs[0].save(args.save)
    imp = impostor_distances(data)
    print(f"  for scale: photos of different people: median distance {np.median(imp):.3f} "
          f"({(imp < 0.6).mean() * 100:.1f} % below 0.6), n = {len(imp)}")
    for run in runs:
        if run.rows:
            sheet = contact_sheet(run.rows, run.labels, cell=args.sheet_cell)
            path = args.sheet if len(runs) == 1 else args.sheet.with_name(f"{args.sheet.stem}-{run.label}{args.sheet.suffix}")
            path.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(path), sheet)
            print(f"  contact sheet of {len(run.rows)} photos ({run.label}): {path}")
    if args.enlarge:
        enlarged(data, dl, tables, base, args.enlarge, args.grain)
    if args.umist:
        dl.cnn_found(np.zeros((64, 64, 3), np.uint8))  # loads the CNN
        umist_baseline(args.umist, dl)
    if args.focal_sweep:
        sub = data[:args.sweep_images]
        tabs = render.load_tables(tables)
        L3 = next(t for t in tabs if t.shape_index == 0 and t.yaw == 0).landmarks3d
        print(f"\n== input focal K^I sweep ({len(sub)} photos; focal x the image's longer side) ==")
        print("focal  pnp_err  yaw_std  |yaw|med  nme0    nme22   id_dist0")
        for f in (1.0, 1.5, 2.0, 3.0, 5.0, 10.0):
            e, sd = pose_stability(sub, L3, f)
            r = Run(f"focal {f}", tables, render.RenderSettings(**{**base, "targets": [0, 22], "focal": f}))
            for d in sub:
                r.measure(d, imageio.read_image(d["path"]), dl, False)
            K = camera.intrinsics(250, 250, focal=f)
            yaws = [abs(camera.estimate_camera(d["lm"], L3, K).yaw) for d in sub]
            n0, n22, d0 = (r.arrays(0.0)[2], r.arrays(22.0)[2], r.arrays(0.0)[1])
            print(f"{f:5.1f}  {e:.4f}   {sd:.2f}     {np.median(yaws):5.1f}    {np.nanmean(n0):.4f}  "
                  f"{np.nanmean(n22):.4f}  {np.nanmedian(d0):.4f}")
    print(f"\n{time.time() - t0:.0f} s; uptime: {os.popen('uptime').read().strip()}")


if __name__ == "__main__":
    main()

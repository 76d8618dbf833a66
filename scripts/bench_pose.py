#!/usr/bin/env python
"""Large-pose bench of `facesynth landmarks` (+ `render`'s input pose): does the pose hold
from frontal to full profile, and is every face either rendered with a sensible pose or failed
with a reason?

1. UMIST (20 people x 19 images, profile -> frontal). Sweep order: the file order (01 = the
   profile end) — except subjects 6, 18 and 20, whose captures turn back to profile on the same
   side halfway: for them the order of the spectral seriation of image similarity (pixels only,
   no pose estimate), listed in SWEEP_ORDER. Subject 7 reaches frontal at image 14 and turns back
   to ~30 deg on the same side, with a strong roll (15-19; the ear seen and the nose are on image
   01's side), so its file order is not monotone either; pixel seriation (tried) puts those
   rolled images at the profile end, so it keeps the file order. Monotonicity is measured on
   the signed yaw for every subject (for a one-sided sweep that is |yaw|). Prints per person:
   Spearman rho of the landmarks' yaw along the sweep, the profile end's and the frontal end's
   |yaw|, failures (code), and the largest jump between consecutive rendered images of the yaw
   `render` fits (its PnP camera: R's yaw, and the viewing yaw that chooses the views). Then the same targets
   against a reference yaw read by eye (tests/data/umist_yaw_by_eye.csv, 15-degree steps, +-10
   deg): many sweeps never reach frontal and three turn back, so the file order cannot be
   monotone in |yaw| for them whatever the estimator does (`against_reference`).
2. Renders as ground truth: LFW View 1 DevTest photos rendered by facesynth to 0/22/40/55/75 deg
   (and mirrored), fed back to the landmarks chain: median |yaw error| per target, failures,
   and at 0 and 22 deg the share read |yaw| <= 20 (the held-back set's bar for frontal photos).
3. Contact sheets (--sheets DIR): UMIST sweeps with the written points, and rendered views of
   UMIST profiles (near_view and frontalize).

    FACESYNTH_MIRROR=../shared/models-src python scripts/bench_pose.py [--tables T] [--n-lfw 100]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
from collections import Counter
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
from facesynth.render.input_pose import InputPose  # noqa: E402

# seriation orders (file numbers) of the subjects whose capture turns back halfway (see above)
SWEEP_ORDER = {
    6: [1, 16, 17, 15, 18, 19, 2, 14, 3, 4, 5, 13, 6, 8, 12, 7, 10, 11, 9],
    18: [17, 15, 18, 16, 2, 1, 14, 19, 3, 13, 12, 4, 5, 11, 6, 10, 7, 9, 8],
    20: [1, 2, 3, 4, 19, 5, 18, 6, 7, 17, 8, 16, 15, 9, 10, 11, 12, 14, 13],
}
TARGETS = (0.0, 22.0, 40.0, 55.0, 75.0)
FRONTAL_MAX = 20.0  # the held-back set's bar for frontal photos (|yaw| <= this)


def _ranks(a) -> np.ndarray:
    """Ranks of `a`, ties sharing their mean rank."""
    a = np.asarray(a, np.float64)
    _, inv, counts = np.unique(a, return_inverse=True, return_counts=True)
    mean_rank = np.cumsum(counts) - (counts - 1) / 2.0
    return mean_rank[inv]


def spearman(a, b) -> float:
    ra, rb = _ranks(a), _ranks(b)
    if ra.std() == 0 or rb.std() == 0:
        return math.nan
    return float(np.corrcoef(ra, rb)[0, 1])


def analyse(lm: L.FaceLandmarker, rgb: np.ndarray):
    """(face or None, pose or None, failure code or None) of the largest face."""
    try:
        (face,) = lm.find(rgb)
        return face, face.pose, None
    except ItemError as e:
        return None, getattr(e, "pose", None), e.code


def render_yaw(rend: R.Renderer, bgr: np.ndarray, face) -> tuple[tuple[float, float] | None, str | None, object]:
    """((|R's yaw|, |viewing yaw|) of the render's input camera, or None; failure code; ItemRender)."""
    p = face.pose
    ip = InputPose(p.yaw, p.pitch, p.roll, p.confidence, face.visible) if p else None
    try:
        r = rend.render(bgr, face.points, "k", ip)
    except ItemError as e:
        return None, e.code, None
    return (abs(r.camera.yaw), abs(rend.view_yaw(r.camera))), None, r


REFERENCE = ROOT / "tests" / "data" / "umist_yaw_by_eye.csv"


def read_reference(path: Path = REFERENCE) -> dict[tuple[int, int], float]:
    """{(subject, image): yaw} of the by-eye UMIST reference (15-degree steps, +-10 deg; signed,
    + = turned like image 01 of the subject). For the bench only: nothing is fitted on it."""
    out = {}
    for line in path.read_text().splitlines():
        if line and line[0].isdigit():
            s, i, y = line.split(",")
            out[int(s), int(i)] = float(y)
    return out


def umist(shared: Path, lm: L.FaceLandmarker, rend: R.Renderer | None, sheets: Path | None) -> None:
    root = shared / "faces" / "umist"
    ref = read_reference()
    rhos, prof, front, jumps, vjumps, fails = [], [], [], [], [], Counter()
    rows, per = [], {}
    print("UMIST: subject, rho, |yaw| at the profile end, at the frontal end, failed, rendered, largest jump of the "
          "rendered yaw between neighbours (R's yaw, the viewing yaw); then the landmarks' yaw per image along the "
          "sweep (- = no pose)")
    for s in range(1, 21):
        order = SWEEP_ORDER.get(s, list(range(1, 20)))
        yaws, ryaws, vyaws, row, nfail = {}, {}, {}, [], 0
        for i in range(1, 20):
            bgr = imageio.read_image(root / f"subject_{s:02d}" / f"{i:02d}.png")
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            face, pose, code = analyse(lm, rgb)
            yaws[i] = pose.yaw if pose else math.nan
            if code:
                fails[code] += 1
                nfail += 1
            ry = None
            if face is not None and rend is not None:
                ry, rcode, _ = render_yaw(rend, bgr, face)
                if rcode:
                    fails["render:" + rcode] += 1
            ryaws[i], vyaws[i] = (math.nan, math.nan) if ry is None else ry
            if sheets is not None:
                row.append(_draw(bgr, face, pose, code))
        per[s] = (yaws, vyaws)
        y = np.array([yaws[i] for i in order])
        ok = np.isfinite(y)
        # along the sweep from the profile end: the signed yaw falls towards frontal (or rises, by side)
        rho = abs(spearman(np.arange(ok.sum()), y[ok])) if ok.sum() > 2 else math.nan
        ry = np.array([ryaws[i] for i in order])
        rok = ry[np.isfinite(ry)]
        jump = float(np.abs(np.diff(rok)).max()) if len(rok) > 1 else 0.0
        vy = np.array([vyaws[i] for i in order])
        vok = vy[np.isfinite(vy)]
        vjump = float(np.abs(np.diff(vok)).max()) if len(vok) > 1 else 0.0
        vjumps.append(vjump)
        rhos.append(rho)
        prof.append(abs(y[0]) if ok[0] else math.nan)
        front.append(abs(y[-1]) if ok[-1] else math.nan)
        jumps.append(jump)
        print(f"  {s:2d}  {rho:5.2f}  {prof[-1]:4.0f}  {front[-1]:4.0f}  failed {nfail:2d}  rendered {int(np.isfinite(ry).sum()):2d}"
              f"  jump {jump:3.0f} {vjump:3.0f}  " + " ".join("  -" if not math.isfinite(v) else f"{v:3.0f}" for v in y))
        if sheets is not None:
            rows.append([row[i - 1] for i in order])
    rhos, prof, front = np.array(rhos), np.array(prof), np.array(front)
    print(f"UMIST as the issue writes it (sweep order: file order, seriation for {sorted(SWEEP_ORDER)}): rho >= 0.9 for "
          f"{int((rhos >= 0.9).sum())}/20 people (median {np.nanmedian(rhos):.2f}, min "
          f"{np.nanmin(rhos):.2f}); profile end >= 60 deg for {int((prof >= 60).sum())}/20 (median {np.nanmedian(prof):.0f}); "
          f"frontal end <= 15 deg for {int((front <= 15).sum())}/20 (median {np.nanmedian(front):.0f}); largest "
          f"render jump between neighbours {max(jumps):.0f} deg ({sum(j > 20 for j in jumps)} people > 20; viewing yaw: "
          f"{max(vjumps):.0f} deg, {sum(j > 20 for j in vjumps)} people > 20); "
          f"failures {dict(fails) or 'none'}")
    against_reference(per, ref)
    if sheets is not None:
        sheets.mkdir(parents=True, exist_ok=True)
        for k in range(0, 20, 5):
            cv2.imwrite(str(sheets / f"umist_{k + 1:02d}-{k + 5:02d}.png"), np.vstack([np.hstack(r) for r in rows[k:k + 5]]))


def against_reference(per: dict[int, tuple[dict, dict]], ref: dict[tuple[int, int], float]) -> None:
    """The UMIST targets against the by-eye reference yaw instead of the file order: per person
    the Spearman rho of the yaw read against the reference (sign: the side the person's profile
    images read most), images the reference calls profile (|ref| >= 75) read >= 60 (and >= 45,
    the held-back set's bar), images it calls frontal (|ref| <= 15) read <= 15 (and <= 20), and
    neighbours in file order whose rendered (viewing) yaws differ by more than 20 deg beyond the
    reference's own step. Unposed images (refused without a pose) count as misses."""
    rhos, jumps = [], []
    prof, front = [], []
    for s, (yaws, ryaws) in per.items():
        r = np.array([ref[s, i] for i in range(1, 20)])
        y = np.array([yaws[i] for i in range(1, 20)])
        ok = np.isfinite(y)
        side = np.sign(np.nanmedian(y[(np.abs(r) >= 60) & ok])) if ((np.abs(r) >= 60) & ok).any() else 1.0
        rhos.append(spearman(r[ok], side * y[ok]) if ok.sum() > 2 else math.nan)
        prof += [abs(v) if math.isfinite(v) else -1.0 for v, t in zip(y, r) if abs(t) >= 75]
        front += [abs(v) if math.isfinite(v) else 999.0 for v, t in zip(y, r) if abs(t) <= 15]
        ry = np.array([ryaws[i] for i in range(1, 20)])
        excess = [abs(ry[k + 1] - ry[k]) - abs(abs(r[k + 1]) - abs(r[k])) for k in range(18)
                  if math.isfinite(ry[k]) and math.isfinite(ry[k + 1])]
        jumps.append(max(excess, default=0.0))
    rhos, prof, front, jumps = map(np.array, (rhos, prof, front, jumps))
    print(f"UMIST against the by-eye reference ({REFERENCE.name}; 15-deg steps, +-10 deg): rho >= 0.9 for "
          f"{int((rhos >= 0.9).sum())}/20 people (median {np.nanmedian(rhos):.2f}, min {np.nanmin(rhos):.2f}); "
          f"profile images (|ref| >= 75) read >= 60: {int((prof >= 60).sum())}/{len(prof)}, >= 45: "
          f"{int((prof >= 45).sum())}/{len(prof)} (median {np.median(prof):.0f}, unposed {int((prof < 0).sum())}); "
          f"frontal images (|ref| <= 15) read <= 15: {int((front <= 15).sum())}/{len(front)}, <= 20: "
          f"{int((front <= 20).sum())}/{len(front)}; neighbours' rendered yaw off by > 20 deg beyond the reference's "
          f"step: {int((jumps > 20).sum())} people (largest {jumps.max():.0f})")
    print("  rho vs reference per person: " + " ".join(f"{s}:{v:.2f}" for s, v in zip(per, rhos)))


def _draw(bgr: np.ndarray, face, pose, code) -> np.ndarray:
    im = cv2.resize(bgr, None, fx=2, fy=2, interpolation=cv2.INTER_CUBIC)
    if face is not None:
        for (x, y), v in zip(face.points * 2, face.visible):
            cv2.circle(im, (int(x), int(y)), 2, (0, 255, 0) if v else (0, 0, 255), -1)
    label = (f"{pose.yaw:.0f}" if pose else "?") + (f" {face.predictor[:2]}" if face else f" {code[:10]}")
    cv2.putText(im, label, (2, 12), 0, 0.4, (0, 255, 255), 1)
    return im


def lfw_renders(shared: Path, lm: L.FaceLandmarker, tables: Path, n: int, sheets: Path | None) -> None:
    lfw = shared / "faces" / "lfw-view1"
    names = [line.split("\t")[0] for line in (lfw / "peopleDevTest.txt").read_text().splitlines()[1:]]
    files = [g[0] for g in (sorted((lfw / "images" / nm).glob("*.jpg")) for nm in names) if g]
    files = files[:: max(1, len(files) // n)][:n]
    rend = R.Renderer.from_folder(tables, R.RenderSettings.from_config({"targets": list(TARGETS), "aligned": False}))
    errs: dict[float, list[float]] = {t: [] for t in TARGETS + tuple(-t for t in TARGETS if t)}
    fails: dict[float, Counter] = {t: Counter() for t in errs}
    shown = []
    for f in files:
        bgr = imageio.read_image(f)
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        face, _, _ = analyse(lm, rgb)
        if face is None:
            continue
        try:
            views = rend.render(bgr, face.points, str(f)).views
        except ItemError:
            continue
        for v in views:
            for sign, img in ((1.0, v.image), (-1.0, cv2.flip(v.image, 1))):
                t = sign * v.pose[0]
                vface, pose, code = analyse(lm, cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
                if pose is not None:
                    errs[t].append(pose.yaw - t)
                if code:
                    fails[t][code] += 1
                if sheets is not None and len(shown) < 24 and abs(t) == 75:
                    shown.append(_draw(img, vface, pose, code))
    print(f"renders as ground truth ({len(files)} LFW DevTest photos rendered by facesynth, and mirrored):")
    for t in sorted(errs):
        e = np.array(errs[t])
        low = ""
        if abs(t) < 30:  # near-frontal targets: the share read frontal (failures count as misses)
            n_all = len(e) + sum(fails[t].values())
            low = f"; |yaw| <= {FRONTAL_MAX:.0f}: {np.mean(np.abs(e + t) <= FRONTAL_MAX) * len(e) / max(n_all, 1):.1%}"
        print(f"  target yaw {t:+4.0f}: median |yaw error| {np.median(np.abs(e)):4.1f} deg, median error "
              f"{np.median(e):+5.1f}, 90th pct {np.percentile(np.abs(e), 90):4.1f} (n={len(e)}){low}; failures "
              f"{dict(fails[t]) or 'none'}")
    if sheets is not None and shown:
        cv2.imwrite(str(sheets / "lfw_renders_75.png"), np.vstack([np.hstack(shown[k:k + 8]) for k in range(0, len(shown) - 7, 8)]))


def umist_render_sheet(shared: Path, lm: L.FaceLandmarker, tables: Path, sheets: Path) -> None:
    """Views rendered from the profile half of a few UMIST sweeps, near_view and frontalize."""
    rows = []
    for frontalize in (False, True):
        rend = R.Renderer.from_folder(tables, R.RenderSettings.from_config({"frontalize": frontalize, "size": 112}))
        for s in (1, 5, 9, 14, 17):
            for i in (1, 4, 8):
                bgr = imageio.read_image(shared / "faces" / "umist" / f"subject_{s:02d}" / f"{i:02d}.png")
                face, pose, code = analyse(lm, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
                cells = [cv2.resize(bgr, (112, 112))]
                if face is not None:
                    _, rcode, r = render_yaw(rend, bgr, face)
                    if r is not None:
                        cells += [v.image for v in r.views[:4]]
                cells += [np.zeros((112, 112, 3), np.uint8)] * (5 - len(cells))
                label = f"{s}.{i} " + (f"yaw {pose.yaw:.0f}" if pose else "?") + ("" if face else f" {code}")
                cv2.putText(cells[0], label, (2, 12), 0, 0.35, (0, 255, 255), 1)
                rows.append(np.hstack(cells[:5]))
    cv2.imwrite(str(sheets / "umist_renders.png"), np.vstack(rows))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shared", type=Path, default=Path(os.environ.get("FACESYNTH_SHARED", ROOT.parent / "shared")))
    ap.add_argument("--tables", type=Path, help="default tables (0/22/40/55/75); default: bake them to a temp folder")
    ap.add_argument("--n-lfw", type=int, default=100, help="LFW DevTest photos rendered")
    ap.add_argument("--sheets", type=Path, help="write contact sheets into this folder")
    ap.add_argument("--only", choices=("umist", "renders"), help="run one part only")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="landmarks setting for the chain under test (repeatable), e.g. pose_model=facemesh")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    tmp = None
    if args.tables is None:
        import subprocess

        tmp = tempfile.TemporaryDirectory(prefix="facesynth-bench-pose-")
        args.tables = Path(tmp.name) / "tables"
        subprocess.run([sys.executable, "-m", "facesynth.cli", "bake", "--config", str(ROOT / "configs" / "bake.yaml"),
                        "--out", str(args.tables), "--set", "bake.previews=false"], check=True, stdout=subprocess.DEVNULL)
    import yaml

    lm = L.FaceLandmarker.from_config({k: yaml.safe_load(v) for k, v in (kv.split("=", 1) for kv in args.set)})
    rend = R.Renderer.from_folder(args.tables, R.RenderSettings.from_config({"aligned": False}))
    if args.only != "renders":
        umist(args.shared, lm, rend, args.sheets)
    if args.only != "umist":
        lfw_renders(args.shared, lm, args.tables, args.n_lfw, args.sheets)
    if args.sheets is not None:
        umist_render_sheet(args.shared, lm, args.tables, args.sheets)
        print(f"contact sheets in {args.sheets}")


if __name__ == "__main__":
    main()

"""End-to-end: `evaluate` and `train-features` on real LFW View 1 faces (dlib-resnet) and on
hand-made IJB-A / pairs protocols with a tiny ONNX model whose features are known exactly."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from tiny_onnx import write_tiny_model

from facesynth import metrics as M
from facesynth.config import load_config
from facesynth.errors import ConfigError
from facesynth.evaluate import SCHEMA, run
from facesynth.features import load_features
from facesynth.pooling import pool_templates
from facesynth.projection import Projection
from facesynth.protocols import read_lfw_pairs
from facesynth.runner import RUN_SCHEMA
from facesynth.train_features import SCHEMA as TRAIN_SCHEMA
from facesynth.train_features import run as run_train

ROOT = Path(__file__).resolve().parents[1]


def _cfg(schema, sets: list[str], path=None) -> dict:
    return load_config({**RUN_SCHEMA, **schema}, path, sets)


def _tiny_embed(tmp_path: Path) -> list[str]:
    """embed.* settings making features = the image's mean RGB colour (exactly)."""
    model = tmp_path / "tiny.onnx"
    if not model.exists():
        write_tiny_model(model, np.eye(3, dtype=np.float32))
    return ["embed.embedder=onnx", f"embed.onnx_model={model}", "embed.onnx_input_size=[8, 8]",
            "embed.onnx_align=none", "embed.onnx_mean=[0, 0, 0]", "embed.onnx_std=[1, 1, 1]",
            "embed.onnx_output=feat", "run.workers=1", "run.quiet=true"]


def _png(path: Path, rgb) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.zeros((16, 16, 3), np.uint8)
    img[:] = np.asarray(rgb, np.uint8)[::-1]  # BGR on disk
    cv2.imwrite(str(path), img)


# ------------------------------------------------------------------------------ LFW, real faces


def test_lfw_view1_real_faces_accuracy(lfw_dir, tmp_path):
    """dlib-resnet, real images only, default pipeline (flip, PCA + power norm, correlation).

    The bound (accuracy >= 0.97) is stated for the whole pairsDevTest.txt with the threshold and
    PCA from pairsDevTrain.txt: that run takes ~10 min on 2 cores, so it runs here only with
    FACESYNTH_FULL_LFW=1 (and in scripts/bench_evaluate.py). By default an evenly spread subset
    of 80 + 80 DevTest pairs is scored with 10-fold cross validation inside it, and the bound is
    checked allowing for the subset's sampling error (two binomial standard errors).
    """
    import os

    full = os.environ.get("FACESYNTH_FULL_LFW") == "1"
    out = tmp_path / "out"
    sets = [f"io.images={lfw_dir / 'images'}", f"io.out={out}", "run.workers=2", "run.quiet=true"]
    if full:
        pairs = lfw_dir / "pairsDevTest.txt"
        sets += [f"evaluate.pairs={pairs}"]
    else:
        n = 80
        lines = (lfw_dir / "pairsDevTest.txt").read_text().splitlines()[1:]
        gen, imp = lines[:500], lines[500:1000]
        pick = np.linspace(0, 499, n).astype(int)
        pairs = tmp_path / "pairsSubset.txt"
        pairs.write_text(f"{n}\n" + "\n".join([gen[i] for i in pick] + [imp[i] for i in pick]) + "\n")
        sets += [f"evaluate.pairs={pairs}", "evaluate.train_pairs=cv"]
    cfg = _cfg(SCHEMA, sets)
    res = run(cfg, progress=False)
    rep = json.loads((out / "report.json").read_text())
    (real,) = rep["variants"]
    acc = real["accuracy"]
    n_pairs = real["n_pairs"]
    if full:
        assert acc["threshold_source"] == "threshold and PCA on pairsDevTrain.txt"
        assert acc["mean"] >= 0.97, acc
    else:
        assert len(acc["folds"]) == 10 and acc["threshold_source"].startswith("10-fold")
        sem = np.sqrt(0.97 * 0.03 / n_pairs)
        assert acc["mean"] >= 0.97 - 2 * sem, acc
    assert real["verification"]["auc"] > 0.98
    assert real["verification"]["tar_at_far"]["0.0001"] is None  # too few impostors for 1e-4
    assert rep["features"]["failed"] == 0 and rep["features"]["views"] == {"real": len(real_keys(pairs))}
    assert (out / "roc.png").stat().st_size > 1000 and "| real |" in (out / "report.md").read_text()
    assert "Acc." in res["table"]
    # a second run reuses the cached features (every shard already finished)
    again = run(cfg, progress=False)
    assert again["report"]["features"]["skipped"] == again["report"]["features"]["total"]
    assert again["report"]["variants"][0]["accuracy"]["mean"] == acc["mean"]


def real_keys(pairs_file: Path) -> set:
    keys = set()
    for p in read_lfw_pairs(pairs_file):
        keys |= p.keys()
    if pairs_file.name == "pairsDevTest.txt":  # the threshold/PCA pairs are embedded too
        for p in read_lfw_pairs(pairs_file.with_name("pairsDevTrain.txt")):
            keys |= p.keys()
    return keys


# ------------------------------------------------------------------------------ IJB-A layout

HEADER = ["TEMPLATE_ID", "SUBJECT_ID", "FILE", "MEDIA_ID", "SIGHTING_ID", "FRAME", "FACE_X", "FACE_Y",
          "FACE_WIDTH", "FACE_HEIGHT"]


def _ijba_dataset(tmp_path: Path, rng) -> tuple[Path, dict]:
    """6 subjects with a base colour each; every template: 1-2 stills + a 3-frame video."""
    root = tmp_path / "ijba"
    colours: dict[str, np.ndarray] = {}
    base = {s: rng.integers(40, 215, 3) for s in range(6)}
    templates = []  # (split, role, tid, sid, [(file, media)])
    n_file = 0

    def new_file(sid, kind, media):
        nonlocal n_file
        n_file += 1
        name = f"{kind}/{n_file}.png"
        c = np.clip(base[sid] + rng.integers(-25, 26, 3), 0, 255)
        colours[name[:-4]] = c.astype(float)
        _png(root / name, c)
        return name, media

    tid = 0
    for split in (1, 2):
        for role in ("train", "a", "b"):
            for sid in range(6):
                tid += 1
                files = [new_file(sid, "img", f"m{n_file + 1}") for _ in range(1 + tid % 2)]
                vid = f"v{tid}"
                files += [new_file(sid, "frame", vid) for _ in range(3)]
                templates.append((split, role, str(tid), str(sid), files))
    for split in (1, 2):
        d11 = root / "IJB-A_11_sets" / f"split{split}"
        d1n = root / "IJB-A_1N_sets" / f"split{split}"
        d11.mkdir(parents=True)
        d1n.mkdir(parents=True)

        def write(path, roles, split=split):
            with open(path, "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(HEADER)
                for sp, role, t, sid, files in templates:
                    if sp == split and role in roles:
                        for file, media in files:
                            w.writerow([t, sid, file, media, "", "", 0, 0, 16, 16])

        for d in (d11, d1n):
            write(d / f"train_{split}.csv", ("train",))
        write(d11 / f"verify_metadata_{split}.csv", ("a", "b"))
        write(d1n / f"search_gallery_{split}.csv", ("a",))
        write(d1n / f"search_probe_{split}.csv", ("b",))
        ta = [t for t in templates if t[0] == split and t[1] == "a"]
        tb = [t for t in templates if t[0] == split and t[1] == "b"]
        (d11 / f"verify_comparisons_{split}.csv").write_text(
            "".join(f"{x[2]},{y[2]}\n" for x in ta for y in tb))
    return root, {"colours": colours, "templates": templates}


def _manual_split(data, split, fars):
    """Everything by hand: template means, projection on train images, correlation, metrics."""
    col = data["colours"]
    ts = [t for t in data["templates"] if t[0] == split]

    def flat(t, col=col):
        X = np.array([col[f[:-4]] for f, _ in t[4]])
        return pool_templates(X, [t[2]] * len(X), [m for _, m in t[4]])[1][0]

    train = sorted({f[:-4] for t in ts if t[1] == "train" for f, _ in t[4]})
    proj = Projection.fit(np.array([col[k] for k in train]))
    a = [t for t in ts if t[1] == "a"]
    b = [t for t in ts if t[1] == "b"]
    Za, Zb = proj.project(np.array([flat(t) for t in a])), proj.project(np.array([flat(t) for t in b]))
    S = M.similarity_matrix(Za, Zb, "correlation")
    same = np.array([[x[3] == y[3] for y in b] for x in a])
    ver = M.verification(S.ravel(), same.ravel(), fars)
    ide = M.cmc(S.T, [y[3] for y in b], [x[3] for x in a])  # probes b vs gallery a
    return ver, ide


def test_ijba_protocol_end_to_end_against_manual(tmp_path):
    rng = np.random.default_rng(7)
    root, data = _ijba_dataset(tmp_path, rng)
    out = tmp_path / "out"
    cfg = _cfg(SCHEMA, _tiny_embed(tmp_path) + ["evaluate.protocol=ijba", f"evaluate.ijba_dir={root}",
                                                 f"io.out={out}", "evaluate.fars=[0.1, 0.01]",
                                                 "evaluate.ranks=[1, 2, 5]",
                                                 # the paper's recipe, one --set away from the defaults
                                                 "evaluate.projection=fit", "evaluate.similarity=correlation"])
    res = run(cfg, progress=False)
    rep = json.loads((out / "report.json").read_text())
    (v,) = rep["variants"]
    assert [s["split"] for s in v["splits"]] == [1, 2]
    tars, r1s = [], []
    for s in v["splits"]:
        ver, ide = _manual_split(data, s["split"], (0.1, 0.01))
        got = s["verification"]
        assert got["n_genuine"] == 6 and got["n_impostor"] == 30
        assert got["auc"] == pytest.approx(ver.auc) and got["eer"] == pytest.approx(ver.eer)
        assert got["tar_at_far"]["0.1"] == pytest.approx(ver.tar_at_far[0].tar)
        assert got["tar_at_far"]["0.01"] is None  # 30 impostor pairs
        assert s["identification"]["rank"]["1"] == pytest.approx(ide.at(1))
        np.testing.assert_allclose(s["identification"]["cmc"], ide.curve)
        tars.append(ver.tar_at_far[0].tar)
        r1s.append(ide.at(1))
    agg = v["verification"]["tar_at_far"]["0.1"]
    assert agg["mean"] == pytest.approx(np.mean(tars)) and agg["std"] == pytest.approx(np.std(tars, ddof=1))
    assert v["identification"]["rank"]["1"]["mean"] == pytest.approx(np.mean(r1s))
    md = (out / "report.md").read_text()
    assert "TAR@FAR=10%" in md and "R1" in md and "±" in md
    assert (out / "roc.png").exists() and (out / "cmc.png").exists()
    assert res["complete"]


# ------------------------------------------------------------------------------ renders + variants


INDEX_COLUMNS = ["key", "subject", "view", "shape", "target_yaw", "target_pitch", "target_roll", "input_yaw",
                 "input_pitch", "input_roll", "flipped", "reprojection_error", "path"]


def _render_folder(tmp_path: Path, keys_colours: dict, views: dict, tar: bool = False,
                   yaws: dict | None = None, input_yaw: float | str = 1.5) -> Path:
    """A render output folder laid out as `facesynth render` writes it: the files writer's
    ``<subject>/<key>__<view>.png`` tree (or one tar shard) plus ``index-00000.csv``; each view's
    target yaw from `yaws` (default 40), the photo's own `input_yaw` ("": unknown)."""
    import io
    import tarfile

    rdir = tmp_path / ("renders_tar" if tar else "renders")
    rdir.mkdir(parents=True, exist_ok=True)
    rows = []
    tf = tarfile.open(rdir / "render-00000.tar", "w") if tar else None
    for key, c in keys_colours.items():
        subject = key.split("/")[0]
        for view, shift in views.items():
            colour = np.clip(np.asarray(c) + shift, 0, 255)
            if tar:
                img = np.zeros((16, 16, 3), np.uint8)
                img[:] = colour.astype(np.uint8)[::-1]
                data = cv2.imencode(".png", img)[1].tobytes()
                info = tarfile.TarInfo(f"{key}.{view}.png")
                info.size = len(data)
                tf.addfile(info, io.BytesIO(data))
                rel = f"render-00000.tar:{key}.{view}.png"
            else:
                rel = f"{subject}/{key.split('/')[-1]}__{view}.png"
                _png(rdir / rel, colour)
            rows.append([key, subject, view, 0, (yaws or {}).get(view, 40), 0, 0, input_yaw, 0, 0, 0, 0.02, rel])
    if tf is not None:
        tf.close()
    with open(rdir / "index-00000.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(INDEX_COLUMNS)
        w.writerows(rows)
    return rdir


def _colour_people(tmp_path: Path, seed: int, people: int, photos: int, base: tuple, jitter: int):
    """Flat-colour photos of `people` subjects (`photos` each, colour = the subject's base colour
    drawn from `base` + a jitter), their manifest and every pair of them (a,b,same CSV).
    Returns (colours by key, manifest path, sorted keys, pairs path)."""
    rng = np.random.default_rng(seed)
    imgs = tmp_path / "imgs"
    colours = {}
    for s in range(people):
        b = rng.integers(base[0], base[1], 3)
        for i in range(photos):
            key = f"p{s}/p{s}_{i}"
            colours[key] = np.clip(b + rng.integers(-jitter, jitter + 1, 3), 0, 255)
            _png(imgs / f"{key}.png", colours[key])
    manifest = imgs / "manifest.csv"
    manifest.write_text("path\n" + "".join(f"{k}.png\n" for k in colours))
    keys = sorted(colours)
    pairs = tmp_path / "pairs.csv"
    lines = ["a,b,same"]
    for i, a in enumerate(keys):
        for b in keys[i + 1:]:
            lines.append(f"{a},{b},{int(a.split('/')[0] == b.split('/')[0])}")
    pairs.write_text("\n".join(lines) + "\n")
    return colours, manifest, keys, pairs


def test_pairs_protocol_variants_with_renders_and_model(tmp_path):
    colours, manifest, keys, pairs = _colour_people(tmp_path, 1, 8, 3, (30, 225), 30)
    rdir = _render_folder(tmp_path, colours, {"aligned": 4, "s00_y40_p00": -6, "s00_y75_p00": 10})

    # train-features on the same manifest (with its renders), then evaluate with that model
    tout = tmp_path / "train"
    tcfg = _cfg(TRAIN_SCHEMA, _tiny_embed(tmp_path) + [f"io.manifest={manifest}", f"io.out={tout}",
                                                       f"io.renders={rdir}", "train.views=real+renders",
                                                       "pca.dims=2"])
    tres = run_train(tcfg, progress=False)
    assert tres["n_train"] == 24 and tres["out_dim"] == 2
    proj = Projection.load(tout / "projection.npz")
    assert proj.config["views"] == ["real", "renders"] and proj.config["embed"]["embedder"] == "onnx"
    fs = load_features(tres["features"]["cache"])
    pooled = fs.pool(("real", "renders"), keys)
    # by hand: mean of real and the two poses (aligned excluded) of the first key
    c0 = np.asarray(colours[keys[0]], float)
    np.testing.assert_allclose(pooled.X[0], np.mean([c0, c0 - 6, np.clip(c0 + 10, 0, 255)], axis=0), atol=1e-4)
    refit = Projection.fit(pooled.X, dims=2, alpha=0.5)
    np.testing.assert_allclose(proj.project(pooled.X), refit.project(pooled.X), atol=1e-12)

    out = tmp_path / "eval"
    ecfg = _cfg(SCHEMA, _tiny_embed(tmp_path) + [
        "evaluate.protocol=pairs", f"evaluate.pairs={pairs}", f"io.manifest={manifest}", f"io.out={out}",
        f"io.renders={rdir}", "evaluate.projection=model", f"io.model={tout / 'projection.npz'}",
        "evaluate.variants=[real, real+aligned, real+renders, renders, {views: all, match: pose}]",
        "evaluate.fars=[0.1]"])
    res = run(ecfg, progress=False)
    names = [v["name"] for v in res["report"]["variants"]]
    assert names == ["real", "real+aligned", "real+renders", "renders", "all (pose-matched, mean)"]
    assert [v["pooling"]["mean_views"] for v in res["report"]["variants"]] == [1.0, 2.0, 3.0, 2.0, 4.0]
    assert res["report"]["variants"][-1]["match"] == "pose" and res["report"]["variants"][0]["match"] == "pool"
    assert res["report"]["features"]["views"] == {"real": 24, "aligned": 24, "s00_y40_p00": 24,
                                                  "s00_y75_p00": 24}
    md = (out / "report.md").read_text()
    assert all(f"| {n} |" in md for n in names)
    assert (out / "roc.png").exists() and not (out / "cmc.png").exists()
    # the tar writer's layout gives the same features as the files writer's
    tdir = _render_folder(tmp_path, colours, {"aligned": 4, "s00_y40_p00": -6, "s00_y75_p00": 10}, tar=True)
    tcfg2 = _cfg(TRAIN_SCHEMA, _tiny_embed(tmp_path) + [f"io.manifest={manifest}", f"io.out={tmp_path / 't2'}",
                                                        f"io.renders={tdir}", "train.views=real+renders",
                                                        "pca.dims=2"])
    t2 = run_train(tcfg2, progress=False)
    fs2 = load_features(t2["features"]["cache"])
    np.testing.assert_array_equal(fs2.pool(("real", "renders"), keys).X, pooled.X)
    # identity-supervised: every photo and each of its renders a sample of its subject (the folder)
    wout = tmp_path / "train-wccn"
    wres = run_train(_cfg(TRAIN_SCHEMA, _tiny_embed(tmp_path) + [
        f"io.manifest={manifest}", f"io.out={wout}", f"io.renders={rdir}", "train.views=real+renders",
        "pca.supervised=wccn", "pca.shrink=0.2"]), progress=False)
    assert wres["samples"] == {"photos": 24, "rendered_views": 48, "identities": 8, "identities_used": 8}
    assert "from 24 photos and 48 rendered views of 8 identities" in wres["text"]
    wproj = Projection.load(wout / "projection.npz")
    assert wproj.config["supervised"] == "wccn" and wproj.config["samples"]["identities"] == 8
    wrep = run(_cfg(SCHEMA, _tiny_embed(tmp_path) + [
        "evaluate.protocol=pairs", f"evaluate.pairs={pairs}", f"io.manifest={manifest}", f"io.out={tmp_path / 'ew'}",
        f"io.renders={rdir}", "evaluate.projection=model", f"io.model={wout / 'projection.npz'}",
        "evaluate.fars=[0.1]"]), progress=False)
    assert wrep["report"]["variants"][0]["accuracy"]["mean"] > 0.5
    with pytest.raises(ConfigError, match="pca.supervised needs the subjects"):
        run(_cfg(SCHEMA, _tiny_embed(tmp_path) + [
            "evaluate.protocol=pairs", f"evaluate.pairs={pairs}", f"io.manifest={manifest}",
            f"io.out={tmp_path / 'ew2'}", f"evaluate.train_manifest={manifest}", "evaluate.projection=fit",
            "pca.supervised=wccn", "evaluate.fars=[0.1]"]), progress=False)
    # the model of a different embedder is refused
    bad = dict(ecfg, embed=dict(ecfg["embed"], embedder="dlib-resnet"))
    with pytest.raises(ConfigError, match="trained with embed.embedder"):
        run(bad, progress=False)


def test_configs_load_and_cli_help():
    from click.testing import CliRunner

    from facesynth.cli import main

    for name, schema in (("evaluate", SCHEMA), ("train-features", TRAIN_SCHEMA)):
        path = ROOT / "configs" / f"{name}.yaml"
        extra = {"io": {"out": "/tmp/x", "manifest": "m.csv"} if name == "train-features" else {"out": "/tmp/x"}}
        cfg = load_config({**RUN_SCHEMA, **schema}, path, (), extra)
        assert cfg["embed"]["embedder"] == "dlib-resnet"
        r = CliRunner().invoke(main, [name, "--help"])
        assert r.exit_code == 0 and "embed.embedder" in r.output


# ------------------------------------------------------------------------------ LFW View 2 folds


def test_lfw_view2_folds_threshold_from_other_folds(tmp_path):
    from facesynth.pooling import FeatureSet
    from facesynth.scoring import KeyFeatures, ProjectionRule, lfw_protocol

    rng = np.random.default_rng(5)
    people = [f"P{i:02d}" for i in range(40)]
    centre = {p: rng.normal(size=8) for p in people}
    lines, keys = ["10\t3"], set()
    for f in range(10):
        ps = people[4 * f: 4 * f + 4]  # folds are person-disjoint, as in View 2
        lines += [f"{ps[i]}\t1\t2" for i in range(3)]
        lines += [f"{ps[i]}\t3\t{ps[i + 1]}\t4" for i in range(3)]
    path = tmp_path / "pairs.txt"
    path.write_text("\n".join(lines) + "\n")
    folds = read_lfw_pairs(path)
    assert len(folds) == 10 and all(len(f) == 6 and f.same.sum() == 3 for f in folds)
    for f in folds:
        keys |= f.keys()
    keys = sorted(keys)
    X = np.array([centre[k.split("/")[0]] + 0.6 * rng.normal(size=8) for k in keys], np.float32)
    feats = KeyFeatures(FeatureSet(np.array(keys), np.array(["real"] * len(keys)), X), ("real",), keys, True)
    res = lfw_protocol(feats, folds, None, ProjectionRule("none", {}), "cosine", (0.1,))
    acc = res["accuracy"]
    assert acc["threshold_source"] == "the other 9 folds" and len(acc["folds"]) == 10
    # fold 0 by hand: threshold on folds 1..9, accuracy on fold 0
    idx = {k: i for i, k in enumerate(keys)}
    score = lambda ps: M.similarity(X[[idx[k] for k in ps.a]], X[[idx[k] for k in ps.b]], "cosine")
    from facesynth.protocols import PairSet

    others = PairSet.concat(folds[1:])
    thr, _ = M.best_threshold(score(others), others.same)
    assert acc["thresholds"][0] == pytest.approx(thr)
    assert acc["folds"][0] == pytest.approx(M.accuracy_at(score(folds[0]), folds[0].same, thr))
    assert acc["mean"] == pytest.approx(np.mean(acc["folds"]))
    assert acc["std"] == pytest.approx(np.std(acc["folds"], ddof=1))
    assert res["verification"]["n_genuine"] == 30 and res["n_pairs"] == 60
    bad = tmp_path / "bad.txt"
    bad.write_text("10\t3\nA\t1\n")
    with pytest.raises(ConfigError, match="header promises"):
        read_lfw_pairs(bad)


def test_array_job_shards_then_report(tmp_path):
    """Cluster use: each array task extracts one shard; the run that finds every shard done
    writes the report, reusing the cached shards."""
    imgs = tmp_path / "imgs"
    keys = []
    for s in range(4):
        for i in range(2):
            keys.append(f"q{s}/q{s}_{i}")
            _png(imgs / f"{keys[-1]}.png", (40 * s + 20 + 5 * i, 200 - 40 * s, 90 + 10 * i))
    manifest = imgs / "manifest.csv"
    manifest.write_text("path\n" + "".join(f"{k}.png\n" for k in keys))
    pairs = tmp_path / "pairs.csv"
    pairs.write_text("".join(f"{a},{b},{int(a[:2] == b[:2])}\n" for i, a in enumerate(keys) for b in keys[i + 1:]))
    base = _tiny_embed(tmp_path) + ["evaluate.protocol=pairs", f"evaluate.pairs={pairs}", f"io.manifest={manifest}",
                                    f"io.out={tmp_path / 'out'}", "evaluate.projection=none", "run.num_shards=2",
                                    "evaluate.fars=[0.1]"]
    first = run(_cfg(SCHEMA, [*base, "run.shard_index=1"]), progress=False)
    assert first["complete"] is False and "1 of 2 shards" in first["text"]
    assert not (tmp_path / "out" / "report.json").exists()
    last = run(_cfg(SCHEMA, base), progress=False)
    assert last["complete"] and last["report"]["features"]["shards_skipped"] == 1
    assert last["report"]["variants"][0]["verification"]["n_genuine"] == 4


def test_yaw_model_from_train_features_and_cross_pose_variant(tmp_path):
    """train-features --set train.yaw_model=true learns |yaw| from the training renders' embeddings
    (here the tiny embedder's mean colour, which the renders shift with their pose) and writes
    yaw_model.npz; evaluate's match: cross variant reads it for photos without a pose and reports
    where each photo's yaw came from; a model of another embedder is refused."""
    colours, manifest, keys, pairs = _colour_people(tmp_path, 2, 6, 2, (60, 160), 20)
    views = {"yaw00_s00": 0, "yaw40_s00": 30, "yaw75_s00": 60}  # colour shift grows with the pose
    rdir = _render_folder(tmp_path, colours, views, yaws={v: int(v[3:5]) for v in views}, input_yaw="")
    tout = tmp_path / "train"
    with pytest.raises(ConfigError, match="train.yaw_model learns from rendered views: set io.renders"):
        run_train(_cfg(TRAIN_SCHEMA, _tiny_embed(tmp_path) + [f"io.manifest={manifest}", f"io.out={tout}",
                                                              "train.yaw_model=true"]), progress=False)
    tres = run_train(_cfg(TRAIN_SCHEMA, _tiny_embed(tmp_path) + [
        f"io.manifest={manifest}", f"io.out={tout}", f"io.renders={rdir}", "train.yaw_model=true"]), progress=False)
    assert tres["n_train"] == 12  # the projection still pools train.views (real) only
    y = tres["yaw_model"]
    assert y["n_views"] == 36 and y["views_by_yaw"] == {"0": 12, "40": 12, "75": 12}
    assert "yaw model: from 36 rendered views" in tres["text"]
    from facesynth.yaw_model import YawModel

    model = YawModel.load(tout / "yaw_model.npz")
    assert model.config["embed"]["embedder"] == "onnx" and model.config["manifest"] == str(manifest)
    fs = load_features(tres["features"]["cache"])
    rendered = fs.views != "real"
    assert np.abs(model.predict(fs.X[rendered]) - fs.yaws[rendered]).mean() == pytest.approx(
        y["train_mean_abs_error"])

    common = _tiny_embed(tmp_path) + ["evaluate.protocol=pairs", f"evaluate.pairs={pairs}", f"io.manifest={manifest}",
                                      f"io.renders={rdir}", "evaluate.fars=[0.1]", "evaluate.plots=false"]
    res = run(_cfg(SCHEMA, common + [
        f"io.out={tmp_path / 'e'}", f"io.yaw_model={tout / 'yaw_model.npz'}",
        "evaluate.variants=[real, {views: real+renders, match: cross}, {name: c5, views: all, match: cross, weight: 0.5}]"]),
        progress=False)
    v = res["report"]["variants"]
    assert [x["name"] for x in v] == ["real", "real+renders (cross-pose, 0.25)", "c5"]
    assert v[1]["match"] == "cross" and v[1]["weight"] == 0.25 and v[2]["weight"] == 0.5
    # the photos' own pose is unknown here (no landmarks, none in the render index): read by the model
    assert v[1]["yaw_from"] == {"model": 12} and v[1]["images_with_renders"] == 12
    assert res["report"]["yaw_model"]["n_views"] == 36
    # a yaw model trained with another embedder is refused
    other = tmp_path / "other.onnx"
    write_tiny_model(other, np.eye(3, dtype=np.float32))
    bad = [x.replace(str(tmp_path / "tiny.onnx"), str(other)) for x in common]
    with pytest.raises(ConfigError, match="io.yaw_model .* embed.onnx_model"):
        run(_cfg(SCHEMA, bad + [f"io.out={tmp_path / 'e2'}", f"io.yaw_model={tout / 'yaw_model.npz'}",
                                "evaluate.variants=[{views: real+renders, match: cross}]"]), progress=False)
    with pytest.raises(ConfigError, match="match: pose / cross compare two images"):
        run(_cfg(SCHEMA, common + [f"io.out={tmp_path / 'e3'}", "evaluate.pairs_by=template",
                                   "evaluate.variants=[{views: all, match: cross}]"]), progress=False)


@pytest.mark.parametrize("variant, message", [
    ("{views: all, match: pool, weight: 0.5}", "weight applies to match: cross only"),
    ("{views: all, match: cross, weight: -1}", "weight must be a number >= 0"),
    ("{views: all, match: cross, weight: yes}", "weight must be a number >= 0"),
    ("{views: all, match: cross, fuse: max}", "fuse applies to match: pose only"),
    ("{views: all, match: sideways}", "match is one of pool, pose, cross"),
    ("{views: all, max_yaw: 120}", "max_yaw must be a number of degrees"),
    ("{views: all, max_yaw: near}", "max_yaw must be a number of degrees"),
])
def test_variant_schema_refuses_bad_cross_settings(tmp_path, variant, message):
    with pytest.raises(ConfigError, match=message):
        _cfg(SCHEMA, [f"io.out={tmp_path}", f"evaluate.variants=[{variant}]"])

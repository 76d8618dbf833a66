"""View pooling, template flattening on a hand-made IJB-A protocol, PCA/power-norm round trip,
and the feature cache (per-shard npz, resume after a kill)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from facesynth import metrics as M
from facesynth.errors import ConfigError
from facesynth.features import FeatureWriter, load_feature_npz
from facesynth.pooling import FeatureSet, parse_views, pool_templates, view_matches
from facesynth.projection import Projection, signed_power
from facesynth.scoring import KeyFeatures, identify_templates, template_features, verify_templates
from facesynth.manifest import Item
from facesynth.protocols import find_ijba_splits, read_ijba_comparisons, read_ijba_metadata
from facesynth.runner import Result


def test_view_specs():
    assert parse_views("real+aligned") == ("real", "aligned")
    assert parse_views(["renders"]) == ("renders",)
    with pytest.raises(ConfigError):
        parse_views(" + ")
    assert view_matches("real", ("real",)) and not view_matches("aligned", ("real",))
    assert view_matches("s00_y40_p00", ("renders",)) and not view_matches("aligned", ("renders",))
    assert not view_matches("real", ("renders",))
    assert view_matches("s03_y40_p00", ("*y40*",)) and not view_matches("s03_y55_p00", ("*y40*",))
    assert view_matches("aligned", ("all",)) and view_matches("real", ("all",))


def _fs(rows: list[tuple[str, str, list[float]]]) -> FeatureSet:
    return FeatureSet(np.array([r[0] for r in rows]), np.array([r[1] for r in rows]),
                      np.array([r[2] for r in rows], np.float32))


def test_pool_views_mean_fallback_and_missing():
    fs = _fs([
        ("a", "real", [1, 0]), ("a", "aligned", [0, 1]), ("a", "s0_y40", [2, 2]), ("a", "s0_y75", [4, 0]),
        ("b", "real", [3, 3]),                       # b has no renders
        ("c", "s0_y40", [1, 1]),                     # c has no real image
    ])
    p = fs.pool(("real", "aligned"), ["a", "b", "c", "zzz"])
    np.testing.assert_allclose(p.X[0], [0.5, 0.5])
    np.testing.assert_allclose(p.X[1], [3, 3])
    np.testing.assert_allclose(p.X[2], [1, 1])       # c falls back to its only (render) row
    assert p.ok.tolist() == [True, True, True, False]
    assert p.n_views.tolist() == [2, 1, 1, 0]
    assert p.fallback.tolist() == [False, False, True, False]
    r = fs.pool(("renders",), ["a", "b"], fallback=False)
    np.testing.assert_allclose(r.X[0], [3, 1])       # mean of the two poses, not real/aligned
    assert r.ok.tolist() == [True, False]
    q = fs.pool(("real", "renders"), ["a"])
    np.testing.assert_allclose(q.X[0], [7 / 3, 2 / 3])
    assert p.summary()["missing"] == 1 and p.summary()["fallback"] == 1


# ------------------------------------------------------------------------------ IJB-A templates

HEADER = ["TEMPLATE_ID", "SUBJECT_ID", "FILE", "MEDIA_ID", "SIGHTING_ID", "FRAME", "FACE_X", "FACE_Y",
          "FACE_WIDTH", "FACE_HEIGHT"]

# feature of each image (2-D, so the manual computation is easy to read)
FEAT = {
    "img/1": [1.0, 0.0], "img/2": [0.0, 1.0], "frame/10_1": [2.0, 0.0], "frame/10_2": [4.0, 2.0],
    "frame/10_3": [0.0, 4.0], "img/3": [1.0, 1.0], "frame/20_1": [3.0, 1.0], "frame/20_2": [1.0, 3.0],
    "img/4": [0.0, 2.0], "img/5": [-1.0, 1.0], "img/6": [2.0, 2.0],
}

# template 101 (subject 1): two stills + a video of 3 frames (media 10)
# template 102 (subject 1): one still + a video of 2 frames (media 20)
# template 201 (subject 2): two stills; template 202 (subject 2): one still shared with 201
ROWS = [
    (101, 1, "img/1.jpg", 1), (101, 1, "img/2.jpg", 2),
    (101, 1, "frame/10_1.png", 10), (101, 1, "frame/10_2.png", 10), (101, 1, "frame/10_3.png", 10),
    (102, 1, "img/3.jpg", 3), (102, 1, "frame/20_1.png", 20), (102, 1, "frame/20_2.png", 20),
    (201, 2, "img/4.jpg", 4), (201, 2, "img/5.jpg", 5),
    (202, 2, "img/5.jpg", 5), (202, 2, "img/6.jpg", 6),
]

# manual flattening: mean over each video's frames, then over the template's media
MANUAL = {
    "101": np.mean([[1, 0], [0, 1], np.mean([[2, 0], [4, 2], [0, 4]], axis=0)], axis=0),  # (1, 1)
    "102": np.mean([[1, 1], np.mean([[3, 1], [1, 3]], axis=0)], axis=0),                   # (1.5, 1.5)
    "201": np.mean([[0, 2], [-1, 1]], axis=0),                                             # (-0.5, 1.5)
    "202": np.mean([[-1, 1], [2, 2]], axis=0),                                             # (0.5, 1.5)
}


def _write_csv(path: Path, rows, header=True):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        if header:
            w.writerow(HEADER)
        for tid, sid, file, media in rows:
            w.writerow([tid, sid, file, media, "", "", 0, 0, 10, 10])


@pytest.fixture
def mini_ijba(tmp_path) -> Path:
    split = tmp_path / "IJB-A_11_sets" / "split1"
    split.mkdir(parents=True)
    _write_csv(split / "verify_metadata_1.csv", ROWS)
    _write_csv(split / "train_1.csv", [(900, 9, "img/4.jpg", 4), (901, 9, "img/6.jpg", 6)])
    (split / "verify_comparisons_1.csv").write_text("101,102\n101,201\n102,202\n201,202\n")
    s1n = tmp_path / "IJB-A_1N_sets" / "split1"
    s1n.mkdir(parents=True)
    _write_csv(s1n / "train_1.csv", [(900, 9, "img/4.jpg", 4), (901, 9, "img/6.jpg", 6)])
    _write_csv(s1n / "search_gallery_1.csv", [r for r in ROWS if r[0] in (101, 201)])
    _write_csv(s1n / "search_probe_1.csv", [r for r in ROWS if r[0] in (102, 202)])
    return tmp_path


def _key_features(meta) -> KeyFeatures:
    keys = sorted(set(meta.key.tolist()))
    fs = FeatureSet(np.array(keys), np.array(["real"] * len(keys)), np.array([FEAT[k] for k in keys], np.float32))
    return KeyFeatures(fs, ("real",), keys, True)


def test_pool_templates_by_hand():
    X = np.array([[1, 0], [0, 1], [2, 0], [4, 2], [0, 4]], float)
    tids, T = pool_templates(X, ["t"] * 5, ["a", "b", "v", "v", "v"])
    np.testing.assert_allclose(T[0], [1, 1])
    # without media ids every row is its own media: a plain mean
    _, T2 = pool_templates(X, ["t"] * 5, None)
    np.testing.assert_allclose(T2[0], X.mean(axis=0))
    # the same media id in two templates is pooled separately per template
    tids, T3 = pool_templates(np.array([[1, 0], [3, 0], [5, 0]], float), ["x", "x", "y"], ["m", "m", "m"])
    assert tids.tolist() == ["x", "y"]
    np.testing.assert_allclose(T3, [[2, 0], [5, 0]])


def test_ijba_mini_protocol_templates_verification_identification(mini_ijba):
    (split,) = find_ijba_splits(mini_ijba)
    assert split.n == 1 and split.verify_metadata.name == "verify_metadata_1.csv"
    assert split.train.parent == split.verify_metadata.parent  # the 1:1 set's own train file
    assert split.train_search is not None and split.train_search.parent == split.search_gallery.parent
    meta = read_ijba_metadata(split.verify_metadata, mini_ijba)
    assert len(meta.items) == 11  # img/5 appears in two templates but is one item
    assert meta.subject == {"101": "1", "102": "1", "201": "2", "202": "2"}
    feats = _key_features(meta)
    index, T, lost = template_features(feats, meta)
    assert lost == 0
    for tid, want in MANUAL.items():
        np.testing.assert_allclose(T[index[tid]], want, err_msg=tid)

    comps = read_ijba_comparisons(split.verify_comparisons)
    assert comps == [("101", "102"), ("101", "201"), ("102", "202"), ("201", "202")]
    ver, roc = verify_templates(feats, meta, comps, None, "cosine", (0.5,))
    cos = lambda a, b: float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))
    want = [cos(MANUAL["101"], MANUAL["102"]), cos(MANUAL["101"], MANUAL["201"]),
            cos(MANUAL["102"], MANUAL["202"]), cos(MANUAL["201"], MANUAL["202"])]
    labels = np.array([True, False, False, True])
    ref = M.verification(np.array(want), labels, (0.5,))
    assert ver["auc"] == pytest.approx(ref.auc) and ver["eer"] == pytest.approx(ref.eer)
    np.testing.assert_allclose(roc.tar, ref.roc.tar)
    assert ver["n_genuine"] == 2 and ver["n_impostor"] == 2

    gal = read_ijba_metadata(split.search_gallery, mini_ijba)
    prb = read_ijba_metadata(split.search_probe, mini_ijba)
    ide = identify_templates(_key_features(meta), gal, prb, None, "cosine", (1, 2))
    # probe 102 (subject 1) vs gallery 101 / 201: cos(102,101) = 1 > cos(102,201) -> rank 1
    # probe 202 (subject 2): cos(202,201) vs cos(202,101)
    r202 = 1 + int(cos(MANUAL["202"], MANUAL["101"]) >= cos(MANUAL["202"], MANUAL["201"]))
    assert ide["rank"]["1"] == pytest.approx(np.mean([True, r202 == 1]))  # probe 102 is rank 1
    assert ide["rank"]["2"] == 1.0 and ide["n_mated"] == 2


# ------------------------------------------------------------------------------ projection


def test_projection_fit_save_load_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    X = rng.normal(size=(300, 16)) @ rng.normal(size=(16, 16)) + 5.0
    p = Projection.fit(X, dims=8, whiten=True, alpha=0.5, config={"embed": {"embedder": "dlib-resnet"}})
    assert p.out_dim == 8 and p.in_dim == 16
    np.testing.assert_allclose(p.components @ p.components.T, np.eye(8), atol=1e-10)
    # whitened PCA coordinates of the training set have unit variance, before the power step
    Z = (X - p.mean) @ p.components.T * p.scale
    np.testing.assert_allclose(Z.var(axis=0, ddof=1), np.ones(8), rtol=1e-8)
    Y = p.project(X[:5])
    np.testing.assert_allclose(np.linalg.norm(Y, axis=1), 1.0)
    np.testing.assert_allclose(Y, signed_power(Z[:5], 0.5) / np.linalg.norm(signed_power(Z[:5], 0.5), axis=1,
                                                                             keepdims=True))
    path = p.save(tmp_path / "projection.npz")
    with np.load(path, allow_pickle=False) as z:  # no pickled objects inside
        assert set(z.files) >= {"mean", "components", "scale", "alpha", "config"}
    q = Projection.load(path)
    np.testing.assert_array_equal(q.project(X), p.project(X))
    assert q.config["embed"] == {"embedder": "dlib-resnet"} and q.config["dims_kept"] == 8
    assert q.config["n_train"] == 300 and q.alpha == 0.5
    # a refit on the same data is identical (axis signs are fixed)
    np.testing.assert_array_equal(Projection.fit(X, dims=8, whiten=True).components, p.components)
    with pytest.raises(ConfigError):
        q.project(np.zeros((1, 15)))


def test_projection_without_pca_and_power():
    X = np.array([[4.0, -9.0], [1.0, 0.0]])
    p = Projection.fit(X, pca=False, alpha=0.5)
    np.testing.assert_allclose(p.project(X), [[2 / np.sqrt(13), -3 / np.sqrt(13)], [1, 0]])
    np.testing.assert_allclose(signed_power(np.array([-4.0, 0.0, 9.0]), 0.5), [-2, 0, 3])
    # rank-deficient data keeps only the axes with variance
    assert Projection.fit(np.array([[0, 0, 1.0], [1, 1, 1.0], [2, 2, 1.0]])).out_dim == 1


# ------------------------------------------------------------------------------ feature cache


def _result(views, X):
    X = np.asarray(X, np.float32)
    return Result({"views": views, "faces": ["hog"] * len(views), "rows": len(views), "dim": X.shape[1]},
                  {"features": X.tobytes()})


def test_feature_writer_resume_after_kill(tmp_path):
    folder = tmp_path / "vectors"
    items = [Item(f"k{i}", tmp_path / f"{i}.jpg", "s") for i in range(3)]
    w = FeatureWriter(folder, 0)
    w.resume([])
    recs = []
    for it, X in zip(items[:2], ([[1, 2]], [[3, 4], [5, 6]])):
        res = _result(["real"] if len(X) == 1 else ["real", "aligned"], X)
        recs.append({"key": it.key, "status": "ok", **res.record, **w.write(it, res)})
    # the process dies: a third item's rows reached the part file but not the journal
    w._f.write(np.float32([[9, 9]]).tobytes())
    w._f.close()
    w2 = FeatureWriter(folder, 0)
    w2.resume(recs)
    res = _result(["real"], [[7, 8]])
    recs.append({"key": "k2", "status": "ok", **res.record, **w2.write(items[2], res)})
    w2.close(recs)
    fs = load_feature_npz(folder / "shard-00000.npz")
    assert fs.keys.tolist() == ["k0", "k1", "k1", "k2"]
    assert fs.views.tolist() == ["real", "real", "aligned", "real"]
    np.testing.assert_array_equal(fs.X, [[1, 2], [3, 4], [5, 6], [7, 8]])
    assert not (folder / "shard-00000.part.f32").exists()
    meta = json.loads(str(np.load(folder / "shard-00000.npz", allow_pickle=False)["meta"]))
    assert "facesynth" in meta
    # killed after close() but before done.json: the journal resumes from the npz
    w3 = FeatureWriter(folder, 0)
    w3.resume(recs)
    w3.close(recs)
    np.testing.assert_array_equal(load_feature_npz(folder / "shard-00000.npz").X, fs.X)


def test_supervised_projection_removes_known_within_class_directions(tmp_path):
    """Synthetic identities in 12-D: identity lives in axes 0-5, every subject's samples vary a lot
    along axes 6-7 (the "pose" the renders synthesize) and a little elsewhere. WCCN / LDA learned
    from labelled samples scale the pose axes down, so new identities with the same nuisance verify
    better than with raw features or PCA; the map round-trips through the npz without pickle."""
    rng = np.random.default_rng(3)

    def people(n, per=6):
        centres = np.zeros((n, 12))
        centres[:, :6] = rng.normal(size=(n, 6))
        X = np.repeat(centres, per, axis=0) + 0.05 * rng.normal(size=(n * per, 12))
        X[:, 6:8] += 3.0 * rng.normal(size=(n * per, 2))
        return X, np.repeat(np.arange(n), per)

    Xtr, ytr = people(80)
    Xte, yte = people(40)
    i, j = np.triu_indices(len(Xte), 1)
    same = yte[i] == yte[j]

    def eer(P):
        Z = P.project(Xte) if P is not None else Xte / np.linalg.norm(Xte, axis=1, keepdims=True)
        return M.verification((Z[i] * Z[j]).sum(1), same, [0.01]).eer

    for method in ("wccn", "lda"):
        P = Projection.fit(Xtr, labels=ytr.astype(str), supervised=method, shrink=0.05, alpha=1.0)
        # the pose axes' share of the projected within-class spread is what it removes
        W = P.components
        assert np.linalg.norm(W[:, 6:8]) < 0.2 * np.linalg.norm(W[:, :6]), method
        assert eer(P) < 0.5 * min(eer(None), eer(Projection.fit(Xtr, alpha=1.0))), method
        P.save(tmp_path / f"{method}.npz")
        Q = Projection.load(tmp_path / f"{method}.npz")
        np.testing.assert_allclose(Q.project(Xte), P.project(Xte))
        assert Q.config["supervised"] == method
    P = Projection.fit(Xtr, labels=ytr.astype(str), supervised="lda", supervised_dims=6, alpha=1.0)
    assert P.out_dim == 6
    with pytest.raises(ConfigError, match="no subject has two"):
        Projection.fit(Xtr[:5], labels=np.arange(5).astype(str), supervised="wccn")


def test_pose_matched_comparison_by_hand():
    """Each image's views grouped by the pose they show (the photo's own pose for real and aligned,
    the target for renders, shapes averaged); each group meets the other image's group of the
    nearest pose, both ways; the scores are fused by mean or max."""
    from facesynth.scoring import PoseMatchedFeatures

    rng = np.random.default_rng(5)
    a0, a1, a2, b0, b1 = rng.normal(size=(5, 4))
    fs = FeatureSet(np.array(["A", "A", "A", "B", "B"]), np.array(["real", "yaw40_s00", "yaw40_s01", "real", "yaw00_s00"]),
                    np.stack([a0, a1, a2, b0, b1]).astype(np.float32), np.full(5, ""),
                    np.array([5.0, 40.0, 40.0, 38.0, 0.0], np.float32))

    def cos(x, y):
        return float(x @ y / np.linalg.norm(x) / np.linalg.norm(y))
    a12 = (a1.astype(np.float32).astype(np.float64) + a2.astype(np.float32)) / 2
    sims = [cos(a0, b1), cos(a12, b0), cos(a0, b1), cos(a12, b0)]  # 5->0, 40->38; 0->5, 38->40
    for fuse, want in (("mean", np.mean(sims)), ("max", np.max(sims))):
        pm = PoseMatchedFeatures(fs, ("all",), ["A", "B"], True, fuse)
        got = pm.score(None, ["A", "A"], ["B", "C"], "cosine")
        assert got[0] == pytest.approx(want, abs=1e-6) and got[1] == -np.inf
    assert pm.groups.summary() == {"images": 2, "missing": 0, "fallback": 0, "mean_poses": 2.0}
    # pooled comparison of the same rows, for contrast
    from facesynth.scoring import KeyFeatures

    kf = KeyFeatures(fs, ("all",), ["A", "B"], True)
    assert kf.score(None, ["A"], ["B"], "cosine")[0] == pytest.approx(cos(a0 + a1 + a2, b0 + b1), abs=1e-6)


def test_max_yaw_pools_the_photo_with_its_near_frontal_renders():
    """Synthetic identities: each photo = identity + noise; its 0/22-degree renders = identity + their own
    noise (they add what the embedder reads well), its 40-75-degree renders = a weak identity part plus
    one pose direction shared by everybody (what a frontal-trained embedder does with turned views).
    Pooling every view drags all people together; `max_yaw: 30` keeps the photo, its aligned view
    (even for a turned photo) and the near-frontal renders, and separates people better than the
    photo alone and than pooling everything."""
    from facesynth.evaluate import variant_list

    rng = np.random.default_rng(3)
    d, people, per = 32, 40, 3
    ident = M.l2_normalize(rng.normal(size=(people, d)))
    pose_axis = M.l2_normalize(rng.normal(size=(1, d)))[0]
    keys, views, X, yaws = [], [], [], []
    for p in range(people):
        for i in range(per):
            k = f"p{p}/{i}"
            photo_yaw = 50.0 if i == 0 else 10.0
            for v, y in (("real", photo_yaw), ("aligned", photo_yaw), ("yaw00_s01", 0.0), ("yaw22_s02", 22.0),
                         ("yaw40_s03", 40.0), ("yaw55_s04", 55.0), ("yaw75_s05", 75.0)):
                x = ident[p] + 1.2 * rng.normal(size=d) / np.sqrt(d)
                if y >= 40 and v not in ("real", "aligned"):
                    x = 0.3 * ident[p] + pose_axis + 2.0 * rng.normal(size=d) / np.sqrt(d)
                keys.append(k), views.append(v), X.append(x), yaws.append(y)
    fs = FeatureSet(np.array(keys), np.array(views), np.array(X, np.float32), None, np.array(yaws, np.float32))
    ks = sorted(set(keys))
    pairs = [(a, b) for i, a in enumerate(ks) for b in ks[i + 1:]]
    same = np.array([a.split("/")[0] == b.split("/")[0] for a, b in pairs])
    frontal, everything, real = variant_list([{"views": "all", "max_yaw": 30}, "all", "real"])
    assert frontal.name == "all (renders <= 30 deg)" and frontal.record() == {"match": "pool", "max_yaw": 30.0}
    eer = {}
    for v in (frontal, everything, real):
        f = v.features(fs, ks, True)
        eer[v.name] = M.verification(f.score(None, [a for a, _ in pairs], [b for _, b in pairs], "cosine"),
                                     same, [0.01]).eer
    # the frontal pool holds 4 views per image: the turned photo keeps its aligned view, no far render
    pooled = frontal.features(fs, ks, True).pooled
    assert pooled.n_views.tolist() == [4] * len(ks)
    assert eer["all (renders <= 30 deg)"] < 0.5 * eer["real"] and eer["all (renders <= 30 deg)"] < 0.5 * eer["all"]
    # the same rows as the pose names' pattern, and nothing dropped without max_yaw
    assert np.array_equal(pooled.X, fs.pool(("real", "aligned", "yaw00*", "yaw22*"), ks).X)
    assert fs.renders_within(None) is fs
    with pytest.raises(ConfigError, match="max_yaw needs the pose"):
        FeatureSet(fs.keys, fs.views, fs.X).renders_within(30)

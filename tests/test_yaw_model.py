"""The yaw model learned from rendered views, and the cross-pose comparison it serves."""

from __future__ import annotations

import numpy as np
import pytest

from facesynth import metrics as M
from facesynth.errors import ConfigError
from facesynth.pooling import FeatureSet, photo_yaws
from facesynth.scoring import CrossPoseFeatures, KeyFeatures
from facesynth.yaw_model import YawModel

YAWS = (0.0, 22.0, 40.0, 55.0, 75.0)


def _posed_set(n_people: int = 40, d: int = 16, shift: float = 2.0, seed: int = 0):
    """Synthetic embeddings with a known pose-dependent shift: a view of person p at |yaw| y is
    identity_p + (y / 75) * shift * pose_axis + noise. Each person has a frontal photo (yaw 5,
    from landmarks) rendered at every pose (the renders carry the same shift) and a profile photo
    (yaw 75, pose unknown: the gate refused it, no renders)."""
    rng = np.random.default_rng(seed)
    ident = rng.normal(size=(n_people, d)) / np.sqrt(d)
    axis = np.zeros(d)
    axis[0] = 1.0

    def view(p, y):
        return ident[p] + (y / 75.0) * shift * axis + 0.08 * rng.normal(size=d) / np.sqrt(d)
    keys, views, X, yaws = [], [], [], []
    for p in range(n_people):
        keys.append(f"p{p}/front"), views.append("real"), X.append(view(p, 5.0)), yaws.append(5.0)
        for y in YAWS:
            keys.append(f"p{p}/front"), views.append(f"yaw{int(y):02d}_s00"), X.append(view(p, y)), yaws.append(y)
        keys.append(f"p{p}/profile"), views.append("real"), X.append(view(p, 75.0)), yaws.append(np.nan)
    fs = FeatureSet(np.array(keys), np.array(views), np.array(X, np.float32), np.full(len(keys), "landmarks"),
                    np.array(yaws, np.float32))
    return fs


def _cross_pairs(people: range):
    """profile photo of p vs frontal photo of p (genuine) and of p + 1 (impostor)."""
    a = [f"p{p}/profile" for p in people] * 2
    b = [f"p{p}/front" for p in people] + [f"p{(p + 1) % len(people) + people.start}/front" for p in people]
    return a, b, np.r_[np.ones(len(people), bool), np.zeros(len(people), bool)]


def test_yaw_model_learns_the_pose_shift_from_renders_and_cross_pose_removes_it():
    train, test = _posed_set(seed=0), _posed_set(seed=1)  # other people, same pose axis
    rendered = ~np.isin(train.views, ["real"])
    model = YawModel.fit(train.X[rendered], train.yaws[rendered])
    assert model.config["n_views"] == 200 and model.config["views_by_yaw"]["75"] == 40
    # the profile photos' yaw (unknown to the landmarks) is read from their embedding
    yaw, source = photo_yaws(test, [f"p{p}/profile" for p in range(40)] + ["p0/front"], model.predict)
    assert list(source[:40]) == ["model"] * 40 and source[40] == "recorded" and yaw[40] == 5.0
    assert np.abs(yaw[:40] - 75.0).mean() < 20.0 and yaw[:40].min() > 47.5  # each meets a 55 or 75 render

    a, b, same = _cross_pairs(range(40))
    keys = sorted(set(test.keys.tolist()))
    real = KeyFeatures(test, ("real",), keys, True).score(None, a, b, "cosine")
    cross = CrossPoseFeatures(test, ("real", "renders"), keys, True, 1.0, model)
    got = cross.score(None, a, b, "cosine")
    # the profile met the frontal photo's render turned like it: the pose shift separates them less
    eer_real, eer_cross = M.verification(real, same).eer, M.verification(got, same).eer
    assert eer_real > 0.15 and eer_cross <= 0.05, (eer_real, eer_cross)
    heavy = CrossPoseFeatures(test, ("real", "renders"), keys, True, 5.0, model).score(None, a, b, "cosine")
    assert M.verification(heavy, same).eer < 0.03
    assert cross.yaw_summary() == {"yaw_from": {"recorded": 40, "model": 40}, "images_with_renders": 40}
    # without the model the profiles' yaw is unknown and they have no renders: no term exists,
    # the photos alone (scaled by 1 + 2 * weight)
    blind = CrossPoseFeatures(test, ("real", "renders"), keys, True, 0.5).score(None, a, b, "cosine")
    np.testing.assert_allclose(blind, 2.0 * real, atol=1e-6)


def test_cross_pose_score_by_hand():
    rng = np.random.default_rng(3)
    a0, al, b0, b22, b55a, b55b = rng.normal(size=(6, 4))
    fs = FeatureSet(np.array(["A", "A", "B", "B", "B", "B"]),
                    np.array(["real", "aligned", "real", "yaw22_s00", "yaw55_s00", "yaw55_s01"]),
                    np.stack([a0, al, b0, b22, b55a, b55b]).astype(np.float32), np.full(6, ""),
                    np.array([50.0, 50.0, 10.0, 22.0, 55.0, 55.0], np.float32))

    def cos(x, y):
        return float(x @ y / np.linalg.norm(x) / np.linalg.norm(y))
    f32 = [v.astype(np.float32).astype(np.float64) for v in (a0, al, b0, b22, b55a, b55b)]
    b55 = (f32[4] + f32[5]) / 2  # shapes of one pose averaged
    # A (50 deg) meets B's 55-degree render; A has no render: that term is the only one
    want = cos(a0, b0) + 2 * 0.3 * cos(a0, b55)
    got = CrossPoseFeatures(fs, ("real", "renders"), ["A", "B"], True, 0.3).score(None, ["A", "B"], ["B", "C"], "cosine")
    assert got[0] == pytest.approx(want, abs=1e-6) and got[1] == -np.inf
    # with aligned in the spec the photo side is real+aligned pooled
    pa = f32[0] + f32[1]
    want = cos(pa, b0) + 2 * 0.3 * cos(pa, b55)
    assert CrossPoseFeatures(fs, ("all",), ["A", "B"], True, 0.3).score(None, ["A"], ["B"], "cosine")[0] == \
        pytest.approx(want, abs=1e-6)
    # weight 0: the photos alone
    assert CrossPoseFeatures(fs, ("all",), ["A", "B"], True, 0.0).score(None, ["A"], ["B"], "cosine")[0] == \
        pytest.approx(cos(pa, b0), abs=1e-6)
    # B's photo (10 deg) would meet A's render nearest 10 deg: give A one at 40 and both terms count
    fs2 = FeatureSet(np.r_[fs.keys, ["A"]], np.r_[fs.views, ["yaw40_s00"]],
                     np.r_[fs.X, a0[None].astype(np.float32) * 2 + 1], np.r_[fs.faces, [""]], np.r_[fs.yaws, [40.0]])
    a40 = f32[0] * 2 + 1
    want = cos(a0, b0) + 2 * 0.3 * (cos(a0, b55) + cos(a40, b0)) / 2
    assert CrossPoseFeatures(fs2, ("real", "renders"), ["A", "B"], True, 0.3).score(None, ["A"], ["B"], "cosine")[0] \
        == pytest.approx(want, abs=1e-5)
    with pytest.raises(ConfigError, match="need real or aligned"):
        CrossPoseFeatures(fs, ("renders",), ["A", "B"], True, 0.3)


def test_yaw_model_save_load_and_refusals(tmp_path):
    fs = _posed_set(n_people=5)
    rendered = fs.views != "real"
    embed = {"embedder": "dlib-resnet", "onnx_model": None}
    model = YawModel.fit(fs.X[rendered], fs.yaws[rendered], config={"embed": embed})
    path = model.save(tmp_path / "yaw_model.npz")
    with np.load(path, allow_pickle=False) as z:  # no pickled object in the file
        assert sorted(z.files) == ["bias", "coef", "config", "format"]
    back = YawModel.load(path, embed)
    np.testing.assert_array_equal(back.predict(fs.X), model.predict(fs.X))
    assert back.config["n_views"] == 25
    with pytest.raises(ConfigError, match="embed.embedder = 'dlib-resnet' but this run uses 'onnx'"):
        YawModel.load(path, {"embedder": "onnx", "onnx_model": "m.onnx"})
    with pytest.raises(ConfigError, match="expects 16"):
        back.predict(np.zeros((2, 8)))
    np.savez(tmp_path / "other.npz", coef=np.zeros(3))
    with pytest.raises(ConfigError, match="not a facesynth yaw model"):
        YawModel.load(tmp_path / "other.npz")
    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(ConfigError, match="cannot read the yaw model"):
        YawModel.load(tmp_path / "junk.npz")
    with pytest.raises(ConfigError, match="at least two poses"):
        YawModel.fit(fs.X[:3], np.full(3, 40.0))

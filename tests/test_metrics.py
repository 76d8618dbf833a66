"""Metric code against answers computed by hand on small score sets."""

from __future__ import annotations

import numpy as np
import pytest

from facesynth import metrics as M


def test_roc_points_with_ties():
    # scores:   0.9 g, 0.8 i, 0.8 g, 0.5 i, 0.3 g, 0.1 i   (3 genuine, 3 impostor)
    s = np.array([0.9, 0.8, 0.8, 0.5, 0.3, 0.1])
    g = np.array([1, 0, 1, 0, 1, 0], bool)
    roc = M.roc_curve(s, g)
    # thresholds: inf, 0.9, 0.8 (tie enters together), 0.5, 0.3, 0.1
    np.testing.assert_allclose(roc.thresholds, [np.inf, 0.9, 0.8, 0.5, 0.3, 0.1])
    np.testing.assert_allclose(roc.tar, [0, 1 / 3, 2 / 3, 2 / 3, 1, 1])
    np.testing.assert_allclose(roc.far, [0, 0, 1 / 3, 2 / 3, 2 / 3, 1])
    # AUC = P(g > i) + P(g = i)/2 over the 9 (g, i) pairs:
    # g=0.9 beats all 3; g=0.8 beats 0.5, 0.1 and ties 0.8; g=0.3 beats 0.1  -> (3 + 2 + 0.5 + 1) / 9
    assert M.auc(roc) == pytest.approx(6.5 / 9)


def test_auc_equals_mann_whitney_on_random_ties():
    rng = np.random.default_rng(0)
    s = rng.integers(0, 6, 200).astype(float)  # many ties
    g = rng.random(200) < 0.4
    gs, im = s[g], s[~g]
    mw = (np.sum(gs[:, None] > im[None, :]) + 0.5 * np.sum(gs[:, None] == im[None, :])) / (len(gs) * len(im))
    assert M.auc(M.roc_curve(s, g)) == pytest.approx(mw)


def test_tar_at_far_threshold_from_impostors():
    # 10 impostors 0.0..0.9, genuine scores around them
    imp = np.arange(10) / 10.0
    gen = np.array([0.95, 0.85, 0.75, 0.65, 0.05])
    s = np.r_[gen, imp]
    g = np.r_[np.ones(5, bool), np.zeros(10, bool)]
    # FAR 0.1: one impostor may pass -> threshold = 2nd highest impostor 0.8, accept s > 0.8
    r = M.tar_at_far(s, g, 0.1)
    assert r.threshold == pytest.approx(0.8)
    assert r.achieved_far == pytest.approx(0.1)
    assert r.tar == pytest.approx(2 / 5)  # 0.95, 0.85
    # FAR 0.3: three may pass -> threshold 0.6 -> accepted genuine 0.95 .85 .75 .65
    r = M.tar_at_far(s, g, 0.3)
    assert r.threshold == pytest.approx(0.6) and r.tar == pytest.approx(4 / 5)
    assert r.achieved_far == pytest.approx(0.3)
    # FAR 0.25 -> floor(2.5) = 2 impostors -> threshold 0.7 -> genuine 0.95 .85 .75
    r = M.tar_at_far(s, g, 0.25)
    assert r.threshold == pytest.approx(0.7) and r.tar == pytest.approx(3 / 5)


def test_tar_at_far_ties_never_exceed_target():
    # 4 impostors tied at the top: allowing 1 would need to split the tie -> none accepted
    imp = np.array([0.9, 0.9, 0.9, 0.9, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1])
    gen = np.array([0.95, 0.9, 0.5])
    s, g = np.r_[gen, imp], np.r_[np.ones(3, bool), np.zeros(10, bool)]
    r = M.tar_at_far(s, g, 0.1)
    assert r.threshold == pytest.approx(0.9)
    assert r.achieved_far == 0.0  # ties at the threshold are rejected
    assert r.tar == pytest.approx(1 / 3)  # the genuine 0.9 tie is rejected too
    r = M.tar_at_far(s, g, 0.4)  # four may pass: exactly the tied block
    assert r.threshold == pytest.approx(0.1) and r.achieved_far == pytest.approx(0.4)
    assert r.tar == 1.0


def test_far_below_one_over_n_impostor_is_na():
    s = np.r_[np.ones(5), np.zeros(50)]
    g = np.r_[np.ones(5, bool), np.zeros(50, bool)]
    res = M.verification(s, g, fars=(1e-1, 1e-2, 1e-3))
    d = res.to_dict()
    assert d["tar_at_far"]["0.1"] == 1.0
    assert d["tar_at_far"]["0.01"] is None and d["tar_at_far"]["0.001"] is None
    assert "50 impostor pairs" in d["na_reason"]["0.01"]
    # exactly 1/FAR impostors is enough: 100 impostors at FAR 1e-2 -> k = 1
    s2 = np.r_[np.ones(5), np.linspace(0, 0.5, 100)]
    g2 = np.r_[np.ones(5, bool), np.zeros(100, bool)]
    r = M.tar_at_far(s2, g2, 1e-2)
    assert r.tar == 1.0 and r.achieved_far == pytest.approx(0.01)


def test_all_genuine_and_all_impostor():
    s = np.array([0.3, 0.2, 0.9])
    allg = M.verification(s, np.ones(3, bool))
    assert allg.n_impostor == 0 and allg.eer is None and allg.auc is None
    assert all(t.tar is None for t in allg.tar_at_far)
    alli = M.verification(s, np.zeros(3, bool))
    assert alli.n_genuine == 0 and alli.eer is None and alli.auc is None
    assert all(t.tar is None and t.reason == "no genuine pairs" for t in alli.tar_at_far)
    # accuracy is still defined
    assert M.accuracy_at(s, np.ones(3, bool), 0.0) == 1.0
    t, acc = M.best_threshold(s, np.zeros(3, bool))
    assert acc == 1.0 and t > 0.9


def test_eer_by_hand():
    # perfectly separated -> 0
    s = np.array([0.9, 0.8, 0.2, 0.1])
    g = np.array([1, 1, 0, 0], bool)
    assert M.eer(M.roc_curve(s, g)) == pytest.approx(0.0)
    # g: 0.9 0.4 ; i: 0.6 0.1. ROC pts (far,tar): (0,0) (0,.5) (.5,.5) (.5,1) (1,1)
    # FAR = 1-TAR on segment (0,.5)->(.5,.5) at far = 0.5 -> EER 0.5
    s = np.array([0.9, 0.4, 0.6, 0.1])
    g = np.array([1, 1, 0, 0], bool)
    assert M.eer(M.roc_curve(s, g)) == pytest.approx(0.5)
    # everything tied: ROC is the diagonal, EER 0.5
    assert M.eer(M.roc_curve(np.zeros(6), np.array([1, 0, 1, 0, 1, 0], bool))) == pytest.approx(0.5)
    # 3 g (.9 .8 .7), 3 i (.75 .2 .1): pts (0,0)(0,1/3)(0,2/3)(1/3,2/3)(1/3,1)...
    # far - (1 - tar) crosses 0 between (0,2/3) and (1/3,2/3): far = 1/3
    s = np.array([0.9, 0.8, 0.7, 0.75, 0.2, 0.1])
    g = np.array([1, 1, 1, 0, 0, 0], bool)
    assert M.eer(M.roc_curve(s, g)) == pytest.approx(1 / 3)


def test_best_threshold_midpoint_and_accuracy():
    s = np.array([0.9, 0.7, 0.6, 0.4, 0.35, 0.1])
    g = np.array([1, 1, 0, 1, 0, 0], bool)
    # thresholds between 0.7/0.6 -> 5/6 (0.4 genuine lost); between .4/.35 -> 5/6 (.6 impostor in)
    t, acc = M.best_threshold(s, g)
    assert acc == pytest.approx(5 / 6)
    assert t == pytest.approx(0.375)  # the lower of two separate optima (the first best run)
    assert M.accuracy_at(s, g, t) == pytest.approx(5 / 6)
    # a genuine/impostor tie at 0.5 makes the candidates 0.3 and 0.7 equally good (3/4):
    # the middle of that run, index len//2, is taken
    t, acc = M.best_threshold(np.array([0.9, 0.5, 0.5, 0.1]), np.array([1, 1, 0, 0], bool))
    assert acc == pytest.approx(0.75) and t == pytest.approx(0.7)


def test_cmc_known_ranks_and_ties():
    gallery = ["a", "b", "c", "d"]
    probes = ["a", "b", "c", "x"]  # x has no mate
    sim = np.array([
        [0.9, 0.1, 0.2, 0.3],   # a: rank 1
        [0.8, 0.5, 0.9, 0.1],   # b: two impostors above -> rank 3
        [0.4, 0.6, 0.6, 0.1],   # c: tied with b -> counts against: rank 2
        [0.9, 0.9, 0.9, 0.9],   # x: not mated, ignored
    ])
    r = M.cmc(sim, probes, gallery)
    assert r.ranks.tolist() == [1, 3, 2]
    assert r.n_mated == 3 and r.n_probes == 4 and r.n_gallery == 4
    np.testing.assert_allclose(r.curve, [1 / 3, 2 / 3, 1, 1])
    assert r.at(1) == pytest.approx(1 / 3) and r.at(5) == 1.0  # beyond the gallery size: the last value


def test_cmc_several_gallery_entries_per_identity():
    sim = np.array([[0.2, 0.7, 0.5, 0.9]])
    r = M.cmc(sim, ["a"], ["a", "a", "b", "c"])
    assert r.ranks.tolist() == [2]  # best mate 0.7, only c (0.9) above it


def test_similarities():
    a = np.array([[1.0, 2.0, 3.0], [1.0, 0.0, 0.0]])
    b = np.array([[2.0, 4.0, 6.5], [0.0, 1.0, 0.0]])
    cos = M.similarity(a, b, "cosine")
    assert cos[1] == pytest.approx(0.0)
    assert cos[0] == pytest.approx(a[0] @ b[0] / np.linalg.norm(a[0]) / np.linalg.norm(b[0]))
    corr = M.similarity(a, b, "correlation")
    assert corr[0] == pytest.approx(np.corrcoef(a[0], b[0])[0, 1])
    assert corr[1] == pytest.approx(np.corrcoef(a[1], b[1])[0, 1])  # -0.5
    mat = M.similarity_matrix(a, b, "correlation")
    assert mat[0, 0] == pytest.approx(corr[0]) and mat[1, 1] == pytest.approx(corr[1])
    with pytest.raises(ValueError):
        M.similarity(a, b, "euclid")


def test_mean_std_and_nonfinite_scores():
    d = M.mean_std([0.9, 1.0, None, 0.8])
    assert d["mean"] == pytest.approx(0.9) and d["std"] == pytest.approx(0.1) and d["n"] == 3
    # -inf (a pair that could not be encoded) is a valid "reject everything" score
    s = np.array([0.9, -np.inf, 0.1, 0.2])
    g = np.array([1, 1, 0, 0], bool)
    res = M.verification(s, g, fars=(0.5,))
    assert res.tar_at_far[0].tar == pytest.approx(0.5)
    assert res.auc == pytest.approx(0.5)

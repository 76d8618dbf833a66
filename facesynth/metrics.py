"""Verification and identification metrics: ROC, TAR@FAR, EER, AUC, CMC, accuracy; similarities.

Conventions (shared by every function here, so results are reproducible to the last pair):
- scores are similarities: higher means "more likely the same identity";
- a pair is *accepted* at threshold ``t`` when ``score >= t`` on the ROC sweep; the ROC has one
  point per distinct score, so tied scores enter together (a diagonal segment, which is what
  makes the trapezoid AUC equal the Mann-Whitney probability with ties counted half);
- TAR at a target FAR takes its threshold from the impostor scores alone: with ``k =
  floor(FAR * N_impostor)`` impostors allowed, the threshold is the (k+1)-th highest impostor
  score and a pair is accepted when strictly above it, so the achieved FAR never exceeds the
  target even with ties (a genuine pair tied with that impostor is rejected). When ``k == 0``
  (fewer than 1/FAR impostors) the value is not measurable and is reported as None ("n/a");
- CMC ranks count ties against the probe: rank = 1 + the number of non-mate gallery entries
  scoring >= the best mate.
Non-finite scores (e.g. ``-inf`` for a pair whose image could not be encoded) are valid: they
sort below everything.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

DEFAULT_FARS = (1e-2, 1e-3, 1e-4)
DEFAULT_RANKS = (1, 5, 10)


# --------------------------------------------------------------------------------------------
# similarities


def l2_normalize(x: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Rows of `x` (N, D) scaled to unit L2 norm (zero rows stay zero)."""
    x = np.asarray(x, dtype=np.float64)
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    return x / np.maximum(n, eps)


def _prepare(x: np.ndarray, kind: str) -> np.ndarray:
    x = np.atleast_2d(np.asarray(x, dtype=np.float64))
    if kind == "correlation":  # Pearson correlation = cosine of the per-vector centred features
        x = x - x.mean(axis=1, keepdims=True)
    elif kind != "cosine":
        raise ValueError(f"unknown similarity {kind!r} (expected correlation or cosine)")
    return l2_normalize(x)


def similarity(a: np.ndarray, b: np.ndarray, kind: str = "correlation") -> np.ndarray:
    """Row-wise similarity of paired features.

    Args:
        a, b: (N, D) features; row i of `a` is compared with row i of `b`.
        kind: ``correlation`` (Pearson correlation of the two vectors) or ``cosine``.
    Returns:
        (N,) float64 scores in [-1, 1].
    """
    return np.einsum("nd,nd->n", _prepare(a, kind), _prepare(b, kind))


def similarity_matrix(a: np.ndarray, b: np.ndarray, kind: str = "correlation") -> np.ndarray:
    """All-pairs similarity: (M, D) x (N, D) -> (M, N) float64."""
    return _prepare(a, kind) @ _prepare(b, kind).T


# --------------------------------------------------------------------------------------------
# verification


def _split(scores: np.ndarray, genuine: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(scores, dtype=np.float64).ravel()
    g = np.asarray(genuine, dtype=bool).ravel()
    if s.shape != g.shape:
        raise ValueError(f"scores {s.shape} and labels {g.shape} differ in length")
    if np.isnan(s).any():
        raise ValueError("scores contain NaN")
    return s, g


@dataclass
class Roc:
    """ROC curve: arrays of equal length, thresholds descending (first +inf: nothing accepted).

    far[i] / tar[i] are the fractions of impostor / genuine pairs with score >= thresholds[i].
    Empty far or tar classes give NaN columns.
    """

    thresholds: np.ndarray
    far: np.ndarray
    tar: np.ndarray
    n_genuine: int
    n_impostor: int


def roc_curve(scores: np.ndarray, genuine: np.ndarray) -> Roc:
    """ROC of similarity `scores` (N,) with `genuine` (N,) bool labels (True = same identity)."""
    s, g = _split(scores, genuine)
    ng, ni = int(g.sum()), int((~g).sum())
    order = np.argsort(-s, kind="stable")
    s_sorted, g_sorted = s[order], g[order]
    tp = np.cumsum(g_sorted)
    fp = np.cumsum(~g_sorted)
    # keep the last index of each run of equal scores: ties enter together
    last = np.r_[np.nonzero(np.diff(s_sorted))[0], len(s_sorted) - 1] if len(s_sorted) else np.zeros(0, int)
    thr = np.r_[np.inf, s_sorted[last]]
    tp = np.r_[0, tp[last]]
    fp = np.r_[0, fp[last]]
    with np.errstate(invalid="ignore", divide="ignore"):
        tar = tp / ng if ng else np.full(len(tp), np.nan)
        far = fp / ni if ni else np.full(len(fp), np.nan)
    return Roc(thr, np.asarray(far, float), np.asarray(tar, float), ng, ni)


@dataclass
class TarAtFar:
    """TAR at one target FAR; `tar`/`threshold`/`achieved_far` are None when not measurable."""

    far: float
    tar: float | None
    threshold: float | None
    achieved_far: float | None
    reason: str | None = None  # why it is None


def tar_at_far(scores: np.ndarray, genuine: np.ndarray, far: float) -> TarAtFar:
    """True accept rate at a target false accept rate (see the module doc for the rule)."""
    s, g = _split(scores, genuine)
    imp = np.sort(s[~g])[::-1]
    gen = s[g]
    ni = len(imp)
    if not 0.0 < far < 1.0:
        raise ValueError(f"FAR must be in (0, 1), got {far}")
    if len(gen) == 0:
        return TarAtFar(far, None, None, None, "no genuine pairs")
    # the epsilon keeps e.g. 0.01 * 300 = 2.9999999999999996 from losing an allowed impostor
    k = math.floor(far * ni + 1e-9)
    if k == 0:
        return TarAtFar(far, None, None, None,
                        f"{ni} impostor pairs: FAR {far:g} needs at least {math.ceil(1 / far - 1e-9)}")
    thr = float(imp[k]) if k < ni else -np.inf
    achieved = float(np.count_nonzero(imp > thr)) / ni
    tar = float(np.count_nonzero(gen > thr)) / len(gen)
    return TarAtFar(far, tar, thr, achieved)


def eer(roc: Roc) -> float | None:
    """Equal error rate: where FAR = 1 - TAR on the piecewise-linear ROC; None if a class is empty."""
    if roc.n_genuine == 0 or roc.n_impostor == 0:
        return None
    d = roc.far - (1.0 - roc.tar)  # rises from -1 (nothing accepted) to +1 (everything accepted)
    i = int(np.argmax(d >= 0))
    if i == 0:
        return float(roc.far[0])
    f0, f1 = roc.far[i - 1], roc.far[i]
    t0, t1 = roc.tar[i - 1], roc.tar[i]
    denom = (f1 - f0) + (t1 - t0)
    a = (1.0 - t0 - f0) / denom if denom > 0 else 0.0
    return float(f0 + a * (f1 - f0))


def auc(roc: Roc) -> float | None:
    """Area under the ROC (trapezoids; equals P(genuine > impostor) + P(tie)/2)."""
    if roc.n_genuine == 0 or roc.n_impostor == 0:
        return None
    return float(np.sum(np.diff(roc.far) * (roc.tar[1:] + roc.tar[:-1]) / 2.0))


def accuracy_at(scores: np.ndarray, genuine: np.ndarray, threshold: float) -> float:
    """Fraction of pairs classified right when "same" means ``score > threshold``."""
    s, g = _split(scores, genuine)
    if len(s) == 0:
        return float("nan")
    return float(np.mean((s > threshold) == g))


def kfold_accuracy(scores: np.ndarray, genuine: np.ndarray, k: int = 10) -> tuple[list[float], list[float]]:
    """Accuracy of each of `k` folds with the threshold chosen on the other folds (each fold an
    equal share of the genuine and of the impostor pairs, in order): (accuracies, thresholds)."""
    s, g = np.asarray(scores, np.float64), np.asarray(genuine, bool)
    parts = [np.array_split(np.nonzero(g)[0], k), np.array_split(np.nonzero(~g)[0], k)]
    accs, thrs = [], []
    for f in range(k):
        test = np.zeros(len(s), bool)
        test[np.r_[parts[0][f], parts[1][f]].astype(int)] = True
        if not test.any() or test.all():
            continue
        thr, _ = best_threshold(s[~test], g[~test])
        accs.append(accuracy_at(s[test], g[test], thr))
        thrs.append(thr)
    return accs, thrs


def best_threshold(scores: np.ndarray, genuine: np.ndarray) -> tuple[float, float]:
    """Threshold maximizing accuracy on these pairs (rule ``score > t``) and that accuracy.

    Candidates are the midpoints between consecutive distinct scores plus one below the lowest
    and one above the highest, so no candidate equals a score. Among equally accurate
    candidates the middle one of the first best run is taken (deterministic, and it sits in
    the middle of the widest margin between the classes rather than on its edge).
    """
    s, g = _split(scores, genuine)
    if len(s) == 0:
        raise ValueError("no pairs to choose a threshold on")
    u = np.unique(s[np.isfinite(s)])
    if len(u) == 0:
        return 0.0, float(np.mean(~g))
    cand = np.r_[u[0] - 1.0, u[:-1] + np.diff(u) / 2.0, u[-1] + 1.0]
    # accuracy for every candidate at once: accepted = scores above the candidate
    n = len(s)
    ng = int(g.sum())
    gen_sorted = np.sort(s[g])
    imp_sorted = np.sort(s[~g])
    gen_above = ng - np.searchsorted(gen_sorted, cand, side="right")
    imp_below = np.searchsorted(imp_sorted, cand, side="right")
    acc = (gen_above + imp_below) / n
    best = acc.max()
    idx = np.nonzero(acc == best)[0]
    run_end = np.nonzero(np.diff(idx) != 1)[0]
    first_run = idx[: run_end[0] + 1] if len(run_end) else idx
    return float(cand[first_run[len(first_run) // 2]]), float(best)


@dataclass
class VerificationResult:
    """Every verification figure of one score set (JSON-able via `to_dict`)."""

    n_genuine: int
    n_impostor: int
    tar_at_far: list[TarAtFar]
    eer: float | None
    auc: float | None
    roc: Roc = field(repr=False)

    def to_dict(self, curve_points: int = 0) -> dict:
        d = {
            "n_genuine": self.n_genuine,
            "n_impostor": self.n_impostor,
            "tar_at_far": {f"{t.far:g}": t.tar for t in self.tar_at_far},
            "threshold_at_far": {f"{t.far:g}": t.threshold for t in self.tar_at_far},
            "na_reason": {f"{t.far:g}": t.reason for t in self.tar_at_far if t.reason},
            "eer": self.eer,
            "auc": self.auc,
        }
        if curve_points:
            far, tar = downsample_roc(self.roc, curve_points)
            d["roc"] = {"far": far.tolist(), "tar": tar.tolist()}
        return d


def verification(scores: np.ndarray, genuine: np.ndarray, fars=DEFAULT_FARS) -> VerificationResult:
    """ROC, TAR at each FAR, EER and AUC of one set of scored pairs."""
    roc = roc_curve(scores, genuine)
    return VerificationResult(roc.n_genuine, roc.n_impostor, [tar_at_far(scores, genuine, f) for f in fars],
                              eer(roc), auc(roc), roc)


def downsample_roc(roc: Roc, n: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """At most ~`n` (FAR, TAR) points, log-spaced in FAR, keeping the curve's upper envelope."""
    far, tar = roc.far, roc.tar
    if len(far) <= n or roc.n_impostor == 0:
        return far.copy(), tar.copy()
    lo = max(1.0 / roc.n_impostor, 1e-6)
    grid = np.r_[0.0, np.geomspace(lo, 1.0, n - 1)]
    # highest TAR reached with FAR <= each grid value (ROC is monotone: last index <= grid)
    idx = np.searchsorted(far, grid, side="right") - 1
    return grid, tar[np.clip(idx, 0, len(tar) - 1)]


# --------------------------------------------------------------------------------------------
# identification


@dataclass
class CmcResult:
    """Closed-set identification: `curve[k-1]` = fraction of mated probes found within rank k."""

    ranks: np.ndarray          # (P_mated,) int, rank of the first mate of each mated probe
    curve: np.ndarray          # (G,) float cumulative match characteristic
    n_probes: int              # all probes
    n_mated: int               # probes whose identity is in the gallery
    n_gallery: int

    def at(self, k: int) -> float | None:
        if self.n_mated == 0:
            return None
        return float(self.curve[min(k, len(self.curve)) - 1])

    def to_dict(self, ranks=DEFAULT_RANKS, curve_points: int | None = None) -> dict:
        d = {"n_probes": self.n_probes, "n_mated": self.n_mated, "n_gallery": self.n_gallery,
             "rank": {str(k): self.at(k) for k in ranks}}
        if curve_points is None or curve_points >= len(self.curve):
            d["cmc"] = self.curve.tolist()
        else:
            d["cmc"] = self.curve[:curve_points].tolist()
        return d


def cmc(sim: np.ndarray, probe_labels, gallery_labels) -> CmcResult:
    """CMC of a (P, G) similarity matrix; labels are identities (any hashable, compared by value).

    Probes without a mate in the gallery are left out of the curve (counted in `n_probes`).
    """
    sim = np.asarray(sim, dtype=np.float64)
    pl = np.asarray([str(x) for x in probe_labels])
    gl = np.asarray([str(x) for x in gallery_labels])
    if sim.shape != (len(pl), len(gl)):
        raise ValueError(f"similarity {sim.shape} does not match {len(pl)} probes x {len(gl)} gallery")
    mate = pl[:, None] == gl[None, :]
    mated = mate.any(axis=1)
    s, m = sim[mated], mate[mated]
    best_mate = np.where(m, s, -np.inf).max(axis=1) if len(s) else np.zeros(0)
    ranks = 1 + np.count_nonzero((~m) & (s >= best_mate[:, None]), axis=1)
    g = len(gl)
    curve = (np.bincount(ranks, minlength=g + 1)[1:g + 1].cumsum() / max(len(ranks), 1)
             if g else np.zeros(0))
    return CmcResult(ranks.astype(int), curve.astype(float), len(pl), int(mated.sum()), g)


# --------------------------------------------------------------------------------------------
# aggregation


def mean_std(values) -> dict:
    """{"mean", "std" (sample, ddof=1), "sem", "n"} over the non-None values; None when empty."""
    v = np.asarray([x for x in values if x is not None], dtype=np.float64)
    if len(v) == 0:
        return {"mean": None, "std": None, "sem": None, "n": 0}
    std = float(v.std(ddof=1)) if len(v) > 1 else 0.0
    return {"mean": float(v.mean()), "std": std, "sem": std / math.sqrt(len(v)), "n": len(v)}

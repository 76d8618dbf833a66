"""How one pooling variant scores on a protocol: features looked up by key (`KeyFeatures`), the
projection fitted per training split (`ProjectionRule`), similarities of pairs and of flattened
templates, LFW folds (`lfw_protocol`) and IJB-A splits (`ijba_split`, `aggregate_splits`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import metrics as M
from .errors import ConfigError
from .pooling import FeatureSet, own_pose_tokens, photo_yaws, pool_templates, pose_groups
from .projection import PcaSettings, Projection, fit_projection
from .protocols import PairSet, TemplateSet, cv_folds, read_ijba_comparisons, read_ijba_metadata


class KeyFeatures:
    """Raw pooled features of one variant, looked up by key; pairs scored by comparing them."""

    def __init__(self, fs: FeatureSet, tokens: Sequence[str], keys: Sequence[str], fallback: bool):
        self.pooled = fs.pool(tokens, sorted(set(keys)), fallback=fallback)
        self.index = {k: i for i, k in enumerate(self.pooled.keys)}
        self.dim = self.pooled.X.shape[1]

    def score(self, proj: Projection | None, a: Sequence[str], b: Sequence[str], kind: str) -> np.ndarray:
        """(N,) similarity of each pair of keys (a[i], b[i]); -inf where either has no features."""
        Xa, oka = self.get(a)
        Xb, okb = self.get(b)
        s = np.full(len(a), -np.inf)
        ok = oka & okb
        if ok.any():
            s[ok] = M.similarity(project(proj, Xa[ok]), project(proj, Xb[ok]), kind)
        return s

    def get(self, keys: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """((N, D) features, (N,) ok) for `keys` in order (unknown keys: not ok)."""
        idx = np.array([self.index.get(k, -1) for k in keys], dtype=int)
        known = idx >= 0
        X = np.zeros((len(keys), self.dim), np.float32)
        ok = np.zeros(len(keys), bool)
        X[known] = self.pooled.X[idx[known]]
        ok[known] = self.pooled.ok[idx[known]]
        return X, ok


@dataclass
class ProjectionRule:
    """How features are projected before scoring: fitted per training split, fixed, or none."""

    source: str  # fit | model | none
    pca_cfg: dict  # the pca section
    model: Projection | None = None

    def make(self, train_X: np.ndarray | None) -> Projection | None:
        if self.source == "none":
            return None
        if self.source == "model":
            return self.model
        if PcaSettings.from_config(self.pca_cfg).supervised != "none":
            raise ConfigError("pca.supervised needs the subjects of the training photos: fit it with "
                              "train-features and use evaluate.projection: model")
        if train_X is None or len(train_X) < 2:
            raise ConfigError("projection: fit needs training features (>= 2 images) but the protocol gave "
                              f"{0 if train_X is None else len(train_X)}")
        return fit_projection(train_X, PcaSettings.from_config(self.pca_cfg))


def project(p: Projection | None, X: np.ndarray) -> np.ndarray:
    """(N, K) projected features (`p` None: raw features, L2-normalized)."""
    if len(X) == 0:
        return np.zeros((0, p.out_dim if p is not None else X.shape[1]))
    return p.project(X) if p is not None else M.l2_normalize(X)


class PoseMatchedFeatures(KeyFeatures):
    """Pose-matched comparison: each image's selected views grouped by the |yaw| they show
    (`pooling.pose_groups`); a pair's score fuses (mean or max) the similarity of each group of
    one side with the other side's group of the nearest pose, both ways. Projections are fitted
    on the pooled features as for `KeyFeatures`."""

    def __init__(self, fs: FeatureSet, tokens: Sequence[str], keys: Sequence[str], fallback: bool,
                 fuse: str = "mean"):
        super().__init__(fs, tokens, keys, fallback)
        self.groups = pose_groups(fs, tokens, self.pooled.keys, fallback)
        self.fuse = {"mean": np.mean, "max": np.max}[fuse]

    def score(self, proj: Projection | None, a: Sequence[str], b: Sequence[str], kind: str) -> np.ndarray:
        g = self.groups
        Z = project(proj, g.X) if len(g.X) else g.X
        s = np.full(len(a), -np.inf)
        for n, (ka, kb) in enumerate(zip(a, b)):
            i, j = self.index.get(ka), self.index.get(kb)
            if i is None or j is None or not (g.ok[i] and g.ok[j]):
                continue
            (ya, xa), (yb, xb) = ((g.yaw[g.start[k]:g.start[k + 1]], Z[g.start[k]:g.start[k + 1]]) for k in (i, j))
            near = np.abs(ya[:, None] - yb[None, :])
            sims = np.r_[M.similarity(xa, xb[near.argmin(1)], kind), M.similarity(xa[near.argmin(0)], xb, kind)]
            s[n] = float(self.fuse(sims))
        return s


class CrossPoseFeatures(KeyFeatures):
    """Cross-pose comparison: each image's photo (its real view, pooled with its aligned view
    when the spec selects it) is compared with the other image's photo and with the other
    image's rendered pose nearest its own |yaw|, both ways:

        s = sim(p_a, p_b) + 2 * weight * mean(sim(p_a, r_b(yaw_a)), sim(r_a(yaw_b), p_b))

    so a profile photo meets a frontal photo's render turned like it, and every image keeps its
    own photo as the anchor (six renders never outvote the one real view). yaw_x is the |yaw| the
    photo's features record (its landmarks' pose, else the render's fit), else read from its
    embedding by `yaw_model` (learned from renders), else unknown. The mean is over the terms that exist (a term needs the other image's render
    and this photo's yaw); with neither, s is the photos' similarity times (1 + 2 * weight).
    Projections are fitted on the photos' pooled features as for `KeyFeatures`."""

    def __init__(self, fs: FeatureSet, tokens: Sequence[str], keys: Sequence[str], fallback: bool,
                 weight: float, yaw_model=None):
        anchor = own_pose_tokens(tokens)
        if not anchor:
            raise ConfigError(f"match: cross compares each photo with the other image's renders: its views "
                              f"({'+'.join(tokens)}) need real or aligned")
        super().__init__(fs, anchor, keys, fallback)
        self.groups = pose_groups(fs, tokens, self.pooled.keys, rendered_only=True)
        self.weight = float(weight)
        self.yaw, self.yaw_source = photo_yaws(fs, self.pooled.keys,
                                               yaw_model.predict if yaw_model is not None else None)

    def yaw_summary(self) -> dict:
        """How many images' yaw was recorded, read by the yaw model, or is unknown; how many have renders."""
        u, c = np.unique(self.yaw_source, return_counts=True)
        return {"yaw_from": {str(a): int(b) for a, b in zip(u, c)},
                "images_with_renders": int((np.diff(self.groups.start) > 0).sum())}

    def _nearest(self, keys: Sequence[str], yaws: np.ndarray) -> np.ndarray:
        """(N,) group row of each key's rendered pose nearest yaws[n]; -1 where none or yaw unknown."""
        g = self.groups
        out = np.full(len(keys), -1)
        for n, (k, y) in enumerate(zip(keys, yaws)):
            i = self.index.get(k)
            if i is not None and np.isfinite(y) and g.start[i + 1] > g.start[i]:
                out[n] = g.start[i] + int(np.abs(g.yaw[g.start[i]:g.start[i + 1]] - y).argmin())
        return out

    def score(self, proj: Projection | None, a: Sequence[str], b: Sequence[str], kind: str) -> np.ndarray:
        Xa, oka = self.get(a)
        Xb, okb = self.get(b)
        s = np.full(len(a), -np.inf)
        ok = oka & okb
        if not ok.any():
            return s
        a_ok, b_ok = [k for k, o in zip(a, ok) if o], [k for k, o in zip(b, ok) if o]
        Pa, Pb = project(proj, Xa[ok]), project(proj, Xb[ok])
        G = project(proj, self.groups.X) if len(self.groups.X) else self.groups.X
        yaw = {k: self.yaw[i] for k, i in self.index.items()}
        ga = self._nearest(a_ok, np.array([yaw[k] for k in b_ok]))  # a's render nearest b's yaw
        gb = self._nearest(b_ok, np.array([yaw[k] for k in a_ok]))
        photos = M.similarity(Pa, Pb, kind)
        terms = np.full((2, len(Pa)), np.nan)
        if len(G):
            terms[0, gb >= 0] = M.similarity(Pa[gb >= 0], G[gb[gb >= 0]], kind)
            terms[1, ga >= 0] = M.similarity(G[ga[ga >= 0]], Pb[ga >= 0], kind)
        n = np.isfinite(terms).sum(0)
        cross = np.where(n > 0, np.nansum(terms, 0) / np.maximum(n, 1), photos)
        s[ok] = photos + 2.0 * self.weight * cross
        return s


def score_pairs(feats: KeyFeatures, proj: Projection | None, pairs: PairSet, kind: str) -> np.ndarray:
    """(N,) similarity of each pair; -inf where either image has no features."""
    return feats.score(proj, pairs.a, pairs.b, kind)


def train_features(feats: KeyFeatures, keys) -> np.ndarray:
    """The features of a training split's images (those with features), in key order."""
    X, ok = feats.get(sorted(set(keys)))
    return X[ok]


# --------------------------------------------------------------------------------------------
# LFW


def lfw_protocol(feats: KeyFeatures, folds: list[PairSet], train: PairSet | None, rule: ProjectionRule,
                 kind: str, fars: Sequence[float], threshold_source: str = "") -> dict:
    """Accuracy (threshold from training pairs), ROC and TAR@FAR of LFW-format pairs.

    With `train` (View 1 DevTrain) the projection is fitted on its images and the threshold on
    its pairs, then applied to the single test set. Without it, each fold is scored with the
    projection and threshold chosen on the other folds (a single set is first split in 10).
    """
    accs, thrs = [], []
    test_scores, test_labels = [], []
    if train is not None:
        proj = rule.make(train_features(feats, train.keys()) if rule.source == "fit" else None)
        thr, train_acc = M.best_threshold(score_pairs(feats, proj, train, kind), train.same)
        test = PairSet.concat(folds)
        s = score_pairs(feats, proj, test, kind)
        accs.append(M.accuracy_at(s, test.same, thr))
        thrs.append(thr)
        test_scores.append(s)
        test_labels.append(test.same)
        source = threshold_source or "training pairs"
        fold_note = {"train_accuracy": train_acc}
    else:
        if len(folds) == 1:
            folds = cv_folds(folds[0], 10)
            source = threshold_source or "10-fold cross validation inside the set"
        else:
            source = threshold_source or f"the other {len(folds) - 1} folds"
        for i, fold in enumerate(folds):
            others = PairSet.concat([f for j, f in enumerate(folds) if j != i])
            proj = rule.make(train_features(feats, others.keys()) if rule.source == "fit" else None)
            thr, _ = M.best_threshold(score_pairs(feats, proj, others, kind), others.same)
            s = score_pairs(feats, proj, fold, kind)
            accs.append(M.accuracy_at(s, fold.same, thr))
            thrs.append(thr)
            test_scores.append(s)
            test_labels.append(fold.same)
        fold_note = {}
    scores, labels = np.concatenate(test_scores), np.concatenate(test_labels)
    ver = M.verification(scores, labels, fars)
    acc = M.mean_std(accs)
    if len(accs) == 1:  # one test set: the binomial standard error of its accuracy
        a, n = accs[0], len(scores)
        acc.update({"std": None, "sem": math.sqrt(max(a * (1 - a), 0.0) / max(n, 1))})
    return {
        "accuracy": {**acc, "folds": accs, "thresholds": thrs, "threshold_source": source, **fold_note},
        "verification": ver.to_dict(curve_points=200),
        "n_pairs": len(scores),
        "n_unscored": int(np.sum(~np.isfinite(scores))),
        "_roc": ver.roc,
    }


# --------------------------------------------------------------------------------------------
# templates (IJB-A and generic)


def template_features(feats: KeyFeatures, ts: TemplateSet) -> tuple[dict, np.ndarray, int]:
    """Flattened raw template features: ({template id: row}, (T, D), members without features)."""
    X, ok = feats.get(list(ts.key))
    tids, T = pool_templates(X[ok], ts.template[ok], ts.media[ok]) if ok.any() else (np.zeros(0, str),
                                                                                     np.zeros((0, feats.dim)))
    return {t: i for i, t in enumerate(tids.tolist())}, T, int((~ok).sum())


def _template_matrix(index: dict, T: np.ndarray, ids: Sequence[str], proj, dim: int) -> tuple[np.ndarray, np.ndarray]:
    rows = np.array([index.get(str(t), -1) for t in ids], int)
    ok = rows >= 0
    out_dim = proj.out_dim if proj is not None else dim
    Z = np.zeros((len(ids), out_dim))
    if ok.any():
        Z[ok] = project(proj, T[rows[ok]])
    return Z, ok


def score_templates(index: dict, T: np.ndarray, a: Sequence[str], b: Sequence[str], proj, kind: str,
                    dim: int) -> np.ndarray:
    """(N,) similarity of template pairs (a[i], b[i]); -inf where a template has no features."""
    Za, oka = _template_matrix(index, T, a, proj, dim)
    Zb, okb = _template_matrix(index, T, b, proj, dim)
    s = np.full(len(a), -np.inf)
    ok = oka & okb
    if ok.any():
        s[ok] = np.einsum("nd,nd->n", _prep(Za[ok], kind), _prep(Zb[ok], kind))
    return s


def verify_templates(feats: KeyFeatures, meta: TemplateSet, comparisons: list[tuple[str, str]], proj,
                     kind: str, fars: Sequence[float]) -> tuple[dict, M.Roc]:
    """Verification of template comparisons; genuine when both templates share SUBJECT_ID."""
    index, T, lost = template_features(feats, meta)
    a = [c[0] for c in comparisons]
    b = [c[1] for c in comparisons]
    unknown = sorted({t for t in a + b if t not in meta.subject})
    if unknown:
        raise ConfigError(f"verify comparisons name templates absent from the metadata: {unknown[:10]}")
    s = score_templates(index, T, a, b, proj, kind, feats.dim)
    same = np.array([meta.subject[x] == meta.subject[y] for x, y in comparisons], bool)
    ver = M.verification(s, same, fars)
    d = ver.to_dict(curve_points=200)
    d.update({"n_templates": len(meta.subject), "members_without_features": lost,
              "unscored_pairs": int(np.sum(~np.isfinite(s)))})
    return d, ver.roc


def _prep(Z: np.ndarray, kind: str) -> np.ndarray:
    if kind == "correlation":
        Z = Z - Z.mean(axis=1, keepdims=True)
    return M.l2_normalize(Z)


def identify_templates(feats: KeyFeatures, gallery: TemplateSet, probe: TemplateSet, proj, kind: str,
                       ranks: Sequence[int]) -> dict:
    gi, GT, glost = template_features(feats, gallery)
    pi, PT, plost = template_features(feats, probe)
    gids, pids = gallery.template_ids, probe.template_ids
    Zg, okg = _template_matrix(gi, GT, gids, proj, feats.dim)
    Zp, okp = _template_matrix(pi, PT, pids, proj, feats.dim)
    sim = M.similarity_matrix(Zp, Zg, kind) if len(pids) and len(gids) else np.zeros((len(pids), len(gids)))
    sim[~okp, :] = -np.inf  # a template without features finds nothing
    sim[:, ~okg] = -np.inf
    res = M.cmc(sim, [probe.subject[t] for t in pids], [gallery.subject[t] for t in gids])
    d = res.to_dict(ranks)
    d.update({"members_without_features": glost + plost})
    return d


def ijba_split(feats: KeyFeatures, split, root: Path, rule: ProjectionRule, kind: str,
                fars, ranks) -> tuple[dict, M.Roc | None]:
    train = read_ijba_metadata(split.train, root)
    proj = rule.make(train_features(feats, train.key.tolist()) if rule.source == "fit" else None)
    out: dict = {"split": split.n, "n_train_images": len(train.items)}
    roc = None
    if split.verify_metadata is not None:
        meta = read_ijba_metadata(split.verify_metadata, root)
        out["verification"], roc = verify_templates(feats, meta, read_ijba_comparisons(split.verify_comparisons),
                                                    proj, kind, fars)
    if split.search_gallery is not None:
        if split.train_search is not None and rule.source == "fit":
            ts = read_ijba_metadata(split.train_search, root)
            proj = rule.make(train_features(feats, ts.key.tolist()))
        out["identification"] = identify_templates(
            feats, read_ijba_metadata(split.search_gallery, root), read_ijba_metadata(split.search_probe, root),
            proj, kind, ranks)
    return out, roc


def aggregate_splits(per_split: list[dict], fars, ranks) -> dict:
    agg: dict = {}
    vers = [s["verification"] for s in per_split if "verification" in s]
    if vers:
        agg["verification"] = {
            "tar_at_far": {f"{f:g}": M.mean_std([v["tar_at_far"][f"{f:g}"] for v in vers]) for f in fars},
            "eer": M.mean_std([v["eer"] for v in vers]),
            "auc": M.mean_std([v["auc"] for v in vers]),
        }
    ids = [s["identification"] for s in per_split if "identification" in s]
    if ids:
        n = min(len(i["cmc"]) for i in ids)
        agg["identification"] = {
            "rank": {str(r): M.mean_std([i["rank"][str(r)] for i in ids]) for r in ranks},
            "cmc": np.mean([i["cmc"][:n] for i in ids], axis=0).tolist() if n else [],
        }
    return agg



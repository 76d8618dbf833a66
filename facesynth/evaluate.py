"""``facesynth train-features`` and ``facesynth evaluate`` (paper Sec. V-B, VI-B; Tables II-III).

train-features (`run_train`): embed a training manifest (real images and/or its renders),
pool each image's views, fit PCA (+ optional whitening) + signed power normalization + L2
(`features.Projection`) and save ``<out>/projection.npz`` with the config that produced it.

evaluate (`run`): embed every image a protocol needs once (sharded, cached, resumable), then
for each pooling *variant* (e.g. ``real``, ``real+aligned``, ``real+renders``, ``renders``)
pool views per image, flatten templates, project and score by correlation (or cosine):

- ``lfw``: accuracy with the threshold chosen on training pairs (View 1: ``pairsDevTrain.txt``
  beside ``pairsDevTest.txt``, or 10-fold cross validation inside the set; View 2: the other 9
  folds), mean +- std over folds, plus ROC / TAR@FAR / EER / AUC of the test scores;
- ``ijba``: per split, PCA on ``train_N``, verification on the template comparisons and CMC on
  gallery/probe templates; mean +- std over splits;
- ``pairs``: a generic ``a,b,same`` list over manifest keys or template ids.

Outputs in ``<out>``: ``report.json``, ``report.md`` (a table shaped like the paper's Table
II/III, one row per variant), ``roc.png`` (log FAR axis, every variant) and ``cmc.png``.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import __version__
from . import metrics as M
from .config import Field
from .embed import EMBED_SCHEMA
from .errors import ConfigError
from .features import (
    FeatureSet,
    Projection,
    embedder_versions,
    extract_features,
    parse_views,
    pool_templates,
)
from .io import atomic_write_bytes, atomic_write_text
from .manifest import Item, read_manifest
from .render.outputs import read_render_index
from .protocols import (
    PairSet,
    TemplateSet,
    cv_folds,
    find_ijba_splits,
    lfw_image_folder,
    lfw_items,
    read_ijba_comparisons,
    read_ijba_metadata,
    read_lfw_pairs,
    read_pairs_csv,
)


def _positive(v):
    return None if v is None or v >= 1 else "must be >= 1"


def _check_variants(v):
    if not isinstance(v, list) or not v:
        return "must be a non-empty list of view specs, e.g. [real, real+aligned, real+renders, renders]"
    for x in v:
        if isinstance(x, dict):
            if "views" not in x:
                return f"variant {x!r}: a mapping needs 'views' (and optionally 'name')"
        elif not isinstance(x, str) or not x.strip():
            return f"variant {x!r}: expected a view spec string such as real+aligned"
    return None


def _check_fars(v):
    if not isinstance(v, list) or not all(isinstance(x, (int, float)) and 0 < x < 1 for x in v):
        return "must be a list of false accept rates in (0, 1)"
    return None


def _check_ranks(v):
    if not isinstance(v, list) or not all(isinstance(x, int) and x >= 1 for x in v):
        return "must be a list of ranks >= 1"
    return None


PCA_SCHEMA = {
    "pca": {
        "enabled": Field(True, bool, "fit PCA on the training features (false: only power normalization + L2)"),
        "dims": Field(None, int, "PCA dimensions kept (null: all with non-zero variance)", nullable=True,
                      check=_positive),
        "whiten": Field(False, bool, "divide each PCA axis by its standard deviation"),
        "power_alpha": Field(0.5, float, "signed power normalization sign(x)|x|^alpha after PCA (1 = off)",
                             check=lambda v: None if 0 < v <= 1 else "must be in (0, 1]"),
    }
}

_RENDERS_FIELD = Field(None, (str, list), "render output folder(s) whose index CSVs list the rendered "
                       "views (joined by key); a list via --set io.renders='[a, b]'", nullable=True)

TRAIN_SCHEMA = {
    "io": {
        "manifest": Field(None, str, "training manifest (CSV/TSV, plain list or IJB-A CSV)", required=True),
        "root": Field(None, str, "folder relative manifest paths resolve against (default: the manifest's)",
                      nullable=True),
        "renders": _RENDERS_FIELD,
        "out": Field(None, str, "output folder (projection.npz, train_report.json, feature cache)",
                     required=True),
        "cache": Field(None, str, "feature cache folder (default: <out>/features)", nullable=True),
    },
    **EMBED_SCHEMA,
    "train": {
        "views": Field("real", str, "views pooled per training image (element-wise mean), e.g. real, "
                       "real+aligned, real+renders, renders"),
    },
    **PCA_SCHEMA,
}

SCHEMA = {
    "io": {
        "out": Field(None, str, "output folder (report.json, report.md, roc.png, cmc.png, feature cache)",
                     required=True),
        "images": Field(None, str, "image folder of the protocol (LFW: holds <Name>/<Name>_NNNN.jpg, default "
                        "images/ beside the pairs file; IJB-A: holds img/ and frame/, default the "
                        "protocol folder)", nullable=True),
        "manifest": Field(None, str, "pairs protocol: manifest of the items (keys or TEMPLATE_ID/MEDIA_ID "
                          "columns)", nullable=True),
        "root": Field(None, str, "pairs protocol: folder manifest paths resolve against", nullable=True),
        "renders": _RENDERS_FIELD,
        "model": Field(None, str, "projection.npz from train-features (used with "
                       "evaluate.projection: model)", nullable=True),
        "cache": Field(None, str, "feature cache folder (default: <out>/features)", nullable=True),
    },
    **EMBED_SCHEMA,
    "evaluate": {
        "protocol": Field("lfw", str, "benchmark protocol", choices=("lfw", "ijba", "pairs")),
        "pairs": Field(None, str, "lfw: pairs file (pairsDevTest.txt or View 2 pairs.txt); pairs: the "
                       "a,b,same CSV", nullable=True),
        "train_pairs": Field("auto", str, "lfw single-set files: pairs that choose the threshold and fit "
                             "PCA (auto: pairsDevTrain.txt beside pairsDevTest.txt if present; cv: "
                             "10-fold cross validation inside the set; or a path)"),
        "ijba_dir": Field(None, str, "ijba: protocol folder holding the split CSVs", nullable=True),
        "splits": Field(None, list, "ijba: split numbers to run (null: all found)", nullable=True),
        "train_manifest": Field(None, str, "pairs: manifest of training images for projection: fit",
                                nullable=True),
        "pairs_by": Field("key", str, "pairs: a and b are item keys or template ids (TEMPLATE_ID column)",
                          choices=("key", "template")),
        "variants": Field(["real"], list, "pooling variants compared side by side; each a view spec "
                          "(real, aligned, renders, all, view-name patterns joined by +) or "
                          "{name: ..., views: ...}", check=_check_variants),
        "similarity": Field("correlation", str, "similarity of two feature vectors",
                            choices=("correlation", "cosine")),
        "projection": Field("fit", str, "fit: PCA + power norm fitted on the protocol's training split "
                            "(pca section); model: io.model from train-features; none: raw features",
                            choices=("fit", "model", "none")),
        "view_fallback": Field(True, bool, "an image lacking every view of a variant uses all its views "
                               "(counted in the report) instead of failing its pairs"),
        "fars": Field([1e-2, 1e-3, 1e-4], list, "false accept rates for TAR@FAR", check=_check_fars),
        "ranks": Field([1, 5, 10], list, "CMC ranks reported", check=_check_ranks),
        "plots": Field(True, bool, "write roc.png and cmc.png"),
        "title": Field(None, str, "title of the report table and plots", nullable=True),
    },
    **PCA_SCHEMA,
}


# --------------------------------------------------------------------------------------------
# helpers


def _render_dirs(value) -> list[str]:
    if value is None:
        return []
    return [str(v) for v in (value if isinstance(value, list) else [value])]


def variant_list(specs: list) -> list[tuple[str, tuple[str, ...]]]:
    """[(name, view tokens)] from the evaluate.variants config."""
    out = []
    for v in specs:
        if isinstance(v, dict):
            tokens = parse_views(v["views"])
            out.append((str(v.get("name") or "+".join(tokens)), tokens))
        else:
            tokens = parse_views(v)
            out.append(("+".join(tokens), tokens))
    names = [n for n, _ in out]
    if len(set(names)) != len(names):
        raise ConfigError(f"evaluate.variants: duplicate variant names {names}")
    return out


class KeyFeatures:
    """Raw pooled features of one variant, looked up by key."""

    def __init__(self, fs: FeatureSet, tokens: Sequence[str], keys: Sequence[str], fallback: bool):
        self.pooled = fs.pool(tokens, sorted(set(keys)), fallback=fallback)
        self.index = {k: i for i, k in enumerate(self.pooled.keys)}
        self.dim = self.pooled.X.shape[1]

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
    pca_cfg: dict
    model: Projection | None = None

    def make(self, train_X: np.ndarray | None) -> Projection | None:
        if self.source == "none":
            return None
        if self.source == "model":
            return self.model
        if train_X is None or len(train_X) < 2:
            raise ConfigError("projection: fit needs training features (>= 2 images) but the protocol gave "
                              f"{0 if train_X is None else len(train_X)}")
        return Projection.fit(train_X, pca=self.pca_cfg.get("enabled", True), dims=self.pca_cfg.get("dims"),
                              whiten=self.pca_cfg.get("whiten", False),
                              alpha=self.pca_cfg.get("power_alpha", 0.5))


def _project(p: Projection | None, X: np.ndarray) -> np.ndarray:
    if len(X) == 0:
        return np.zeros((0, p.out_dim if p is not None else X.shape[1]))
    return p.project(X) if p is not None else M.l2_normalize(X)


def score_pairs(feats: KeyFeatures, proj: Projection | None, pairs: PairSet, kind: str) -> np.ndarray:
    """(N,) similarity of each pair; -inf where either image has no features."""
    Xa, oka = feats.get(pairs.a)
    Xb, okb = feats.get(pairs.b)
    s = np.full(len(pairs), -np.inf)
    ok = oka & okb
    if ok.any():
        s[ok] = M.similarity(_project(proj, Xa[ok]), _project(proj, Xb[ok]), kind)
    return s


def _train_features(feats: KeyFeatures, keys) -> np.ndarray:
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
        proj = rule.make(_train_features(feats, train.keys()) if rule.source == "fit" else None)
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
            proj = rule.make(_train_features(feats, others.keys()) if rule.source == "fit" else None)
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
        Z[ok] = _project(proj, T[rows[ok]])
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


def _ijba_split(feats: KeyFeatures, split, root: Path, rule: ProjectionRule, kind: str,
                fars, ranks) -> tuple[dict, M.Roc | None]:
    train = read_ijba_metadata(split.train, root)
    proj = rule.make(_train_features(feats, train.key.tolist()) if rule.source == "fit" else None)
    out: dict = {"split": split.n, "n_train_images": len(train.items)}
    roc = None
    if split.verify_metadata is not None:
        meta = read_ijba_metadata(split.verify_metadata, root)
        out["verification"], roc = verify_templates(feats, meta, read_ijba_comparisons(split.verify_comparisons),
                                                    proj, kind, fars)
    if split.search_gallery is not None:
        if split.train_search is not None and rule.source == "fit":
            ts = read_ijba_metadata(split.train_search, root)
            proj = rule.make(_train_features(feats, ts.key.tolist()))
        out["identification"] = identify_templates(
            feats, read_ijba_metadata(split.search_gallery, root), read_ijba_metadata(split.search_probe, root),
            proj, kind, ranks)
    return out, roc


def _aggregate_splits(per_split: list[dict], fars, ranks) -> dict:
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


# --------------------------------------------------------------------------------------------
# protocol setup: which items, how to score


@dataclass
class ProtocolPlan:
    """Items to embed and a function scoring one variant's features."""

    name: str
    items: list
    evaluate: Callable  # (KeyFeatures, ProjectionRule) -> dict (with optional "_roc" / "_rocs")
    info: dict


def _plan_lfw(cfg: dict) -> ProtocolPlan:
    ev = cfg["evaluate"]
    if not ev["pairs"]:
        raise ConfigError("evaluate.pairs is required for protocol lfw (pairsDevTest.txt or pairs.txt)")
    pairs_path = Path(ev["pairs"])
    folds = read_lfw_pairs(pairs_path)
    train, source = None, ""
    if len(folds) == 1 and ev["train_pairs"] != "cv":
        tp = ev["train_pairs"]
        if tp == "auto":
            cand = pairs_path.with_name(pairs_path.name.replace("DevTest", "DevTrain"))
            tp = str(cand) if "DevTest" in pairs_path.name and cand.is_file() else None
        if tp:
            train_folds = read_lfw_pairs(tp)
            if len(train_folds) != 1:
                raise ConfigError(f"evaluate.train_pairs {tp}: expected a single-set pairs file")
            train, source = train_folds[0], f"threshold and PCA on {Path(tp).name}"
    elif len(folds) > 1 and ev["train_pairs"] not in ("auto", "cv"):
        raise ConfigError("evaluate.train_pairs applies to single-set files; View 2 uses the other 9 folds")
    keys = set().union(*(f.keys() for f in folds)) | (train.keys() if train is not None else set())
    images = lfw_image_folder(pairs_path, cfg["io"]["images"])
    items = lfw_items(keys, images)
    fars, kind = ev["fars"], ev["similarity"]

    def evaluate(feats: KeyFeatures, rule: ProjectionRule) -> dict:
        return lfw_protocol(feats, folds, train, rule, kind, fars, source)

    info = {"pairs": str(pairs_path), "folds": len(folds), "n_pairs": sum(len(f) for f in folds),
            "train_pairs": None if train is None else len(train), "images": str(images)}
    return ProtocolPlan("lfw", items, evaluate, info)


def _plan_ijba(cfg: dict) -> ProtocolPlan:
    ev = cfg["evaluate"]
    if not ev["ijba_dir"]:
        raise ConfigError("evaluate.ijba_dir is required for protocol ijba")
    pdir = Path(ev["ijba_dir"])
    splits = find_ijba_splits(pdir, ev["splits"])
    root = Path(cfg["io"]["images"]) if cfg["io"]["images"] else pdir
    items: dict[str, Item] = {}
    for s in splits:
        for f in s.files():
            for it in read_manifest(f, root):
                items.setdefault(it.key, it)
    fars, ranks, kind = ev["fars"], ev["ranks"], ev["similarity"]

    def evaluate(feats: KeyFeatures, rule: ProjectionRule) -> dict:
        per, rocs = [], []
        for s in splits:
            r, roc = _ijba_split(feats, s, root, rule, kind, fars, ranks)
            per.append(r)
            if roc is not None:
                rocs.append(roc)
        return {**_aggregate_splits(per, fars, ranks), "splits": per, "_rocs": rocs}

    info = {"protocol_dir": str(pdir), "splits": [s.n for s in splits], "images": str(root),
            "n_images": len(items)}
    return ProtocolPlan("ijba", list(items.values()), evaluate, info)


def _template_set(items: list[Item]) -> TemplateSet:
    t, k, m, subj = [], [], [], {}
    for it in items:
        tids = it.extra.get("TEMPLATE_IDS") or it.extra.get("TEMPLATE_ID") or it.extra.get("template_id")
        if not tids:
            raise ConfigError(f"evaluate.pairs_by: template needs a TEMPLATE_ID column; item {it.key} has none")
        for tid in str(tids).split(";"):
            t.append(tid)
            k.append(it.key)
            m.append(it.extra.get("MEDIA_ID") or it.extra.get("media_id") or it.key)
            subj.setdefault(tid, it.extra.get("SUBJECT_ID") or it.extra.get("subject_id") or it.subject)
    return TemplateSet(np.array(t, str), np.array(k, str), np.array(m, str), subj,
                       {it.key: it for it in items})


def _plan_pairs(cfg: dict) -> ProtocolPlan:
    ev, io_cfg = cfg["evaluate"], cfg["io"]
    if not ev["pairs"] or not io_cfg["manifest"]:
        raise ConfigError("protocol pairs needs evaluate.pairs (a,b,same CSV) and io.manifest")
    pairs = read_pairs_csv(ev["pairs"])
    items = read_manifest(io_cfg["manifest"], io_cfg["root"])
    train_items = read_manifest(ev["train_manifest"], io_cfg["root"]) if ev["train_manifest"] else []
    if ev["projection"] == "fit" and not train_items:
        raise ConfigError("protocol pairs with evaluate.projection: fit needs evaluate.train_manifest "
                          "(or use projection: model with io.model, or none)")
    by_key = {it.key: it for it in items}
    for it in train_items:
        prev = by_key.setdefault(it.key, it)
        if prev.path != it.path:
            raise ConfigError(f"key {it.key} names {prev.path} in io.manifest but {it.path} in "
                              "evaluate.train_manifest")
    fars, kind = ev["fars"], ev["similarity"]
    train_keys = [it.key for it in train_items]
    if ev["pairs_by"] == "template":
        ts = _template_set(items)
        unknown = sorted({x for x in pairs.a + pairs.b if x not in ts.subject})
        if unknown:
            raise ConfigError(f"pairs file names templates absent from the manifest: {unknown[:10]}")
    else:
        unknown = sorted({x for x in pairs.a + pairs.b if x not in by_key})
        if unknown:
            raise ConfigError(f"pairs file names keys absent from the manifest: {unknown[:10]}")

    def evaluate(feats: KeyFeatures, rule: ProjectionRule) -> dict:
        proj = rule.make(_train_features(feats, train_keys) if rule.source == "fit" else None)
        if ev["pairs_by"] == "template":  # the pairs file's labels are authoritative
            index, T, _ = template_features(feats, ts)
            s = score_templates(index, T, pairs.a, pairs.b, proj, kind, feats.dim)
        else:
            s = score_pairs(feats, proj, pairs, kind)
        ver = M.verification(s, pairs.same, fars)
        thr, acc = M.best_threshold(s, pairs.same)
        return {"verification": ver.to_dict(curve_points=200), "n_pairs": len(pairs),
                "n_unscored": int(np.sum(~np.isfinite(s))),
                "best_accuracy": {"accuracy": acc, "threshold": thr,
                                  "note": "oracle threshold chosen on these same pairs"},
                "_roc": ver.roc}

    info = {"pairs": str(ev["pairs"]), "n_pairs": len(pairs), "pairs_by": ev["pairs_by"],
            "train_images": len(train_items)}
    return ProtocolPlan("pairs", list(by_key.values()), evaluate, info)


PLANNERS = {"lfw": _plan_lfw, "ijba": _plan_ijba, "pairs": _plan_pairs}


# --------------------------------------------------------------------------------------------
# reports


def _pct(x, digits=1) -> str:
    return "n/a" if x is None else f"{100 * x:.{digits}f}"


def _pm(d, digits=1) -> str:
    """'mean ± std' in percent from a mean_std dict or a plain number."""
    if isinstance(d, dict):
        if d.get("mean") is None:
            return "n/a"
        s = f"{100 * d['mean']:.{digits}f}"
        if d.get("std") is not None and d.get("n", 1) > 1:
            s += f" ± {100 * d['std']:.{digits}f}"
        return s
    return _pct(d, digits)


def summary_row(res: dict, fars, ranks) -> dict:
    """The table figures of one variant: accuracy, TAR at each FAR, ranks, EER, AUC."""
    row: dict = {}
    if "accuracy" in res:
        row["accuracy"] = res["accuracy"]
    ver = res.get("verification")
    if ver:
        for f in fars:
            row[f"tar@{f:g}"] = ver["tar_at_far"].get(f"{f:g}")
        row["eer"] = ver.get("eer")
        row["auc"] = ver.get("auc")
    ide = res.get("identification")
    if ide:
        for r in ranks:
            row[f"rank{r}"] = ide["rank"].get(str(r))
    return row


def markdown_table(title: str, variants: list[dict], fars, ranks) -> str:
    """One row per variant, columns as in the paper's Table II/III (values in %)."""
    rows = [v["summary"] for v in variants]
    has_acc = any("accuracy" in r for r in rows)
    has_ver = any(any(k.startswith("tar@") for k in r) for r in rows)
    has_id = any(any(k.startswith("rank") for k in r) for r in rows)
    head = ["Variant (views pooled)"]
    if has_acc:
        head.append("Acc.")
    if has_ver:
        head += [f"TAR@FAR={100 * f:g}%" for f in fars]
    if has_id:
        head += [f"R{r}" for r in ranks]
    if has_ver:
        head += ["EER", "AUC"]
    lines = [f"### {title}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for v, r in zip(variants, rows):
        cells = [f"{v['name']}"]
        if has_acc:
            cells.append(_pm(r.get("accuracy"), 2))
        if has_ver:
            cells += [_pm(r.get(f"tar@{f:g}")) for f in fars]
        if has_id:
            cells += [_pm(r.get(f"rank{k}")) for k in ranks]
        if has_ver:
            cells += [_pm(r.get("eer"), 2), _pm(r.get("auc"), 2)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _mean_roc(rocs: list[M.Roc], grid: np.ndarray) -> np.ndarray:
    """TAR at each grid FAR (best TAR with FAR <= grid value), averaged over splits."""
    tars = []
    for roc in rocs:
        idx = np.searchsorted(roc.far, grid, side="right") - 1
        tars.append(roc.tar[np.clip(idx, 0, len(roc.tar) - 1)])
    return np.mean(tars, axis=0)


def plot_roc(path: Path, curves: list[tuple[str, list[M.Roc]]], title: str) -> Path | None:
    """ROC of every variant in one PNG, log-scale FAR axis from 1/N_impostor to 1."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = [(n, [r for r in rs if r.n_impostor and r.n_genuine]) for n, rs in curves]
    curves = [(n, rs) for n, rs in curves if rs]
    if not curves:
        return None
    lo = min(1.0 / max(r.n_impostor for r in rs) for _, rs in curves)
    grid = np.geomspace(lo, 1.0, 400)
    fig, ax = plt.subplots(figsize=(6, 4.5), dpi=120)
    tars = [_mean_roc(rs, grid) for _, rs in curves]
    for (name, _), tar in zip(curves, tars):
        ax.plot(grid, tar, label=name, lw=1.6)
    ax.set_xscale("log")
    ax.set_xlim(lo, 1.0)
    # zoom on the curves (their lowest TAR, rounded down to 0.05) so close variants stay apart
    ax.set_ylim(max(0.0, np.floor(min(t.min() for t in tars) * 20) / 20 - 0.05), 1.0)
    ax.set_xlabel("False accept rate (FAR)")
    ax.set_ylabel("True accept rate (TAR)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    buf = _png(fig)
    plt.close(fig)
    return atomic_write_bytes(path, buf)


def plot_cmc(path: Path, curves: list[tuple[str, list[float]]], title: str, max_rank: int = 50) -> Path | None:
    """CMC of every variant in one PNG (ranks 1..max_rank)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = [(n, c) for n, c in curves if c]
    if not curves:
        return None
    fig, ax = plt.subplots(figsize=(6, 4.5), dpi=120)
    for name, c in curves:
        c = np.asarray(c[:max_rank])
        ax.plot(np.arange(1, len(c) + 1), c, marker=".", label=name, lw=1.4)
    ax.set_xlabel("Rank")
    ax.set_ylabel("Recognition rate")
    ax.set_ylim(0.0, 1.0)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    buf = _png(fig)
    plt.close(fig)
    return atomic_write_bytes(path, buf)


def _png(fig) -> bytes:
    import io as _io

    b = _io.BytesIO()
    fig.savefig(b, format="png")
    return b.getvalue()


def _jsonable(x):
    """Recursively replace NaN/inf by None and numpy scalars by Python numbers."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items() if not str(k).startswith("_")}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


# --------------------------------------------------------------------------------------------
# commands


def _load_model(cfg: dict) -> Projection | None:
    if cfg["evaluate"]["projection"] != "model":
        return None
    if not cfg["io"]["model"]:
        raise ConfigError("evaluate.projection: model needs io.model (projection.npz from train-features)")
    model = Projection.load(cfg["io"]["model"])
    trained = (model.config.get("embed") or {})
    for k in ("embedder", "onnx_model"):
        if trained.get(k) != cfg["embed"].get(k):
            raise ConfigError(f"io.model was trained with embed.{k} = {trained.get(k)!r} but this run uses "
                              f"{cfg['embed'].get(k)!r}")
    return model


def run(cfg: dict, progress: bool = True) -> dict:
    """``facesynth evaluate``: the whole command; returns a summary dict (``text`` for the CLI)."""
    t0 = time.time()
    ev = cfg["evaluate"]
    out = Path(cfg["io"]["out"])
    variants = variant_list(ev["variants"])
    model = _load_model(cfg)
    plan = PLANNERS[ev["protocol"]](cfg)
    render_dirs = _render_dirs(cfg["io"]["renders"])
    all_tokens = tuple(dict.fromkeys(t for _, toks in variants for t in toks))
    ext = extract_features(plan.items, cfg["embed"], cfg["io"]["cache"] or out / "features", cfg.get("run"),
                           views=all_tokens, render_dirs=render_dirs, progress=progress)
    if not ext.complete:
        text = (f"features: {ext.summary['shards_done']} of {ext.summary['num_shards']} shards finished in "
                f"{ext.cache}; run the remaining shards, then rerun this command without --shard-index "
                "to compute the report")
        return {"text": text, "complete": False, "features": ext.summary}
    fs = ext.features
    rule = ProjectionRule(ev["projection"], cfg["pca"], model)
    all_keys = [it.key for it in plan.items]
    results, roc_curves, cmc_curves = [], [], []
    for name, tokens in variants:
        feats = KeyFeatures(fs, tokens, all_keys, ev["view_fallback"])
        res = plan.evaluate(feats, rule)
        rocs = res.pop("_rocs", None) or ([res.pop("_roc")] if "_roc" in res else [])
        res.pop("_roc", None)
        roc_curves.append((name, rocs))
        ide = res.get("identification")
        if ide and ide.get("cmc"):
            cmc_curves.append((name, ide["cmc"]))
        results.append({"name": name, "views": list(tokens), "pooling": feats.pooled.summary(),
                        **res, "summary": summary_row(res, ev["fars"], ev["ranks"])})
    title = ev["title"] or f"{plan.name}: {Path(plan.info.get('pairs') or plan.info.get('protocol_dir')).name}"
    table = markdown_table(title, results, ev["fars"], ev["ranks"])
    files = {"report_json": str(out / "report.json"), "report_md": str(out / "report.md")}
    if ev["plots"]:
        p = plot_roc(out / "roc.png", roc_curves, title)
        if p:
            files["roc_png"] = str(p)
        p = plot_cmc(out / "cmc.png", cmc_curves, title)
        if p:
            files["cmc_png"] = str(p)
    report = {
        "facesynth": __version__, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "protocol": plan.name, "protocol_info": plan.info, "similarity": ev["similarity"],
        "projection": {"source": ev["projection"], **({"model": cfg["io"]["model"]} if model else cfg["pca"])},
        "embedder": {**embedder_versions(cfg["embed"]), "config": cfg["embed"]},
        "features": {**ext.summary, "rows": len(fs.keys), "views": fs.view_counts(),
                     "render_dirs": render_dirs},
        "pooling": "per image: element-wise mean of the variant's views; templates: mean over the frames "
                   "of each MEDIA_ID, then mean over media; then projection and similarity",
        "variants": results, "files": files, "seconds": round(time.time() - t0, 2),
    }
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "report.json", json.dumps(_jsonable(report), indent=1) + "\n")
    atomic_write_text(out / "report.md", table)
    text = table + "\n" + f"features: {ext.summary['text']}\nreport: {out / 'report.json'}"
    return {"text": text, "complete": True, "report": _jsonable(report), "table": table, "files": files}


def run_train(cfg: dict, progress: bool = True) -> dict:
    """``facesynth train-features``: fit and save ``<out>/projection.npz``; returns a summary."""
    t0 = time.time()
    io_cfg = cfg["io"]
    out = Path(io_cfg["out"])
    tokens = parse_views(cfg["train"]["views"])
    items = read_manifest(io_cfg["manifest"], io_cfg["root"])
    if not items:
        raise ConfigError(f"io.manifest {io_cfg['manifest']}: no items")
    render_dirs = _render_dirs(io_cfg["renders"])
    if render_dirs:
        read_render_index(render_dirs)  # fail early on a bad render folder
    ext = extract_features(items, cfg["embed"], io_cfg["cache"] or out / "features", cfg.get("run"),
                           views=tokens, render_dirs=render_dirs, progress=progress)
    if not ext.complete:
        return {"text": f"features: {ext.summary['shards_done']} of {ext.summary['num_shards']} shards "
                        f"finished in {ext.cache}; rerun without --shard-index once all are done to fit",
                "complete": False, "features": ext.summary}
    pooled = ext.features.pool(tokens, [it.key for it in items], fallback=True)
    X = pooled.X[pooled.ok]
    pca = cfg["pca"]
    meta = {"embed": cfg["embed"], "views": list(tokens), "manifest": str(io_cfg["manifest"]),
            "renders": render_dirs, "versions": embedder_versions(cfg["embed"]), "pca_section": pca,
            "facesynth": __version__}
    proj = Projection.fit(X, pca=pca["enabled"], dims=pca["dims"], whiten=pca["whiten"],
                          alpha=pca["power_alpha"], config=meta)
    path = proj.save(out / "projection.npz")
    ev = proj.explained_variance
    ratio = float(ev.sum() / max(np.var(X, axis=0, ddof=1).sum(), 1e-12)) if pca["enabled"] and len(X) > 1 else 1.0
    report = {"projection": str(path), "n_items": len(items), "n_train": len(X),
              "missing": int((~pooled.ok).sum()), "fallback": int(pooled.fallback.sum()),
              "in_dim": proj.in_dim, "out_dim": proj.out_dim, "explained_variance_ratio": ratio,
              "features": ext.summary, "config": meta, "seconds": round(time.time() - t0, 2)}
    atomic_write_text(out / "train_report.json", json.dumps(_jsonable(report), indent=1) + "\n")
    text = (f"projection: {proj.in_dim} -> {proj.out_dim} dims (PCA {'on' if pca['enabled'] else 'off'}, "
            f"whiten {pca['whiten']}, power {pca['power_alpha']}) from {len(X)} images "
            f"({report['missing']} without features) -> {path}\nfeatures: {ext.summary['text']}")
    return {"text": text, "complete": True, **_jsonable(report)}

"""``facesynth evaluate`` (paper Sec. V-B, VI-B; Tables II-III): embed every image a protocol
needs once (sharded, cached, resumable), then for each pooling *variant* (e.g. ``real``,
``real+aligned``, ``real+renders``, ``renders``) pool views per image, flatten templates,
project and score by correlation (or cosine):

- ``lfw``: accuracy with the threshold chosen on training pairs (View 1: ``pairsDevTrain.txt``
  beside ``pairsDevTest.txt``, or 10-fold cross validation inside the set; View 2: the other 9
  folds), mean +- std over folds, plus ROC / TAR@FAR / EER / AUC of the test scores;
- ``ijba``: per split, PCA on ``train_N``, verification on the template comparisons and CMC on
  gallery/probe templates; mean +- std over splits;
- ``pairs``: a generic ``a,b,same`` list over manifest keys or template ids.

This module holds the command's schema, the protocol glue (`PLANNERS`: which items a protocol
needs and how one variant is scored, with `scoring`) and `run`. Outputs in ``<out>`` (`report`):
``report.json``, ``report.md`` (a table shaped like the paper's Table II/III, one row per
variant), ``roc.png`` (log FAR axis, every variant) and ``cmc.png``.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import __version__
from . import metrics as M
from .config import Field
from .embed import EMBED_SCHEMA
from .errors import ConfigError
from .features import LANDMARKS_FIELD, RENDERS_FIELD, embedder_versions, extract_features, render_dirs
from .io import atomic_write_text
from .manifest import Item, read_manifest
from .pooling import parse_views
from .projection import PCA_SCHEMA, Projection
from .yaw_model import YawModel, check_trained_embedder
from .protocols import (
    TemplateSet,
    find_ijba_splits,
    lfw_image_folder,
    lfw_items,
    read_lfw_pairs,
    read_pairs_csv,
)
from .report import jsonable, markdown_table, plot_cmc, plot_roc, summary_row
from .scoring import (
    CrossPoseFeatures,
    KeyFeatures,
    PoseMatchedFeatures,
    ProjectionRule,
    aggregate_splits,
    ijba_split,
    lfw_protocol,
    score_pairs,
    score_templates,
    template_features,
    train_features,
)


MATCHES = ("pool", "pose", "cross")  # a variant's comparison: pooled features, pose-matched views, cross-pose
FUSES = ("mean", "max")
# match: cross, weight of the photo-vs-render terms: chosen on a hold-out inside LFW View 1 DevTrain
# (0 / 0.25 / 0.5 / 1 measured; 0.25 the one better than real-only in accuracy, EER and TAR@FAR=0.1 %)
CROSS_WEIGHT = 0.25


def _check_variants(v):
    if not isinstance(v, list) or not v:
        return "must be a non-empty list of view specs, e.g. [real, real+aligned, real+renders, renders]"
    for x in v:
        if isinstance(x, dict):
            if "views" not in x:
                return f"variant {x!r}: a mapping needs 'views' (and optionally 'name', 'match', 'fuse')"
            unknown = set(x) - {"name", "views", "match", "fuse", "weight", "max_yaw"}
            if unknown:
                return (f"variant {x!r}: unknown keys {sorted(unknown)} "
                        "(known: name, views, match, fuse, weight, max_yaw)")
            if x.get("match", "pool") not in MATCHES or x.get("fuse", "mean") not in FUSES:
                return f"variant {x!r}: match is one of {', '.join(MATCHES)}, fuse one of {', '.join(FUSES)}"
            if "fuse" in x and x.get("match", "pool") != "pose":
                return f"variant {x!r}: fuse applies to match: pose only"
            if "weight" in x:
                w = x["weight"]
                if x.get("match", "pool") != "cross":
                    return f"variant {x!r}: weight applies to match: cross only"
                if isinstance(w, bool) or not isinstance(w, (int, float)) or not 0 <= w < float("inf"):
                    return f"variant {x!r}: weight must be a number >= 0"
            if "max_yaw" in x:
                m = x["max_yaw"]
                if isinstance(m, bool) or not isinstance(m, (int, float)) or not 0 <= m <= 90:
                    return f"variant {x!r}: max_yaw must be a number of degrees in [0, 90]"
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
        "landmarks": LANDMARKS_FIELD,
        "renders": RENDERS_FIELD,
        "model": Field(None, str, "projection.npz from train-features (used with "
                       "evaluate.projection: model)", nullable=True),
        "yaw_model": Field(None, str, "yaw_model.npz from train-features (train.yaw_model): the |yaw| of "
                           "photos without a recorded pose, read from their embedding, for match: cross "
                           "variants", nullable=True),
        "cache": Field(None, str, "feature cache folder (default: <out>/features)", nullable=True),
    },
    **EMBED_SCHEMA,
    "evaluate": {
        "protocol": Field("lfw", str, "benchmark protocol", choices=("lfw", "ijba", "pairs")),
        "pairs": Field(None, str, "lfw: pairs file (pairsDevTest.txt or View 2 pairs.txt); pairs: the "
                       "a,b,same CSV", nullable=True),
        "train_pairs": Field("auto", str, "lfw single-set files: pairs that choose the threshold and fit "
                             "PCA (auto: pairsDevTrain.txt beside pairsDevTest.txt if present; cv: "
                             "10-fold cross validation inside the set; or a path); pairs: auto / cv = "
                             "accuracy by 10-fold cross validation inside the pairs, or an a,b,same CSV "
                             "over io.manifest / train_manifest keys whose best threshold is applied"),
        "ijba_dir": Field(None, str, "ijba: protocol folder holding the split CSVs", nullable=True),
        "splits": Field(None, list, "ijba: split numbers to run (null: all found)", nullable=True),
        "train_manifest": Field(None, str, "pairs: manifest of training images for projection: fit",
                                nullable=True),
        "pairs_by": Field("key", str, "pairs: a and b are item keys or template ids (TEMPLATE_ID column)",
                          choices=("key", "template")),
        "variants": Field(["real"], list, "pooling variants compared side by side; each a view spec "
                          "(real, aligned, renders, all, view-name patterns joined by +) or "
                          "{name: ..., views: ..., match: pool | pose | cross, fuse: mean | max, weight: w, "
                          "max_yaw: d} (pose: each view compared with the other image's view of the nearest "
                          "pose, scores fused; cross: photo vs photo plus 2w times the mean of each photo vs "
                          f"the other image's render nearest its yaw, w default {CROSS_WEIGHT}; max_yaw: only "
                          "the rendered views at most d degrees from frontal, e.g. {views: all, max_yaw: 30} "
                          "pools the photo, its aligned view and its 0/22-degree renders)",
                          check=_check_variants),
        "similarity": Field("cosine", str, "similarity of two feature vectors (the paper: correlation)",
                            choices=("correlation", "cosine")),
        "projection": Field("none", str, "none: raw L2-normalized features (best measured with dlib-resnet, "
                            "whose features are metric-learned); fit: PCA + power norm fitted on the "
                            "protocol's training split (pca section; the paper's recipe, with similarity: "
                            "correlation); model: io.model from train-features",
                            choices=("none", "fit", "model")),
        "view_fallback": Field(True, bool, "an image lacking every view of a variant uses all its views "
                               "(counted in the report) instead of failing its pairs"),
        "fars": Field([1e-2, 1e-3, 1e-4], list, "false accept rates for TAR@FAR", check=_check_fars),
        "ranks": Field([1, 5, 10], list, "CMC ranks reported", check=_check_ranks),
        "plots": Field(True, bool, "write roc.png and cmc.png"),
        "title": Field(None, str, "title of the report table and plots", nullable=True),
    },
    **PCA_SCHEMA,
}


@dataclass(frozen=True)
class Variant:
    """One row of the report: the views it uses, and how two images are compared (pooled
    features, or pose-matched views fused by mean / max)."""

    name: str
    tokens: tuple
    match: str = "pool"
    fuse: str = "mean"
    weight: float = CROSS_WEIGHT
    max_yaw: float | None = None  # rendered views turned at most this far from frontal (None: all)

    def features(self, fs, keys: list, fallback: bool, yaw_model: YawModel | None = None) -> KeyFeatures:
        fs = fs.renders_within(self.max_yaw)
        if self.match == "pose":
            return PoseMatchedFeatures(fs, self.tokens, keys, fallback, self.fuse)
        if self.match == "cross":
            return CrossPoseFeatures(fs, self.tokens, keys, fallback, self.weight, yaw_model)
        return KeyFeatures(fs, self.tokens, keys, fallback)

    def record(self) -> dict:
        """How the variant compares images, for the report."""
        return {"match": self.match, **({"fuse": self.fuse} if self.match == "pose" else {}),
                **({"weight": self.weight} if self.match == "cross" else {}),
                **({"max_yaw": self.max_yaw} if self.max_yaw is not None else {})}


def variant_list(specs: list) -> list[Variant]:
    """The evaluate.variants config as `Variant`s."""
    out = []
    for v in specs:
        if isinstance(v, dict):
            tokens = parse_views(v["views"])
            match, fuse, weight = v.get("match", "pool"), v.get("fuse", "mean"), float(v.get("weight", CROSS_WEIGHT))
            max_yaw = None if v.get("max_yaw") is None else float(v["max_yaw"])
            default = "+".join(tokens) + {"pose": f" (pose-matched, {fuse})", "cross": f" (cross-pose, {weight:g})",
                                          "pool": ""}[match]
            if max_yaw is not None:
                default += f" (renders <= {max_yaw:g} deg)"  # no | : report.md is a table
            out.append(Variant(str(v.get("name") or default), tokens, match, fuse, weight, max_yaw))
        else:
            tokens = parse_views(v)
            out.append(Variant("+".join(tokens), tokens))
    names = [v.name for v in out]
    if len(set(names)) != len(names):
        raise ConfigError(f"evaluate.variants: duplicate variant names {names}")
    return out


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
            r, roc = ijba_split(feats, s, root, rule, kind, fars, ranks)
            per.append(r)
            if roc is not None:
                rocs.append(roc)
        return {**aggregate_splits(per, fars, ranks), "splits": per, "_rocs": rocs}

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

    threshold_pairs = None
    if ev["train_pairs"] not in ("auto", "cv"):
        if ev["pairs_by"] == "template":
            raise ConfigError("evaluate.train_pairs with pairs_by: template: not supported (use auto: "
                              "10-fold cross validation)")
        threshold_pairs = read_pairs_csv(ev["train_pairs"])
        unknown = sorted({x for x in threshold_pairs.a + threshold_pairs.b if x not in by_key})
        if unknown:
            raise ConfigError(f"evaluate.train_pairs names keys absent from the manifests: {unknown[:10]}")

    def evaluate(feats: KeyFeatures, rule: ProjectionRule) -> dict:
        proj = rule.make(train_features(feats, train_keys) if rule.source == "fit" else None)
        if ev["pairs_by"] == "template":  # the pairs file's labels are authoritative
            index, T, _ = template_features(feats, ts)
            s = score_templates(index, T, pairs.a, pairs.b, proj, kind, feats.dim)
        else:
            s = score_pairs(feats, proj, pairs, kind)
        ver = M.verification(s, pairs.same, fars)
        thr, acc = M.best_threshold(s, pairs.same)
        if threshold_pairs is not None:  # the threshold from other pairs, applied to these
            ts_ = score_pairs(feats, proj, threshold_pairs, kind)
            t_thr, t_acc = M.best_threshold(ts_, threshold_pairs.same)
            a = M.accuracy_at(s, pairs.same, t_thr)
            accuracy = {"mean": a, "std": None, "n": 1, "folds": [a], "thresholds": [t_thr],
                        "sem": math.sqrt(max(a * (1 - a), 0.0) / max(len(s), 1)), "train_accuracy": t_acc,
                        "threshold_source": str(ev["train_pairs"])}
        else:
            accs, thrs = M.kfold_accuracy(s, pairs.same, 10)
            accuracy = {**M.mean_std(accs), "folds": accs, "thresholds": thrs,
                        "threshold_source": "10-fold cross validation inside the pairs"}
        return {"accuracy": accuracy, "verification": ver.to_dict(curve_points=200), "n_pairs": len(pairs),
                "n_unscored": int(np.sum(~np.isfinite(s))),
                "best_accuracy": {"accuracy": acc, "threshold": thr,
                                  "note": "oracle threshold chosen on these same pairs"},
                "_roc": ver.roc}

    info = {"pairs": str(ev["pairs"]), "n_pairs": len(pairs), "pairs_by": ev["pairs_by"],
            "train_images": len(train_items)}
    return ProtocolPlan("pairs", list(by_key.values()), evaluate, info)


PLANNERS = {"lfw": _plan_lfw, "ijba": _plan_ijba, "pairs": _plan_pairs}


def _load_model(cfg: dict) -> Projection | None:
    if cfg["evaluate"]["projection"] != "model":
        return None
    if not cfg["io"]["model"]:
        raise ConfigError("evaluate.projection: model needs io.model (projection.npz from train-features)")
    model = Projection.load(cfg["io"]["model"])
    check_trained_embedder(model.config.get("embed"), cfg["embed"], cfg["io"]["model"], "io.model")
    return model


def run(cfg: dict, progress: bool = True) -> dict:
    """``facesynth evaluate``: the whole command; returns a summary dict (``text`` for the CLI)."""
    t0 = time.time()
    ev = cfg["evaluate"]
    out = Path(cfg["io"]["out"])
    variants = variant_list(ev["variants"])
    model = _load_model(cfg)
    yaw_model = YawModel.load(cfg["io"]["yaw_model"], cfg["embed"]) if cfg["io"]["yaw_model"] else None
    if any(v.match != "pool" for v in variants) and (ev["protocol"] == "ijba" or ev["pairs_by"] == "template"):
        raise ConfigError("evaluate.variants: match: pose / cross compare two images; templates (ijba, "
                          "pairs_by: template) are compared pooled")
    plan = PLANNERS[ev["protocol"]](cfg)
    renders = render_dirs(cfg["io"]["renders"])
    all_tokens = tuple(dict.fromkeys(t for v in variants for t in v.tokens))
    ext = extract_features(plan.items, cfg["embed"], cfg["io"]["cache"] or out / "features", cfg.get("run"),
                           views=all_tokens, render_dirs=renders, progress=progress,
                           landmarks=cfg["io"]["landmarks"])
    if not ext.complete:
        text = (f"features: {ext.summary['shards_done']} of {ext.summary['num_shards']} shards finished in "
                f"{ext.cache}; run the remaining shards, then rerun this command without --shard-index "
                "to compute the report")
        return {"text": text, "complete": False, "features": ext.summary}
    fs = ext.features
    rule = ProjectionRule(ev["projection"], cfg["pca"], model)
    all_keys = [it.key for it in plan.items]
    results, roc_curves, cmc_curves = [], [], []
    for variant in variants:
        name, tokens = variant.name, variant.tokens
        feats = variant.features(fs, all_keys, ev["view_fallback"], yaw_model)
        res = plan.evaluate(feats, rule)
        rocs = res.pop("_rocs", None) or ([res.pop("_roc")] if "_roc" in res else [])
        res.pop("_roc", None)
        roc_curves.append((name, rocs))
        ide = res.get("identification")
        if ide and ide.get("cmc"):
            cmc_curves.append((name, ide["cmc"]))
        results.append({"name": name, "views": list(tokens), **variant.record(),
                        **(feats.yaw_summary() if isinstance(feats, CrossPoseFeatures) else {}),
                        "pooling": feats.pooled.summary(),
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
        "yaw_model": ({"path": cfg["io"]["yaw_model"], **{k: yaw_model.config.get(k) for k in
                       ("n_views", "train_mean_abs_error", "manifest")}} if yaw_model else None),
        "embedder": {**embedder_versions(cfg["embed"]), "config": cfg["embed"]},
        "features": {**ext.summary, "rows": len(fs.keys), "views": fs.view_counts(),
                     "render_dirs": renders},
        "pooling": "per image: element-wise mean of the variant's views; templates: mean over the frames "
                   "of each MEDIA_ID, then mean over media; then projection and similarity",
        "variants": results, "files": files, "seconds": round(time.time() - t0, 2),
    }
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "report.json", json.dumps(jsonable(report), indent=1) + "\n")
    atomic_write_text(out / "report.md", table)
    text = table + "\n" + f"features: {ext.summary['text']}\nreport: {out / 'report.json'}"
    return {"text": text, "complete": True, "report": jsonable(report), "table": table, "files": files}



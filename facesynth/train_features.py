"""``facesynth train-features``: embed a training manifest (real images and/or its renders),
pool each image's views, fit PCA (+ optional whitening), optionally an identity-supervised map
(``pca.supervised``: every selected view of every photo a sample of the manifest's ``subject``),
signed power normalization + L2 (`projection.Projection`) and save ``<out>/projection.npz`` with the config that produced it
(``evaluate.projection: model`` uses it), optionally a yaw model learned from the training renders
(``train.yaw_model``: ``<out>/yaw_model.npz``, `yaw_model.YawModel`, evaluate's ``io.yaw_model``),
and ``<out>/train_report.json``."""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from . import __version__
from .config import Field
from .embed import EMBED_SCHEMA
from .errors import ConfigError
from .features import LANDMARKS_FIELD, RENDERS_FIELD, embedder_versions, extract_features, render_dirs
from .io import atomic_write_text
from .manifest import Item, read_manifest
from .pooling import ALIGNED, REAL, FeatureSet, parse_views, view_matches
from .projection import PCA_SCHEMA, PcaSettings, fit_projection
from .render.outputs import read_render_index
from .report import jsonable
from .yaw_model import YawModel


SCHEMA = {
    "io": {
        "manifest": Field(None, str, "training manifest (CSV/TSV, plain list or IJB-A CSV)", required=True),
        "root": Field(None, str, "folder relative manifest paths resolve against (default: the manifest's)",
                      nullable=True),
        "landmarks": LANDMARKS_FIELD,
        "renders": RENDERS_FIELD,
        "out": Field(None, str, "output folder (projection.npz, train_report.json, feature cache)",
                     required=True),
        "cache": Field(None, str, "feature cache folder (default: <out>/features)", nullable=True),
    },
    **EMBED_SCHEMA,
    "train": {
        "views": Field("real", str, "views pooled per training image (element-wise mean), e.g. real, "
                       "real+aligned, real+renders, renders; with pca.supervised each selected view is a "
                       "sample of its subject instead"),
        "yaw_model": Field(False, bool, "also fit a yaw model on every rendered view of the training images "
                           "(their |yaw| is the render's target): <out>/yaw_model.npz, evaluate's io.yaw_model, "
                           "reads the pose of photos without a recorded pose for match: cross variants "
                           "(needs io.renders)"),
    },
    **PCA_SCHEMA,
}


def run(cfg: dict, progress: bool = True) -> dict:
    """``facesynth train-features``: fit and save ``<out>/projection.npz``; returns a summary."""
    t0 = time.time()
    io_cfg = cfg["io"]
    out = Path(io_cfg["out"])
    tokens = parse_views(cfg["train"]["views"])
    items = read_manifest(io_cfg["manifest"], io_cfg["root"])
    if not items:
        raise ConfigError(f"io.manifest {io_cfg['manifest']}: no items")
    renders = render_dirs(io_cfg["renders"])
    if renders:
        read_render_index(renders)  # fail early on a bad render folder
    want_yaw = bool(cfg["train"]["yaw_model"])
    if want_yaw and not renders:
        raise ConfigError("train.yaw_model learns from rendered views: set io.renders")
    ext = extract_features(items, cfg["embed"], io_cfg["cache"] or out / "features", cfg.get("run"),
                           views=tokens + (("renders",) if want_yaw else ()), render_dirs=renders,
                           progress=progress, landmarks=io_cfg["landmarks"])
    if not ext.complete:
        return {"text": f"features: {ext.summary['shards_done']} of {ext.summary['num_shards']} shards "
                        f"finished in {ext.cache}; rerun without --shard-index once all are done to fit",
                "complete": False, "features": ext.summary}
    pca = cfg["pca"]
    settings = PcaSettings.from_config(pca)
    meta = {"embed": cfg["embed"], "views": list(tokens), "manifest": str(io_cfg["manifest"]),
            "renders": renders, "versions": embedder_versions(cfg["embed"]), "pca_section": pca,
            "facesynth": __version__}
    pooled = ext.features.pool(tokens, [it.key for it in items], fallback=True)
    if settings.supervised == "none":
        X, labels, samples = pooled.X[pooled.ok], None, None
    else:  # every selected view of every photo is a sample of the photo's subject
        X, labels, samples = training_samples(ext.features, tokens, items)
        meta["samples"] = samples
    proj = fit_projection(X, settings, meta, labels)
    path = proj.save(out / "projection.npz")
    ev = proj.explained_variance
    ratio = float(ev.sum() / max(np.var(X, axis=0, ddof=1).sum(), 1e-12)) if pca["enabled"] and len(X) > 1 else 1.0
    report = {"projection": str(path), "n_items": len(items), "n_train": len(X), "samples": samples,
              "missing": int((~pooled.ok).sum()), "fallback": int(pooled.fallback.sum()),
              "in_dim": proj.in_dim, "out_dim": proj.out_dim, "explained_variance_ratio": ratio,
              "features": ext.summary, "config": meta, "seconds": round(time.time() - t0, 2)}
    if want_yaw:
        yaw = fit_yaw_model(ext.features, items, {k: meta[k] for k in ("embed", "manifest", "renders", "versions")})
        report["yaw_model"] = {"path": str(yaw.save(out / "yaw_model.npz")), **yaw.config}
    atomic_write_text(out / "train_report.json", json.dumps(jsonable(report), indent=1) + "\n")
    learned = (f"{settings.supervised} (shrink {settings.shrink}) from {samples['photos']} photos and "
               f"{samples['rendered_views']} rendered views of {samples['identities']} identities "
               f"({samples['identities_used']} with two or more samples)" if samples else f"{len(X)} images")
    text = (f"projection: {proj.in_dim} -> {proj.out_dim} dims (PCA {'on' if pca['enabled'] else 'off'}, "
            f"whiten {pca['whiten']}, power {pca['power_alpha']}) from {learned} "
            f"({report['missing']} without features) -> {path}\n")
    if want_yaw:
        y = report["yaw_model"]
        text += (f"yaw model: from {y['n_views']} rendered views (|yaw| {', '.join(y['views_by_yaw'])}), mean "
                 f"error on them {y['train_mean_abs_error']:.1f} degrees -> {y['path']}\n")
    text += f"features: {ext.summary['text']}"
    return {"text": text, "complete": True, **jsonable(report)}


def fit_yaw_model(fs: FeatureSet, items: Sequence[Item], config: dict) -> YawModel:
    """`YawModel` fitted on the rendered views of `items` (rows other than real and aligned with
    a known yaw: the render's target)."""
    keys = {it.key for it in items}
    rows = [i for i, (k, v) in enumerate(zip(fs.keys.tolist(), fs.views.tolist()))
            if k in keys and v not in (REAL, ALIGNED) and fs.yaws is not None and np.isfinite(fs.yaws[i])]
    if not rows:
        raise ConfigError("train.yaw_model: the training images have no rendered views with a known yaw "
                          "(check io.renders)")
    return YawModel.fit(fs.X[rows], fs.yaws[rows], config=config)


def training_samples(fs: FeatureSet, tokens: Sequence[str], items: Sequence[Item]) -> tuple[np.ndarray, np.ndarray, dict]:
    """The rows of `fs` whose view `tokens` select, as samples of their item's subject.

    Returns:
        ((S, D) float64 features, (S,) subject labels, counts: photos, rendered_views, identities,
        identities_used (with >= 2 samples)).
    """
    subject = {it.key: it.subject for it in items}
    rows = [i for i, (k, v) in enumerate(zip(fs.keys.tolist(), fs.views.tolist()))
            if k in subject and view_matches(v, tokens)]
    labels = np.array([subject[fs.keys[i]] for i in rows], dtype=str)
    views = fs.views[rows].astype(str)
    _, counts = np.unique(labels, return_counts=True)
    samples = {"photos": int((views == REAL).sum()), "rendered_views": int((views != REAL).sum()),
               "identities": len(counts), "identities_used": int((counts >= 2).sum())}
    return fs.X[rows].astype(np.float64), labels, samples

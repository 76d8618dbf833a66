"""``facesynth train-features``: embed a training manifest (real images and/or its renders),
pool each image's views, fit PCA (+ optional whitening) + signed power normalization + L2
(`projection.Projection`) and save ``<out>/projection.npz`` with the config that produced it
(``evaluate.projection: model`` uses it), and ``<out>/train_report.json``."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from . import __version__
from .config import Field
from .embed import EMBED_SCHEMA
from .errors import ConfigError
from .features import LANDMARKS_FIELD, RENDERS_FIELD, embedder_versions, extract_features, render_dirs
from .io import atomic_write_text
from .manifest import read_manifest
from .pooling import parse_views
from .projection import PCA_SCHEMA, PcaSettings, fit_projection
from .render.outputs import read_render_index
from .report import jsonable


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
                       "real+aligned, real+renders, renders"),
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
    ext = extract_features(items, cfg["embed"], io_cfg["cache"] or out / "features", cfg.get("run"),
                           views=tokens, render_dirs=renders, progress=progress,
                           landmarks=io_cfg["landmarks"])
    if not ext.complete:
        return {"text": f"features: {ext.summary['shards_done']} of {ext.summary['num_shards']} shards "
                        f"finished in {ext.cache}; rerun without --shard-index once all are done to fit",
                "complete": False, "features": ext.summary}
    pooled = ext.features.pool(tokens, [it.key for it in items], fallback=True)
    X = pooled.X[pooled.ok]
    pca = cfg["pca"]
    meta = {"embed": cfg["embed"], "views": list(tokens), "manifest": str(io_cfg["manifest"]),
            "renders": renders, "versions": embedder_versions(cfg["embed"]), "pca_section": pca,
            "facesynth": __version__}
    proj = fit_projection(X, PcaSettings.from_config(pca), meta)
    path = proj.save(out / "projection.npz")
    ev = proj.explained_variance
    ratio = float(ev.sum() / max(np.var(X, axis=0, ddof=1).sum(), 1e-12)) if pca["enabled"] and len(X) > 1 else 1.0
    report = {"projection": str(path), "n_items": len(items), "n_train": len(X),
              "missing": int((~pooled.ok).sum()), "fallback": int(pooled.fallback.sum()),
              "in_dim": proj.in_dim, "out_dim": proj.out_dim, "explained_variance_ratio": ratio,
              "features": ext.summary, "config": meta, "seconds": round(time.time() - t0, 2)}
    atomic_write_text(out / "train_report.json", json.dumps(jsonable(report), indent=1) + "\n")
    text = (f"projection: {proj.in_dim} -> {proj.out_dim} dims (PCA {'on' if pca['enabled'] else 'off'}, "
            f"whiten {pca['whiten']}, power {pca['power_alpha']}) from {len(X)} images "
            f"({report['missing']} without features) -> {path}\nfeatures: {ext.summary['text']}")
    return {"text": text, "complete": True, **jsonable(report)}



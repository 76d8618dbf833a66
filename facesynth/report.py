"""The evaluation report: one table row per pooling variant (`summary_row`, `markdown_table`,
shaped like the paper's Table II/III), the ROC and CMC plots of every variant, and report values
made JSON-able."""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

from . import metrics as M
from .io import atomic_write_bytes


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


def _pyplot():
    """matplotlib's pyplot on the file-only backend; imported here, not at the top, because it is
    heavy and only the plots need it (every command's CLI start imports this module)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _mean_roc(rocs: list[M.Roc], grid: np.ndarray) -> np.ndarray:
    """TAR at each grid FAR (best TAR with FAR <= grid value), averaged over splits."""
    tars = []
    for roc in rocs:
        idx = np.searchsorted(roc.far, grid, side="right") - 1
        tars.append(roc.tar[np.clip(idx, 0, len(roc.tar) - 1)])
    return np.mean(tars, axis=0)


def plot_roc(path: Path, curves: list[tuple[str, list[M.Roc]]], title: str) -> Path | None:
    """ROC of every variant in one PNG, log-scale FAR axis from 1/N_impostor to 1."""
    plt = _pyplot()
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
    plt = _pyplot()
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
    b = io.BytesIO()
    fig.savefig(b, format="png")
    return b.getvalue()


def jsonable(x):
    """Recursively replace NaN/inf by None and numpy scalars by Python numbers."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items() if not str(k).startswith("_")}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x



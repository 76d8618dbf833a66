"""View and template pooling (paper Sec. V-B).

A *view spec* such as ``real+aligned`` or ``renders`` selects rows per image, pooled by
element-wise mean (`FeatureSet.pool`). Tokens: ``real`` (the input image), ``aligned`` (the
in-plane aligned view), ``renders`` (every rendered pose, i.e. all views but real and aligned),
``all``, or an fnmatch pattern over view names (``*y40*``). Templates (IJB-A) are *flattened*
by `pool_templates`: mean over the frames of each video (rows sharing MEDIA_ID), then mean over
the template's media.
"""

from __future__ import annotations

import fnmatch
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .errors import ConfigError
from .render.outputs import VIEW_ALIGNED

REAL = "real"
ALIGNED = VIEW_ALIGNED
SPECIAL_TOKENS = ("real", "aligned", "renders", "all")


def parse_views(spec: str | Sequence[str]) -> tuple[str, ...]:
    """``"real+aligned"`` or ``["real", "aligned"]`` -> ("real", "aligned"); validated."""
    tokens = spec.split("+") if isinstance(spec, str) else list(spec)
    tokens = tuple(t.strip() for t in tokens if str(t).strip())
    if not tokens:
        raise ConfigError(f"empty view spec {spec!r} (use e.g. real, real+aligned, renders)")
    return tokens


def view_matches(view: str, tokens: Sequence[str]) -> bool:
    """Whether a row of view name `view` belongs to the spec `tokens`."""
    for t in tokens:
        if t == "all" or t == view:
            return True
        if t == "renders" and view not in (REAL, ALIGNED):
            return True
        if t not in SPECIAL_TOKENS and fnmatch.fnmatchcase(view, t):
            return True
    return False


def needs_renders(tokens: Sequence[str]) -> bool:
    return any(t != REAL for t in tokens)


@dataclass
class FeatureSet:
    """Rows of (key, view) features: keys (R,), views (R,), X (R, D) float32, faces (R,) (how
    the face was found), yaws (R,) float32 |yaw| in degrees the view shows (NaN: unknown)."""

    keys: np.ndarray
    views: np.ndarray
    X: np.ndarray
    faces: np.ndarray | None = None
    yaws: np.ndarray | None = None

    @property
    def dim(self) -> int:
        return int(self.X.shape[1]) if self.X.ndim == 2 else 0

    def renders_within(self, max_yaw: float | None) -> "FeatureSet":
        """These rows without the rendered views turned more than `max_yaw` degrees from frontal
        (their target |yaw|); the photo's own views (real, aligned) are kept whatever its pose.
        None: every row."""
        if max_yaw is None:
            return self
        if self.yaws is None:
            raise ConfigError("max_yaw needs the pose of each rendered view: this feature cache records none "
                              "(re-extract it)")
        keep = np.isin(self.views, (REAL, ALIGNED)) | (self.yaws <= float(max_yaw))
        return FeatureSet(self.keys[keep], self.views[keep], self.X[keep],
                          None if self.faces is None else self.faces[keep], self.yaws[keep])

    def view_counts(self) -> dict[str, int]:
        u, c = np.unique(self.views, return_counts=True)
        return {str(a): int(b) for a, b in zip(u, c)}

    def pool(self, tokens: Sequence[str], keys: Sequence[str], fallback: bool = True) -> Pooled:
        """Element-wise mean of each key's rows whose view matches `tokens`.

        Args:
            tokens: parsed view spec (`parse_views`).
            keys: the keys wanted, in output order.
            fallback: a key with none of the wanted views takes the mean of all its rows (e.g.
                ``renders`` for an image whose pose fit failed falls back to its real view);
                otherwise it is missing.
        Returns:
            Pooled with X (K, D) (zeros where missing), ok (K,), n_views (K,), fallback (K,).
        """
        keys = np.asarray(list(keys), dtype=str)
        k = len(keys)
        d = self.dim
        uv, vinv = np.unique(self.views, return_inverse=True)
        vmask = np.array([view_matches(str(v), tokens) for v in uv], bool)[vinv] if len(uv) else np.zeros(0, bool)
        # map each row's key to its position in `keys` (-1: not wanted)
        order = np.argsort(keys, kind="stable")
        pos = np.searchsorted(keys[order], self.keys)
        pos = np.clip(pos, 0, max(k - 1, 0))
        hit = (keys[order][pos] == self.keys) if k else np.zeros(len(self.keys), bool)
        row_key = np.where(hit, order[pos] if k else 0, -1)

        def mean_rows(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            m = mask & (row_key >= 0)
            sums = np.zeros((k, d), np.float64)
            np.add.at(sums, row_key[m], self.X[m].astype(np.float64))
            cnt = np.bincount(row_key[m], minlength=k)
            return sums, cnt

        sums, cnt = mean_rows(vmask)
        used_fallback = np.zeros(k, bool)
        if fallback and np.any(cnt == 0):
            s_all, c_all = mean_rows(np.ones(len(self.keys), bool))
            fb = (cnt == 0) & (c_all > 0)
            sums[fb], cnt[fb], used_fallback = s_all[fb], c_all[fb], fb
        ok = cnt > 0
        X = np.zeros((k, d), np.float32)
        X[ok] = (sums[ok] / cnt[ok, None]).astype(np.float32)
        return Pooled(list(keys), X, ok, cnt.astype(int), used_fallback)


@dataclass
class Pooled:
    """Per-key pooled features (see `FeatureSet.pool`)."""

    keys: list
    X: np.ndarray
    ok: np.ndarray
    n_views: np.ndarray
    fallback: np.ndarray

    def summary(self) -> dict:
        ok = self.ok
        return {"images": len(self.keys), "missing": int((~ok).sum()), "fallback": int(self.fallback.sum()),
                "mean_views": float(self.n_views[ok].mean()) if ok.any() else 0.0}


def pool_templates(X: np.ndarray, template_ids: Sequence, media_ids: Sequence | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Flatten templates: video pooling (mean over rows of one media) then media pooling.

    Args:
        X: (N, D) features, one row per (template, image) membership.
        template_ids: (N,) template of each row.
        media_ids: (N,) media (video or still) of each row; None: every row its own media.
    Returns:
        (template ids (T,) sorted as strings, (T, D) float64 pooled features).
    """
    X = np.asarray(X, dtype=np.float64)
    t = np.asarray([str(v) for v in template_ids])
    if media_ids is None:
        m = np.arange(len(t)).astype(str)
    else:
        m = np.asarray([str(v) for v in media_ids])
    tids, tinv = np.unique(t, return_inverse=True)
    mids, mcode = np.unique(m, return_inverse=True)
    # media groups are (template, media) pairs: a video in two templates is pooled per template
    pair = tinv.astype(np.int64) * max(len(mids), 1) + mcode
    _, first, minv = np.unique(pair, return_index=True, return_inverse=True)
    msum = np.zeros((len(first), X.shape[1]))
    np.add.at(msum, minv, X)
    mmean = msum / np.bincount(minv, minlength=len(first))[:, None]
    mt = tinv[first]  # template of each media group
    tsum = np.zeros((len(tids), X.shape[1]))
    np.add.at(tsum, mt, mmean)
    return tids, tsum / np.bincount(mt, minlength=len(tids))[:, None]


@dataclass
class PoseGroups:
    """Each key's views grouped by the pose they show, for pose-matched comparison
    (`pose_groups`): rows ``start[i]:start[i + 1]`` of `yaw` / `X` are key i's groups.

    Attributes:
        keys: (K,) keys. start: (K + 1,) offsets. yaw: (G,) |yaw| in degrees of each group.
        X: (G, D) float32 mean raw feature of each group. ok: (K,) the key has a group.
        fallback: (K,) the key had none of the selected views and used all of its views.
    """

    keys: list
    start: np.ndarray
    yaw: np.ndarray
    X: np.ndarray
    ok: np.ndarray
    fallback: np.ndarray

    def groups(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """((n,) yaws, (n, D) features) of key i."""
        a, b = self.start[i], self.start[i + 1]
        return self.yaw[a:b], self.X[a:b]

    def summary(self) -> dict:
        n = np.diff(self.start)
        return {"images": len(self.keys), "missing": int((~self.ok).sum()), "fallback": int(self.fallback.sum()),
                "mean_poses": float(n[self.ok].mean()) if self.ok.any() else 0.0}


def pose_groups(fs: FeatureSet, tokens: Sequence[str], keys: Sequence[str], fallback: bool = True,
                rendered_only: bool = False) -> PoseGroups:
    """Group each key's views of the spec `tokens` by pose: the real image and the aligned view
    show the photo's own pose (one group at its |yaw|, 0 when unknown), each rendered pose is
    a group (its shapes averaged). `fallback` as in `FeatureSet.pool`; `rendered_only`: the
    rendered poses alone (no real or aligned view, no fallback)."""
    keys = list(keys)
    where = {k: i for i, k in enumerate(keys)}
    yaws = fs.yaws if fs.yaws is not None else np.full(len(fs.keys), np.nan, np.float32)
    want = np.array([view_matches(str(v), tokens) and not (rendered_only and v in (REAL, ALIGNED))
                     for v in fs.views], bool) if len(fs.views) else np.zeros(0, bool)
    fallback = fallback and not rendered_only
    rows: dict[int, list[int]] = {}
    for r, k in enumerate(fs.keys.tolist()):
        i = where.get(k)
        if i is not None:
            rows.setdefault(i, []).append(r)
    start, gy, gx = [0], [], []
    ok = np.zeros(len(keys), bool)
    used_fallback = np.zeros(len(keys), bool)
    for i in range(len(keys)):
        rs = rows.get(i, [])
        sel = [r for r in rs if want[r]]
        if not sel and fallback and rs:
            sel, used_fallback[i] = rs, True
        by_pose: dict[float, list[int]] = {}
        for r in sel:
            y = float(yaws[r])
            # the photo's own views share its pose; rendered poses are their target
            y = 0.0 if not np.isfinite(y) else round(y, 1)
            by_pose.setdefault(y, []).append(r)
        for y in sorted(by_pose):
            gy.append(y)
            gx.append(fs.X[by_pose[y]].astype(np.float64).mean(0))
        ok[i] = bool(by_pose)
        start.append(len(gy))
    X = np.array(gx, np.float32).reshape(len(gy), fs.dim)
    return PoseGroups(keys, np.array(start, np.int64), np.array(gy, np.float64), X, ok, used_fallback)


def own_pose_tokens(tokens: Sequence[str]) -> tuple[str, ...]:
    """The views of the spec `tokens` that show the photo's own pose: real and/or aligned."""
    return tuple(v for v in (REAL, ALIGNED) if view_matches(v, tokens))


def photo_yaws(fs: FeatureSet, keys: Sequence[str], predict=None) -> tuple[np.ndarray, np.ndarray]:
    """Each key's |yaw| in degrees: the one its real row records (the landmarks' pose, else the
    render's fit), else `predict` (a function (N, D) raw features -> (N,) degrees, e.g.
    `yaw_model.YawModel.predict`) of its real row, else NaN.

    Returns:
        ((K,) float64 yaws, (K,) str source of each: recorded, model or unknown).
    """
    keys = list(keys)
    where = {k: i for i, k in enumerate(keys)}
    yaw = np.full(len(keys), np.nan)
    row = np.full(len(keys), -1)
    for r in np.flatnonzero(fs.views == REAL):
        i = where.get(str(fs.keys[r]))
        if i is not None:
            row[i] = r
            if fs.yaws is not None:
                yaw[i] = float(fs.yaws[r])
    source = np.where(np.isfinite(yaw), "recorded", "unknown").astype(object)
    todo = ~np.isfinite(yaw) & (row >= 0)
    if predict is not None and todo.any():
        yaw[todo] = predict(fs.X[row[todo]])
        source[todo] = "model"
    return yaw, source.astype(str)

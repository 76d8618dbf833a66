"""A photo's |yaw| read from its embedding, learned from rendered views (`YawModel`).

Every rendered view shows a known pose (its target yaw), so a training set's renders label the
embedding with pose for free: a ridge regression from the L2-normalized feature to |yaw| is
fitted on them (``facesynth train-features --set train.yaw_model=true`` writes
``<out>/yaw_model.npz``). ``evaluate`` uses it (``io.yaw_model``) for the cross-pose comparison
(`scoring.CrossPoseFeatures`) of photos whose pose the landmarks do not give — typically the
profiles the landmarks gate refused. Saved as a small npz without pickle, refused when the
embedder differs (`check_trained_embedder`).
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import ConfigError
from .io import atomic_write_bytes

FORMAT = "facesynth-yaw-model-v1"
RIDGE = 1e-2  # chosen on LFW View 1 DevTrain renders (1e-2 / 1 / 10 measured; UMIST moved least at 1e-2)
MAX_YAW = 90.0


def check_trained_embedder(trained: dict | None, embed_cfg: dict, path: str | os.PathLike, what: str) -> None:
    """Refuse a model trained with other embedder settings than this run's `embed_cfg`."""
    trained = trained or {}
    for k in ("embedder", "onnx_model"):
        if trained.get(k) != embed_cfg.get(k):
            raise ConfigError(f"{what} {path} was trained with embed.{k} = {trained.get(k)!r} but this run "
                              f"uses {embed_cfg.get(k)!r}")


@dataclass
class YawModel:
    """|yaw| in degrees ~ clip(l2(x) @ coef + bias, 0, 90).

    Attributes:
        coef: (D,) weights on the L2-normalized feature. bias: degrees.
        config: how it was trained (embed section, counts, training error), JSON-able.
    """

    coef: np.ndarray
    bias: float
    config: dict = field(default_factory=dict)

    @property
    def dim(self) -> int:
        return int(self.coef.shape[0])

    @classmethod
    def fit(cls, X: np.ndarray, yaw: np.ndarray, ridge: float = RIDGE, config: dict | None = None) -> YawModel:
        """Ridge regression of |yaw| (N,) degrees on features X (N, D) (L2-normalized here)."""
        X = np.asarray(X, np.float64)
        yaw = np.abs(np.asarray(yaw, np.float64))
        if X.ndim != 2 or len(X) != len(yaw):
            raise ConfigError(f"yaw model: {len(yaw)} yaws for features of shape {X.shape}")
        if len(X) < 2 or np.ptp(yaw) == 0:
            raise ConfigError(f"yaw model: needs rendered views of at least two poses, got {len(X)} views of "
                              f"{len(np.unique(yaw))} pose(s)")
        Z = np.c_[_l2(X), np.ones(len(X))]
        reg = ridge * np.eye(Z.shape[1])
        reg[-1, -1] = 0.0  # the bias is not shrunk
        w = np.linalg.solve(Z.T @ Z + reg, Z.T @ yaw)
        model = cls(w[:-1], float(w[-1]), {})
        err = np.abs(model.predict(X) - yaw)
        poses = {f"{y:g}": int(n) for y, n in zip(*np.unique(np.round(yaw, 1), return_counts=True))}
        model.config = {**(config or {}), "ridge": ridge, "n_views": int(len(X)), "views_by_yaw": poses,
                        "train_mean_abs_error": float(err.mean())}
        return model

    def predict(self, X: np.ndarray) -> np.ndarray:
        """(N, D) raw features -> (N,) |yaw| in degrees, within [0, 90]."""
        X = np.atleast_2d(np.asarray(X, np.float64))
        if X.shape[1] != self.dim:
            raise ConfigError(f"features have {X.shape[1]} dimensions but the yaw model expects {self.dim} "
                              "(trained with another embedder?)")
        return np.clip(_l2(X) @ self.coef + self.bias, 0.0, MAX_YAW)

    def save(self, path: str | os.PathLike) -> Path:
        buf = io.BytesIO()
        np.savez(buf, coef=self.coef, bias=np.array(self.bias), format=np.array(FORMAT),
                 config=np.array(json.dumps(self.config, sort_keys=True, default=str)))
        return atomic_write_bytes(Path(path), buf.getvalue())

    @classmethod
    def load(cls, path: str | os.PathLike, embed_cfg: dict | None = None) -> YawModel:
        """Read a saved model; with `embed_cfg`, refuse one trained with another embedder."""
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z.get("format", "")) != FORMAT:
                    raise ConfigError(f"{path}: not a facesynth yaw model (train-features --set train.yaw_model=true)")
                model = cls(np.asarray(z["coef"], np.float64), float(z["bias"]), json.loads(str(z["config"])))
        except (OSError, ValueError, KeyError) as e:
            raise ConfigError(f"{path}: cannot read the yaw model ({e})") from None
        if embed_cfg is not None:
            check_trained_embedder(model.config.get("embed"), embed_cfg, path, "io.yaw_model")
        return model


def _l2(X: np.ndarray) -> np.ndarray:
    return X / np.maximum(np.linalg.norm(X, axis=1, keepdims=True), 1e-12)

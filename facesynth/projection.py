"""The projection of pooled features before scoring: PCA fitted on training features
(optionally whitened), optionally an identity-supervised linear map learned with subject labels
(`within_class_map`: within-class covariance normalization or LDA, where every training photo and
each of its rendered views is a sample of its subject, so the map learns to discount the pose
variation the renders synthesize), signed power normalization ``sign(x)|x|^alpha`` and L2
normalization (`Projection`), configured by the ``pca`` section of train-features and evaluate
and saved as a small npz without pickle. PCA is affine, so pooling raw features and then projecting equals
projecting and then pooling before the power step: facesynth pools raw features and projects
the pooled vector.
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import Field, settings_class
from .errors import ConfigError
from .io import atomic_write_bytes


SUPERVISED = ("none", "wccn", "lda")


def _positive(v):
    return None if v is None or v >= 1 else "must be >= 1"


PCA_SCHEMA = {
    "pca": {
        "enabled": Field(True, bool, "fit PCA on the training features (false: only power normalization + L2)"),
        "dims": Field(None, int, "PCA dimensions kept (null: all with non-zero variance)", nullable=True,
                      check=_positive),
        "whiten": Field(False, bool, "divide each PCA axis by its standard deviation"),
        "power_alpha": Field(0.5, float, "signed power normalization sign(x)|x|^alpha after PCA (1 = off)",
                             check=lambda v: None if 0 < v <= 1 else "must be in (0, 1]"),
        "supervised": Field("none", str, "identity-supervised map after PCA, learned from every training photo "
                            "and its rendered views as samples of its subject (train-features: the manifest's "
                            "subject column): wccn = within-class covariance normalization; lda = wccn, then "
                            "the between-class axes (supervised_dims kept); none",
                            choices=SUPERVISED),
        "shrink": Field(0.5, float, "wccn / lda: the within-class covariance is shrunk this far towards a "
                        "multiple of the identity before it is inverted (1: no normalization)",
                        check=lambda v: None if 0 <= v <= 1 else "must be in [0, 1]"),
        "supervised_dims": Field(None, int, "lda: between-class axes kept (null: all)", nullable=True,
                                 check=_positive),
    }
}


PcaSettings = settings_class("pca", PCA_SCHEMA["pca"])


def signed_power(x: np.ndarray, alpha: float) -> np.ndarray:
    """``sign(x) * |x| ** alpha`` element-wise (alpha = 1: identity)."""
    return np.sign(x) * np.abs(x) ** alpha


@dataclass
class Projection:
    """x -> L2(signed_power((x - mean) @ components.T * scale, alpha)).

    Attributes:
        mean: (D,) training mean (zeros when PCA is off).
        components: (K, D) principal axes as rows, by decreasing variance (identity when off).
        scale: (K,) 1/sqrt(variance) when whitened, else ones.
        explained_variance: (K,) variance along each axis on the training set.
        alpha: power normalization exponent.
        config: the settings that produced it (JSON-able), plus training counts.
    """

    mean: np.ndarray
    components: np.ndarray
    scale: np.ndarray
    explained_variance: np.ndarray
    alpha: float  # fit() and load() always give it (no second copy of the pca section's default here)
    config: dict = field(default_factory=dict)

    @property
    def in_dim(self) -> int:
        return int(self.components.shape[1])

    @property
    def out_dim(self) -> int:
        return int(self.components.shape[0])

    @classmethod
    def fit(cls, X: np.ndarray, pca: bool = True, dims: int | None = None, whiten: bool = False,
            alpha: float = 0.5, config: dict | None = None, eps: float = 1e-10,
            labels: np.ndarray | None = None, supervised: str = "none", shrink: float = 0.5,
            supervised_dims: int | None = None) -> Projection:
        """Fit on training features X (N, D).

        `dims` None keeps every axis with non-negligible variance (at most min(D, N - 1)).
        Axis signs are fixed (largest-magnitude loading positive) so fits are reproducible.
        """
        X = np.asarray(X, dtype=np.float64)
        n, d = X.shape
        if supervised != "none":
            base = cls.fit(X, pca, dims, whiten, alpha, config, eps)
            W = within_class_map(base.linear(X), labels, supervised, shrink, supervised_dims)
            comps = W @ (base.components * base.scale[:, None])
            Y = (X - base.mean) @ comps.T
            cfg = {**base.config, "supervised": supervised, "shrink": shrink, "supervised_dims": supervised_dims}
            return cls(base.mean, comps, np.ones(len(comps)), Y.var(axis=0, ddof=1), alpha, cfg)
        cfg = dict(config or {})
        cfg.update({"pca": pca, "dims": dims, "whiten": whiten, "alpha": alpha, "n_train": int(n)})
        if not pca:
            return cls(np.zeros(d), np.eye(d), np.ones(d), X.var(axis=0) if n else np.ones(d), alpha, cfg)
        if n < 2:
            raise ConfigError(f"PCA needs at least 2 training features, got {n}")
        mean = X.mean(axis=0)
        Xc = X - mean
        cov = Xc.T @ Xc / (n - 1)
        w, V = np.linalg.eigh(cov)
        w, V = w[::-1], V[:, ::-1]
        keep = int(np.sum(w > eps * max(w[0], eps)))
        keep = min(keep, n - 1, d)
        if dims is not None:
            if dims < 1:
                raise ConfigError(f"PCA dims must be >= 1, got {dims}")
            keep = min(keep, int(dims))
        w, V = w[:keep], V[:, :keep]
        sign = np.sign(V[np.argmax(np.abs(V), axis=0), np.arange(keep)])
        V = V * np.where(sign == 0, 1.0, sign)
        scale = 1.0 / np.sqrt(w) if whiten else np.ones(keep)
        cfg["dims_kept"] = keep
        return cls(mean, V.T.copy(), scale, w, alpha, cfg)

    def linear(self, X: np.ndarray) -> np.ndarray:
        """(N, D) raw features -> (N, K) float64 after the linear part (before power and L2)."""
        X = np.atleast_2d(np.asarray(X, dtype=np.float64))
        if X.shape[1] != self.in_dim:
            raise ConfigError(f"features have {X.shape[1]} dimensions but the projection expects "
                              f"{self.in_dim} (trained with another embedder?)")
        return (X - self.mean) @ self.components.T * self.scale

    def project(self, X: np.ndarray) -> np.ndarray:
        """(N, D) raw features -> (N, K) float64 normalized features."""
        Y = signed_power(self.linear(X), self.alpha)
        n = np.linalg.norm(Y, axis=1, keepdims=True)
        return Y / np.maximum(n, 1e-12)

    def save(self, path: str | os.PathLike) -> Path:
        """Atomic npz without pickle: arrays plus the config as a JSON string."""
        buf = io.BytesIO()
        np.savez(buf, mean=self.mean, components=self.components, scale=self.scale,
                 explained_variance=self.explained_variance, alpha=np.array(float(self.alpha)),
                 config=np.array(json.dumps(self.config, sort_keys=True, default=str)),
                 format=np.array("facesynth-projection-v1"))
        return atomic_write_bytes(Path(path), buf.getvalue())

    @classmethod
    def load(cls, path: str | os.PathLike) -> Projection:
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z.get("format", "")) != "facesynth-projection-v1":
                    raise ConfigError(f"{path}: not a facesynth projection file (train-features output)")
                return cls(z["mean"], z["components"], z["scale"], z["explained_variance"],
                           float(z["alpha"]), json.loads(str(z["config"])))
        except (OSError, ValueError, KeyError) as e:
            raise ConfigError(f"{path}: cannot read the projection ({e})") from None


def within_class_map(Y: np.ndarray, labels: np.ndarray | None, method: str, shrink: float,
                     dims: int | None = None) -> np.ndarray:
    """The identity-supervised linear map of training samples Y (N, K) with subject `labels` (N,).

    Sw is the within-class covariance (samples about their subject's mean, over subjects with
    >= 2 samples), shrunk: S = (1 - shrink) Sw / (tr Sw / K) + shrink I. ``wccn``: W = S^(-1/2),
    so directions in which a subject's samples vary (pose, when renders are samples) are scaled
    down relative to the rest. ``lda``: then rotated to the between-class axes of the normalized
    space, by decreasing between-class variance, `dims` kept.
    Returns:
        float64 (K', K).
    Raises:
        ConfigError when no subject has two samples.
    """
    if method not in SUPERVISED or method == "none":
        raise ConfigError(f"pca.supervised: expected wccn or lda, got {method!r}")
    if labels is None or len(labels) != len(Y):
        raise ConfigError(f"pca.supervised {method}: needs a subject label for every training sample")
    Y = np.asarray(Y, np.float64)
    _, inv = np.unique(np.asarray(labels).astype(str), return_inverse=True)
    counts = np.bincount(inv)
    means = np.zeros((len(counts), Y.shape[1]))
    np.add.at(means, inv, Y)
    means /= counts[:, None]
    multi = counts[inv] >= 2
    if not multi.any():
        raise ConfigError(f"pca.supervised {method}: no subject has two training samples (give the manifest a "
                          "subject column, several photos per subject, or renders)")
    D = Y[multi] - means[inv[multi]]
    k = Y.shape[1]
    Sw = D.T @ D / max(len(D) - int((counts >= 2).sum()), 1)
    S = (1.0 - shrink) * Sw / max(np.trace(Sw) / k, 1e-12) + shrink * np.eye(k)
    w, V = np.linalg.eigh(S)
    W = (V / np.sqrt(np.maximum(w, 1e-12))) @ V.T
    if method == "wccn":
        return W
    B = W @ (((means - Y.mean(0)) * counts[:, None]).T @ (means - Y.mean(0)) / len(Y)) @ W.T
    b, Q = np.linalg.eigh(B)
    Q = Q[:, ::-1]
    Q = Q * np.where(np.sign(Q[np.argmax(np.abs(Q), axis=0), np.arange(k)]) < 0, -1.0, 1.0)
    return (Q.T @ W)[: dims or k]


def fit_projection(X: np.ndarray, pca: PcaSettings, config: dict | None = None,
                   labels: np.ndarray | None = None) -> Projection:
    """`Projection.fit` on training features X (N, D) (and their subject `labels`, for a
    supervised map) as the ``pca`` section says."""
    return Projection.fit(X, pca=pca.enabled, dims=pca.dims, whiten=pca.whiten, alpha=pca.power_alpha, config=config,
                          labels=labels, supervised=pca.supervised, shrink=pca.shrink,
                          supervised_dims=pca.supervised_dims)

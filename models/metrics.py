"""Evaluation metrics of METHOD.md §2 [4.1–4.2].

- NMSE = Σ_j (y*_j − a*_j)² / Σ_j (y*_j − ȳ)², ȳ the mean of the *training* outputs
  (dimensionless; 1 means no better than predicting the training mean).
- NLPD = −(1/M) Σ_j log p(y*_j | x*_j, D) (nats; lower is better; depends on the units of y).
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from bucketfill.core.errors import InputError


class _Model(Protocol):
    train_y: np.ndarray | None

    def predict(self, X: Any) -> tuple[np.ndarray, np.ndarray]: ...

    def log_predictive_density(self, X: Any, y: Any) -> np.ndarray: ...


def _vector(value: Any, name: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be numeric: {exc}", field=name) from exc
    if arr.ndim != 1 or arr.size == 0:
        raise InputError(f"{name} must be a non-empty 1-D array, got shape {arr.shape}",
                         field=name)
    if not np.isfinite(arr).all():
        raise InputError(f"{name} has NaN or infinite values", field=name)
    return arr


def nmse(y_true: Any, y_pred: Any, train_mean: float) -> float:
    """Normalised mean squared error of predictions y_pred (m,) of y_true (m,)."""
    yt, yp = _vector(y_true, "y_true"), _vector(y_pred, "y_pred")
    if yt.shape != yp.shape:
        raise InputError(f"y_true has {yt.size} values, y_pred {yp.size}", field="y_pred")
    denom = float(np.sum((yt - float(train_mean)) ** 2))
    if denom == 0.0:
        raise InputError("NMSE is undefined: every y_true equals the training mean",
                         field="y_true")
    return float(np.sum((yt - yp) ** 2)) / denom


def nlpd(log_densities: Any) -> float:
    """Negative log predictive density: minus the mean of per-point log p(y* | x*, D)."""
    return -float(np.mean(_vector(log_densities, "log_densities")))


def evaluate(model: _Model, X: Any, y: Any) -> dict[str, float]:
    """{"nmse", "nlpd", "n"} of a fitted model on test data X (m, d), y (m,)."""
    if model.train_y is None:
        raise InputError("the model is not fitted")
    mean, _ = model.predict(X)
    lpd = model.log_predictive_density(X, y)
    return {"nmse": nmse(y, mean, float(np.mean(model.train_y))), "nlpd": nlpd(lpd),
            "n": int(np.asarray(y).shape[0])}

"""The soil-state encoder: PCA of depth maps (METHOD.md §1; the seed kept 2 components, 96 %).

Fitted by an SVD of the centred, flattened training maps (numpy). ``n_components`` fixes the
count k; ``explained_variance`` (a fraction in (0, 1]) picks the smallest k reaching it; with
neither, k = 2 (the seed's soil state). The fitted state is a few arrays plus a small JSON-ready
dict, so a model bundle stores it without pickle (``to_arrays``, ``meta``, ``from_arrays``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from bucketfill.core.errors import BundleError, InputError

KIND = "pca-depth-map"


class PCAEncoder:
    """PCA of depth maps (n, H, W) -> soil state (n, k).

    Attributes after :meth:`fit`: ``mean_`` (H*W,), ``components_`` (k, H*W) orthonormal rows,
    ``explained_variance_`` (k,) (m^2), ``explained_variance_ratio_`` (k,) (fractions of the
    total variance), ``total_explained_`` (their sum), ``map_shape`` (H, W).
    """

    def __init__(self, n_components: int | None = None,
                 explained_variance: float | None = None) -> None:
        if n_components is not None and explained_variance is not None:
            raise InputError("give n_components or explained_variance, not both",
                             field="n_components")
        if n_components is not None and (isinstance(n_components, bool)
                                         or not isinstance(n_components, int | np.integer)
                                         or n_components < 1):
            raise InputError(f"n_components must be a positive integer, got {n_components!r}",
                             field="n_components")
        if explained_variance is not None and not 0 < float(explained_variance) <= 1:
            raise InputError(f"explained_variance must be in (0, 1], got {explained_variance}",
                             field="explained_variance")
        self.n_components = None if n_components is None else int(n_components)
        self.explained_variance = (None if explained_variance is None
                                   else float(explained_variance))
        self.mean_: np.ndarray | None = None
        self.components_: np.ndarray | None = None
        self.explained_variance_: np.ndarray | None = None
        self.explained_variance_ratio_: np.ndarray | None = None
        self.map_shape: tuple[int, int] | None = None

    @property
    def k(self) -> int:
        """Number of components kept."""
        return 0 if self.components_ is None else len(self.components_)

    @property
    def total_explained_(self) -> float:
        """Fraction of the training variance the kept components explain."""
        if self.explained_variance_ratio_ is None:
            raise InputError("the encoder is not fitted", field="encoder")
        return float(self.explained_variance_ratio_.sum())

    @staticmethod
    def _maps(maps: object, shape: tuple[int, int] | None) -> np.ndarray:
        try:
            arr = np.asarray(maps, dtype=float)
        except (TypeError, ValueError) as exc:
            raise InputError(f"maps must be numeric: {exc}", field="maps") from exc
        if arr.ndim != 3:
            raise InputError(f"maps must be (n, H, W), got shape {arr.shape}", field="maps")
        if shape is not None and arr.shape[1:] != shape:
            raise InputError(f"maps must be {shape}, got {arr.shape[1:]}", field="maps")
        if not np.all(np.isfinite(arr)):
            raise InputError("maps must be finite", field="maps")
        return arr

    def fit(self, maps: object) -> PCAEncoder:
        """Fit on training maps (n, H, W) (m); needs n >= 2."""
        arr = self._maps(maps, None)
        n = len(arr)
        if n < 2:
            raise InputError(f"PCA needs at least 2 maps, got {n}", field="maps")
        x = arr.reshape(n, -1)
        mean = x.mean(axis=0)
        _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
        var = s**2 / (n - 1)
        total = float(var.sum())
        if total <= 0:
            raise InputError("the maps do not vary: nothing for PCA to explain", field="maps")
        ratio = var / total
        if self.n_components is not None:
            k = self.n_components
            if k > len(var):
                raise InputError(f"n_components={k} exceeds the {len(var)} available",
                                 field="n_components")
        elif self.explained_variance is not None:
            k = int(np.searchsorted(np.cumsum(ratio), self.explained_variance - 1e-12) + 1)
            k = min(k, len(var))
        else:
            k = min(2, len(var))
        comps = vt[:k].copy()
        # a deterministic sign: the largest-magnitude entry of each component is positive
        flip = np.sign(comps[np.arange(k), np.abs(comps).argmax(axis=1)])
        comps *= flip[:, None]
        self.mean_ = mean
        self.components_ = comps
        self.explained_variance_ = var[:k].copy()
        self.explained_variance_ratio_ = ratio[:k].copy()
        self.map_shape = (int(arr.shape[1]), int(arr.shape[2]))
        return self

    def _fitted(self) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
        if self.mean_ is None or self.components_ is None or self.map_shape is None:
            raise InputError("the encoder is not fitted", field="encoder")
        return self.mean_, self.components_, self.map_shape

    def transform(self, maps: object) -> np.ndarray:
        """Soil states (n, k) of maps (n, H, W)."""
        mean, comps, shape = self._fitted()
        arr = self._maps(maps, shape)
        return (arr.reshape(len(arr), -1) - mean) @ comps.T

    def inverse_transform(self, states: object) -> np.ndarray:
        """Maps (n, H, W) reconstructed from soil states (n, k)."""
        mean, comps, shape = self._fitted()
        s = np.asarray(states, dtype=float)
        if s.ndim != 2 or s.shape[1] != len(comps) or not np.all(np.isfinite(s)):
            raise InputError(f"states must be finite (n, {len(comps)}), got {s.shape}",
                             field="states")
        return (s @ comps + mean).reshape(len(s), *shape)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The fitted state as arrays (for safetensors)."""
        mean, comps, _ = self._fitted()
        assert self.explained_variance_ is not None and self.explained_variance_ratio_ is not None
        return {"mean": mean.copy(), "components": comps.copy(),
                "explained_variance": self.explained_variance_.copy(),
                "explained_variance_ratio": self.explained_variance_ratio_.copy()}

    def meta(self) -> dict[str, Any]:
        """JSON-ready description: kind, map shape, k, the requested count or fraction."""
        _, comps, shape = self._fitted()
        return {"kind": KIND, "map_shape": list(shape), "n_components": len(comps),
                "requested_components": self.n_components,
                "requested_explained_variance": self.explained_variance,
                "total_explained": self.total_explained_}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> PCAEncoder:
        """Rebuild a fitted encoder; raises BundleError when arrays and meta disagree."""
        try:
            if meta.get("kind") != KIND:
                raise BundleError(f"encoder kind {meta.get('kind')!r} is not {KIND!r}",
                                  field="kind")
            h, w = (int(v) for v in meta["map_shape"])
            mean = np.asarray(arrays["mean"], dtype=float)
            comps = np.asarray(arrays["components"], dtype=float)
            var = np.asarray(arrays["explained_variance"], dtype=float)
            ratio = np.asarray(arrays["explained_variance_ratio"], dtype=float)
        except (KeyError, TypeError, ValueError) as exc:
            raise BundleError(f"malformed encoder state: {exc}", field="encoder") from exc
        k = int(meta.get("n_components", len(comps)))
        if mean.shape != (h * w,) or comps.shape != (k, h * w) or var.shape != (k,) \
                or ratio.shape != (k,):
            raise BundleError("encoder arrays do not match their map shape and component count",
                              field="encoder")
        for a in (mean, comps, var, ratio):
            if not np.all(np.isfinite(a)):
                raise BundleError("encoder arrays hold non-finite values", field="encoder")
        enc = cls(n_components=k)
        enc.explained_variance = meta.get("requested_explained_variance")
        enc.n_components = meta.get("requested_components")
        enc.mean_, enc.components_ = mean, comps
        enc.explained_variance_, enc.explained_variance_ratio_ = var, ratio
        enc.map_shape = (h, w)
        return enc

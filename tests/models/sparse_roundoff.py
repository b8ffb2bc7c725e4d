"""The round-off scale of a sparse VHGPR's latent moments evaluated two ways (shared by the
sparse model's tests).

The variances cancel k** + kᵀWk with W = L^{-T}(S − I)L^{-1}, whose entries reach ~1/jitter:
two evaluations of the same variance that differ only in the kernel's round-off (or in the
BLAS's summation order, which its thread count sets) differ by ~eps · Σ|W| · σ0⁴; a mean by
~eps · Σ|α| · σ0²."""

from __future__ import annotations

import torch

from bucketfill.models import SparseVHGPR

EPS = torch.finfo(torch.float64).eps


def roundoff_tol(model: SparseVHGPR, name: str) -> float:
    """That scale (raw units) for the latent moment ``name`` ("a", "c2", "mu" or "s2"), times
    10."""
    c = model._cache[0 if name in ("a", "c2") else 1]
    if name in ("a", "mu"):
        return 10 * EPS * float(c["alpha"].abs().sum() * c["os"]) * (
            model._y_std if name == "a" else 1.0)
    return 10 * EPS * float(c["w"].abs().sum() * c["os"] ** 2) * (
        model._y_std**2 if name == "c2" else 1.0)

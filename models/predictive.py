"""Quantities of the VHGPR predictive distribution beyond its moments.

``p(y* | x*) = ∫ N(y* | a*, c*² + e^{g}) N(g | μ*, σ*²) dg`` is a scale mixture of normals with
the common mean ``a*``; with Gauss–Hermite nodes ``t_j`` and weights ``w_j`` it is the finite
mixture ``Σ_j (w_j / √π) N(y* | a*, c*² + exp(μ* + √2 σ* t_j))`` (METHOD.md §2). The mixture is
symmetric about ``a*``, so its central interval of probability ``p`` is ``a* ± q`` with
``Σ_j (w_j/√π) (2 Φ(q / s_j) − 1) = p``, solved here by bisection (vectorised over the batch).
The homoscedastic GP is the case σ*² = 0 (one component).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import ndtr

from bucketfill.core.errors import InputError


def mixture_scales(c2: np.ndarray, mu: np.ndarray, s2: np.ndarray, nodes: int = 32
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Component standard deviations (b, J) and weights (J,) of the predictive mixture."""
    t, w = np.polynomial.hermite.hermgauss(nodes)
    w = w / math.sqrt(math.pi)
    sd_g = np.sqrt(np.maximum(np.asarray(s2, dtype=np.float64), 0.0))
    g = np.asarray(mu, dtype=np.float64)[:, None] + math.sqrt(2.0) * sd_g[:, None] * t[None, :]
    var = np.asarray(c2, dtype=np.float64)[:, None] + np.exp(g)
    return np.sqrt(np.maximum(var, 1e-300)), w


def central_interval(
    a: np.ndarray,
    c2: np.ndarray,
    mu: np.ndarray,
    s2: np.ndarray,
    probability: float,
    nodes: int = 32,
    iterations: int = 80,
) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper ends (b,) of the central predictive interval of ``probability``."""
    p = float(probability)
    if not 0.0 < p < 1.0:
        raise InputError(f"interval probability must be in (0, 1), got {probability}",
                         field="interval")
    a = np.asarray(a, dtype=np.float64)
    sd, w = mixture_scales(c2, mu, s2, nodes)
    lo = np.zeros(a.shape)
    hi = sd.max(axis=1) * 40.0  # Φ(40) = 1 to double precision for every component
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        cover = ((2.0 * ndtr(mid[:, None] / sd) - 1.0) * w[None, :]).sum(axis=1)
        below = cover < p
        lo = np.where(below, mid, lo)
        hi = np.where(below, hi, mid)
    q = 0.5 * (lo + hi)
    return a - q, a + q

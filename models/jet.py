"""Closed-form derivatives of a GP's latent moments in some of its inputs (a "jet").

The scoop optimiser needs, for many states at once, the gradient and Hessian of the scoop cost
in the three action coordinates. Autograd with a forward-difference Hessian costs p + 1 forward
and backward passes through the predictive equations per Newton iteration; for the
squared-exponential ARD kernels of :mod:`bucketfill.models.gp` the same derivatives have a closed
form that costs one product with a cached n × n matrix per input coordinate and no backward
pass. This module holds that closed form, in normalised units; the models convert to raw units.

For a kernel row ``k_i(x) = σ² exp(-½ Σ_d (x_d − X_id)² / ℓ_d²)`` and ``D_id = (x_d − X_id)/ℓ_d²``
(d over the differentiated coordinates only):

- ``∂k_i/∂x_d = −k_i D_id``, ``∂²k_i/∂x_d∂x_e = k_i (D_id D_ie − δ_de / ℓ_d²)``;
- a weighted sum ``m(x) = Σ_i w_i k_i`` (the predictive mean of f, or of g) differentiates term
  by term;
- a quadratic form ``v(x) = σ² − kᵀ A k`` (a predictive variance, with A the cached inverse) has
  ``∇v = −2 Jᵀ A k`` and ``∇²v = −2 (Jᵀ A J + Σ_i (A k)_i ∇²k_i)`` with ``J = ∂k/∂x``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch

__all__ = ["BoundSEJets", "JetKernel", "LatentJet", "SEJet", "se_jet"]


class SEJet(NamedTuple):
    """A weighted sum and a quadratic form of one SE kernel's row, with their derivatives.

    ``mean`` (r,), ``mean_grad`` (r, p), ``mean_hess`` (r, p, p); the same for ``var``
    (``None`` when no quadratic form was asked for). Normalised units.
    """

    mean: torch.Tensor
    mean_grad: torch.Tensor
    mean_hess: torch.Tensor
    var: torch.Tensor | None
    var_grad: torch.Tensor | None
    var_hess: torch.Tensor | None
    """The variance's Hessian; without its ``−2 Jᵀ A J`` term when ``var_curv`` is None."""
    var_curv: torch.Tensor | None = None
    """The ``−2 Jᵀ A J`` term of ``var_hess`` (r, p, p) alone (the one that costs a product
    with A per coordinate), when it was computed; it is included in ``var_hess`` then."""


class LatentJet(NamedTuple):
    """Latent moments (a, c2, mu, s2) with their gradients and Hessians in p input coordinates.

    Raw units, like :class:`bucketfill.models.gp.LatentMoments`: each ``value`` field (r,),
    each ``grad`` field (r, p), each ``hess`` field (r, p, p); derivatives with respect to the
    raw input coordinates asked for.
    """

    a: torch.Tensor
    c2: torch.Tensor
    mu: torch.Tensor
    s2: torch.Tensor
    da: torch.Tensor
    dc2: torch.Tensor
    dmu: torch.Tensor
    ds2: torch.Tensor
    ha: torch.Tensor
    hc2: torch.Tensor
    hmu: torch.Tensor
    hs2: torch.Tensor
    qc2: torch.Tensor | None = None
    """The ``−2 Jᵀ A J`` (curvature) terms of ``hc2`` and ``hs2`` alone, (r, p, p), when they
    were computed (``curvature=True``: ``hc2``/``hs2`` include them); None otherwise, and then
    ``hc2``/``hs2`` lack them (the caller adds a curvature it keeps, e.g. from a nearby point)."""
    qs2: torch.Tensor | None = None


def se_jet(
    k: torch.Tensor,
    x: torch.Tensor,
    X: torch.Tensor,
    lengthscale: torch.Tensor,
    weights: torch.Tensor,
    outputscale: torch.Tensor | None = None,
    A: torch.Tensor | None = None,
    curvature: bool = True,
) -> SEJet:
    """The jet of ``Σ_i w_i k_i(x)`` and of ``σ² − k(x)ᵀ A k(x)`` in the coordinates of ``x``.

    ``k`` (r, n): the kernel rows k(x, X) over all input coordinates (already computed);
    ``x`` (r, p), ``X`` (n, p), ``lengthscale`` (p,): the differentiated coordinates of the test
    and training inputs and their lengthscales; ``weights`` (n,); ``outputscale`` σ² and ``A``
    (n, n, symmetric) for the quadratic form (both or neither). A variance that comes out
    negative (round-off) is clamped to 0 with zero derivatives, as the predictive equations
    clamp it. ``curvature=False`` leaves the ``−2 Jᵀ A J`` term out of the variance's Hessian
    (p products with A per row saved); the rest costs one product with A per row.
    """
    inv_l2 = lengthscale.reshape(-1).pow(-2)  # (p,)
    D = (x[:, None, :] - X[None, :, :]) * inv_l2  # (r, n, p)
    eye = torch.diag(inv_l2)

    def weighted(c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Σ_i c_i, −Σ_i c_i D_i and Σ_i c_i (D_i D_iᵀ − diag(1/ℓ²)) for row weights c (r, n)."""
        total = c.sum(dim=1)
        grad = -torch.bmm(c[:, None, :], D)[:, 0]
        hess = torch.bmm(D.transpose(1, 2), c[:, :, None] * D) - total[:, None, None] * eye
        return total, grad, hess

    mean, mean_grad, mean_hess = weighted(k * weights)
    if A is None or outputscale is None:
        return SEJet(mean, mean_grad, mean_hess, None, None, None)

    q = k @ A  # (r, n): A k (A symmetric)
    quad, quad_grad, quad_hess = weighted(q * k)  # kᵀAk, ½∇, the Σ (Ak)_i ∇²k_i part
    var = outputscale - quad
    var_grad = -2.0 * quad_grad
    var_hess = -2.0 * quad_hess
    curv = None
    if curvature:
        r, n, p = D.shape
        J = k[:, :, None] * D  # −∂k/∂x (the sign cancels in Jᵀ A J)
        AJ = (J.transpose(1, 2).reshape(r * p, n) @ A).reshape(r, p, n)
        curv = -2.0 * torch.bmm(AJ, J)
        var_hess = var_hess + curv
    neg = var <= 0
    if bool(neg.any()):
        var = var.clamp_min(0.0)
        var_grad = torch.where(neg[:, None], torch.zeros_like(var_grad), var_grad)
        var_hess = torch.where(neg[:, None, None], torch.zeros_like(var_hess), var_hess)
        if curv is not None:
            curv = torch.where(neg[:, None, None], torch.zeros_like(curv), curv)
    return SEJet(mean, mean_grad, mean_hess, var, var_grad, var_hess, curv)


class JetKernel(NamedTuple):
    """One SE-ARD kernel term of a fitted GP, normalised units: its training inputs (n, d),
    lengthscales (d,), outputscale σ², the weights of its mean (n,) and the cached inverse A
    (n, n) of its variance's quadratic form (None: no variance)."""

    X: torch.Tensor
    lengthscale: torch.Tensor
    outputscale: torch.Tensor
    weights: torch.Tensor
    A: torch.Tensor | None


class BoundSEJets:
    """Jets of a GP's kernel terms at many inputs that differ only in the columns ``cols``.

    An SE kernel factorises over input coordinates: ``k_i(x) = σ² c_i e_i(x_cols)`` with
    ``c_i = exp(-½ Σ_{d ∉ cols} (x_d − X_id)² / ℓ_d²)``. The factors ``c`` of the fixed columns
    are computed once, at binding (``xn`` (b, d), normalised; the values in ``cols`` are not
    used); :meth:`jets` then evaluates rows of the batch at new values of ``cols`` only (an
    optimiser moving the action of ``b`` fixed states).
    """

    def __init__(self, kernels: Sequence[JetKernel], xn: torch.Tensor,
                 cols: torch.Tensor) -> None:
        d = xn.shape[1]
        mask = torch.ones(d, dtype=torch.bool)
        mask[cols] = False
        fixed = torch.arange(d)[mask]
        self.kernels = list(kernels)
        self.cols = cols
        self._c: list[torch.Tensor] = []
        self._Xc: list[torch.Tensor] = []
        self._lc: list[torch.Tensor] = []
        for kern in self.kernels:
            ls = kern.lengthscale.reshape(-1)
            z = (xn[:, None, fixed] - kern.X[None, :, fixed]) / ls[fixed]
            self._c.append(kern.outputscale * torch.exp(-0.5 * z.pow(2).sum(-1)))  # (b, n)
            self._Xc.append(kern.X[:, cols])
            self._lc.append(ls[cols])

    def jets(self, rows: torch.Tensor | None, xc: torch.Tensor,
             curvature: bool = True) -> list[SEJet]:
        """The jets (one per kernel) of the batch rows ``rows`` (None: all) at the normalised
        values ``xc`` (r, p) of the columns."""
        out = []
        for kern, c, Xc, lc in zip(self.kernels, self._c, self._Xc, self._lc, strict=True):
            z = (xc[:, None, :] - Xc[None, :, :]) / lc
            k = (c if rows is None else c[rows]) * torch.exp(-0.5 * z.pow(2).sum(-1))
            out.append(se_jet(k, xc, Xc, lc, kern.weights, kern.outputscale, kern.A, curvature))
        return out

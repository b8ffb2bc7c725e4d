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

from typing import NamedTuple

import torch

__all__ = ["LatentJet", "SEJet", "se_jet"]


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


def se_jet(
    k: torch.Tensor,
    x: torch.Tensor,
    X: torch.Tensor,
    lengthscale: torch.Tensor,
    weights: torch.Tensor,
    outputscale: torch.Tensor | None = None,
    A: torch.Tensor | None = None,
) -> SEJet:
    """The jet of ``Σ_i w_i k_i(x)`` and of ``σ² − k(x)ᵀ A k(x)`` in the coordinates of ``x``.

    ``k`` (r, n): the kernel rows k(x, X) over all input coordinates (already computed);
    ``x`` (r, p), ``X`` (n, p), ``lengthscale`` (p,): the differentiated coordinates of the test
    and training inputs and their lengthscales; ``weights`` (n,); ``outputscale`` σ² and ``A``
    (n, n, symmetric) for the quadratic form (both or neither). A variance that comes out
    negative (round-off) is clamped to 0 with zero derivatives, as the predictive equations
    clamp it.
    """
    inv_l2 = lengthscale.reshape(-1).pow(-2)  # (p,)
    D = (x[:, None, :] - X[None, :, :]) * inv_l2  # (r, n, p)
    eye = torch.diag(inv_l2)

    kw = k * weights
    mean = kw.sum(dim=1)
    mean_grad = -torch.einsum("rn,rnp->rp", kw, D)
    mean_hess = torch.einsum("rn,rnp,rnq->rpq", kw, D, D) - mean[:, None, None] * eye
    if A is None or outputscale is None:
        return SEJet(mean, mean_grad, mean_hess, None, None, None)

    r, n, p = D.shape
    q = k @ A  # (r, n): A k (A symmetric)
    qk = q * k
    var = outputscale - qk.sum(dim=1)
    J = -(k[:, :, None] * D)  # (r, n, p)
    AJ = (J.transpose(1, 2).reshape(r * p, n) @ A).reshape(r, p, n)  # (A J)ᵀ per state
    jaj = torch.einsum("rpn,rnq->rpq", AJ, J)
    var_grad = 2.0 * torch.einsum("rn,rnp->rp", qk, D)  # −2 Jᵀ A k
    qk_hess = torch.einsum("rn,rnp,rnq->rpq", qk, D, D) - qk.sum(dim=1)[:, None, None] * eye
    var_hess = -2.0 * (jaj + qk_hess)
    neg = var <= 0
    if bool(neg.any()):
        var = var.clamp_min(0.0)
        var_grad = torch.where(neg[:, None], torch.zeros_like(var_grad), var_grad)
        var_hess = torch.where(neg[:, None, None], torch.zeros_like(var_hess), var_hess)
    return SEJet(mean, mean_grad, mean_hess, var, var_grad, var_hess)

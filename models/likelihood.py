"""VHGPR as a GPyTorch likelihood and the marginalised variational bound F (METHOD.md §2).

All quantities here are in *normalised* units (standardised inputs and outputs); the model class
in :mod:`bucketfill.models.gp` converts to and from raw units. float64 throughout.

Notation (N training points): K_f, K_g are the N×N covariances of the signal f and of the log
noise variance g; Λ = diag(λ), λ_i > 0, are the variational parameters; β = (Λ − ½I)1;
B = I + Λ^½ K_g Λ^½. The variational posterior q(g) = N(μ, Σ) has

    μ = K_g β + μ0 1,     Σ = (K_g^{-1} + Λ)^{-1} = K_g − K_g Λ^½ B^{-1} Λ^½ K_g,

and R = diag(exp(μ_i − Σ_ii / 2)) (the exponent clipped to ±``settings.log_noise_clip`` as an
overflow guard for wild line-search trials; never active at a fitted optimum). The bound is

    F = log N(y | 0, K_f + R) − ¼ tr(Σ) − KL(N(μ, Σ) ‖ N(μ0 1, K_g)),
    KL = ½ [tr(B^{-1}) + βᵀ K_g β − N + log|B|].

K_g is never inverted. The diagonal of Σ is taken from the same factor of B: substituting
K_g = Λ^{-½}(B − I)Λ^{-½} into the stable form gives Σ = Λ^{-½}(I − B^{-1})Λ^{-½}, so
Σ_ii = (1 − [B^{-1}]_ii) / λ_i, and tr(B^{-1}), diag(B^{-1}) and log|B| all come from one
Cholesky factor of B (no N×N triangular solve against K_g Λ^½). The two factorised terms have
hand-written gradients (``_GaussianLogLik``, ``_InverseDiagLogdet``) so that a gradient costs
one matrix product instead of a backward pass through two Cholesky factorisations.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any

import gpytorch
import numpy as np
import torch
from gpytorch.constraints import Positive
from gpytorch.kernels import RBFKernel, ScaleKernel

from bucketfill.core.errors import InputError, ModelFitError

from .settings import NumericalSettings

LOG_2PI = math.log(2.0 * math.pi)


def ard_se_kernel(d: int) -> ScaleKernel:
    """The ARD squared-exponential kernel σ0² exp(−½ Σ_i (x_i − x′_i)² / l_i²), float64."""
    kernel = ScaleKernel(
        RBFKernel(ard_num_dims=d, lengthscale_constraint=Positive()),
        outputscale_constraint=Positive(),
    )
    return kernel.double()


class _ARDSquaredExponential(torch.autograd.Function):
    """k(x1, x2) = σ0² exp(−½ Σ_k (x1_ik − x2_jk)² / l_k²), (n1, n2), with a hand-written backward.

    Inputs x1 (n1, d), x2 (n2, d), lengthscale (1, d), outputscale (). The squared distances use
    the expansion |z1|² + |z2|² − 2 z1·z2 of the scaled inputs z = x / l, centred on the mean of
    z2 for accuracy (as gpytorch does), so the forward is one (n1, d)×(d, n2) product and a few
    elementwise passes; the backward needs one product for x1 and the lengthscales (and one more
    when x2 requires a gradient) instead of a pass back through every elementwise step.
    """

    @staticmethod
    def forward(ctx: Any, x1: torch.Tensor, x2: torch.Tensor, lengthscale: torch.Tensor,
                outputscale: torch.Tensor) -> Any:
        same = x1 is x2
        z2 = x2 / lengthscale
        centre = z2.mean(dim=0, keepdim=True)
        z2 = z2 - centre
        z1 = z2 if same else x1 / lengthscale - centre
        sq = z1 @ z2.T
        sq.mul_(-2.0).add_(z1.pow(2).sum(1, keepdim=True)).add_(z2.pow(2).sum(1)[None, :])
        sq.clamp_min_(0.0)
        if same:
            sq.fill_diagonal_(0.0)
        e = sq.mul_(-0.5).exp_()
        ctx.save_for_backward(z1, z2, e, lengthscale, outputscale)
        return e * outputscale

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> Any:
        z1, z2, e, lengthscale, outputscale = ctx.saved_tensors
        need_x1, need_x2, need_ls, need_os = ctx.needs_input_grad
        ge = grad * e  # dF/dK ∘ exp(...): the kernel entries' sensitivities without σ0²
        grad_x1 = grad_x2 = grad_ls = grad_os = None
        if need_os:
            grad_os = ge.sum().reshape(outputscale.shape)
        if need_x1 or need_x2 or need_ls:
            row, col = ge.sum(1)[:, None], ge.sum(0)[:, None]
            ge_z2 = ge @ z2  # (n1, d): Σ_j ge_ij z2_j
            scale = outputscale / lengthscale
            if need_ls:
                # Σ_ij ge_ij (z1_ik − z2_jk)², expanded
                dist = ((z1.pow(2) * row).sum(0) + (z2.pow(2) * col).sum(0)
                        - 2.0 * (z1 * ge_z2).sum(0))
                grad_ls = (scale * dist).reshape(lengthscale.shape)
            if need_x1:
                grad_x1 = -scale * (z1 * row - ge_z2)
            if need_x2:
                grad_x2 = -scale * (z2 * col - ge.T @ z1)
        return grad_x1, grad_x2, grad_ls, grad_os


def dense_kernel(kernel: ScaleKernel, x1: torch.Tensor, x2: torch.Tensor) -> torch.Tensor:
    """The dense matrix k(x1, x2), (n1, n2), differentiable in x1, x2 and the hyperparameters.

    ``kernel`` is an :func:`ard_se_kernel` (the module holds the parameters); the matrix equals
    ``kernel.forward(x1, x2)`` but is computed by :class:`_ARDSquaredExponential`. Pass the same
    tensor object as x1 and x2 for a symmetric matrix with an exact diagonal σ0².
    """
    out: torch.Tensor = _ARDSquaredExponential.apply(
        x1, x2, kernel.base_kernel.lengthscale, kernel.outputscale)
    return out


def robust_cholesky(
    matrix: torch.Tensor, settings: NumericalSettings, what: str
) -> tuple[torch.Tensor, float]:
    """Lower Cholesky factor of ``matrix + jitter I``, escalating the jitter ×10 on failure.

    Returns (L, jitter used). Raises ``ModelFitError`` naming ``what`` when even
    ``settings.max_jitter`` fails or the matrix is not finite (a NaN or infinity in the lower
    triangle always reaches a pivot, so a successful factorisation certifies finiteness; the
    full check runs only after a failure). ``matrix`` is not modified.
    """
    work = matrix.clone()
    return _cholesky_in_place(work, torch.diagonal(matrix), settings, what)


def _cholesky_in_place(
    work: torch.Tensor, diag: torch.Tensor, settings: NumericalSettings, what: str
) -> tuple[torch.Tensor, float]:
    """Cholesky factor of ``work`` with its diagonal set to ``diag + jitter`` (work is
    overwritten on the diagonal; ``diag`` must not be a view of ``work``)."""
    jitter = settings.jitter
    work_diag = torch.diagonal(work)
    checked = False
    while True:
        work_diag.copy_(diag).add_(jitter)
        factor, info = torch.linalg.cholesky_ex(work)
        if int(info) == 0:
            return factor, jitter
        if not checked:
            checked = True
            if not (bool(torch.isfinite(work).all()) and bool(torch.isfinite(diag).all())):
                raise ModelFitError(f"{what} has non-finite entries")
        jitter *= 10.0
        if jitter > settings.max_jitter * (1 + 1e-12):
            raise ModelFitError(
                f"Cholesky factorisation of {what} failed even with jitter {settings.max_jitter:g}"
            )


class _GaussianLogLik(torch.autograd.Function):
    """log N(y | 0, K + diag(r)) with the analytic gradient ½(ααᵀ − A^{-1}) (A = K + diag r,
    α = A^{-1} y).

    Inputs k (N, N), r (N,) (or a tensor broadcastable to it), y (N,). The forward factorises A
    once (Cholesky with the settings' jitter, the diagonal added in place) and keeps A^{-1}, so
    the backward is O(N²) instead of differentiating through the factorisation.
    """

    @staticmethod
    def forward(ctx: Any, k: torch.Tensor, r: torch.Tensor, y: torch.Tensor,
                settings: NumericalSettings) -> Any:
        work = k.clone()
        diag = torch.diagonal(k) + r
        chol, _ = _cholesky_in_place(work, diag, settings, "K_f + R")
        a_inv = torch.cholesky_inverse(chol)
        alpha = a_inv @ y
        ctx.save_for_backward(a_inv, alpha)
        ctx.r_shape = r.shape
        n = y.shape[0]
        return (-0.5 * (y * alpha).sum() - torch.log(torch.diagonal(chol)).sum()
                - 0.5 * n * LOG_2PI)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> Any:
        a_inv, alpha = ctx.saved_tensors
        half = 0.5 * float(grad)
        grad_k = torch.addr(a_inv, alpha, alpha, beta=-half, alpha=half)
        grad_r = torch.diagonal(grad_k)
        if grad_r.shape != ctx.r_shape:
            grad_r = grad_r.sum().reshape(ctx.r_shape)
        else:
            grad_r = grad_r.clone()
        return grad_k, grad_r, -float(grad) * alpha, None


def symmetric_sandwich(p: torch.Tensor, d: torch.Tensor, min_blocked: int = 500,
                       blocks: int = 6) -> torch.Tensor:
    """P diag(d) P (N, N) for a symmetric P (N, N) and d (N,).

    For N >= ``min_blocked`` only the lower block triangle is multiplied (``blocks`` block rows,
    (1 + 1/blocks) N³ flops instead of 2 N³) and the rest mirrored: 30 -> 23 ms at N = 1000
    on one thread.
    """
    n = p.shape[0]
    if n < min_blocked:
        return p @ (d[:, None] * p)
    pd = p * d[None, :]
    out = torch.empty_like(p)
    edges = [round(n * k / blocks) for k in range(blocks + 1)]
    for lo, hi in itertools.pairwise(edges):
        out[lo:hi, :hi] = pd[lo:hi] @ p[:, :hi]
    for lo, hi in itertools.pairwise(edges):
        if hi < n:
            out[lo:hi, hi:] = out[hi:, lo:hi].T
    return out


class _InverseDiagLogdet(torch.autograd.Function):
    """(diag(B^{-1}), log|B|) of B = I + Λ^½ K_g Λ^½, from k_g (N, N) and sqrt_lam = λ^½ (N,).

    The gradient in B is G = g_ld B^{-1} − B^{-1} diag(g_diag) B^{-1} (one matrix product);
    then dF/dK_g = Λ^½ G Λ^½ and dF/dλ^½_i = 2 Σ_j G_ij [K_g]_ij λ^½_j.
    """

    @staticmethod
    def forward(ctx: Any, k_g: torch.Tensor, sqrt_lam: torch.Tensor,
                settings: NumericalSettings) -> Any:
        b = k_g * sqrt_lam[:, None]
        b.mul_(sqrt_lam[None, :])
        diag = torch.diagonal(b) + 1.0
        chol, _ = _cholesky_in_place(b, diag, settings, "B = I + Λ^½ K_g Λ^½")
        b_inv = torch.cholesky_inverse(chol)
        ctx.save_for_backward(b_inv, k_g, sqrt_lam)
        return torch.diagonal(b_inv).clone(), 2.0 * torch.log(torch.diagonal(chol)).sum()

    @staticmethod
    def backward(ctx: Any, grad_diag: torch.Tensor, grad_logdet: torch.Tensor) -> Any:
        b_inv, k_g, sqrt_lam = ctx.saved_tensors
        grad_b = symmetric_sandwich(b_inv, grad_diag)
        grad_b.mul_(-1.0).add_(b_inv, alpha=float(grad_logdet))
        grad_b.mul_(sqrt_lam[:, None]).mul_(sqrt_lam[None, :])  # now dF/dK_g
        grad_s = 2.0 * (grad_b * k_g).sum(1) / sqrt_lam
        return grad_b, grad_s, None


@dataclass
class BoundTerms:
    """F and its parts (normalised units, torch float64).

    Attributes: bound (scalar F), log_lik (log N(y | 0, K_f + R)), trace_term (¼ tr Σ), kl,
    mu (N,) and sigma_diag (N,) of q(g), r (N,) = diag R, beta = λ − ½ (N,).
    """

    bound: torch.Tensor
    log_lik: torch.Tensor
    trace_term: torch.Tensor
    kl: torch.Tensor
    mu: torch.Tensor
    sigma_diag: torch.Tensor
    r: torch.Tensor
    beta: torch.Tensor


def vhgpr_bound_terms(
    k_f: torch.Tensor,
    k_g: torch.Tensor,
    lam: torch.Tensor,
    mu0: torch.Tensor,
    y: torch.Tensor,
    settings: NumericalSettings,
) -> BoundTerms:
    """Evaluate F (METHOD.md §2) in the stable forms; differentiable in all tensor arguments.

    Args: k_f, k_g: (N, N) covariances; lam: (N,) λ > 0; mu0: scalar μ0; y: (N,) targets.
    """
    n = y.shape[0]
    sqrt_lam = lam.sqrt()
    beta = lam - 0.5
    b_inv_diag, logdet_b = _InverseDiagLogdet.apply(k_g, sqrt_lam, settings)
    kg_beta = k_g @ beta
    mu = kg_beta + mu0
    sigma_diag = (1.0 - b_inv_diag) / lam
    clip = settings.log_noise_clip
    r = torch.exp((mu - 0.5 * sigma_diag).clamp(-clip, clip))
    log_lik = _GaussianLogLik.apply(k_f, r, y, settings)
    trace_term = 0.25 * sigma_diag.sum()
    kl = 0.5 * (b_inv_diag.sum() + (beta * kg_beta).sum() - n + logdet_b)
    bound = log_lik - trace_term - kl
    return BoundTerms(bound=bound, log_lik=log_lik, trace_term=trace_term, kl=kl, mu=mu,
                      sigma_diag=sigma_diag, r=r, beta=beta)


# --------------------------------------------------------------------------- λ at its optimum
#
# With the hyperparameters held, the stationary points of F in λ are the fixed points of
# METHOD §2's condition λ_i = ½ − ½ R_ii([A^{-1}]_ii − α_i²) (A = K_f + R, α = A^{-1} y).
# Writing a_i = ∂ log N(y | 0, A)/∂ log R_ii = ½ R_ii (α_i² − [A^{-1}]_ii), the condition is
# a = β, and the gradient in λ is
#
#     ∇_λ F = P (a − β),    P = ∂ log R/∂λ = K_g + ½ Σ∘Σ   (positive definite),
#
# so plain fixed-point sweeps λ ← ½ + a are gradient steps preconditioned by P^{-1}; they
# diverge along K_g's large eigenvectors, where a moves with λ. Newton's method in λ solves
# (I − D P) δ = a − β with D = ∂a/∂ log R (the Hessian of the log likelihood in log R):
#
#     D = diag(a) + ½ (r rᵀ) ∘ A^{-1} ∘ (A^{-1} − 2 α αᵀ),
#
# by GMRES (D P has few large eigenvalues: a few dozen products). Along the directions K_g
# cannot see, δ = a − β, a fixed-point sweep, which lands on the fixed point at once.
#
# At such a point the derivatives of F in K_f, K_g and μ0 with λ held are those of F with λ at
# its optimum (the envelope theorem), and they need no N³ product:
#
#     ∂F/∂K_f = ½ (α αᵀ − A^{-1}),   ∂F/∂μ0 = Σ_i a_i,
#     ∂F/∂K_g = sym(a βᵀ) − ½ β βᵀ + M − ΛΣM − MΣΛ − ½ ΛΣΛ − ½ ΛΣ diag(a − β) ΣΛ,
#
# M = diag(−½ a − ¼) (from dΣ = (I − ΣΛ) dK_g (I − ΛΣ)); the last term, the only N³ one,
# vanishes at a = β, where the whole reduces to ½ (β βᵀ − (K_g + Λ^{-1})^{-1}).


@dataclass
class FixedPointState:
    """F at (hyperparameters, λ) with what λ's Newton step and the closed-form gradients
    need; normalised units, torch float64, no autograd graph.

    Attributes: bound (F, a 0-d tensor, the value :func:`vhgpr_bound_terms` gives), lam (N,),
    beta = λ − ½, mu (N,) = K_g β + μ0, a (N,) = ∂ log N(y | 0, A)/∂ log R_ii (0 where
    log R_ii is on the overflow clip), r (N,) = diag R, alpha = A^{-1} y, a_inv = A^{-1}
    (N, N), b_inv = B^{-1} (N, N), clipped (N,) bool.
    """

    bound: torch.Tensor
    lam: torch.Tensor
    beta: torch.Tensor
    mu: torch.Tensor
    a: torch.Tensor
    r: torch.Tensor
    alpha: torch.Tensor
    a_inv: torch.Tensor
    b_inv: torch.Tensor
    clipped: torch.Tensor

    @property
    def residual(self) -> torch.Tensor:
        """a − β (N,): λ_i minus the fixed point ½ + a_i, negated; zero where F is stationary."""
        return self.a - self.beta

    def sigma(self) -> torch.Tensor:
        """Σ = Λ^{-½} (I − B^{-1}) Λ^{-½} (N, N), the covariance of q(g)."""
        sqrt_lam = self.lam.sqrt()
        out = self.b_inv.neg()
        torch.diagonal(out).add_(1.0)
        return out.div_(sqrt_lam[:, None]).div_(sqrt_lam[None, :])

    def lambda_gradient(self, k_g: torch.Tensor, sigma: torch.Tensor | None = None
                        ) -> torch.Tensor:
        """∇_λ F = (K_g + ½ Σ∘Σ)(a − β) (N,)."""
        s = self.sigma() if sigma is None else sigma
        res = self.residual
        return k_g @ res + 0.5 * (s * s) @ res


def vhgpr_fixed_point_state(
    k_f: torch.Tensor,
    k_g: torch.Tensor,
    lam: torch.Tensor,
    mu0: torch.Tensor,
    y: torch.Tensor,
    settings: NumericalSettings,
) -> FixedPointState:
    """F and its pieces at λ (N,) for fixed covariances k_f, k_g (N, N), μ0 and y (N,).

    The same arithmetic as :func:`vhgpr_bound_terms` (jitter included), without a graph; one
    Cholesky factorisation and inverse each of B and of A = K_f + R. Raises ``ModelFitError``
    when a factorisation fails.
    """
    with torch.no_grad():
        n = y.shape[0]
        sqrt_lam = lam.sqrt()
        b = k_g * sqrt_lam[:, None]
        b.mul_(sqrt_lam[None, :])
        chol_b, _ = _cholesky_in_place(b, torch.diagonal(b) + 1.0, settings,
                                       "B = I + Λ^½ K_g Λ^½")
        b_inv = torch.cholesky_inverse(chol_b)
        b_inv_diag = torch.diagonal(b_inv)
        beta = lam - 0.5
        kg_beta = k_g @ beta
        sigma_diag = (1.0 - b_inv_diag) / lam
        exponent = kg_beta + mu0 - 0.5 * sigma_diag
        clip = settings.log_noise_clip
        clipped = exponent.abs() > clip
        r = torch.exp(exponent.clamp(-clip, clip))
        chol_a, _ = _cholesky_in_place(k_f.clone(), torch.diagonal(k_f) + r, settings, "K_f + R")
        a_inv = torch.cholesky_inverse(chol_a)
        alpha = a_inv @ y
        log_lik = (-0.5 * (y * alpha).sum() - torch.log(torch.diagonal(chol_a)).sum()
                   - 0.5 * n * LOG_2PI)
        kl = 0.5 * (b_inv_diag.sum() + (beta * kg_beta).sum() - n
                    + 2.0 * torch.log(torch.diagonal(chol_b)).sum())
        bound = log_lik - 0.25 * sigma_diag.sum() - kl
        a = torch.where(clipped, 0.0, 0.5 * r * (alpha.pow(2) - torch.diagonal(a_inv)))
    return FixedPointState(bound=bound, lam=lam, beta=beta, mu=kg_beta + mu0, a=a, r=r,
                           alpha=alpha, a_inv=a_inv, b_inv=b_inv, clipped=clipped)


def rescaled_start(lam: torch.Tensor, mu: torch.Tensor, k_g: torch.Tensor, mu0: torch.Tensor
                   ) -> torch.Tensor:
    """A starting λ (N,) for new covariances k_g and μ0 from a solution λ, μ = K_g β + μ0 of
    other ones: β scaled by the s > 0 that brings K_g,new s β + μ0,new closest to the old μ
    (least squares; it keeps μ exactly when only k_g's outputscale changed). λ itself would
    move μ with every change of k_g and start the solve further from its optimum."""
    with torch.no_grad():
        beta = lam - 0.5
        u = k_g @ beta
        denom = float(u @ u)
        if not math.isfinite(denom) or denom <= 0.0:
            return lam
        s = float(u @ (mu - mu0)) / denom
        if not math.isfinite(s) or s <= 0.0:
            return lam
        return torch.maximum(0.5 + s * beta, 0.25 * lam)  # λ_i > 0 where β_i < 0 and s > 1


def _gmres(matvec: Any, b: torch.Tensor, rtol: float, maxiter: int) -> torch.Tensor | None:
    """x with ‖matvec(x) − b‖ ≤ rtol ‖b‖ by GMRES from x = 0 (Arnoldi with twice-applied
    Gram–Schmidt, no restart); None when ``maxiter`` steps do not get there."""
    norm_b = float(b.norm())
    if norm_b == 0.0:
        return torch.zeros_like(b)
    basis = [b / norm_b]
    hess = torch.zeros(maxiter + 1, maxiter, dtype=b.dtype)
    rhs = torch.zeros(maxiter + 1, dtype=b.dtype)
    rhs[0] = norm_b
    for k in range(maxiter):
        w = matvec(basis[k])
        v = torch.stack(basis)
        for _ in range(2):
            h = v @ w
            w = w - v.T @ h
            hess[:k + 1, k] += h
        hess[k + 1, k] = w.norm()
        # driver "gelsd" (SVD): the CPU default "gelsy" does not return the same bits for the
        # same matrix from call to call, which made VHGPR fits differ run to run
        coef = torch.linalg.lstsq(hess[:k + 2, :k + 1], rhs[:k + 2, None],
                                  driver="gelsd").solution[:, 0]
        resid = float((hess[:k + 2, :k + 1] @ coef - rhs[:k + 2]).norm())
        if resid <= rtol * norm_b or float(hess[k + 1, k]) <= 1e-14 * norm_b:
            return v.T @ coef if resid <= rtol * norm_b * 10 else None
        basis.append(w / hess[k + 1, k])
    return None


def newton_matrices(state: FixedPointState, k_g: torch.Tensor,
                    sigma: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(D, P) (N, N) at ``state``: D = ∂a/∂ log R, P = K_g + ½ Σ∘Σ = ∂ log R/∂λ."""
    with torch.no_grad():
        s = state.sigma() if sigma is None else sigma
        p = s * s
        p.mul_(0.5).add_(k_g)
        r = torch.where(state.clipped, 0.0, state.r)
        d = state.a_inv - 2.0 * state.alpha[:, None] * state.alpha[None, :]
        d.mul_(state.a_inv).mul_(0.5 * r[:, None]).mul_(r[None, :])
        torch.diagonal(d).add_(state.a)
        return d, p


def lambda_newton_direction(state: FixedPointState, k_g: torch.Tensor,
                            sigma: torch.Tensor | None = None, shift: float = 0.0,
                            matrices: tuple[torch.Tensor, torch.Tensor] | None = None,
                            rtol: float = 1e-10, maxiter: int = 200) -> torch.Tensor:
    """The step δ (N,) of ((1 + shift) I − D P) δ = a − β: Newton's for the stationarity
    condition a(λ) = β(λ) at ``shift`` 0 (see the comment above :class:`FixedPointState`),
    tending to the fixed-point sweep (a − β)/(1 + shift) as the shift grows (Levenberg–
    Marquardt damping; an ascent direction once 1 + shift exceeds D P's largest eigenvalue).
    By GMRES, densely if GMRES stalls."""
    with torch.no_grad():
        d, p = newton_matrices(state, k_g, sigma) if matrices is None else matrices
        res = state.residual
        n = res.shape[0]
        diag = 1.0 + shift
        delta = _gmres(lambda v: diag * v - d @ (p @ v), res, rtol, min(maxiter, n))
        if delta is None:
            system = -(d @ p)
            torch.diagonal(system).add_(diag)
            delta = torch.linalg.solve(system, res)
        return delta


def profile_gradients(state: FixedPointState, include_residual_term: bool = False
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(∂F/∂K_f (N, N), ∂F/∂K_g (N, N), ∂F/∂μ0) with λ held, in closed form.

    Without ``include_residual_term`` the N³ term −½ ΛΣ diag(a − β) ΣΛ, zero at a stationary
    point in λ, is left out: at λ's optimum these are then the gradients of F with λ at its
    optimum, in O(N²) given the state.
    """
    with torch.no_grad():
        alpha, lam, a, beta = state.alpha, state.lam, state.a, state.beta
        grad_kf = torch.outer(alpha, alpha).sub_(state.a_inv).mul_(0.5)
        s = state.sigma()
        m = -0.5 * a - 0.25
        grad_kg = (torch.outer(lam, m) + torch.outer(m, lam)).add_(torch.outer(lam, lam),
                                                                    alpha=0.5)
        grad_kg.mul_(s).neg_()
        grad_kg.add_(torch.outer(a, beta).add_(torch.outer(beta, a)), alpha=0.5)
        grad_kg.add_(torch.outer(beta, beta), alpha=-0.5)
        torch.diagonal(grad_kg).add_(m)
        if include_residual_term:
            ls = lam[:, None] * s
            grad_kg.sub_(0.5 * (ls * state.residual[None, :]) @ ls.T)
        return grad_kf, grad_kg, a.sum()


def solve_lambda(
    k_f: torch.Tensor,
    k_g: torch.Tensor,
    lam0: torch.Tensor,
    mu0: torch.Tensor,
    y: torch.Tensor,
    settings: NumericalSettings,
    tol: float | None = None,
) -> tuple[FixedPointState, dict[str, Any]]:
    """λ at its optimum for fixed covariances, by damped Newton's method from ``lam0`` (N,).

    Each step takes :func:`lambda_newton_direction` at a Levenberg–Marquardt shift ν (0 for a
    pure Newton step; GMRES to the forcing tolerance ``settings.lambda_gmres_rtol`` × the
    residual, within [``lambda_gmres_rtol_min``, ``lambda_gmres_rtol``]), shortened so that no
    log R_ii moves by more than ``lambda_step_reach`` to first order and no λ_i falls below
    ``lambda_step_floor`` of its value, projected onto ``lambda_bounds``, and keeps it when
    F rises by at least ``lambda_sufficient_rise`` of the rise its gradient predicts;
    otherwise ν grows (× ``lambda_damping_factor``, from ``lambda_damping_start``) and the
    step is tried again (at most ``lambda_damping_tries`` times), so far from the optimum the
    steps turn into damped fixed-point sweeps; after a kept step ν returns to 0 if the step cut
    the residual to ``lambda_contraction`` or less or ν is below ``lambda_damping_reset``, else
    falls by the factor. Stops when max_i |λ_i − clip(½ + a_i)| ≤ ``tol`` (default
    ``settings.lambda_tol``; ``"converged"``); when F no longer changes beyond round-off
    (``lambda_flat_rtol`` of |F| + N) and a step does not cut that residual so far
    (``"flat"``: λ is stationary to round-off); when no step raises F (``"stalled"``); or
    after ``settings.lambda_newton_maxiter`` steps (``"max_iter"``). Returns the state at the
    last λ and {status, steps, evaluations (of F), residual}. Raises ``InputError`` on arrays
    of the wrong shape, non-finite values or a λ not positive, ``ModelFitError`` when F cannot
    be evaluated at ``lam0`` or is not finite there.
    """
    n = y.shape[0] if y.ndim == 1 else -1
    for name, arr, shape in (("y", y, (n,)), ("k_f", k_f, (n, n)), ("k_g", k_g, (n, n)),
                             ("lam0", lam0, (n,)), ("mu0", mu0, ())):
        if tuple(arr.shape) != shape or not bool(torch.isfinite(arr).all()):
            raise InputError(f"{name} must be finite with shape {shape} (N = {n} targets), got "
                             f"shape {tuple(arr.shape)}", field=name)
    if not bool((lam0 > 0).all()):
        raise InputError("lam0 must be positive", field="lam0")
    lo, hi = settings.lambda_bounds
    tol = settings.lambda_tol if tol is None else float(tol)
    with torch.no_grad():
        lam = lam0.clamp(lo, hi)
        state = vhgpr_fixed_point_state(k_f, k_g, lam, mu0, y, settings)
        if not math.isfinite(float(state.bound)):
            raise ModelFitError("the bound F is non-finite at the starting λ")
        evaluations, status, steps, shift = 1, "max_iter", 0, 0.0
        reach, grow = settings.lambda_step_reach, settings.lambda_damping_factor
        contraction, gmres_rtol = settings.lambda_contraction, settings.lambda_gmres_rtol

        def gap(st: FixedPointState) -> float:
            return float(((st.lam + st.residual).clamp(lo, hi) - st.lam).abs().max())

        current = gap(state)
        for steps in range(settings.lambda_newton_maxiter + 1):
            if current <= tol:
                status = "converged"
                break
            if steps == settings.lambda_newton_maxiter:
                break
            sigma = state.sigma()
            grad = state.lambda_gradient(k_g, sigma)
            matrices = newton_matrices(state, k_g, sigma)
            f0 = float(state.bound)
            flat = settings.lambda_flat_rtol * (abs(f0) + y.shape[0])
            accepted = None
            for _ in range(settings.lambda_damping_tries):
                rtol = min(gmres_rtol, max(settings.lambda_gmres_rtol_min, gmres_rtol * current))
                delta = lambda_newton_direction(state, k_g, sigma, shift, matrices, rtol=rtol,
                                                maxiter=settings.lambda_gmres_maxiter)
                finite = bool(torch.isfinite(delta).all())
                if finite:
                    # a trust region: no noise variance R_ii moves by more than the factor
                    # e^reach (to first order, Δ log R = P δ), no λ_i falls below the floor
                    move = float((matrices[1] @ delta).abs().max())
                    if move > reach:
                        delta = delta * (reach / move)
                trial = (torch.maximum(lam + delta, settings.lambda_step_floor * lam).clamp(lo, hi)
                         if finite else lam)
                rise = float(grad @ (trial - lam)) if finite else -math.inf
                if rise >= -flat:
                    try:
                        new: FixedPointState | None = vhgpr_fixed_point_state(
                            k_f, k_g, trial, mu0, y, settings)
                    except ModelFitError:
                        new = None
                    evaluations += 1
                    value = float(new.bound) if new is not None else math.nan
                    if math.isfinite(value) and (
                            (rise > flat and value >= f0 + settings.lambda_sufficient_rise * rise)
                            or (rise <= flat and value >= f0 - flat)):
                        accepted = new
                        break
                    if rise <= flat:
                        break
                shift = max(grow * shift, settings.lambda_damping_start)
            if accepted is None:
                status = "stalled"
                break
            new_gap = gap(accepted)
            contracted = new_gap <= contraction * current
            flat_step = abs(float(accepted.bound) - f0) <= flat and not contracted
            # back to Newton's step once a damped one has contracted the residual
            shift = 0.0 if shift < settings.lambda_damping_reset or contracted else shift / grow
            state, lam, current = accepted, accepted.lam, new_gap
            if flat_step:
                status = "converged" if current <= tol else "flat"
                steps += 1
                break
    return state, {"status": status, "steps": steps, "evaluations": evaluations,
                   "residual": current}


class VHGPRLikelihood(gpytorch.likelihoods.Likelihood):
    """The heteroscedastic likelihood y_i = f(x_i) + ε_i, ε_i ~ N(0, exp(g(x_i))).

    Holds the variational posterior q(g) of the log noise variance at the N training inputs:
    λ (N,) stored as ``raw_log_lambda`` (λ = exp(raw)), the prior mean ``mu0`` and the ARD
    squared-exponential noise kernel ``noise_kernel`` = ScaleKernel(RBFKernel(ard_num_dims=d)).
    Normalised units.
    """

    def __init__(self, n_train: int, d: int) -> None:
        super().__init__()
        self.noise_kernel = ard_se_kernel(d)
        self.register_parameter(
            "raw_log_lambda",
            torch.nn.Parameter(torch.full((n_train,), math.log(0.5), dtype=torch.float64)),
        )
        self.register_parameter("mu0", torch.nn.Parameter(torch.zeros((), dtype=torch.float64)))
        self.train_inputs: torch.Tensor | None = None

    @property
    def lam(self) -> torch.Tensor:
        """λ (N,), positive."""
        return torch.exp(self.raw_log_lambda)

    def set_train_inputs(self, x: torch.Tensor) -> None:
        """The (N, d) normalised training inputs at which q(g) lives."""
        self.train_inputs = x

    def effective_noise(self, settings: NumericalSettings) -> torch.Tensor:
        """R_ii = exp(μ_i − Σ_ii/2) (N,), the noise variances the bound F uses."""
        if self.train_inputs is None:
            raise ModelFitError("the likelihood has no training inputs")
        x = self.train_inputs
        k_g = dense_kernel(self.noise_kernel, x, x)
        n = x.shape[0]
        eye = torch.eye(n, dtype=x.dtype)
        lam = self.lam
        b = eye + lam.sqrt()[:, None] * k_g * lam.sqrt()[None, :]
        chol_b, _ = robust_cholesky(b, settings, "B = I + Λ^½ K_g Λ^½")
        b_inv_diag = torch.linalg.solve_triangular(chol_b, eye, upper=False).pow(2).sum(0)
        mu = k_g @ (lam - 0.5) + self.mu0
        clip = settings.log_noise_clip
        return torch.exp((mu - 0.5 * (1.0 - b_inv_diag) / lam).clamp(-clip, clip))

    def forward(self, function_samples: torch.Tensor, *args: Any, **kwargs: Any) -> Any:
        """p(y | f) at the training inputs with the effective noise R of the bound F."""
        settings = kwargs.get("settings") or NumericalSettings()
        r = self.effective_noise(settings)
        return torch.distributions.Normal(function_samples, r.sqrt())


class SignalGP(gpytorch.models.GP):
    """The zero-mean signal GP f with covariance ``covar_module`` (ARD SE), normalised units."""

    def __init__(self, d: int) -> None:
        super().__init__()
        self.covar_module = ard_se_kernel(d)


class VHGPRMarginalLogLikelihood(gpytorch.mlls.MarginalLogLikelihood):
    """The marginalised variational bound F of VHGPR (a lower bound on log p(y)).

    ``mll(x, y)`` returns F (a scalar, *not* divided by N) for normalised inputs x (N, d) and
    targets y (N,); :meth:`terms` also returns the cached pieces used for prediction.
    """

    def __init__(
        self,
        likelihood: VHGPRLikelihood,
        model: SignalGP,
        settings: NumericalSettings | None = None,
    ) -> None:
        super().__init__(likelihood, model)
        self.settings = settings or NumericalSettings()

    def terms(self, x: torch.Tensor, y: torch.Tensor) -> BoundTerms:
        likelihood = self.likelihood
        assert isinstance(likelihood, VHGPRLikelihood)  # by construction, not user input
        model = self.model
        k_f = dense_kernel(model.covar_module, x, x)
        k_g = dense_kernel(likelihood.noise_kernel, x, x)
        return vhgpr_bound_terms(k_f, k_g, likelihood.lam, likelihood.mu0, y, self.settings)

    def forward(self, x: torch.Tensor, y: torch.Tensor, **kwargs: Any) -> torch.Tensor:
        return self.terms(x, y).bound


# --------------------------------------------------------------------------- chained likelihood


def se_kernel_matrix(x1: torch.Tensor, x2: torch.Tensor, lengthscale: torch.Tensor,
                     outputscale: torch.Tensor) -> torch.Tensor:
    """σ0² exp(−½ Σ_k (x1_ik − x2_jk)² / l_k²) (n1, n2) for x1 (n1, d), x2 (n2, d), lengthscale
    (1, d) and outputscale () given as tensors (the fused kernel of :func:`dense_kernel`,
    differentiable in all four)."""
    out: torch.Tensor = _ARDSquaredExponential.apply(x1, x2, lengthscale, outputscale)
    return out


class HeteroscedasticGaussianLikelihood(gpytorch.likelihoods.Likelihood):
    """p(y | f, g) = N(y | f, exp(g)): a likelihood over two latent functions (chained GP).

    The latent values come in the last dimension, ``[..., 0]`` = f (the mean of y) and
    ``[..., 1]`` = g (the log noise variance), as a two-task
    :class:`~gpytorch.distributions.MultitaskMultivariateNormal` (n, 2) from a model such as
    :class:`bucketfill.models.sparse.ChainedSVGP`, whose f and g are independent under q. Use
    it the GPyTorch way: ``likelihood(model(x))`` is the predictive distribution of y (the
    Gauss–Hermite mixture below), ``likelihood(samples)`` the conditional N(f, exp(g)), and
    ``gpytorch.mlls.VariationalELBO(likelihood, model, num_data)`` trains the model.

    - :meth:`forward` ``(function_samples (..., n, 2))`` -> ``Normal(f, exp(g / 2))``.
    - :meth:`expected_log_prob`: E_q[log N(y | f, e^g)] per point (..., n). The expectation
      over f is closed form, −½ log 2π − ½ g − ½ ((y − m_f)² + v_f) e^{−g}; the one over
      g ~ N(m_g, v_g) is a Gauss–Hermite rule of ``quadrature_nodes`` nodes.
    - :meth:`marginal`: p(y) = ∫ N(y | m_f, v_f + e^g) N(g | m_g, v_g) dg by the same rule: a
      mixture of ``quadrature_nodes`` normals (``torch.distributions.MixtureSameFamily``) whose
      ``log_prob`` is the Gauss–Hermite predictive density, ``mean`` m_f and ``variance``
      v_f + Σ_j w_j e^{g_j} (≈ v_f + exp(m_g + v_g/2), METHOD [3.14]).
    - :meth:`log_marginal`: log p(y) per point (for ``gpytorch.mlls.PredictiveLogLikelihood``).

    Units are whatever the model's are (the sparse model works in normalised units).
    """

    def __init__(self, quadrature_nodes: int = 20) -> None:
        super().__init__()
        if isinstance(quadrature_nodes, bool) or not isinstance(quadrature_nodes, int) \
                or quadrature_nodes < 2:
            raise InputError(f"quadrature_nodes must be an integer >= 2, got "
                             f"{quadrature_nodes!r}", field="quadrature_nodes")
        self.quadrature_nodes = quadrature_nodes
        nodes, weights = np.polynomial.hermite.hermgauss(quadrature_nodes)
        # g_j = m_g + √2 s_g t_j with weights w_j / √π (sum to one)
        self.register_buffer("gh_nodes", torch.from_numpy(math.sqrt(2.0) * nodes),
                             persistent=False)
        self.register_buffer("gh_log_weights",
                             torch.from_numpy(np.log(weights) - 0.5 * math.log(math.pi)),
                             persistent=False)

    # ---- the latent moments

    @staticmethod
    def _check_latent(values: torch.Tensor, what: str) -> None:
        if values.ndim < 2 or values.shape[-1] != 2:
            raise InputError(
                f"{what} must end in a dimension of 2 (f and g), got shape "
                f"{tuple(values.shape)}: this likelihood needs a two-latent model (e.g. "
                "ChainedSVGP)", field="function_dist")

    def _moments(self, function_dist: Any) -> tuple[torch.Tensor, ...]:
        """(m_f, v_f, m_g, v_g), each (..., n), of a two-task distribution (..., n, 2)."""
        if not isinstance(function_dist, gpytorch.distributions.MultivariateNormal):
            raise InputError(f"function_dist must be a MultitaskMultivariateNormal, got "
                             f"{type(function_dist).__name__}", field="function_dist")
        mean = function_dist.mean
        self._check_latent(mean, "function_dist's mean")
        var = function_dist.variance.clamp_min(0.0)
        return mean[..., 0], var[..., 0], mean[..., 1], var[..., 1]

    def _check_observations(self, observations: torch.Tensor, like: torch.Tensor) -> None:
        if not isinstance(observations, torch.Tensor):
            raise InputError(f"observations must be a torch.Tensor, got "
                             f"{type(observations).__name__}", field="observations")
        try:
            torch.broadcast_shapes(observations.shape, like.shape)
        except RuntimeError as exc:
            raise InputError(f"observations have shape {tuple(observations.shape)}, the latent "
                             f"values {tuple(like.shape)} per function", field="observations"
                             ) from exc

    def _g_nodes(self, m_g: torch.Tensor, v_g: torch.Tensor) -> torch.Tensor:
        """Gauss–Hermite nodes of g (..., n, J)."""
        nodes = self.gh_nodes.to(m_g)
        return m_g[..., None] + v_g.sqrt()[..., None] * nodes

    # ---- GPyTorch's likelihood interface

    def forward(self, function_samples: torch.Tensor, *args: Any, **kwargs: Any) -> Any:
        """The conditional N(y | f, exp(g)) of latent samples (..., n, 2)."""
        self._check_latent(function_samples, "function_samples")
        f, g = function_samples[..., 0], function_samples[..., 1]
        return torch.distributions.Normal(f, torch.exp(0.5 * g))

    def expected_log_prob(self, observations: torch.Tensor, function_dist: Any,
                          *args: Any, **kwargs: Any) -> torch.Tensor:
        """E_q[log N(y | f, e^g)] (..., n): closed form over f, Gauss–Hermite over g."""
        m_f, v_f, m_g, v_g = self._moments(function_dist)
        self._check_observations(observations, m_f)
        return self.expected_log_prob_from_moments(observations, m_f, v_f, m_g, v_g)

    def expected_log_prob_from_moments(self, y: torch.Tensor, m_f: torch.Tensor,
                                       v_f: torch.Tensor, m_g: torch.Tensor,
                                       v_g: torch.Tensor) -> torch.Tensor:
        """:meth:`expected_log_prob` from the marginal moments of f and g (each (..., n))."""
        g = self._g_nodes(m_g, v_g)  # (..., n, J)
        sq = ((y - m_f).pow(2) + v_f)[..., None]
        log_n = -0.5 * (LOG_2PI + g + sq * torch.exp(-g))
        return (log_n * torch.exp(self.gh_log_weights.to(m_f))).sum(-1)

    def marginal(self, function_dist: Any, *args: Any, **kwargs: Any) -> Any:
        """The predictive distribution of y: a Gauss–Hermite mixture of normals (..., n)."""
        m_f, v_f, m_g, v_g = self._moments(function_dist)
        g = self._g_nodes(m_g, v_g)
        scale = (v_f[..., None] + torch.exp(g)).sqrt()
        logits = self.gh_log_weights.to(m_f).expand(scale.shape)
        return torch.distributions.MixtureSameFamily(
            torch.distributions.Categorical(logits=logits),
            torch.distributions.Normal(m_f[..., None].expand(scale.shape), scale),
        )

    def log_marginal(self, observations: torch.Tensor, function_dist: Any,
                     *args: Any, **kwargs: Any) -> torch.Tensor:
        """log p(y) (..., n) by the Gauss–Hermite rule of :meth:`marginal`."""
        dist = self.marginal(function_dist)
        self._check_observations(observations, dist.mean)
        out: torch.Tensor = dist.log_prob(observations)
        return out

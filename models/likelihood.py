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

import math
from dataclasses import dataclass
from typing import Any

import gpytorch
import torch
from gpytorch.constraints import Positive
from gpytorch.kernels import RBFKernel, ScaleKernel

from bucketfill.core.errors import ModelFitError

from .settings import NumericalSettings

LOG_2PI = math.log(2.0 * math.pi)


def ard_se_kernel(d: int) -> ScaleKernel:
    """The ARD squared-exponential kernel σ0² exp(−½ Σ_i (x_i − x′_i)² / l_i²), float64."""
    kernel = ScaleKernel(
        RBFKernel(ard_num_dims=d, lengthscale_constraint=Positive()),
        outputscale_constraint=Positive(),
    )
    return kernel.double()


def dense_kernel(kernel: ScaleKernel, x1: torch.Tensor, x2: torch.Tensor) -> torch.Tensor:
    """The dense matrix k(x1, x2), (n1, n2), differentiable in x1, x2 and the hyperparameters."""
    return torch.as_tensor(kernel.forward(x1, x2))


def robust_cholesky(
    matrix: torch.Tensor, settings: NumericalSettings, what: str
) -> tuple[torch.Tensor, float]:
    """Lower Cholesky factor of ``matrix + jitter I``, escalating the jitter ×10 on failure.

    Returns (L, jitter used). Raises ``ModelFitError`` naming ``what`` when even
    ``settings.max_jitter`` fails or the matrix is not finite.
    """
    if not bool(torch.isfinite(matrix).all()):
        raise ModelFitError(f"{what} has non-finite entries")
    eye = torch.eye(matrix.shape[-1], dtype=matrix.dtype, device=matrix.device)
    jitter = settings.jitter
    while True:
        factor, info = torch.linalg.cholesky_ex(matrix + jitter * eye)
        if int(info) == 0:
            return factor, jitter
        jitter *= 10.0
        if jitter > settings.max_jitter * (1 + 1e-12):
            raise ModelFitError(
                f"Cholesky factorisation of {what} failed even with jitter {settings.max_jitter:g}"
            )


class _GaussianLogLik(torch.autograd.Function):
    """log N(y | 0, A) with the analytic gradient ½(ααᵀ − A^{-1}) (α = A^{-1} y).

    The forward factorises A once (Cholesky with the settings' jitter) and keeps A^{-1}, so the
    backward is O(N²) instead of differentiating through the factorisation.
    """

    @staticmethod
    def forward(ctx: Any, a: torch.Tensor, y: torch.Tensor, settings: NumericalSettings) -> Any:
        chol, _ = robust_cholesky(a, settings, "K_f + R")
        a_inv = torch.cholesky_inverse(chol)
        alpha = a_inv @ y
        ctx.save_for_backward(a_inv, alpha)
        n = y.shape[0]
        return (-0.5 * (y * alpha).sum() - torch.log(torch.diagonal(chol)).sum()
                - 0.5 * n * LOG_2PI)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> Any:
        a_inv, alpha = ctx.saved_tensors
        grad_a = 0.5 * grad * (alpha[:, None] * alpha[None, :] - a_inv)
        return grad_a, -grad * alpha, None


class _InverseDiagLogdet(torch.autograd.Function):
    """(diag(B^{-1}), log|B|) of a symmetric positive-definite B, with the analytic gradient
    g_ld B^{-1} − B^{-1} diag(g_diag) B^{-1} (one matrix product in the backward)."""

    @staticmethod
    def forward(ctx: Any, b: torch.Tensor, settings: NumericalSettings) -> Any:
        chol, _ = robust_cholesky(b, settings, "B = I + Λ^½ K_g Λ^½")
        b_inv = torch.cholesky_inverse(chol)
        ctx.save_for_backward(b_inv)
        return torch.diagonal(b_inv).clone(), 2.0 * torch.log(torch.diagonal(chol)).sum()

    @staticmethod
    def backward(ctx: Any, grad_diag: torch.Tensor, grad_logdet: torch.Tensor) -> Any:
        (b_inv,) = ctx.saved_tensors
        grad_b = grad_logdet * b_inv - b_inv @ (grad_diag[:, None] * b_inv)
        return grad_b, None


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
    eye = torch.eye(n, dtype=y.dtype, device=y.device)
    sqrt_lam = lam.sqrt()
    beta = lam - 0.5
    b = eye + sqrt_lam[:, None] * k_g * sqrt_lam[None, :]
    b_inv_diag, logdet_b = _InverseDiagLogdet.apply(b, settings)
    kg_beta = k_g @ beta
    mu = kg_beta + mu0
    sigma_diag = (1.0 - b_inv_diag) / lam
    clip = settings.log_noise_clip
    r = torch.exp((mu - 0.5 * sigma_diag).clamp(-clip, clip))
    log_lik = _GaussianLogLik.apply(k_f + torch.diag(r), y, settings)
    trace_term = 0.25 * sigma_diag.sum()
    kl = 0.5 * (b_inv_diag.sum() + (beta * kg_beta).sum() - n + logdet_b)
    bound = log_lik - trace_term - kl
    return BoundTerms(bound=bound, log_lik=log_lik, trace_term=trace_term, kl=kl, mu=mu,
                      sigma_diag=sigma_diag, r=r, beta=beta)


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

"""The VHGPR bound F: against an independent dense numpy transcription, gradients, fixed point."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bucketfill.core.errors import ModelFitError
from bucketfill.models import VHGPR, NumericalSettings
from bucketfill.models.gp import _box, _minimise
from bucketfill.models.likelihood import (
    SignalGP,
    VHGPRLikelihood,
    VHGPRMarginalLogLikelihood,
    robust_cholesky,
)


def _se(x: np.ndarray, lengthscales: np.ndarray, variance: float) -> np.ndarray:
    diff = (x[:, None, :] - x[None, :, :]) / lengthscales
    return variance * np.exp(-0.5 * (diff**2).sum(-1))


def dense_bound(x, y, ls_f, sf2, ls_g, sg2, mu0, lam) -> float:
    """F of METHOD.md §2 written with explicit inverses and determinants (no stable forms)."""
    n = len(y)
    k_f, k_g = _se(x, ls_f, sf2), _se(x, ls_g, sg2)
    sigma = np.linalg.inv(np.linalg.inv(k_g) + np.diag(lam))
    mu = k_g @ (lam - 0.5) + mu0
    r = np.exp(mu - np.diag(sigma) / 2)
    a = k_f + np.diag(r)
    log_n = -0.5 * y @ np.linalg.solve(a, y) - 0.5 * np.linalg.slogdet(a)[1] \
        - 0.5 * n * np.log(2 * np.pi)
    k_g_inv = np.linalg.inv(k_g)
    dm = mu - mu0
    kl = 0.5 * (np.trace(k_g_inv @ sigma) + dm @ k_g_inv @ dm - n
                + np.linalg.slogdet(k_g)[1] - np.linalg.slogdet(sigma)[1])
    return float(log_n - 0.25 * np.trace(sigma) - kl)


def _random_problem(seed: int, n: int = 25, d: int = 2):
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((n, d))
    y = np.sin(x[:, 0]) + 0.3 * rng.standard_normal(n)
    # noise lengthscales short enough that K_g is well conditioned: the dense transcription
    # inverts K_g explicitly and must itself be accurate to far better than 1e-8
    hyp = {
        "ls_f": rng.uniform(0.5, 2.0, d), "sf2": rng.uniform(0.5, 2.0),
        "ls_g": rng.uniform(0.3, 0.8, d), "sg2": rng.uniform(0.2, 1.5),
        "mu0": rng.uniform(-3.0, 0.0), "lam": rng.uniform(0.05, 2.0, n),
    }
    return x, y, hyp


def _mll(x: np.ndarray, hyp: dict, settings: NumericalSettings):
    n, d = x.shape
    lik, gp = VHGPRLikelihood(n, d), SignalGP(d)

    def f64(value) -> torch.Tensor:
        return torch.tensor(value, dtype=torch.float64)

    with torch.no_grad():
        gp.covar_module.base_kernel.lengthscale = f64(hyp["ls_f"])[None, :]
        gp.covar_module.outputscale = f64(hyp["sf2"])
        lik.noise_kernel.base_kernel.lengthscale = f64(hyp["ls_g"])[None, :]
        lik.noise_kernel.outputscale = f64(hyp["sg2"])
        lik.mu0.fill_(hyp["mu0"])
        lik.raw_log_lambda.copy_(torch.log(f64(hyp["lam"])))
    return VHGPRMarginalLogLikelihood(lik, gp, settings), lik, gp


# jitter is added inside the factorisations; make it negligible for the exact comparison
EXACT = NumericalSettings(jitter=1e-300, max_jitter=1e-300)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_bound_equals_dense_numpy_transcription(seed: int) -> None:
    x, y, hyp = _random_problem(seed)
    mll, _, _ = _mll(x, hyp, EXACT)
    with torch.no_grad():
        value = float(mll(torch.from_numpy(x), torch.from_numpy(y)))
    expected = dense_bound(x, y, **hyp)
    assert value == pytest.approx(expected, rel=1e-8)


def test_bound_gradients_match_finite_differences() -> None:
    x, y, hyp = _random_problem(3, n=15)
    mll, lik, gp = _mll(x, hyp, EXACT)
    xt, yt = torch.from_numpy(x), torch.from_numpy(y)
    params = [lik.raw_log_lambda, lik.mu0, gp.covar_module.raw_outputscale,
              gp.covar_module.base_kernel.raw_lengthscale, lik.noise_kernel.raw_outputscale,
              lik.noise_kernel.base_kernel.raw_lengthscale]
    grads = torch.autograd.grad(mll(xt, yt), params)
    h = 1e-6
    for param, grad in zip(params, grads, strict=True):
        flat = param.data.view(-1)
        for i in range(flat.numel()):
            old = float(flat[i])
            with torch.no_grad():
                flat[i] = old + h
                up = float(mll(xt, yt))
                flat[i] = old - h
                down = float(mll(xt, yt))
                flat[i] = old
            fd = (up - down) / (2 * h)
            assert float(grad.view(-1)[i]) == pytest.approx(fd, rel=1e-5, abs=1e-6)


def _heteroscedastic(n: int, seed: int):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-2, 2, (n, 1))
    sd = 0.05 + 0.5 * np.exp(-((x[:, 0] - 1) ** 2))
    return x, np.sin(2 * x[:, 0]) + sd * rng.standard_normal(n)


def test_lambda_satisfies_fixed_point_at_trained_optimum() -> None:
    # Trained to convergence; the fixed point λ = ½ − ½R((K_f+R)^{-1}_ii − α²) is checked through
    # the posterior mean it implies (μ − μ0 = K_g β): K_g is numerically singular along smooth
    # directions, where λ does not influence F and is not identified, so comparing λ entrywise
    # would test noise. The gradient of F in λ is −(K_g + ½Σ∘Σ)(λ − λ_fixed).
    x, y = _heteroscedastic(60, 3)
    model = VHGPR(settings=NumericalSettings(lambda_maxiter=1000, joint_maxiter=1000,
                                             plateau_tol=1e-12)).fit(x, y)
    residual = torch.from_numpy(model.fixed_point_residual())
    xn, _ = model._normalised_train()
    with torch.no_grad():
        k_g = model.likelihood.noise_kernel.forward(xn, xn)
        shift = (k_g @ residual).norm() / (k_g @ (model.likelihood.lam - 0.5)).norm()
    assert float(shift) < 1e-3


def test_lambda_fixed_point_entrywise_with_well_conditioned_noise_kernel() -> None:
    # Hyperparameters held, a short noise lengthscale makes K_g well conditioned, so λ is
    # identified and the fixed point must hold entry by entry.
    x, y, hyp = _random_problem(4, n=20, d=1)
    x = np.linspace(-2.0, 2.0, 20)[:, None]  # evenly spaced: no near-duplicate rows in K_g
    noise_sd = 0.05 + 0.3 * (x[:, 0] > 0)
    y = np.sin(2 * x[:, 0]) + noise_sd * np.random.default_rng(4).standard_normal(20)
    hyp["ls_g"] = np.array([0.3])
    hyp["lam"] = np.full(20, 0.5)
    mll, lik, _ = _mll(x, hyp, NumericalSettings())
    xt, yt = torch.from_numpy(x), torch.from_numpy(y)
    settings = NumericalSettings(ftol=1e-15, gtol=1e-10, plateau_tol=1e-15)
    box = _box(lik.raw_log_lambda, -12.0, 6.0)
    _minimise([box], lambda: -mll(xt, yt), 2000, settings)
    lik.set_train_inputs(xt)
    with torch.no_grad():
        k_f = mll.model.covar_module.forward(xt, xt)
        r = lik.effective_noise(NumericalSettings())
        a_inv = torch.linalg.inv(k_f + torch.diag(r))
        alpha = a_inv @ yt
        target = 0.5 - 0.5 * r * (torch.diagonal(a_inv) - alpha**2)
    np.testing.assert_allclose(lik.lam.detach().numpy(), target.numpy(), atol=1e-5)


def test_robust_cholesky_raises_model_fit_error_on_indefinite_matrix() -> None:
    with pytest.raises(ModelFitError, match="Cholesky factorisation of test matrix failed"):
        robust_cholesky(-torch.eye(3, dtype=torch.float64), NumericalSettings(), "test matrix")


def test_fit_with_non_finite_bound_raises_model_fit_error(monkeypatch) -> None:
    x, y = _heteroscedastic(20, 0)
    monkeypatch.setattr(VHGPRMarginalLogLikelihood, "forward",
                        lambda self, x, y, **kw: torch.tensor(float("nan"), requires_grad=True))
    with pytest.raises(ModelFitError, match="non-finite"):
        VHGPR(settings=NumericalSettings(lambda_solver="lbfgs")).fit(x, y)


def test_newton_fit_with_non_finite_bound_raises_model_fit_error(monkeypatch) -> None:
    from bucketfill.models import likelihood

    x, y = _heteroscedastic(20, 0)
    real = likelihood.vhgpr_fixed_point_state

    def nan_bound(*args, **kwargs):
        state = real(*args, **kwargs)
        state.bound = state.bound * float("nan")
        return state

    monkeypatch.setattr(likelihood, "vhgpr_fixed_point_state", nan_bound)
    with pytest.raises(ModelFitError, match="non-finite"):
        VHGPR(settings=NumericalSettings(lambda_solver="newton")).fit(x, y)

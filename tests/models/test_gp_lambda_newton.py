"""λ at its optimum (settings.lambda_solver = "newton"): the Newton solve of METHOD §2's
stationarity condition, the closed-form gradients at it, and fits that use them."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bucketfill.core.errors import InputError
from bucketfill.models import VHGPR, NumericalSettings
from bucketfill.models.likelihood import (
    ard_se_kernel,
    dense_kernel,
    lambda_newton_direction,
    newton_matrices,
    profile_gradients,
    solve_lambda,
    vhgpr_bound_terms,
    vhgpr_fixed_point_state,
)

NEWTON = NumericalSettings(lambda_solver="newton")
"""The Newton path of λ (the default; named so that these tests keep it if the default moves)."""

def _problem(seed: int, n: int = 40, d: int = 2, ls_g: float = 0.8):
    """Covariances k_f, k_g (n, n), a random λ, μ0 and heteroscedastic targets y."""
    rng = np.random.default_rng(seed)
    x = torch.from_numpy(rng.uniform(-2, 2, (n, d)))
    sd = 0.05 + 0.4 * (x[:, 0] > 0)
    y = torch.sin(2 * x[:, 0]) + sd * torch.from_numpy(rng.standard_normal(n))
    y = (y - y.mean()) / y.std()
    kf_mod, kg_mod = ard_se_kernel(d), ard_se_kernel(d)
    with torch.no_grad():
        kf_mod.base_kernel.lengthscale = torch.full((1, d), 0.7, dtype=torch.float64)
        kg_mod.base_kernel.lengthscale = torch.full((1, d), ls_g, dtype=torch.float64)
        kg_mod.outputscale = torch.tensor(1.3, dtype=torch.float64)
        k_f = dense_kernel(kf_mod, x, x)
        k_g = dense_kernel(kg_mod, x, x)
    lam = torch.from_numpy(rng.uniform(0.2, 1.5, n))
    mu0 = torch.tensor(-2.5, dtype=torch.float64)
    return k_f, k_g, lam, mu0, y


def _autograd(k_f, k_g, lam, mu0, y, settings=None):
    """F and its gradients in (K_f, K_g, λ, μ0) by autograd through vhgpr_bound_terms."""
    leaves = [t.clone().requires_grad_(True) for t in (k_f, k_g, lam, mu0)]
    bound = vhgpr_bound_terms(*leaves, y, settings or NumericalSettings()).bound
    grads = torch.autograd.grad(bound, leaves)
    sym = [0.5 * (grads[0] + grads[0].T), 0.5 * (grads[1] + grads[1].T)]
    return float(bound.detach()), sym[0], sym[1], grads[2], grads[3]


def _fixed_point_target(k_f, k_g, lam, mu0, y) -> np.ndarray:
    """½ − ½ R_ii([A^{-1}]_ii − α_i²), written out densely in numpy (METHOD §2)."""
    kf, kg, lm = k_f.numpy(), k_g.numpy(), lam.numpy()
    sigma = np.linalg.inv(np.linalg.inv(kg) + np.diag(lm))
    r = np.exp(kg @ (lm - 0.5) + float(mu0) - 0.5 * np.diag(sigma))
    a_inv = np.linalg.inv(kf + np.diag(r))
    alpha = a_inv @ y.numpy()
    return 0.5 - 0.5 * r * (np.diag(a_inv) - alpha**2)


@pytest.mark.parametrize("seed", [0, 1])
def test_state_bound_and_closed_form_gradients_match_autograd(seed: int) -> None:
    k_f, k_g, lam, mu0, y = _problem(seed)
    bound, g_kf, g_kg, g_lam, g_mu0 = _autograd(k_f, k_g, lam, mu0, y)
    state = vhgpr_fixed_point_state(k_f, k_g, lam, mu0, y, NumericalSettings())
    assert float(state.bound) == pytest.approx(bound, rel=1e-12)
    c_kf, c_kg, c_mu0 = profile_gradients(state, include_residual_term=True)
    torch.testing.assert_close(c_kf, g_kf, rtol=1e-9, atol=1e-10)
    torch.testing.assert_close(c_kg, g_kg, rtol=1e-9, atol=1e-10)
    assert float(c_mu0) == pytest.approx(float(g_mu0), rel=1e-10)
    # ∇_λ F = (K_g + ½ Σ∘Σ)(a − β); away from the optimum it is far from zero
    torch.testing.assert_close(state.lambda_gradient(k_g), g_lam, rtol=1e-6, atol=1e-8)
    assert float(g_lam.abs().max()) > 0.1
    # the N³ term is what the cheap form leaves out, and it matters away from the optimum
    _, cheap, _ = profile_gradients(state)
    assert float((cheap - g_kg).abs().max()) > 1e-3


def test_newton_matrices_are_the_jacobians_of_a_and_log_r() -> None:
    # D = ∂a/∂ log R and P = ∂ log R/∂λ, against autograd Jacobians of independent code
    k_f, k_g, lam, mu0, y = _problem(2, n=15)
    settings = NumericalSettings(jitter=1e-300, max_jitter=1e-300)
    state = vhgpr_fixed_point_state(k_f, k_g, lam, mu0, y, settings)
    d, p = newton_matrices(state, k_g)

    def a_of(log_r: torch.Tensor) -> torch.Tensor:
        r = torch.exp(log_r)
        a_inv = torch.linalg.inv(k_f + torch.diag(r))
        alpha = a_inv @ y
        return 0.5 * r * (alpha**2 - torch.diagonal(a_inv))

    def log_r_of(lm: torch.Tensor) -> torch.Tensor:
        sigma = torch.linalg.inv(torch.linalg.inv(k_g) + torch.diag(lm))
        return k_g @ (lm - 0.5) + mu0 - 0.5 * torch.diagonal(sigma)

    torch.testing.assert_close(d, torch.autograd.functional.jacobian(a_of, torch.log(state.r)),
                               rtol=1e-7, atol=1e-9)
    torch.testing.assert_close(p, torch.autograd.functional.jacobian(log_r_of, lam),
                               rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("shift", [0.0, 3.0])
def test_newton_direction_solves_its_system(shift: float) -> None:
    k_f, k_g, lam, mu0, y = _problem(3)
    state = vhgpr_fixed_point_state(k_f, k_g, lam, mu0, y, NumericalSettings())
    d, p = newton_matrices(state, k_g)
    system = (1.0 + shift) * torch.eye(len(lam), dtype=torch.float64) - d @ p
    expected = torch.linalg.solve(system, state.residual)
    delta = lambda_newton_direction(state, k_g, shift=shift)
    torch.testing.assert_close(delta, expected, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("seed", [0, 4])
def test_solved_lambda_satisfies_the_stationarity_condition(seed: int) -> None:
    k_f, k_g, lam, mu0, y = _problem(seed, ls_g=0.4)  # K_g well conditioned: λ identified
    settings = NumericalSettings(lambda_tol=1e-9)
    state, info = solve_lambda(k_f, k_g, lam, mu0, y, settings)
    assert info["status"] == "converged" and info["residual"] <= 1e-9
    assert 1 <= info["steps"] <= 12
    target = _fixed_point_target(k_f, k_g, state.lam, mu0, y)
    np.testing.assert_allclose(state.lam.numpy(), target, atol=1e-6)
    bound, _, g_kg, g_lam, _ = _autograd(k_f, k_g, state.lam, mu0, y)
    assert float(g_lam.abs().max()) < 1e-5  # stationary in λ
    # so the cheap gradient in K_g is the whole one, and it is ½(ββᵀ − (K_g + Λ^{-1})^{-1})
    _, cheap_kg, _ = profile_gradients(state)
    torch.testing.assert_close(cheap_kg, g_kg, rtol=1e-5, atol=1e-6)
    c_g = torch.linalg.inv(k_g + torch.diag(1.0 / state.lam))
    torch.testing.assert_close(cheap_kg, 0.5 * (torch.outer(state.beta, state.beta) - c_g),
                               rtol=1e-5, atol=1e-6)
    # a maximum: F falls along random directions from it
    gen = torch.Generator().manual_seed(seed)
    for _ in range(5):
        step = 0.05 * torch.randn(len(lam), generator=gen, dtype=torch.float64)
        moved = vhgpr_fixed_point_state(k_f, k_g, state.lam + step, mu0, y, settings)
        assert float(moved.bound) < bound


def test_plain_fixed_point_sweeps_diverge_where_newton_converges() -> None:
    # why the solve is Newton's method: λ ← ½ + a overshoots along K_g's large eigenvectors
    k_f, k_g, lam, mu0, y = _problem(5, n=60, ls_g=1.5)
    settings = NumericalSettings()
    start = torch.full_like(lam, 0.5)
    state = vhgpr_fixed_point_state(k_f, k_g, start, mu0, y, settings)
    sweep = (0.5 + state.a).clamp(*settings.lambda_bounds)
    swept = vhgpr_fixed_point_state(k_f, k_g, sweep, mu0, y, settings)
    solved, info = solve_lambda(k_f, k_g, start, mu0, y, settings)
    assert info["status"] == "converged"
    assert float(swept.bound) < float(state.bound) < float(solved.bound)


def test_solve_lambda_from_far_away_converges_to_the_same_optimum() -> None:
    k_f, k_g, lam, mu0, y = _problem(6)
    settings = NumericalSettings(lambda_tol=1e-9)
    near, _ = solve_lambda(k_f, k_g, lam, mu0, y, settings)
    far, info = solve_lambda(k_f, k_g, torch.full_like(lam, 20.0), mu0, y, settings)
    assert info["status"] == "converged"
    assert float(far.bound) == pytest.approx(float(near.bound), abs=1e-8)
    np.testing.assert_allclose(far.lam.numpy(), near.lam.numpy(), atol=1e-5)


def test_solve_lambda_rejects_bad_input() -> None:
    k_f, k_g, lam, mu0, y = _problem(7, n=10)
    settings = NumericalSettings()
    with pytest.raises(InputError, match="lam0"):
        solve_lambda(k_f, k_g, lam[:5], mu0, y, settings)
    with pytest.raises(InputError, match="lam0"):
        solve_lambda(k_f, k_g, -lam, mu0, y, settings)
    with pytest.raises(InputError, match="k_g"):
        solve_lambda(k_f, k_g[:5], lam, mu0, y, settings)
    with pytest.raises(InputError, match="y"):
        solve_lambda(k_f, k_g, lam, mu0, y * math.nan, settings)


# --------------------------------------------------------------------------- fits


def _hetero(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-2, 2, (n, 2))
    sd = 0.05 + 0.5 * np.exp(-((x[:, 0] - 1) ** 2))
    return x, np.sin(2 * x[:, 0]) + 0.3 * x[:, 1] + sd * rng.standard_normal(n)


@pytest.mark.slow
def test_newton_fit_reaches_the_bound_of_a_long_reference_run() -> None:
    # the reference: λ as L-BFGS-B variables, run far past any plateau (≈15 s); measured,
    # 6000 joint iterations end at -21.237083 where the Newton fit reaches -21.237077
    x, y = _hetero(30, 0)
    reference = VHGPR(settings=NumericalSettings(
        lambda_solver="lbfgs", lambda_maxiter=800, joint_maxiter=1500, plateau_tol=1e-12,
        ftol=1e-15, gtol=1e-9)).fit(x, y)
    fit = VHGPR(settings=NEWTON).fit(x, y)
    assert fit.bound_ >= reference.bound_ - 1e-5 * len(y)
    assert fit.fit_report["iterations"] < reference.fit_report["iterations"] / 5
    xt, yt = _hetero(400, 1)
    nlpd_fit = -float(np.mean(fit.log_predictive_density(xt, yt)))
    nlpd_ref = -float(np.mean(reference.log_predictive_density(xt, yt)))
    assert nlpd_fit <= nlpd_ref + 1e-3


def test_newton_fit_reports_a_converged_lambda_at_its_fixed_point() -> None:
    x, y = _hetero(60, 2)
    model = VHGPR(settings=NEWTON).fit(x, y)
    rep = model.fit_report
    assert rep["converged"] is True and not model.fit_warnings()
    assert rep["stages"]["lambda"]["status"] == "converged"
    assert rep["stages"]["joint"]["status"] in ("converged", "plateau")
    # the model's own fixed-point check, from its cached factors
    assert rep["lambda_residual_max"] <= 1e-6  # the last solve's tolerance is 1e-8
    assert rep["lambda_mean_shift"] < 1e-6
    run = model.fit_info_["runs"][0]
    assert run["lambda_stage"]["solves"] == run["joint_stage"]["evaluations"] + 2
    assert run["lambda_stage"]["unconverged"] == 0
    # the bound the fit reports is the one the model's parameters give
    xn, yn = model._normalised_train()
    with torch.no_grad():
        bound = float(model.mll(xn, yn)) - len(y) * math.log(model._y_std)
    assert model.bound_ == pytest.approx(bound, abs=1e-9)


def test_newton_fit_with_capped_lambda_solves_says_so() -> None:
    x, y = _hetero(40, 3)
    model = VHGPR(settings=NumericalSettings(lambda_solver="newton",
                                               lambda_newton_maxiter=1)).fit(x, y)
    rep = model.fit_report
    assert rep["lambda_unconverged_solves"] >= 1
    assert rep["lambda_unconverged_solves"] == rep["stages"]["lambda"]["unconverged"]
    assert any("solves of λ stopped before their tolerance" in w for w in model.fit_warnings())
    # a solve that cannot finish at the kept hyperparameters makes the fit unconverged
    rep_first = VHGPR(settings=NumericalSettings(lambda_solver="newton", lambda_newton_maxiter=1,
                                                 lambda_final_tol=1e-300)).fit(x, y).fit_report
    assert rep_first["stages"]["lambda"]["status"] in ("max_iter", "flat", "stalled")
    if rep_first["stages"]["lambda"]["status"] != "flat":
        assert rep_first["converged"] is False


def test_lambda_solver_setting_is_checked_and_travels() -> None:
    with pytest.raises(InputError, match="lambda_solver"):
        NumericalSettings(lambda_solver="sgd")
    with pytest.raises(InputError, match="hyper_first_step"):
        NumericalSettings(hyper_first_step=0.0)
    s = NumericalSettings(lambda_solver="lbfgs", lambda_tol=1e-7)
    assert NumericalSettings.from_dict(s.to_dict()) == s
    assert NumericalSettings().lambda_solver == "newton"


@pytest.mark.parametrize(("field", "value"), [
    ("lambda_step_reach", 0.0), ("lambda_step_reach", math.inf),
    ("lambda_step_floor", 0.0), ("lambda_step_floor", 1.0),
    ("lambda_sufficient_rise", 1.0), ("lambda_contraction", -0.5),
    ("lambda_damping_tries", 0), ("lambda_damping_factor", 1.0), ("lambda_damping_start", 0.0),
    ("lambda_damping_reset", 0.0), ("lambda_flat_rtol", math.nan),
    ("lambda_gmres_rtol", 1.5), ("lambda_gmres_rtol_min", 0.1),
    ("lambda_gmres_maxiter", 0),
])
def test_newton_solve_settings_are_checked(field: str, value: float) -> None:
    with pytest.raises(InputError, match=field):
        NumericalSettings(**{field: value})


def test_newton_solve_follows_its_settings() -> None:
    # the solve's constants come from the settings. From λ = 20 the default trust region
    # (log R moves by <= 8 per step) converges in ~40 steps; at 2 the same 50 steps end far
    # from the optimum (measured: residual 12, F -3e4 against -44). GMRES capped at one
    # iteration falls back to the dense solve: the same optimum.
    k_f, k_g, _, mu0, y = _problem(6)
    start = torch.full_like(y, 20.0)
    ref, info = solve_lambda(k_f, k_g, start, mu0, y, NumericalSettings(lambda_tol=1e-9))
    assert info["status"] == "converged"
    short, info_short = solve_lambda(k_f, k_g, start, mu0, y,
                                     NumericalSettings(lambda_tol=1e-9, lambda_step_reach=2.0))
    assert info_short["status"] == "max_iter" and info_short["steps"] == 50
    assert float(short.bound) < float(ref.bound) - 100.0
    capped, info_capped = solve_lambda(k_f, k_g, start, mu0, y,
                                       NumericalSettings(lambda_tol=1e-9, lambda_gmres_maxiter=1))
    assert info_capped["status"] == "converged"
    assert float(capped.bound) == pytest.approx(float(ref.bound), abs=1e-8)

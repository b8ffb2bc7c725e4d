"""SparseVHGPR and its likelihood against independent references: Monte Carlo and numerical
integration of the likelihood, GPyTorch's own VariationalELBO and predictive path, VHGPR's bound
and predictions when the inducing inputs are the training inputs, finite differences."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import gpytorch
import numpy as np
import pytest
import scipy.integrate
import torch
from sparse_roundoff import roundoff_tol

from bucketfill.core.errors import BundleError, InputError
from bucketfill.models import VHGPR, HeteroscedasticGaussianLikelihood, SparseVHGPR
from bucketfill.models.bundle import MANIFEST_FILE, seal_manifest
from bucketfill.models.likelihood import dense_kernel, se_kernel_matrix
from bucketfill.models.sparse import ChainedSVGP, SparseSettings, _dense_moments_kl, _NegativeELBO

FAST = SparseSettings(max_steps=150, init_points=60, batch_size=64)


def _data(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-2, 2, (n, 2))
    sd = 0.05 + 0.4 * (x[:, 0] > 0)
    return x, np.sin(2 * x[:, 0]) + 0.3 * x[:, 1] + sd * rng.standard_normal(n)


def _two_task(mean: torch.Tensor, var: torch.Tensor) -> Any:
    """A two-task distribution (n, 2) with independent entries of the given moments (n, 2)."""
    mvns = [gpytorch.distributions.MultivariateNormal(mean[:, k], torch.diag(var[:, k]))
            for k in range(2)]
    return gpytorch.distributions.MultitaskMultivariateNormal.from_independent_mvns(mvns)


@pytest.fixture(scope="module")
def moments() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    mean = torch.tensor([[0.3, -1.0], [-0.5, 0.4], [1.2, -2.5]], dtype=torch.float64)
    var = torch.tensor([[0.2, 0.5], [0.05, 1.5], [0.6, 0.1]], dtype=torch.float64)
    y = torch.tensor([0.1, 0.9, -0.4], dtype=torch.float64)
    return mean, var, y


@pytest.fixture(scope="module")
def fitted() -> tuple[SparseVHGPR, np.ndarray, np.ndarray]:
    x, y = _data(300)
    return SparseVHGPR(num_inducing=20, training=FAST).fit(x, y), x, y


# ---------------------------------------------------------------------------- the likelihood


def test_expected_log_prob_matches_a_monte_carlo_estimate(moments) -> None:
    mean, var, y = moments
    lik = HeteroscedasticGaussianLikelihood()
    got = lik.expected_log_prob(y, _two_task(mean, var))
    gen = torch.Generator().manual_seed(0)
    draws = mean + var.sqrt() * torch.randn(400_000, 3, 2, generator=gen, dtype=torch.float64)
    logp = torch.distributions.Normal(draws[..., 0], torch.exp(0.5 * draws[..., 1])).log_prob(y)
    mc, se = logp.mean(0), logp.std(0) / math.sqrt(draws.shape[0])
    assert torch.all((got - mc).abs() < 4 * se + 1e-9), (got, mc, se)


def test_expected_log_prob_matches_its_closed_form(moments) -> None:
    mean, var, y = moments
    got = HeteroscedasticGaussianLikelihood().expected_log_prob(y, _two_task(mean, var))
    m_f, v_f, m_g, v_g = mean[:, 0], var[:, 0], mean[:, 1], var[:, 1]
    closed = -0.5 * (math.log(2 * math.pi) + m_g
                     + ((y - m_f) ** 2 + v_f) * torch.exp(-m_g + v_g / 2))
    torch.testing.assert_close(got, closed, rtol=1e-10, atol=1e-10)


def test_marginal_density_matches_numerical_integration(moments) -> None:
    mean, var, y = moments
    pred = HeteroscedasticGaussianLikelihood(quadrature_nodes=32)(_two_task(mean, var))
    logp = pred.log_prob(y)
    for i in range(3):
        m_f, v_f, m_g, v_g = (float(v) for v in (mean[i, 0], var[i, 0], mean[i, 1], var[i, 1]))

        def integrand(g: float, i: int = i, m_f: float = m_f, v_f: float = v_f,
                      m_g: float = m_g, v_g: float = v_g) -> float:
            s2 = v_f + math.exp(g)
            return (math.exp(-0.5 * (float(y[i]) - m_f) ** 2 / s2) / math.sqrt(2 * math.pi * s2)
                    * math.exp(-0.5 * (g - m_g) ** 2 / v_g) / math.sqrt(2 * math.pi * v_g))

        ref, _ = scipy.integrate.quad(integrand, m_g - 12 * math.sqrt(v_g),
                                      m_g + 12 * math.sqrt(v_g), epsabs=1e-14)
        assert float(logp[i]) == pytest.approx(math.log(ref), abs=1e-6)
    torch.testing.assert_close(pred.mean, mean[:, 0])
    torch.testing.assert_close(pred.variance, var[:, 0] + torch.exp(mean[:, 1] + var[:, 1] / 2),
                               rtol=1e-8, atol=0)


def test_conditional_is_normal_with_variance_exp_g() -> None:
    samples = torch.tensor([[[0.5, math.log(0.04)], [-1.0, 0.0]]], dtype=torch.float64)
    cond = HeteroscedasticGaussianLikelihood()(samples)
    torch.testing.assert_close(cond.mean, torch.tensor([[0.5, -1.0]], dtype=torch.float64))
    torch.testing.assert_close(cond.stddev, torch.tensor([[0.2, 1.0]], dtype=torch.float64))


def test_likelihood_refuses_a_single_latent_function() -> None:
    lik = HeteroscedasticGaussianLikelihood()
    one = gpytorch.distributions.MultivariateNormal(torch.zeros(3, dtype=torch.float64),
                                                    torch.eye(3, dtype=torch.float64))
    with pytest.raises(InputError, match="two-latent model"):
        lik(one)
    with pytest.raises(InputError, match="observations"):
        lik.expected_log_prob(torch.zeros(5, dtype=torch.float64),
                              _two_task(torch.zeros(3, 2, dtype=torch.float64),
                                        torch.ones(3, 2, dtype=torch.float64)))
    with pytest.raises(InputError, match="quadrature_nodes"):
        HeteroscedasticGaussianLikelihood(quadrature_nodes=1)


# ---------------------------------------------------------------------------- the bound


def _random_model(n: int, m: int, d: int, seed: int = 0) -> tuple[ChainedSVGP, torch.Tensor,
                                                                  torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(n, d, generator=gen, dtype=torch.float64)
    y = torch.randn(n, generator=gen, dtype=torch.float64)
    gp = ChainedSVGP(torch.randn(2, m, d, generator=gen, dtype=torch.float64))
    dist = gp.base_strategy._variational_distribution
    with torch.no_grad():
        dist.variational_mean.copy_(torch.randn(2, m, generator=gen, dtype=torch.float64))
        dist.chol_variational_covar.mul_(0.4).add_(
            0.05 * torch.randn(2, m, m, generator=gen, dtype=torch.float64))
        gp.mean_module.mu0.fill_(-1.3)
        gp.covar_module.base_kernel.lengthscale = torch.rand(2, 1, d, generator=gen,
                                                             dtype=torch.float64) + 0.5
    gp.base_strategy.variational_params_initialized.fill_(1)
    gp.train()
    return gp, x, y


def test_dense_bound_equals_gpytorch_variational_elbo_and_its_gradient() -> None:
    gp, x, y = _random_model(50, 7, 3)
    lik = HeteroscedasticGaussianLikelihood()
    params = list(gp.parameters())
    reference = -gpytorch.mlls.VariationalELBO(lik, gp, num_data=200)(gp(x), y)
    ref_grad = torch.autograd.grad(reference, params)
    for dense in (True, False):
        loss = _NegativeELBO(gp, lik, 200, dense=dense)(x, y, 1 / 50)
        grad = torch.autograd.grad(loss, params)
        assert float(loss) == pytest.approx(float(reference), rel=1e-10)
        for g, r in zip(grad, ref_grad, strict=True):
            torch.testing.assert_close(g, r, rtol=1e-7, atol=1e-10)


def test_dense_moments_equal_gpytorch_predictive_moments() -> None:
    gp, x, _ = _random_model(30, 6, 2, seed=1)
    with torch.no_grad():
        (m_f, v_f, m_g, v_g), _ = _dense_moments_kl(gp, x)
        out = gp(x)
    torch.testing.assert_close(torch.stack([m_f, m_g], -1), out.mean)
    torch.testing.assert_close(torch.stack([v_f, v_g], -1), out.variance)


def _sparse_copy_of_exact(exact: VHGPR, x: np.ndarray, y: np.ndarray,
                          jitter: float) -> SparseVHGPR:
    """A SparseVHGPR with Z = X, VHGPR's hyperparameters, and q(u) set to VHGPR's posterior
    of f and g at X (whitened, in the numerically stable forms); ``jitter`` on K_zz."""
    n = x.shape[0]
    sp = SparseVHGPR(num_inducing=n, input_names=exact.input_names,
                     training=SparseSettings(inducing_jitter=jitter))
    sp.input_names, sp.n_inputs = list(exact.input_names), x.shape[1]
    sp.train_X, sp.train_y = x.copy(), y.copy()
    sp._set_normalisation(exact._x_mean, exact._x_std, exact._y_mean, exact._y_std)
    xn, yn = sp._normalised_train()
    sp._build_modules(x.shape[1], n)
    terms = exact._terms
    eye = torch.eye(n, dtype=torch.float64)
    with torch.no_grad():
        kf, kg = (dense_kernel(k, xn, xn) for k in (exact.gp.covar_module,
                                                    exact.likelihood.noise_kernel))
        a = kf + torch.diag(terms.r)
        sqrt_lam = exact.likelihood.lam.sqrt()
        b = eye + sqrt_lam[:, None] * kg * sqrt_lam[None, :]
        means, chols = [], []
        lf = torch.linalg.cholesky(kf + jitter * eye)
        lg = torch.linalg.cholesky(kg + jitter * eye)
        # q(f) = N(K A^{-1} y, K − K A^{-1} K): whitened N(Lᵀ A^{-1} y, I − Lᵀ A^{-1} L)
        means.append(lf.T @ torch.linalg.solve(a, yn))
        chols.append(eye - lf.T @ torch.linalg.solve(a, lf))
        # q(g) = N(K β + μ0, K − K Λ^½ B^{-1} Λ^½ K)
        means.append(lg.T @ terms.beta)
        chols.append(eye - lg.T @ (sqrt_lam[:, None]
                                   * torch.linalg.solve(b, sqrt_lam[:, None] * lg)))
        gp = sp.gp
        gp.covar_module.base_kernel.lengthscale = torch.stack([
            exact.gp.covar_module.base_kernel.lengthscale,
            exact.likelihood.noise_kernel.base_kernel.lengthscale])
        gp.covar_module.outputscale = torch.stack([exact.gp.covar_module.outputscale,
                                                   exact.likelihood.noise_kernel.outputscale])
        gp.mean_module.mu0.copy_(exact.likelihood.mu0)
        base = gp.base_strategy
        base.inducing_points.copy_(xn.expand(2, -1, -1))
        dist = base._variational_distribution
        dist.variational_mean.copy_(torch.stack(means))
        dist.chol_variational_covar.copy_(torch.stack(
            [torch.linalg.cholesky(0.5 * (s + s.T)) for s in chols]))
        base.variational_params_initialized.fill_(1)
    sp._build_cache()
    sp._fitted = True
    return sp


def test_with_inducing_inputs_at_the_data_the_bound_and_predictions_are_vhgprs() -> None:
    rng = np.random.default_rng(4)
    x = np.sort(rng.uniform(-2, 2, 40))[:, None]
    y = np.sin(2 * x[:, 0]) + (0.05 + 0.5 * (x[:, 0] > 0)) * rng.standard_normal(40)
    exact = VHGPR().fit(x, y)
    assert not exact.fit_report["noise_collapsed"]
    # the bound (normalised units) with a jitter far below K_f's smallest useful eigenvalue
    sp = _sparse_copy_of_exact(exact, x, y, jitter=1e-10)
    xn, yn = sp._normalised_train()
    with torch.no_grad():
        moments, kl = _dense_moments_kl(sp.gp, xn)
        elbo = sp.likelihood.expected_log_prob_from_moments(yn, *moments).sum() - kl
    assert float(elbo) == pytest.approx(float(exact._terms.bound), abs=5e-4)
    # predictions with the default jitter 1e-6 (the cache solves against K_zz)
    sp = _sparse_copy_of_exact(exact, x, y, jitter=SparseSettings().inducing_jitter)
    xt = np.linspace(-2.5, 2.5, 31)[:, None]
    mean_s, var_s = sp.predict(xt)
    mean_e, var_e = exact.predict(xt)
    np.testing.assert_allclose(mean_s, mean_e, atol=2e-3 * y.std())
    np.testing.assert_allclose(var_s, var_e, rtol=2e-3, atol=2e-6 * y.var())  # jitter 1e-6
    yt = np.sin(2 * xt[:, 0])
    # (where the predictive sd is 0.01 the jitter's 0.7 % of the variance moves a density
    # three sds out by 0.02 nats)
    np.testing.assert_allclose(sp.log_predictive_density(xt, yt),
                               exact.log_predictive_density(xt, yt), atol=0.03)


def test_a_fit_with_all_inputs_inducing_lands_near_vhgpr() -> None:
    x, y = _data(80, seed=2)
    xt, yt = _data(400, seed=3)
    exact = VHGPR().fit(x, y)
    sp = SparseVHGPR(num_inducing=200, training=SparseSettings(max_steps=300)).fit(x, y)
    assert sp.num_inducing_used == 80
    nlpd_s = -sp.log_predictive_density(xt, yt).mean()
    nlpd_e = -exact.log_predictive_density(xt, yt).mean()
    assert nlpd_s == pytest.approx(nlpd_e, abs=0.05)
    # the ELBO is a bound on the same marginal likelihood as F, and the fit starts from F
    assert sp.bound_ == pytest.approx(exact.bound_, abs=0.02 * abs(exact.bound_) + 1.0)


# ---------------------------------------------------------------------------- the model


def test_fit_learns_the_two_noise_levels(fitted) -> None:
    model, _, _ = fitted
    xq = np.array([[-1.0, 0.0], [1.0, 0.0]])
    with torch.no_grad():
        sd = model.latent(torch.from_numpy(xq)).noise_variance.sqrt().numpy()
    assert sd[0] == pytest.approx(0.05, rel=0.5)
    assert sd[1] == pytest.approx(0.45, rel=0.3)
    assert model.fit_report["stages"]["adam"]["iterations"] == FAST.max_steps
    assert math.isfinite(model.bound_)


def test_cached_latent_equals_gpytorchs_predictive_in_raw_units(fitted) -> None:
    model, _, _ = fitted
    xq = torch.from_numpy(_data(25, seed=9)[0])
    with torch.no_grad():
        lat = model.latent(xq)
        out = model.gp((xq - model._x_mean_t) / model._x_std_t)
    s = model._y_std
    # the cache solves against K_zz once (L^{-T} m, L^{-T}(S − I)L^{-1}); GPyTorch solves per
    # query (L^{-1} k*): equal up to K_zz's conditioning
    tol = {"rtol": 1e-4, "atol": 1e-5}
    torch.testing.assert_close(lat.a, out.mean[:, 0] * s + model._y_mean, **tol)
    torch.testing.assert_close(lat.c2, out.variance[:, 0] * s**2, **tol)
    torch.testing.assert_close(lat.mu, out.mean[:, 1] + 2 * math.log(s), **tol)
    torch.testing.assert_close(lat.s2, out.variance[:, 1], **tol)
    # and log_density is the likelihood's predictive mixture of the same moments
    yq = torch.linspace(-1, 1, 25, dtype=torch.float64)
    gh = model.likelihood.__class__(model.settings.quadrature_nodes)
    ref = gh(out).log_prob((yq - model._y_mean) / s) - math.log(s)
    torch.testing.assert_close(model.log_density(xq, yq), ref, **tol)


def _per_function_moments(model: SparseVHGPR, xn: torch.Tensor) -> list[torch.Tensor]:
    """(a, c2, mu, s2) in normalised units the straightforward way: each function's kernel on
    its own (se_kernel_matrix), then k α and σ0² + kᵀ W k from the cached α and W."""
    out = []
    for c in model._cache:
        k = se_kernel_matrix(xn, c["z"], c["ls"], c["os"])
        out += [k @ c["alpha"], (c["prior_var"] + ((k @ c["w"]) * k).sum(1)).clamp_min(0.0)]
    out[2] = out[2] + model._mu0
    return out


def test_fused_prediction_equals_the_per_function_formulas_to_round_off(fitted) -> None:
    model, _, _ = fitted
    z = model.gp.base_strategy.inducing_points.detach()
    # f's and g's inducing inputs moved apart in training: the fused kernel serves both sets
    assert float((z[0] - z[1]).abs().max()) > 1e-3
    xq = torch.from_numpy(_data(400, seed=11)[0] * 1.3)  # inside and outside the data
    xn = (xq - model._x_mean_t) / model._x_std_t
    with torch.no_grad():
        lat = model._latent_normalised(xn)
        ref = _per_function_moments(model, xn)
    eps = torch.finfo(torch.float64).eps
    tols = []
    for k in range(4):
        c = model._cache[k // 2]
        if k % 2 == 0:  # a mean: a weighted sum of kernel entries of relative round-off ~eps
            tols.append(1e3 * eps * float(c["alpha"].abs().sum() * c["os"]) + 1e3 * eps)
        else:  # a variance σ0² + kᵀWk: the kernel's round-off times Σ|W| (~1/jitter)
            tols.append(1e3 * eps * float(c["w"].abs().sum() * c["os"] ** 2))
    for k, (value, r) in enumerate(zip(lat, ref, strict=True)):
        err = float((value - r).abs().max())
        assert err <= tols[k], (k, err, tols[k])
    # the same moments when a gradient is asked for (no in-place passes; torch may order the
    # batched product's sums differently then, so to the same round-off)
    xg = xn.clone().requires_grad_(True)
    lat_g = model._latent_normalised(xg)
    for k, (value, r) in enumerate(zip(lat_g, lat, strict=True)):
        assert value.requires_grad
        err = float((value.detach() - r).abs().max())
        assert err <= tols[k], (k, err, tols[k])


def test_predict_agrees_with_gpytorchs_model_and_likelihood(fitted) -> None:
    model, _, _ = fitted
    xq = _data(60, seed=12)[0]
    mean, var = model.predict(xq)
    xn = (torch.from_numpy(xq) - model._x_mean_t) / model._x_std_t
    with torch.no_grad():
        q = model.gp(xn)  # the GPyTorch path: q(f, g) (n, 2), then the likelihood's p(y)
        marginal = model.likelihood(q)
    s = model._y_std
    # the cache's solve against K_zz against GPyTorch's per-query solve (as above)
    tol = {"rtol": 1e-4, "atol": 1e-5}
    np.testing.assert_allclose(mean, marginal.mean.numpy() * s + model._y_mean, **tol)
    noise = torch.exp(q.mean[:, 1] + 0.5 * q.variance[:, 1])
    np.testing.assert_allclose(var, (q.variance[:, 0] + noise).numpy() * s**2, **tol)
    # the likelihood's Gauss–Hermite E[e^g] against predict's closed form exp(μ + s²/2)
    np.testing.assert_allclose(var, marginal.variance.numpy() * s**2, rtol=1e-3)


def test_latent_gradient_matches_finite_differences(fitted) -> None:
    model, _, _ = fitted
    x0 = torch.tensor([[0.3, -0.7], [-1.1, 0.4]], dtype=torch.float64)
    xg = x0.clone().requires_grad_(True)
    lat = model.latent(xg)
    for name in ("a", "c2", "mu", "s2"):
        grad, = torch.autograd.grad(getattr(lat, name).sum(), xg, retain_graph=True)
        # c2 = k** + k*ᵀ W k* (and s2) cancel to ~1e-10, so the difference's round-off is
        # ~1e-10 / h: at h = 1e-4 it reached 2.6e-6 for a fit from another exact start
        h = 1e-3
        for j in range(2):
            step = torch.zeros_like(x0)
            step[:, j] = h
            with torch.no_grad():
                fd = (getattr(model.latent(x0 + step), name)
                      - getattr(model.latent(x0 - step), name)) / (2 * h)
            torch.testing.assert_close(grad[:, j], fd, rtol=1e-3, atol=2e-6)


def test_latent_jet_matches_autograd_gradients_and_their_differences(fitted) -> None:
    model, _, _ = fitted
    x0 = torch.tensor([[0.3, -0.7], [-1.1, 0.4], [1.5, 1.2]], dtype=torch.float64)
    jet = model.latent_jet(x0, cols=[0, 1])
    lat = model.latent(x0)

    def grad_of(name: str, x: torch.Tensor) -> torch.Tensor:
        xg = x.clone().requires_grad_(True)
        out, = torch.autograd.grad(getattr(model.latent(xg), name).sum(), xg)
        return out

    # the variances cancel to ~1e-10 (see the finite-difference test above), so a central
    # difference of their gradients at h carries ~1e-10/h of round-off, which with torch's
    # thread count (other tests in the same worker) reached the 2e-6 bound at h = 1e-4; at
    # h = 1e-3 the truncation error (~h² · the third derivative) stays far inside rtol 1e-3
    h = 1e-3
    for name in ("a", "c2", "mu", "s2"):
        # the variances k** + kᵀWk cancel: W = L^{-T}(S − I)L^{-1} has entries up to ~1/jitter,
        # so the jet's factorised kernel and latent's fused one differ by the kernel's
        # round-off times Σ|W| (sparse_roundoff; ~1e-11 at one BLAS thread, 1.1e-9 seen with
        # the thread count an earlier service test in the worker left)
        torch.testing.assert_close(getattr(jet, name), getattr(lat, name), rtol=1e-9,
                                   atol=max(1e-9, roundoff_tol(model, name)))
        torch.testing.assert_close(getattr(jet, "d" + name), grad_of(name, x0),
                                   rtol=1e-5, atol=1e-5)
        for j in range(2):
            step = torch.zeros_like(x0)
            step[:, j] = h
            fd = (grad_of(name, x0 + step) - grad_of(name, x0 - step)) / (2 * h)
            torch.testing.assert_close(getattr(jet, "h" + name)[:, j], fd, rtol=1e-3,
                                       atol=2e-6, msg=name)


def test_save_load_round_trip(fitted, tmp_path: Path) -> None:
    model, _, _ = fitted
    model.save(tmp_path / "m", metrics={"note": 1})
    back = SparseVHGPR.load(tmp_path / "m")
    xq = _data(50, seed=5)[0]
    for a, b in zip(model.predict(xq), back.predict(xq), strict=True):
        np.testing.assert_array_equal(a, b)
    assert back.num_inducing == 20 and back.training == FAST
    assert back.hyperparameters() == model.hyperparameters()
    assert back.bound_ == model.bound_
    assert back.fit_report["stages"] == model.fit_report["stages"]


def test_load_refuses_a_bundle_whose_inducing_count_was_edited(fitted, tmp_path: Path) -> None:
    model, _, _ = fitted
    path = model.save(tmp_path / "m")
    manifest = json.loads((path / MANIFEST_FILE).read_text())
    manifest["sparse"]["num_inducing"] = 7
    (path / MANIFEST_FILE).write_text(json.dumps(seal_manifest(manifest)))
    with pytest.raises(BundleError, match="shape"):
        SparseVHGPR.load(path)
    manifest["sparse"]["training"]["batch_size"] = 0
    (path / MANIFEST_FILE).write_text(json.dumps(seal_manifest(manifest)))
    with pytest.raises(BundleError, match="batch_size"):
        SparseVHGPR.load(path)


def test_a_vhgpr_bundle_is_not_a_sparse_one(tmp_path: Path) -> None:
    x, y = _data(30)
    VHGPR().fit(x, y).save(tmp_path / "v")
    with pytest.raises(BundleError, match="expected a 'sparse-vhgpr'"):
        SparseVHGPR.load(tmp_path / "v")


@pytest.mark.parametrize("init", ["kmeans", "greedy"])
def test_inducing_inputs_start_spread_over_the_data(init: str) -> None:
    x, y = _data(400, seed=6)
    model = SparseVHGPR(num_inducing=12, training=SparseSettings(
        max_steps=1, init_points=50, inducing_init=init, learn_inducing=False)).fit(x, y)
    z = model.gp.base_strategy.inducing_points.detach()[0] * model._x_std_t + model._x_mean_t
    assert z.shape == (12, 2)
    assert torch.unique(z, dim=0).shape[0] == 12
    # every quadrant of the input square holds some
    quadrants = {(bool(a > 0), bool(b > 0)) for a, b in z.tolist()}
    assert len(quadrants) == 4
    assert float(z.abs().max()) <= 2.0


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"num_inducing": 0}, "num_inducing"),
    ({"num_inducing": 2.5}, "num_inducing"),
    ({"num_inducing": True}, "num_inducing"),
    ({"training": {"max_steps": 3}}, "training"),
    ({"seed": "a"}, "seed"),
])
def test_constructor_refuses_bad_arguments(kwargs, field) -> None:
    with pytest.raises(InputError) as info:
        SparseVHGPR(**kwargs)
    assert info.value.field == field


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"batch_size": 0}, "batch_size"),
    ({"learning_rate": -1.0}, "learning_rate"),
    ({"learning_rate": math.nan}, "learning_rate"),
    ({"inducing_init": "random"}, "inducing_init"),
    ({"device": "tpu"}, "device"),
    ({"decay_start": 1.5}, "decay_start"),
    ({"init_points": 1}, "init_points"),
])
def test_sparse_settings_refuse_bad_values(kwargs, field) -> None:
    with pytest.raises(InputError) as info:
        SparseSettings(**kwargs)
    assert info.value.field == field


def test_sparse_settings_from_dict_refuses_unknown_keys() -> None:
    with pytest.raises(InputError, match="unknown sparse settings"):
        SparseSettings.from_dict({"max_steps": 5, "epochs": 3})
    assert SparseSettings.from_dict(FAST.to_dict()) == FAST


def test_bad_data_and_queries_are_refused(fitted) -> None:
    model, _, _ = fitted
    with pytest.raises(InputError, match="NaN"):
        SparseVHGPR().fit(np.array([[0.0], [np.nan], [1.0]]), np.zeros(3))
    with pytest.raises(InputError, match="not fitted"):
        SparseVHGPR().predict(np.zeros((2, 1)))
    with pytest.raises(InputError, match="2 columns"):
        model.predict(np.zeros((3, 3)))
    with pytest.raises(InputError, match=r"torch\.Tensor"):
        model.latent(np.zeros((3, 2)))
    with pytest.raises(InputError, match="rows"):
        model.log_predictive_density(np.zeros((3, 2)), np.zeros(4))

"""The closed-form jet of the latent moments (models.jet) and of the scoop cost, against autograd
gradients and central differences of them; and the optimiser driven by it."""

import numpy as np
import pytest
import torch

from bucketfill.core.errors import InputError
from bucketfill.models import VHGPR, HomoscedasticGP
from bucketfill.models.control import (
    ControlSettings,
    optimise_scoop,
    scoop_cost,
    scoop_cost_jet,
)

BOUNDS = np.array([[0.0, 0.04], [0.0, 0.12], [0.0, 0.08]])
FIELDS = ("a", "c2", "mu", "s2")


@pytest.fixture(scope="module", params=[VHGPR, HomoscedasticGP], ids=["vhgpr", "homo"])
def model(request):
    rng = np.random.default_rng(5)
    n = 90
    S = rng.uniform(0, 1.5, size=(n, 2))
    U = rng.uniform(BOUNDS[:, 0], BOUNDS[:, 1], size=(n, 3))
    y = S[:, 0] * (0.5 + 2.5 * U[:, 1]) + 1.5 * U[:, 0]
    y = y + (0.02 + 0.05 * S[:, 0]) * rng.normal(size=n)
    return request.param(seed=0).fit(np.hstack([S, U]), y)


def _test_inputs(model, m=7, seed=1):
    rng = np.random.default_rng(seed)
    X = np.asarray(model.train_X)
    lo, hi = X.min(0), X.max(0)
    return torch.as_tensor(rng.uniform(lo, hi, size=(m, X.shape[1])))


def _autograd_grad(fn, X, cols):
    x = X.clone().requires_grad_(True)
    out = fn(x)
    if not out.requires_grad:  # a constant (the homoscedastic GP's noise)
        return torch.zeros(X.shape[0], len(cols), dtype=X.dtype)
    return torch.autograd.grad(out.sum(), x)[0][:, cols]


def _reference(fn, X, cols, h=1e-6):
    """Autograd gradient and the central difference of it (Hessian) in ``cols``."""
    g = _autograd_grad(fn, X, cols)
    rows = []
    for c in cols:
        e = torch.zeros_like(X)
        e[:, c] = h
        rows.append((_autograd_grad(fn, X + e, cols) - _autograd_grad(fn, X - e, cols)) / (2 * h))
    return g, torch.stack(rows, dim=1)


@pytest.mark.parametrize("cols", [[2, 3, 4], [0, 1, 2, 3, 4], [1]])
def test_latent_jet_matches_autograd(model, cols):
    X = _test_inputs(model)
    jet = model.latent_jet(X, cols)
    lat = model.latent(X)
    for name in FIELDS:
        value = getattr(jet, name)
        torch.testing.assert_close(value, getattr(lat, name), rtol=1e-9, atol=1e-12)
        g, H = _reference(lambda x, name=name: getattr(model.latent(x), name), X, cols)
        scale = float(H.abs().max()) + 1e-12
        torch.testing.assert_close(getattr(jet, "d" + name), g, rtol=1e-7, atol=1e-10)
        assert float((getattr(jet, "h" + name) - H).abs().max()) <= 1e-5 * scale, name
        # symmetric Hessians
        hess = getattr(jet, "h" + name)
        torch.testing.assert_close(hess, hess.transpose(1, 2))


def test_latent_jet_rejects_bad_columns(model):
    X = _test_inputs(model)
    for cols in ([], [0, 0], [5], [-1]):
        with pytest.raises(InputError, match="cols"):
            model.latent_jet(X, cols)
    with pytest.raises(InputError):
        model.latent_jet(X[:, :3], [0])


def test_scoop_cost_jet_matches_autograd(model):
    X = _test_inputs(model, m=9, seed=2)
    S, U = X[:, :2], X[:, 2:]
    for y_d in (0.4, 0.95):
        cost, grad, hess = scoop_cost_jet(model, S, U, y_d)
        torch.testing.assert_close(cost, scoop_cost(model, S, U, y_d)[0], rtol=1e-9, atol=1e-12)

        def fn(x, y_d=y_d):
            return scoop_cost(model, x[:, :2], x[:, 2:], y_d)[0]

        g, H = _reference(fn, X, [2, 3, 4])
        torch.testing.assert_close(grad, g, rtol=1e-7, atol=1e-10)
        assert float((hess - H).abs().max()) <= 1e-5 * float(H.abs().max())


def test_analytic_newton_reaches_the_same_optimum_as_finite_differences(model):
    rng = np.random.default_rng(4)
    S = rng.uniform(0.2, 1.4, size=(6, 2))
    for y_d in (0.4, 0.65, 0.95):
        exact = optimise_scoop(model, S, y_d, BOUNDS, ControlSettings(hessian="analytic"))
        fd = optimise_scoop(model, S, y_d, BOUNDS, ControlSettings(hessian="fd"))
        for a, b in zip(exact, fd, strict=True):
            assert a.status != "failed"
            # the same local minimum: equal costs to the optimiser's resolution
            assert a.cost == pytest.approx(b.cost, rel=1e-6, abs=1e-9)
            np.testing.assert_allclose(a.action, b.action, atol=2e-4 * BOUNDS[:, 1].max())

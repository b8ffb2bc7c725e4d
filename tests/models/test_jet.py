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


@pytest.fixture(scope="module")
def soil_models():
    rng = np.random.default_rng(7)
    m = 150
    S0 = rng.uniform(0, 1.2, size=(m, 2))
    v = 0.025 * rng.integers(1, 9, m)
    Xi = np.column_stack([S0, v])
    return [VHGPR(seed=1).fit(Xi, S0[:, 0] + 5.0 * v + (0.02 + 0.1 * v) * rng.normal(size=m)),
            VHGPR(seed=2).fit(Xi, S0[:, 1] + 0.03 * rng.normal(size=m))]


def test_predicted_warm_starts_track_the_optimum_to_first_order(model):
    from bucketfill.models.control import _predicted_starts

    s_bar = np.array([[0.7, 0.6]])
    y_d = 0.65
    head = optimise_scoop(model, s_bar, y_d, BOUNDS)[0]
    for h in (0.02, 0.01):
        s = s_bar + h * np.array([[1.0, -0.5]])
        truth = optimise_scoop(model, s, y_d, BOUNDS, starts=head.action[None, None])[0].action
        pred = _predicted_starts(model, s_bar, [head], s, 1, y_d, BOUNDS, 2)[0]
        err_pred = np.abs(pred - truth).max()
        err_plain = np.abs(head.action - truth).max()
        # first order: the prediction's error is a small fraction of the optimum's move
        assert err_pred <= 0.2 * err_plain + 1e-9, (h, err_pred, err_plain)


def test_predicted_warm_starts_give_the_same_decision_and_costs(model, soil_models):
    from bucketfill.models.control import decide_transition

    for s0, y_d in ((0.3, 0.65), (0.8, 0.95), (1.2, 0.4)):
        s = np.array([s0, 0.5])
        runs = {w: decide_transition(model, soil_models, s, y_d, 0.2, 0.025, BOUNDS,
                                     settings=ControlSettings(warm_start=w))
                for w in ("option", "predicted")}
        a, b = runs["option"], runs["predicted"]
        assert a.decision == b.decision
        assert a.scoop_cost == pytest.approx(b.scoop_cost, rel=1e-9)
        for oa, ob in zip(a.drag_options, b.drag_options, strict=True):
            # the same optima to the optimiser's resolution: far inside the Monte Carlo error
            assert abs(oa.cost - ob.cost) <= 1e-3 * oa.stderr + 1e-9 * abs(oa.cost)

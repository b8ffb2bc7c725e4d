"""The closed-form jet of the latent moments (models.jet) and of the scoop cost, against autograd
gradients and central differences of them; and the optimiser driven by it."""

import numpy as np
import pytest
import torch
from toy_fill import BOUNDS, toy_fill_model

from bucketfill.core.errors import InputError
from bucketfill.models import VHGPR, HomoscedasticGP
from bucketfill.models.control import (
    ControlSettings,
    optimise_scoop,
    scoop_cost,
    scoop_cost_jet,
)

FIELDS = ("a", "c2", "mu", "s2")


@pytest.fixture(scope="module", params=[VHGPR, HomoscedasticGP], ids=["vhgpr", "homo"])
def model(request):
    return toy_fill_model(request.param)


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
        # the samples at the scoop's tolerance, where both starts reach the same optima (the
        # samples' own looser stop is test_sample_tolerance's)
        runs = {w: decide_transition(model, soil_models, s, y_d, 0.2, 0.025, BOUNDS,
                                     settings=ControlSettings(warm_start=w, sample_gtol=None))
                for w in ("option", "predicted")}
        a, b = runs["option"], runs["predicted"]
        assert a.decision == b.decision
        assert a.scoop_cost == pytest.approx(b.scoop_cost, rel=1e-9)
        for oa, ob in zip(a.drag_options, b.drag_options, strict=True):
            # the same optima to the optimiser's resolution (a sample stops where no step
            # gains more than ftol): far inside the Monte Carlo error
            assert abs(oa.cost - ob.cost) <= (1e-3 * oa.stderr + 1e-9 * abs(oa.cost)
                                              + ControlSettings().ftol)


# --- the fused jet (numpy) and the optimiser on it ------------------------------------------


@pytest.mark.parametrize("cols", [[2, 3, 4], [0, 1, 2, 3, 4], [1]])
def test_fused_jet_equals_the_bound_jet(model, cols):
    X = _test_inputs(model, m=9).numpy()
    ref = model.latent_jet(torch.as_tensor(X), cols)
    bound = model.bind_fused_jet(X, cols)
    rows = np.array([4, 0, 7])
    for curvature in (True, False):
        jet = bound.at(None, X[:, cols], curvature=curvature)
        part = bound.at(rows, X[rows][:, cols], curvature=curvature)
        for name in ref._fields:
            want = getattr(ref if curvature else model.latent_jet(torch.as_tensor(X), cols,
                                                                   curvature=False), name)
            got = getattr(jet, name)
            if want is None:
                assert got is None, name
                continue
            want = want.numpy()
            scale = float(np.abs(want).max()) + 1e-12
            if "c2" in name or "s2" in name:
                # a variance is its prior minus a quadratic form that nearly cancels it: its
                # round-off is relative to the prior, not to the small difference (a subset of
                # the rows, blocked differently, reached 1.4e-10 of c2 itself)
                scale += float(bound.plan.prior.max())
            assert np.abs(got - want).max() <= 1e-9 * scale, (name, curvature)
            # a subset of the rows: the same to round-off (the products block differently)
            assert np.abs(getattr(part, name) - got[rows]).max() <= 1e-10 * scale, name


def test_fused_curvature_of_some_columns_is_the_block_of_all(model):
    X = _test_inputs(model, m=6).numpy()
    cols = [2, 3, 4]
    bound = model.bind_fused_jet(X, cols)
    _, state = bound.evaluate(None, X[:, cols])
    qc2, qs2 = bound.curvature(state)
    free = np.array([[1, 1, 1], [1, 0, 1], [0, 0, 1], [0, 1, 1], [1, 1, 0], [0, 0, 0]], bool)
    qc2_f, qs2_f = bound.curvature(state, free)
    mask = free[:, :, None] & free[:, None, :]
    np.testing.assert_allclose(qc2_f, qc2 * mask, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(qs2_f, qs2 * mask, rtol=1e-12, atol=1e-14)
    only_f = bound.curvature(state, None, terms=(True, False))
    np.testing.assert_array_equal(only_f[1], 0.0)
    np.testing.assert_allclose(only_f[0], qc2, rtol=1e-12, atol=1e-14)


def test_fused_jet_refuses_bad_inputs(model):
    X = _test_inputs(model).numpy()
    with pytest.raises(InputError, match="cols"):
        model.bind_fused_jet(X, [0, 0])
    with pytest.raises(InputError, match="X"):
        model.bind_fused_jet(X[:, :3], [0])
    bad = X.copy()
    bad[0, 0] = np.nan
    with pytest.raises(InputError, match="X"):
        model.bind_fused_jet(bad, [0])


def test_fused_jet_plan_follows_a_refit():
    rng = np.random.default_rng(8)
    X = rng.uniform(0, 1, size=(40, 3))
    m = VHGPR(seed=0).fit(X, X[:, 0] + 0.05 * rng.normal(size=40))
    first = m.bind_fused_jet(X[:3], [2]).at(None, X[:3, 2:]).a
    m.fit(X, 2.0 * X[:, 1] + 0.05 * rng.normal(size=40))
    again = m.bind_fused_jet(X[:3], [2]).at(None, X[:3, 2:]).a
    np.testing.assert_allclose(again, m.latent(torch.as_tensor(X[:3])).a.numpy(), rtol=1e-9)
    assert np.abs(again - first).max() > 0.1


def test_fused_optimiser_takes_the_bound_jet_loops_steps(model):
    """The numpy Newton loop on the fused jet and the torch loop on the bound jet: the same
    iterations and optima (to round-off) from the same starts, problem by problem."""
    from bucketfill.models.control import (
        _fused_scoop,
        _jet_derivatives,
        _starts,
        minimise_on_unit_box,
    )

    rng = np.random.default_rng(6)
    S = rng.uniform(0.2, 1.4, size=(5, 2))
    settings = ControlSettings(curvature_reuse_rtol=0.0)
    lo = torch.as_tensor(BOUNDS[:, 0])
    width = torch.as_tensor(BOUNDS[:, 1] - BOUNDS[:, 0])
    for y_d in (0.4, 0.95):
        U0 = _starts(model, S, y_d, BOUNDS, settings)
        S_rep = torch.as_tensor(np.repeat(S, U0.shape[1], axis=0))
        derivs = _jet_derivatives(model, S_rep, y_d, lo, width, S_rep.shape[0])
        ref = minimise_on_unit_box(lambda z, i: None,
                                   (torch.as_tensor(U0.reshape(-1, 3)) - lo) / width, settings,
                                   derivs=derivs)
        fused, _ = _fused_scoop(model, S, y_d, BOUNDS, settings, U0, None)
        np.testing.assert_array_equal(fused.iterations, ref.iterations.numpy())
        np.testing.assert_array_equal(fused.converged, ref.converged.numpy())
        np.testing.assert_allclose(fused.f, ref.f.numpy(), rtol=1e-9)
        np.testing.assert_allclose(fused.z, ref.z.numpy(), atol=1e-8)


def test_reusing_the_noise_curvature_keeps_the_optima(model):
    rng = np.random.default_rng(9)
    S = rng.uniform(0.2, 1.4, size=(8, 2))
    for y_d in (0.4, 0.65, 0.95):
        exact = optimise_scoop(model, S, y_d, BOUNDS, ControlSettings(curvature_reuse_rtol=0.0))
        reuse = optimise_scoop(model, S, y_d, BOUNDS)
        for a, b in zip(exact, reuse, strict=True):
            assert a.status == b.status == "converged"
            assert b.cost == pytest.approx(a.cost, rel=1e-10)
            # the same optimum to the optimiser's resolution (flat directions: see above)
            np.testing.assert_allclose(b.action, a.action, atol=2e-5 * BOUNDS[:, 1].max())


REFERENCE = ControlSettings(hessian="fd", warm_start="option", sample_gtol=None)


@pytest.mark.parametrize("sampler", ["importance", "quadrature"])
def test_fast_path_decides_and_costs_as_the_reference_path(model, soil_models, sampler):
    """The fused jet, its Newton loop, predicted starts and the reused curvature against the
    path before them (forward-difference Hessians on autograd, option warm starts), on fixed
    states: the same decisions, the scoop-now cost to 1e-8 and each option's cost far inside
    its error (the same optima; the samples differ only where a run stopped on its iteration
    cap: measured at most 3e-7 of the Monte Carlo standard error, 0.011 of the quadrature's
    much smaller error estimate)."""
    from bucketfill.models.control import decide_transition

    for s0, y_d in ((0.3, 0.65), (0.8, 0.95), (1.2, 0.4), (0.6, 0.65)):
        s = np.array([s0, 0.5])
        ref = decide_transition(model, soil_models, s, y_d, 0.2, 0.025, BOUNDS,
                                settings=replace_sampler(REFERENCE, sampler))
        # both with the samples at the scoop's tolerance (test_sample_tolerance checks the
        # samples' own looser stop against it)
        fast = decide_transition(model, soil_models, s, y_d, 0.2, 0.025, BOUNDS,
                                 settings=ControlSettings(sampler=sampler, sample_gtol=None))
        assert fast.decision == ref.decision
        assert fast.scoop_cost == pytest.approx(ref.scoop_cost, rel=1e-8)
        for a, b in zip(fast.drag_options, ref.drag_options, strict=True):
            assert abs(a.cost - b.cost) <= 0.05 * b.stderr + 1e-9 * abs(b.cost), (a, b)


def replace_sampler(settings, sampler):
    from dataclasses import replace

    return replace(settings, sampler=sampler)


def _quadratic_problem(Q, z_min):
    """``derivs``/``curvature`` of f(z) = ½ (z − z*)ᵀ Q (z − z*) for the numpy loop, counting
    the evaluated rows."""
    calls = {"rows": 0}

    def derivs(z, idx):
        calls["rows"] += z.shape[0]
        d = z - z_min[idx]
        f = 0.5 * np.einsum("ri,ij,rj->r", d, Q, d)
        r = z.shape[0]
        return f, d @ Q, np.broadcast_to(Q, (r, 3, 3)).copy(), np.zeros((r, 1)), np.zeros((r, 1))

    def curvature(idx, state, aux, free, H):
        return np.zeros((idx.size, 3, 3))

    return derivs, curvature, calls


def test_numpy_loop_stops_where_no_step_can_pass_the_ftol_test():
    from bucketfill.models import control

    Q = 1e-2 * np.eye(3)
    z_min = np.full((2, 3), 0.5)
    # problem 0: gradient 2e-7 (above gtol) but the model gains 2e-12 (below ftol);
    # problem 1: a real step to take
    z0 = z_min + np.array([[2e-5, 0.0, 0.0], [0.2, -0.1, 0.05]])
    settings = ControlSettings()
    derivs, curvature, calls = _quadratic_problem(Q, z_min)
    res = control._minimise_dense_np(derivs, curvature, z0, settings, None)
    assert res.converged.all() and not res.failed.any()
    np.testing.assert_array_equal(res.z[0], z0[0])  # not moved, and never evaluated again
    np.testing.assert_allclose(res.z[1], z_min[1], atol=1e-9)
    # without the rule, the line search tries each step size on problem 0 and takes none
    old = control._MODEL_GAIN_FTOL
    try:
        control._MODEL_GAIN_FTOL = 0.0
        derivs0, curvature0, calls0 = _quadratic_problem(Q, z_min)
        res0 = control._minimise_dense_np(derivs0, curvature0, z0, settings, None)
    finally:
        control._MODEL_GAIN_FTOL = old
    np.testing.assert_array_equal(res0.z, res.z)
    np.testing.assert_array_equal(res0.iterations, res.iterations)
    assert calls["rows"] < calls0["rows"]


def test_numpy_loop_reports_a_problem_whose_derivatives_overflow_failed():
    from bucketfill.models import control

    Q = np.eye(3)
    z_min = np.full((2, 3), 0.3)
    base, curvature, _ = _quadratic_problem(Q, z_min)

    def derivs(z, idx):
        f, g, H, aux, state = base(z, idx)
        wild = idx == 1  # problem 1: its derivatives overflow
        return (np.where(wild, np.inf, f), np.where(wild[:, None], np.inf, g),
                np.where(wild[:, None, None], np.inf, H), aux, state)

    res = control._minimise_dense_np(derivs, curvature, np.full((2, 3), 0.8), ControlSettings(),
                                     None)
    assert res.failed.tolist() == [False, True]
    assert res.converged.tolist() == [True, False]
    np.testing.assert_allclose(res.z[0], 0.3, atol=1e-6)
    np.testing.assert_array_equal(res.z[1], 0.8)  # stopped where it was

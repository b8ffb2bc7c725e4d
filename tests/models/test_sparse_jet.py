"""SparseVHGPR's closed-form jets (``latent_jet``, ``bind_jet`` -> ``BoundLatentJet.at``) against
autograd gradients of ``latent`` and central differences of them, as tests/models/test_jet.py
does for VHGPR; and the scoop optimiser driven by them.

The sparse variances are σ0² + k(x)ᵀ W k(x) with W = L^{-T}(S − I)L^{-1}, whose entries reach
~1/jitter: two evaluations of the same variance that differ only in the kernel's round-off
(the jet's factorised kernel, the prediction's fused one) differ by ~eps · Σ|W| · σ0⁴, so the
tolerances below are that scale (``_var_tol``) rather than VHGPR's 1e-9."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from sparse_roundoff import roundoff_tol
from toy_fill import BOUNDS, toy_fill_data

from bucketfill.core.errors import InputError
from bucketfill.models import SparseSettings, SparseVHGPR
from bucketfill.models.control import ControlSettings, optimise_scoop, scoop_cost, scoop_cost_jet
from bucketfill.models.gp import BoundLatentJet
from bucketfill.models.jet import LatentJet

FIELDS = ("a", "c2", "mu", "s2")


@pytest.fixture(scope="module")
def model() -> SparseVHGPR:
    """A fill-like model on [s (2), u (3)]: the toy world's 400 points."""
    settings = SparseSettings(max_steps=200, init_points=80, batch_size=128)
    return SparseVHGPR(num_inducing=25, seed=0, training=settings).fit(*toy_fill_data(400))


def _test_inputs(model: SparseVHGPR, m: int = 7, seed: int = 1) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    X = np.asarray(model.train_X)
    lo, hi = X.min(0), X.max(0)
    return torch.as_tensor(rng.uniform(lo, hi, size=(m, X.shape[1])))


_tol = roundoff_tol


def _shortest_lengthscale(model: SparseVHGPR) -> float:
    ls = model.gp.covar_module.base_kernel.lengthscale.detach().reshape(2, -1)
    return float((ls * model._x_std_t).min())


def _autograd_grad(model: SparseVHGPR, name: str, X: torch.Tensor, cols: list[int]
                   ) -> torch.Tensor:
    x = X.clone().requires_grad_(True)
    out = getattr(model.latent(x), name)
    return torch.autograd.grad(out.sum(), x)[0][:, cols]


def _reference(model: SparseVHGPR, name: str, X: torch.Tensor, cols: list[int],
               h: float = 1e-4) -> tuple[torch.Tensor, torch.Tensor]:
    """Autograd gradient and its central difference (the Hessian) in ``cols``. h = 1e-4 (raw
    units, inputs span ~0.1–1.5): the variances' round-off (``_tol``) over h stays below
    the difference's truncation error."""
    g = _autograd_grad(model, name, X, cols)
    rows = []
    for c in cols:
        e = torch.zeros_like(X)
        e[:, c] = h
        rows.append((_autograd_grad(model, name, X + e, cols)
                     - _autograd_grad(model, name, X - e, cols)) / (2 * h))
    return g, torch.stack(rows, dim=1)


def _check_jet(model: SparseVHGPR, jet: LatentJet, X: torch.Tensor, cols: list[int]) -> None:
    lat = model.latent(X.clone())
    for name in FIELDS:
        atol = _tol(model, name)
        torch.testing.assert_close(getattr(jet, name), getattr(lat, name).detach(), rtol=0,
                                   atol=atol, msg=name)
        g, H = _reference(model, name, X, cols)
        # a derivative's round-off: the value's over the shortest lengthscale (raw units)
        torch.testing.assert_close(getattr(jet, "d" + name), g, rtol=1e-9,
                                   atol=atol / _shortest_lengthscale(model), msg=name)
        hess = getattr(jet, "h" + name)
        scale = float(H.abs().max()) + 1e-12
        assert float((hess - H).abs().max()) <= 1e-5 * scale, name
        torch.testing.assert_close(hess, hess.transpose(1, 2))


@pytest.mark.parametrize("cols", [[2, 3, 4], [0, 1, 2, 3, 4], [1]])
def test_bound_jet_matches_autograd_and_differences(model, cols) -> None:
    X = _test_inputs(model)
    bound = model.bind_jet(X, cols)
    assert isinstance(bound, BoundLatentJet)
    torch.testing.assert_close(bound.cols, torch.as_tensor(cols))
    jet = bound.at(None, X[:, cols])
    assert isinstance(jet, LatentJet)
    assert jet.qc2 is not None and jet.qs2 is not None
    _check_jet(model, jet, X, cols)
    # latent_jet is the same bound jet evaluated at X's own values
    for a, b in zip(jet, model.latent_jet(X, cols), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_bound_jet_at_new_values_of_some_rows_is_the_jet_at_the_moved_inputs(model) -> None:
    X = _test_inputs(model, m=9, seed=3)
    cols = [2, 3, 4]
    bound = model.bind_jet(X, cols)
    rows = torch.tensor([7, 0, 4])
    rng = np.random.default_rng(8)
    values = torch.as_tensor(rng.uniform(BOUNDS[:, 0], BOUNDS[:, 1], size=(3, 3)))
    jet = bound.at(rows, values)
    moved = X[rows].clone()
    moved[:, cols] = values
    _check_jet(model, jet, moved, cols)
    # the bound factors are X's outside cols: what X held in cols does not matter
    other = X.clone()
    other[:, cols] = 0.0
    again = model.bind_jet(other, cols).at(rows, values)
    for a, b in zip(jet, again, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-14)


def test_bound_jet_without_curvature_leaves_out_only_the_jt_w_j_terms(model) -> None:
    X = _test_inputs(model, m=5, seed=4)
    cols = [2, 3, 4]
    bound = model.bind_jet(X, cols)
    full = bound.at(None, X[:, cols], curvature=True)
    part = bound.at(None, X[:, cols], curvature=False)
    assert part.qc2 is None and part.qs2 is None
    assert full.qc2 is not None and full.qs2 is not None
    for name in ("a", "c2", "mu", "s2", "da", "dc2", "dmu", "ds2", "ha", "hmu"):
        torch.testing.assert_close(getattr(part, name), getattr(full, name), rtol=0, atol=0)
    torch.testing.assert_close(part.hc2 + full.qc2, full.hc2, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(part.hs2 + full.qs2, full.hs2, rtol=1e-10, atol=1e-12)
    assert float(full.qc2.abs().max()) > 0  # the term is there to leave out


def test_bind_jet_rejects_bad_columns_and_inputs(model) -> None:
    X = _test_inputs(model)
    for cols in ([], [0, 0], [5], [-1]):
        with pytest.raises(InputError, match="cols"):
            model.bind_jet(X, cols)
    with pytest.raises(InputError):
        model.bind_jet(X[:, :3], [0])
    with pytest.raises(InputError, match="not fitted"):
        SparseVHGPR().bind_jet(X, [0])


def test_scoop_cost_jet_matches_autograd(model) -> None:
    X = _test_inputs(model, m=9, seed=2)
    S, U = X[:, :2], X[:, 2:]
    for y_d in (0.4, 0.95):
        cost, grad, hess = scoop_cost_jet(model, S, U, y_d)
        ref = scoop_cost(model, S, U, y_d)[0]
        torch.testing.assert_close(cost, ref, rtol=1e-7, atol=1e-10)
        Xg = X.clone().requires_grad_(True)
        g = torch.autograd.grad(scoop_cost(model, Xg[:, :2], Xg[:, 2:], y_d)[0].sum(), Xg)[0]
        torch.testing.assert_close(grad, g[:, 2:], rtol=1e-5, atol=1e-8)
        h = 1e-4
        rows = []
        for c in range(2, 5):
            e = torch.zeros_like(X)
            e[:, c] = h
            gp_, gm_ = (torch.autograd.grad(scoop_cost(
                model, xx[:, :2], xx[:, 2:], y_d)[0].sum(), xx)[0][:, 2:]
                for xx in ((X + e).requires_grad_(True), (X - e).requires_grad_(True)))
            rows.append((gp_ - gm_) / (2 * h))
        H = torch.stack(rows, dim=1)
        assert float((hess - H).abs().max()) <= 1e-4 * float(H.abs().max())


def test_the_optimiser_takes_the_analytic_path_and_finds_the_fd_optimum(model, monkeypatch
                                                                         ) -> None:
    calls: list[str] = []

    def counting(name: str):
        original = getattr(SparseVHGPR, name)

        def bound(self, X, cols):
            calls.append(name)
            return original(self, X, cols)
        return bound

    # the controller binds the model's closed-form jet (bind_jet, or a fused evaluation of the
    # same jet where the model offers one) instead of differencing autograd gradients
    for name in ("bind_jet", "bind_fused_jet"):
        if callable(getattr(SparseVHGPR, name, None)):
            monkeypatch.setattr(SparseVHGPR, name, counting(name))
    rng = np.random.default_rng(4)
    S = rng.uniform(0.2, 1.4, size=(6, 2))
    for y_d in (0.4, 0.65, 0.95):
        exact = optimise_scoop(model, S, y_d, BOUNDS, ControlSettings(hessian="analytic"))
        assert calls, "the analytic Hessian path did not bind the sparse model's jet"
        calls.clear()
        fd = optimise_scoop(model, S, y_d, BOUNDS, ControlSettings(hessian="fd"))
        assert not calls  # the finite-difference path is the other one
        for a, b in zip(exact, fd, strict=True):
            assert a.status != "failed"
            # the same local minimum: equal costs to the optimiser's resolution; the actions
            # to 1e-3 of the box (the fill surface is flat along the drag length near some
            # optima: actions 4.7e-5 apart at costs equal to 1e-6 were seen)
            assert a.cost == pytest.approx(b.cost, rel=1e-6, abs=1e-9)
            np.testing.assert_allclose(a.action, b.action, atol=1e-3 * BOUNDS[:, 1].max())


@pytest.mark.parametrize("cols", [[2, 3, 4], [1]])
def test_fused_jet_of_a_sparse_model_equals_its_bound_jet_and_latent(model, cols) -> None:
    """The controller's fused evaluation of the same kernel terms (where the model offers it):
    the jitter of the prior variance comes through the terms' scaling (``_jet_kernels``)."""
    if not callable(getattr(model, "bind_fused_jet", None)):
        pytest.skip("no fused jet in this version")
    X = _test_inputs(model, m=9, seed=6)
    ref = model.latent_jet(X, cols)
    lat = model.latent(X.clone())
    jet = model.bind_fused_jet(X.numpy(), cols).at(None, X[:, cols].numpy())
    for name in FIELDS:
        got = getattr(jet, name)
        np.testing.assert_allclose(got, getattr(lat, name).detach().numpy(), rtol=0,
                                   atol=_tol(model, name), err_msg=name)
        # the derivatives: the values' round-off over the shortest lengthscale, once or twice
        ell = _shortest_lengthscale(model)
        for prefix, atol in (("d", _tol(model, name) / ell), ("h", _tol(model, name) / ell**2)):
            want = getattr(ref, prefix + name).numpy()
            np.testing.assert_allclose(getattr(jet, prefix + name), want, rtol=1e-9, atol=atol,
                                       err_msg=prefix + name)

"""The controller's cooperative cancellation hook (``should_stop``) on small analytic models."""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
import pytest
import torch

from bucketfill.core.errors import WorkCancelled
from bucketfill.models.control import decide_transition, optimise_scoop

BOUNDS = np.array([[0.0, 0.04], [0.0, 0.12], [0.0, 0.08]])
DRAG_STEP = 0.025


class _Lat(NamedTuple):
    a: torch.Tensor
    c2: torch.Tensor
    mu: torch.Tensor
    s2: torch.Tensor

    @property
    def variance(self) -> torch.Tensor:
        return self.c2 + torch.exp(self.mu + 0.5 * self.s2)


class _Fill:
    """Fill mean s0 (0.5 + 2.5 u2) + 1.5 u1 with a small constant noise, over x = [s, u]."""

    def __init__(self) -> None:
        rng = np.random.default_rng(0)
        S = np.column_stack([rng.uniform(0, 1.6, 40), rng.normal(0, 0.3, 40)])
        U = rng.uniform(BOUNDS[:, 0], BOUNDS[:, 1], size=(40, 3))
        self.train_X = np.hstack([S, U])
        self.train_y = S[:, 0] * (0.5 + 2.5 * U[:, 1]) + 1.5 * U[:, 0]

    def latent(self, X: torch.Tensor) -> _Lat:
        a = X[:, 0] * (0.5 + 2.5 * X[:, 3]) + 1.5 * X[:, 2] - 3.0 * (X[:, 4] - 0.04) ** 2
        one = torch.ones_like(a)
        return _Lat(a, 1e-4 * one, math.log(4e-4) * one, 1e-3 * one)


class _Soil:
    """Soil component j after dragging v: s_j + 5 v (j = 0) or s_j, with a small noise."""

    def __init__(self, j: int) -> None:
        self.j = j

    def latent(self, X: torch.Tensor) -> _Lat:
        a = X[:, self.j] + (5.0 * X[:, -1] if self.j == 0 else 0.0)
        one = torch.ones_like(a)
        return _Lat(a, 1e-4 * one, math.log(1e-3) * one, 1e-3 * one)

    def log_density_from_latent(self, lat: _Lat, y: torch.Tensor) -> torch.Tensor:
        var = lat.c2 + torch.exp(lat.mu + 0.5 * lat.s2)
        return -0.5 * ((y - lat.a) ** 2 / var + torch.log(2 * math.pi * var))


class _Counter:
    """A should_stop that answers True from its ``stop_at``-th call on."""

    def __init__(self, stop_at: float = math.inf) -> None:
        self.calls = 0
        self.stop_at = stop_at

    def __call__(self) -> bool:
        self.calls += 1
        return self.calls >= self.stop_at


def _decide(**kwargs: Any) -> Any:
    return decide_transition(
        _Fill(), [_Soil(0), _Soil(1)], [[0.6, 0.1]], 0.65, 4 * DRAG_STEP, DRAG_STEP, BOUNDS,
        k=16, **kwargs,
    )


def test_optimise_scoop_with_a_silent_hook_is_unchanged():
    S = np.array([[0.4, 0.0], [0.9, 0.2]])
    plain = optimise_scoop(_Fill(), S, 0.65, BOUNDS)
    hook = _Counter()
    hooked = optimise_scoop(_Fill(), S, 0.65, BOUNDS, should_stop=hook)
    assert hook.calls > 0
    for a, b in zip(plain, hooked, strict=True):
        np.testing.assert_array_equal(a.action, b.action)
        assert (a.cost, a.status, a.iterations) == (b.cost, b.status, b.iterations)


def test_decision_with_a_silent_hook_is_unchanged():
    plain = _decide()
    hooked = _decide(should_stop=_Counter())
    assert hooked.decision == plain.decision
    assert hooked.scoop_cost == plain.scoop_cost
    assert [o.cost for o in hooked.drag_options] == [o.cost for o in plain.drag_options]


def test_hook_that_answers_true_stops_the_optimiser():
    with pytest.raises(WorkCancelled):
        optimise_scoop(_Fill(), [[0.4, 0.0]], 0.65, BOUNDS, should_stop=_Counter(stop_at=1))


@pytest.mark.parametrize("stop_at", [1, 2, 5])
def test_hook_stops_the_decision_at_the_check_that_answers_true(stop_at: int):
    hook = _Counter(stop_at=stop_at)
    with pytest.raises(WorkCancelled):
        _decide(should_stop=hook)
    assert hook.calls == stop_at  # nothing is asked, nor run, after the stop


def test_decision_checks_its_hook_in_every_stage():
    hook = _Counter()
    _decide(should_stop=hook)
    # the entry, and per optimiser iteration at least once, in both optimiser stages
    assert hook.calls >= 3


# --- the fused path (a fitted GP fill model: closed-form jets, the numpy Newton loop) ---------


@pytest.fixture(scope="module")
def gp_models() -> tuple[Any, list[Any]]:
    from bucketfill.models import VHGPR

    rng = np.random.default_rng(2)
    n = 60
    S = np.column_stack([rng.uniform(0, 1.6, n), rng.normal(0, 0.3, n)])
    U = rng.uniform(BOUNDS[:, 0], BOUNDS[:, 1], size=(n, 3))
    y = S[:, 0] * (0.5 + 2.5 * U[:, 1]) + 1.5 * U[:, 0] + 0.03 * rng.normal(size=n)
    fill = VHGPR(seed=0).fit(np.hstack([S, U]), y)
    return fill, [_Soil(0), _Soil(1)]


def _decide_gp(models: tuple[Any, list[Any]], **kwargs: Any) -> Any:
    fill, soil = models
    return decide_transition(fill, soil, [[0.6, 0.1]], 0.65, 4 * DRAG_STEP, DRAG_STEP, BOUNDS,
                             k=16, **kwargs)


def test_fused_path_with_a_silent_hook_is_unchanged(gp_models: Any) -> None:
    assert callable(getattr(gp_models[0], "bind_fused_jet", None))
    plain = _decide_gp(gp_models)
    hook = _Counter()
    hooked = _decide_gp(gp_models, should_stop=hook)
    assert hook.calls >= 3
    assert hooked.decision == plain.decision and hooked.scoop_cost == plain.scoop_cost
    assert [o.cost for o in hooked.drag_options] == [o.cost for o in plain.drag_options]


def test_fused_path_stops_at_the_check_that_answers_true(gp_models: Any) -> None:
    calls = _Counter()
    _decide_gp(gp_models, should_stop=calls)
    # stops in the heads' optimiser, between the stages and in the samples' optimiser
    for stop_at in (1, 2, calls.calls // 2, calls.calls - 1, calls.calls):
        hook = _Counter(stop_at=stop_at)
        with pytest.raises(WorkCancelled):
            _decide_gp(gp_models, should_stop=hook)
        assert hook.calls == stop_at
    with pytest.raises(WorkCancelled):
        optimise_scoop(gp_models[0], [[0.4, 0.0]], 0.65, BOUNDS, should_stop=_Counter(1))

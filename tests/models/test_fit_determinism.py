"""A VHGPR fit is a function of its data and seed: the same bits every time."""

import numpy as np
import torch

from bucketfill.models.gp import VHGPR
from bucketfill.models.likelihood import (
    lambda_newton_direction,
    newton_matrices,
    vhgpr_fixed_point_state,
)
from bucketfill.models.settings import NumericalSettings


def _problem(n: int = 90):
    g = torch.Generator().manual_seed(4)
    x = torch.randn(n, 3, generator=g, dtype=torch.float64)
    d2 = ((x[:, None, :] - x[None, :, :]) ** 2).sum(-1)
    return (torch.exp(-0.5 * d2), 0.5 * torch.exp(-0.25 * d2),
            torch.randn(n, generator=g, dtype=torch.float64))


def test_the_newton_direction_of_lambda_is_the_same_bits_every_call() -> None:
    k_f, k_g, y = _problem()
    lam = torch.full((y.shape[0],), 0.5, dtype=torch.float64)
    state = vhgpr_fixed_point_state(k_f, k_g, lam, torch.tensor(-2.0, dtype=torch.float64), y,
                                    NumericalSettings())
    sigma = state.sigma()
    matrices = newton_matrices(state, k_g, sigma)
    first = lambda_newton_direction(state, k_g, sigma, 0.0, matrices)
    assert all(torch.equal(first, lambda_newton_direction(state, k_g, sigma, 0.0, matrices))
               for _ in range(5))


def test_two_fits_of_the_same_data_are_identical() -> None:
    rng = np.random.default_rng(2)
    x = rng.uniform(-1, 1, size=(70, 2))
    y = np.sin(2 * x[:, 0]) + (0.05 + 0.2 * (x[:, 1] > 0)) * rng.standard_normal(70)
    a, b = VHGPR(seed=0).fit(x, y), VHGPR(seed=0).fit(x, y)
    assert a.bound_ == b.bound_
    for key, value in a._state().items():
        assert torch.equal(value, b._state()[key]), key

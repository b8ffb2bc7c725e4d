"""The central predictive interval: exact quantiles of the Gauss–Hermite mixture."""

import numpy as np
import pytest
from scipy.stats import norm

from bucketfill.core.errors import InputError
from bucketfill.models.predictive import central_interval


def test_without_noise_uncertainty_the_interval_is_the_normal_one():
    a, c2, mu = np.array([0.5]), np.array([0.001]), np.array([np.log(0.003)])
    lo, hi = central_interval(a, c2, mu, np.zeros(1), 0.9)
    half = norm.ppf(0.95) * np.sqrt(0.004)
    assert lo[0] == pytest.approx(0.5 - half, rel=1e-9)
    assert hi[0] == pytest.approx(0.5 + half, rel=1e-9)


def test_interval_covers_its_probability_of_monte_carlo_draws():
    rng = np.random.default_rng(0)
    a, c2, mu, s2 = 0.6, 0.0004, np.log(0.002), 1.5  # strongly uncertain noise: heavy tails
    g = mu + np.sqrt(s2) * rng.normal(size=400_000)
    y = a + np.sqrt(c2 + np.exp(g)) * rng.normal(size=g.size)
    for p in (0.5, 0.9, 0.99):
        lo, hi = central_interval(np.array([a]), np.array([c2]), np.array([mu]),
                                  np.array([s2]), p)
        cover = np.mean((y >= lo[0]) & (y <= hi[0]))
        assert cover == pytest.approx(p, abs=0.004)


def test_heavy_tails_widen_the_interval_beyond_the_moment_matched_normal():
    a, c2, mu, s2 = np.array([0.6]), np.array([0.0]), np.array([np.log(0.002)]), np.array([2.0])
    _lo, hi = central_interval(a, c2, mu, s2, 0.99)
    sd = np.sqrt(np.exp(mu + s2 / 2))
    assert hi[0] - a[0] > norm.ppf(0.995) * sd[0]


@pytest.mark.parametrize("p", [0.0, 1.0, -0.5, float("nan")])
def test_probability_outside_the_open_unit_interval_is_refused(p):
    with pytest.raises(InputError):
        central_interval(np.zeros(1), np.ones(1), np.zeros(1), np.zeros(1), p)


def test_density_from_repeated_moments_equals_the_density_at_repeated_inputs():
    import torch

    from bucketfill.models import VHGPR

    rng = np.random.default_rng(1)
    X = rng.uniform(0, 1, (40, 2))
    y = np.sin(3 * X[:, 0]) + (0.05 + 0.2 * X[:, 1]) * rng.normal(size=40)
    m = VHGPR(seed=0).fit(X, y)
    Xs = torch.as_tensor(rng.uniform(0, 1, (3, 2)))
    ys = torch.as_tensor(rng.normal(size=12))
    lat = m.latent(Xs)
    repeated = type(lat)(*(t.repeat_interleave(4) for t in lat))
    direct = m.log_density(Xs.repeat_interleave(4, dim=0), ys)
    np.testing.assert_allclose(m.log_density_from_latent(repeated, ys).numpy(), direct.numpy(),
                               rtol=1e-12)
    with pytest.raises(InputError):
        m.log_density_from_latent(lat, ys)

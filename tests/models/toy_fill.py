"""The toy world that the jet, compiled-loop, sample-tolerance and sparse-jet tests share: its
data (a fill that grows with the soil state and the action, with noise that grows with the
state), the small fill model fitted to 90 of its points, and two soil models of its drag."""

import numpy as np

BOUNDS = np.array([[0.0, 0.04], [0.0, 0.12], [0.0, 0.08]])
"""The action box of the toy world (m)."""


def toy_fill_data(n):
    """``n`` points (seed 5) of the toy world: inputs [s (2), u (3)] (n, 5) and fills (n,); the
    fill grows with s and the drag, its noise with s0."""
    rng = np.random.default_rng(5)
    S = rng.uniform(0, 1.5, size=(n, 2))
    U = rng.uniform(BOUNDS[:, 0], BOUNDS[:, 1], size=(n, 3))
    y = S[:, 0] * (0.5 + 2.5 * U[:, 1]) + 1.5 * U[:, 0]
    y = y + (0.02 + 0.05 * S[:, 0]) * rng.normal(size=n)
    return np.hstack([S, U]), y


def toy_fill_model(cls):
    """``cls`` (VHGPR or HomoscedasticGP) fitted to the toy world's 90 points (seed 5)."""
    return cls(seed=0).fit(*toy_fill_data(90))


def toy_soil_models():
    """The two soil-state models of the toy world's drag: each component grows with the
    dragged length (120 points, seed 11), VHGPR fits."""
    from bucketfill.models import VHGPR

    rng = np.random.default_rng(11)
    X = np.column_stack([rng.uniform(0, 1.5, 120), rng.uniform(0, 1.5, 120),
                         rng.uniform(0, 0.3, 120)])
    return [VHGPR(seed=0).fit(X, X[:, c] + 0.8 * X[:, 2] + 0.03 * rng.normal(size=120))
            for c in (0, 1)]

"""The small fill model that the jet, compiled-loop and sample-tolerance tests share: 90 points
of a toy world whose fill grows with the soil state and the action, with noise that grows with
the state; and two soil models of its drag."""

import numpy as np

BOUNDS = np.array([[0.0, 0.04], [0.0, 0.12], [0.0, 0.08]])
"""The action box of the toy world (m)."""


def toy_fill_model(cls):
    """``cls`` (VHGPR or HomoscedasticGP) fitted to the toy world's 90 points (seed 5)."""
    rng = np.random.default_rng(5)
    n = 90
    S = rng.uniform(0, 1.5, size=(n, 2))
    U = rng.uniform(BOUNDS[:, 0], BOUNDS[:, 1], size=(n, 3))
    y = S[:, 0] * (0.5 + 2.5 * U[:, 1]) + 1.5 * U[:, 0]
    y = y + (0.02 + 0.05 * S[:, 0]) * rng.normal(size=n)
    return cls(seed=0).fit(np.hstack([S, U]), y)


def toy_soil_models():
    """The two soil-state models of the toy world's drag: each component grows with the
    dragged length (120 points, seed 11), VHGPR fits."""
    from bucketfill.models import VHGPR

    rng = np.random.default_rng(11)
    X = np.column_stack([rng.uniform(0, 1.5, 120), rng.uniform(0, 1.5, 120),
                         rng.uniform(0, 0.3, 120)])
    return [VHGPR(seed=0).fit(X, X[:, c] + 0.8 * X[:, 2] + 0.03 * rng.normal(size=120))
            for c in (0, 1)]

"""The small fill model that the jet and compiled-loop tests share: 90 points of a toy world
whose fill grows with the soil state and the action, with noise that grows with the state."""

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

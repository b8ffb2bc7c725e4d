"""Geometry shared by the world, the robot, the heuristic and the service.

Frames and units: metres and radians. The *dig plane* is x (forward, the drag direction) and z
(up). A bucket pose in that plane is its centre (x, z) and its rotation angle ``theta`` (radians,
positive = the opening turns upward, i.e. the curl of a scoop).

The scoop trajectory (METHOD.md §1): the bucket rotates about its centre at constant angular
velocity while the centre follows a parabola parameterised by ``u = [u1, u2, u3]``:

- ``u1 >= 0``: how far the centre moves down below its start height,
- ``u2 >= 0``: how far the centre moves forward,
- ``u3 >= -u1``: the height, relative to the start, that the centre reaches at the end.

With phase ``t in [0, 1]`` (time over the scoop duration) the centre is
``x(t) = x0 + u2 t`` and ``z(t) = z0 + A t^2 + B t`` with ``A = (sqrt(u1) + sqrt(u1 + u3))^2`` and
``B = -2 sqrt(A u1)``, the unique parabola that starts at the start point, bottoms out ``u1``
below it and ends at ``u3``. ``u = 0`` is the shallow scoop (pure rotation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bucketfill.core.errors import InputError


def _check_action(u: np.ndarray) -> tuple[float, float, float]:
    u = np.asarray(u, dtype=float)
    if u.shape != (3,):
        raise InputError(f"scoop action must have 3 components, got shape {u.shape}", field="u")
    if not np.all(np.isfinite(u)):
        raise InputError("scoop action must be finite", field="u")
    u1, u2, u3 = (float(v) for v in u)
    if u1 < 0 or u2 < 0:
        raise InputError(f"scoop action needs u1 >= 0 and u2 >= 0, got {u1}, {u2}", field="u")
    if u3 < -u1:
        raise InputError(f"scoop action needs u3 >= -u1, got u3={u3}, u1={u1}", field="u")
    return u1, u2, u3


def parabola_coefficients(u1: float, u3: float) -> tuple[float, float]:
    """Return ``(A, B)`` of ``z(t) = A t^2 + B t`` for a dip ``u1`` and end height ``u3``."""
    a = (math.sqrt(u1) + math.sqrt(u1 + u3)) ** 2
    b = -2.0 * math.sqrt(a * u1)
    return a, b


@dataclass(frozen=True)
class ScoopTrajectory:
    """A sampled scoop: phase ``t`` (n,), centre ``x``, ``z`` (n,) in metres, ``theta`` (n,) rad."""

    t: np.ndarray
    x: np.ndarray
    z: np.ndarray
    theta: np.ndarray


def scoop_trajectory(
    u: np.ndarray,
    start: tuple[float, float],
    theta_start: float,
    theta_end: float,
    n: int = 50,
) -> ScoopTrajectory:
    """Sample the scoop parabola ``u`` from centre ``start = (x0, z0)`` at ``n`` phases.

    The rotation goes from ``theta_start`` to ``theta_end`` at constant angular velocity.
    """
    u1, u2, u3 = _check_action(np.asarray(u, dtype=float))
    if n < 2:
        raise InputError(f"a trajectory needs at least 2 samples, got {n}", field="n")
    a, b = parabola_coefficients(u1, u3)
    t = np.linspace(0.0, 1.0, n)
    x = start[0] + u2 * t
    z = start[1] + a * t**2 + b * t
    theta = theta_start + (theta_end - theta_start) * t
    return ScoopTrajectory(t=t, x=x, z=z, theta=theta)

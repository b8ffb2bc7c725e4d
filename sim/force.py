"""The simulated wrist force/torque sensor with noise, a raw bias and tare semantics."""

from __future__ import annotations

import numpy as np

from bucketfill.sim.params import ForceSensorParams


class WristForceSensor:
    """6-axis F/T reading [Fx, Fy, Fz, Tx, Ty, Tz] (N, N m) of the bucket's load.

    The raw reading is the weight of bucket and soil (-z), the drag resistance while cutting
    (-x), the torque of the weight about the sensor (lever ``lever_x``), a constant bias, and
    Gaussian noise per reading. :meth:`tare` stores the current raw reading as the zero;
    :meth:`read` returns raw minus tare (a fresh noisy sample each call).
    """

    def __init__(self, params: ForceSensorParams, rng: np.random.Generator) -> None:
        self.params = params
        self._rng = rng
        self._tare = np.zeros(6)

    def raw(self, soil_mass: float, drag_force: float) -> np.ndarray:
        """A raw noisy reading (6,) for ``soil_mass`` (kg) held and ``drag_force`` (N)."""
        p = self.params
        weight = (p.bucket_mass + soil_mass) * p.gravity
        f = np.array([-drag_force, 0.0, -weight]) + np.asarray(p.bias, dtype=float)
        t = np.array([0.0, weight * p.lever_x, 0.0])
        noise = self._rng.normal(size=6) * np.array([p.noise_force] * 3 + [p.noise_torque] * 3)
        return np.concatenate([f, t]) + noise

    def tare(self, soil_mass: float, drag_force: float) -> None:
        """Zero the sensor at the current load."""
        self._tare = self.raw(soil_mass, drag_force)

    def read(self, soil_mass: float, drag_force: float) -> np.ndarray:
        """Tared reading (6,): raw minus the stored tare."""
        return self.raw(soil_mass, drag_force) - self._tare

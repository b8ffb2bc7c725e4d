"""Pure workspace clamps applied between planning and sending (no I/O, no SDK).

A robot backend plans in the dig plane (:class:`~bucketfill.core.devices.BucketPose`), passes
every target through :func:`clamp_pose` / :func:`clamp_path`, and only then converts and sends.
The clamp never moves a target *out* of the box; it reports which samples it changed so the caller
can log them. :func:`check_speed` refuses (rather than silently retimes) a path whose samples are
farther apart than the arm may travel in one control period.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bucketfill.core.errors import InputError
from bucketfill.core.geometry import BucketPose


@dataclass(frozen=True)
class Workspace:
    """The allowed box of bucket poses in the dig plane and the speed limits.

    ``x_min..x_max``, ``z_min..z_max`` (m) bound the bucket centre, ``theta_min..theta_max`` (rad)
    its rotation; ``max_speed`` (m/s) and ``max_angular_speed`` (rad/s) bound a streamed path.
    """

    x_min: float = -0.5
    x_max: float = 1.5
    z_min: float = -0.5
    z_max: float = 1.0
    theta_min: float = -math.pi / 2
    theta_max: float = math.pi
    max_speed: float = 1.0
    max_angular_speed: float = 3.0

    def __post_init__(self) -> None:
        values = [float(getattr(self, f)) for f in self.__dataclass_fields__]
        if not all(math.isfinite(v) for v in values):
            raise InputError("workspace limits must be finite", field="workspace")
        for lo, hi in (("x_min", "x_max"), ("z_min", "z_max"), ("theta_min", "theta_max")):
            if getattr(self, lo) > getattr(self, hi):
                raise InputError(f"workspace {lo} must be <= {hi}", field="workspace")
        if self.max_speed <= 0 or self.max_angular_speed <= 0:
            raise InputError("workspace speed limits must be > 0", field="workspace")


def clamp_pose(pose: BucketPose, workspace: Workspace) -> tuple[BucketPose, bool]:
    """Return ``pose`` clamped into ``workspace`` and whether anything changed."""
    x = min(max(pose.x, workspace.x_min), workspace.x_max)
    z = min(max(pose.z, workspace.z_min), workspace.z_max)
    theta = min(max(pose.theta, workspace.theta_min), workspace.theta_max)
    clamped = BucketPose(x, z, theta, y=pose.y)
    return clamped, clamped != pose


def clamp_path(
    x: np.ndarray, z: np.ndarray, theta: np.ndarray, workspace: Workspace
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Clamp a sampled path (each (n,), metres / radians) into ``workspace``.

    Returns the clamped ``x``, ``z``, ``theta`` (new arrays) and a boolean mask (n,) of the
    samples that changed. Raises :class:`InputError` for unequal shapes or non-finite values.
    """
    xs, zs, ts = (np.asarray(a, dtype=float) for a in (x, z, theta))
    if xs.ndim != 1 or xs.shape != zs.shape or xs.shape != ts.shape:
        raise InputError("path arrays must be 1-D and equally long", field="path")
    if not (np.all(np.isfinite(xs)) and np.all(np.isfinite(zs)) and np.all(np.isfinite(ts))):
        raise InputError("path must be finite", field="path")
    cx = np.clip(xs, workspace.x_min, workspace.x_max)
    cz = np.clip(zs, workspace.z_min, workspace.z_max)
    ct = np.clip(ts, workspace.theta_min, workspace.theta_max)
    changed = (cx != xs) | (cz != zs) | (ct != ts)
    return cx, cz, ct, changed


def check_speed(
    x: np.ndarray, z: np.ndarray, theta: np.ndarray, period: float, workspace: Workspace
) -> None:
    """Refuse a path streamed every ``period`` seconds that exceeds the workspace speed limits.

    Raises :class:`InputError` naming the first offending sample.
    """
    if not (math.isfinite(period) and period > 0):
        raise InputError(f"period must be > 0 s, got {period}", field="period")
    step = np.hypot(np.diff(x), np.diff(z)) / period
    rot = np.abs(np.diff(theta)) / period
    bad = np.flatnonzero((step > workspace.max_speed) | (rot > workspace.max_angular_speed))
    if bad.size:
        i = int(bad[0])
        raise InputError(
            f"path too fast at sample {i + 1}: {step[i]:.3f} m/s (limit {workspace.max_speed}), "
            f"{rot[i]:.3f} rad/s (limit {workspace.max_angular_speed}); lengthen the duration",
            field="duration",
        )

"""The pure workspace clamp between planning and sending."""

from __future__ import annotations

import numpy as np
import pytest

from bucketfill.client.safety import Workspace, check_speed, clamp_path, clamp_pose
from bucketfill.core.devices import BucketPose
from bucketfill.core.errors import InputError

WS = Workspace(x_min=0.0, x_max=1.0, z_min=-0.2, z_max=0.5, theta_min=-0.5, theta_max=2.0)


def test_pose_inside_the_workspace_is_unchanged() -> None:
    pose = BucketPose(0.5, 0.1, 0.3)
    out, changed = clamp_pose(pose, WS)
    assert out == pose and not changed


def test_pose_outside_is_clamped_to_the_boundary() -> None:
    out, changed = clamp_pose(BucketPose(1.7, -0.9, 3.0), WS)
    assert changed
    assert (out.x, out.z, out.theta) == (1.0, -0.2, 2.0)


def test_clamp_path_reports_exactly_the_changed_samples() -> None:
    x = np.array([0.1, 0.2, 0.3])
    z = np.array([0.0, -0.3, 0.1])
    th = np.array([0.0, 0.1, 0.2])
    cx, cz, _, changed = clamp_path(x, z, th, WS)
    np.testing.assert_array_equal(changed, [False, True, False])
    np.testing.assert_array_equal(cz, [0.0, -0.2, 0.1])
    np.testing.assert_array_equal(cx, x)
    assert z[1] == -0.3  # the input is not modified


def test_clamp_path_rejects_non_finite_samples() -> None:
    with pytest.raises(InputError, match="finite"):
        clamp_path(np.array([0.0, np.nan]), np.zeros(2), np.zeros(2), WS)


def test_speed_check_refuses_a_too_fast_path_naming_the_sample() -> None:
    x = np.array([0.0, 0.001, 0.1])
    with pytest.raises(InputError, match="sample 2"):
        check_speed(x, np.zeros(3), np.zeros(3), 0.002, WS)


def test_speed_check_accepts_a_path_within_limits() -> None:
    x = np.linspace(0.0, 0.1, 101)  # 1 mm per 2 ms = 0.5 m/s
    check_speed(x, np.zeros(101), np.zeros(101), 0.002, WS)


def test_workspace_with_inverted_bounds_is_refused() -> None:
    with pytest.raises(InputError, match="z_min"):
        Workspace(z_min=1.0, z_max=0.0)

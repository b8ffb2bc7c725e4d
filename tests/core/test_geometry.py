import numpy as np
import pytest

from bucketfill.core.errors import InputError
from bucketfill.core.geometry import scoop_trajectory


def test_parabola_dips_by_u1_moves_forward_by_u2_and_ends_at_u3():
    u = np.array([0.03, 0.12, 0.05])
    tr = scoop_trajectory(u, start=(0.2, 0.1), theta_start=0.0, theta_end=1.6, n=2001)
    assert tr.z.min() == pytest.approx(0.1 - 0.03, abs=1e-6)
    assert tr.z[-1] == pytest.approx(0.1 + 0.05, abs=1e-12)
    assert tr.x[-1] - tr.x[0] == pytest.approx(0.12, abs=1e-12)
    assert tr.z[0] == pytest.approx(0.1) and tr.x[0] == pytest.approx(0.2)


def test_rotation_is_at_constant_angular_velocity():
    tr = scoop_trajectory(np.array([0.02, 0.1, 0.0]), (0, 0), 0.3, 1.5, n=11)
    np.testing.assert_allclose(np.diff(tr.theta), 0.12, atol=1e-12)


def test_zero_action_is_pure_rotation():
    tr = scoop_trajectory(np.zeros(3), (0.0, 0.0), 0.0, 1.0, n=7)
    np.testing.assert_allclose(tr.x, 0.0)
    np.testing.assert_allclose(tr.z, 0.0)


@pytest.mark.parametrize(
    "u", [[-0.01, 0.1, 0.0], [0.01, -0.1, 0.0], [0.02, 0.1, -0.05], [np.nan, 0, 0], [0, 0]]
)
def test_invalid_actions_are_refused(u):
    with pytest.raises(InputError):
        scoop_trajectory(np.array(u, dtype=float), (0, 0), 0.0, 1.0)

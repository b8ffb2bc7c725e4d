"""The device interfaces and the backend registry (no hardware, no SDK)."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from bucketfill.core import devices
from bucketfill.core.devices import (
    BucketPose,
    Camera,
    CameraIntrinsics,
    Capture,
    check_extrinsics,
    check_pose,
    make_camera,
    make_robot,
    register_camera,
    transform_points,
)
from bucketfill.core.errors import InputError


def test_unknown_camera_name_raises_input_error_listing_known_backends() -> None:
    with pytest.raises(InputError) as err:
        make_camera("kinect")
    assert "kinect" in str(err.value)
    assert "realsense" in str(err.value) and "replay" in str(err.value)


def test_unknown_robot_name_raises_input_error_listing_known_backends() -> None:
    with pytest.raises(InputError) as err:
        make_robot("ur5")
    assert "ur10e" in str(err.value)


def test_unknown_configuration_key_raises_input_error() -> None:
    with pytest.raises(InputError, match="bad configuration"):
        make_robot("ur10e", hostt="127.0.0.1")


def test_builtin_backends_are_registered_and_built_without_importing_sdks() -> None:
    code = (
        "import sys\n"
        "from bucketfill.core.devices import available_cameras, available_robots, "
        "make_camera, make_robot\n"
        "assert {'realsense', 'replay'} <= set(available_cameras()), available_cameras()\n"
        "assert 'ur10e' in available_robots()\n"
        "make_robot('ur10e', host='127.0.0.1'); make_camera('realsense')\n"
        "print(sorted(m for m in ('rtde_control', 'rtde_receive', 'dashboard_client', "
        "'pyrealsense2') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_features_are_readable_while_disconnected() -> None:
    cam = make_camera("realsense", width=64, height=48)
    assert not cam.is_connected
    assert cam.intrinsics.width == 64 and cam.intrinsics.height == 48
    assert cam.extrinsics.shape == (4, 4)


def test_register_camera_makes_a_backend_buildable_by_name() -> None:
    @register_camera("test-constant")
    class ConstantCamera(Camera):
        def __init__(self, depth: float = 1.0) -> None:
            self.depth = depth
            self._on = False

        @property
        def is_connected(self) -> bool:
            return self._on

        def connect(self) -> None:
            self._on = True

        def disconnect(self) -> None:
            self._on = False

        @property
        def intrinsics(self) -> CameraIntrinsics:
            return CameraIntrinsics(2, 2, 1.0, 1.0, 0.5, 0.5)

        @property
        def extrinsics(self) -> np.ndarray:
            return np.eye(4)

        def capture(self) -> Capture:
            self._require_connected()
            return Capture(np.zeros((4, 3)), np.full((2, 2), self.depth, np.float32), 0.0)

    cam = make_camera("test-constant", depth=2.0)
    assert isinstance(cam, ConstantCamera) and cam.name == "test-constant"
    with cam as c:
        assert c.is_connected
        assert float(c.capture().depth[0, 0]) == 2.0
    assert not cam.is_connected
    devices._CAMERAS.pop("test-constant")


def test_check_pose_rejects_non_finite_values() -> None:
    with pytest.raises(InputError, match="finite"):
        check_pose(BucketPose(0.0, 0.0, math.nan))
    with pytest.raises(InputError, match="BucketPose"):
        check_pose((0.0, 0.0, 0.0))


def test_extrinsics_must_be_a_rigid_transform() -> None:
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(InputError, match="rotation"):
        check_extrinsics(bad)
    with pytest.raises(InputError, match="4x4"):
        check_extrinsics(np.eye(3))


def test_transform_points_applies_rotation_then_translation() -> None:
    t = np.eye(4)
    t[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # 90 degrees about z
    t[:3, 3] = [1.0, 2.0, 3.0]
    out = transform_points(np.array([[1.0, 0.0, 0.0]]), t)
    np.testing.assert_allclose(out, [[1.0, 3.0, 3.0]])


def test_backends_are_declared_as_entry_points_naming_their_modules() -> None:
    assert devices.backend_modules() == {
        "realsense": "bucketfill.client.backends.realsense",
        "replay": "bucketfill.client.backends.replay",
        "sim": "bucketfill.sim.devices",
        "ur10e": "bucketfill.client.backends.ur10e",
    }


def test_building_a_backend_imports_only_its_own_module() -> None:
    code = (
        "import sys\n"
        "from bucketfill.core.devices import make_robot\n"
        "make_robot('ur10e', host='127.0.0.1')\n"
        "print(sorted(m for m in sys.modules if m.startswith(('bucketfill.client.backends.', "
        "'bucketfill.sim'))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "['bucketfill.client.backends.ur10e']"

"""The realsense backend through the real pyrealsense2 SDK, fed by a software_device.

pyrealsense2 is a declared extra (``bucketfill[camera]``, needs libusb-1.0-0): if it is missing
these tests fail, they do not skip.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyrealsense2  # noqa: F401  - fail loudly if the SDK is missing
import pytest

from bucketfill.client.backends.realsense import RealSenseCamera, SoftwareSource
from bucketfill.client.backends.replay import ReplayCamera, record, save_recording
from bucketfill.core.devices import CameraIntrinsics, make_camera
from bucketfill.core.errors import DeviceError, InputError

Rig = tuple[RealSenseCamera, SoftwareSource]
K = CameraIntrinsics(width=64, height=48, fx=60.0, fy=58.0, ppx=31.5, ppy=23.5)
HEIGHT = 1.2  # the camera looks straight down from 1.2 m above the world origin
# Camera optical frame (x right, y down, z forward) -> world (x forward, y lateral, z up).
LOOK_DOWN = np.array([[1.0, 0, 0, 0], [0, -1.0, 0, 0], [0, 0, -1.0, HEIGHT], [0, 0, 0, 1.0]])


@pytest.fixture
def camera() -> Iterator[Rig]:
    source = SoftwareSource(K, depth_units=0.0001)
    cam = make_camera("realsense", width=K.width, height=K.height, extrinsics=LOOK_DOWN,
                      source=source)
    assert isinstance(cam, RealSenseCamera)
    with cam:
        yield cam, source


def _pixels() -> tuple[np.ndarray, np.ndarray]:
    v, u = np.mgrid[0:K.height, 0:K.width]
    return (u - K.ppx) / K.fx, (v - K.ppy) / K.fy  # ray slopes x/z, y/z


def test_flat_surface_is_reconstructed_at_its_height(camera: Rig) -> None:
    cam, source = camera
    source.feed_metres(np.full((K.height, K.width), 0.5))
    cap = cam.capture()
    assert cam.depth_scale == pytest.approx(0.0001)
    assert cap.points.shape == (K.width * K.height, 3)
    np.testing.assert_allclose(cap.points[:, 2], HEIGHT - 0.5, atol=1e-6)
    sx, _ = _pixels()
    np.testing.assert_allclose(np.sort(cap.points[:, 0]), np.sort(0.5 * sx.ravel()), atol=1e-5)
    np.testing.assert_allclose(cap.depth, 0.5, atol=1e-6)


def test_tilted_plane_is_reconstructed_within_tolerance(camera: Rig) -> None:
    cam, source = camera
    sx, _ = _pixels()
    # The plane z_cam = 0.5 + 0.2 x_cam: along each ray z = 0.5 / (1 - 0.2 sx).
    source.feed_metres(0.5 / (1.0 - 0.2 * sx))
    pts = cam.capture().points
    a = np.c_[pts[:, 0], pts[:, 1], np.ones(len(pts))]
    coef, *_ = np.linalg.lstsq(a, pts[:, 2], rcond=None)
    # In the world: z = 1.2 - (0.5 + 0.2 x).
    np.testing.assert_allclose(coef, [-0.2, 0.0, HEIGHT - 0.5], atol=1e-3)
    resid = pts[:, 2] - a @ coef
    assert np.abs(resid).max() < 5e-4  # the 0.1 mm depth quantisation, deprojected


def test_step_surface_keeps_its_two_levels(camera: Rig) -> None:
    cam, source = camera
    depth = np.full((K.height, K.width), 0.5)
    depth[:, K.width // 2:] = 0.4  # a step 10 cm up on the right half
    source.feed_metres(depth)
    pts = cam.capture().points
    left = pts[pts[:, 0] < 0]
    right = pts[pts[:, 0] > 0]
    np.testing.assert_allclose(left[:, 2], HEIGHT - 0.5, atol=1e-6)
    np.testing.assert_allclose(right[:, 2], HEIGHT - 0.4, atol=1e-6)
    assert len(left) == len(right) == K.width * K.height // 2


def test_invalid_zero_depth_pixels_are_dropped(camera: Rig) -> None:
    cam, source = camera
    depth = np.full((K.height, K.width), 0.5)
    depth[:10, :10] = 0.0
    source.feed_metres(depth)
    cap = cam.capture()
    assert len(cap.points) == K.width * K.height - 100
    assert float(cap.depth[0, 0]) == 0.0


def test_no_frame_within_the_timeout_raises_device_error() -> None:
    source = SoftwareSource(K)
    cam = RealSenseCamera(width=K.width, height=K.height, source=source, timeout_ms=50)
    with cam, pytest.raises(DeviceError, match="no depth frame"):
        cam.capture()


def test_capture_before_connect_raises_device_error() -> None:
    cam = RealSenseCamera(width=K.width, height=K.height, source=SoftwareSource(K))
    with pytest.raises(DeviceError, match="not connected"):
        cam.capture()


def test_bad_stream_size_is_refused() -> None:
    with pytest.raises(InputError, match="width"):
        RealSenseCamera(width=0)


def test_replay_of_a_recording_matches_the_sdk_deprojection(camera: Rig, tmp_path: Path) -> None:
    cam, source = camera
    sx, sy = _pixels()
    depth = 0.45 + 0.05 * np.sin(3 * sx) * np.cos(2 * sy)
    source.feed_metres(depth)
    source.feed_metres(depth + 0.01)
    path = record(cam, tmp_path / "rec.npz", frames=2)
    source.feed_metres(depth)
    sdk = cam.capture().points
    replay = make_camera("replay", path=path)
    assert isinstance(replay, ReplayCamera) and replay.frames == 2
    with replay:
        first = replay.capture()
        second = replay.capture()
        with pytest.raises(DeviceError, match="played"):
            replay.capture()
    np.testing.assert_allclose(first.points, sdk, atol=1e-5)
    np.testing.assert_allclose(second.points[:, 2], sdk[:, 2] - 0.01, atol=1e-5)
    np.testing.assert_allclose(replay.extrinsics, LOOK_DOWN)


def test_replay_refuses_a_file_of_another_format(tmp_path: Path) -> None:
    bad = tmp_path / "x.npz"
    np.savez(bad, depth=np.zeros((1, 2, 2)))
    with pytest.raises(InputError, match="not a bucketfill-depth-replay"):
        ReplayCamera(bad)


def test_save_recording_refuses_frames_of_the_wrong_size(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="image size"):
        save_recording(tmp_path / "r.npz", np.zeros((1, 5, 5)), K, np.eye(4))

"""The ur10e backend through the real ur_rtde library against the protocol-level emulator.

Each test runs its own emulated controller in a separate process on a loopback address of its
own (ur_emulator.py). ur_rtde is a declared extra (``bucketfill[robot]``): if it is missing these
tests fail, they do not skip.
"""

from __future__ import annotations

import math
import random
import socket
import time
from collections.abc import Iterator

import numpy as np
import pytest
import rtde_control  # noqa: F401  - fail loudly if the SDK is missing
from scipy.spatial.transform import Rotation
from ur_emulator import EmulatorConfig, EmulatorHandle

from bucketfill.client.backends.ur10e import DigPlaneFrame, UR10eRobot, UR10eSettings
from bucketfill.client.safety import Workspace
from bucketfill.client.store import TrialStore
from bucketfill.core.devices import BucketPose, make_robot
from bucketfill.core.errors import DeviceError, InputError
from bucketfill.core.geometry import parabola_coefficients, scoop_trajectory

FRAME = DigPlaneFrame(origin=(0.6, 0.0, 0.3), yaw=0.0, tool_rotvec=(math.pi, 0.0, 0.0))
SETTINGS = UR10eSettings(connect_timeout_s=5.0, protective_stop_wait_s=0.6, weigh_samples=50,
                         recovery_timeout_s=10.0)
START = BucketPose(0.0, 0.1, 0.0)  # the emulator's start pose (0.6, 0, 0.4, pi, 0, 0)
DT = 1.0 / SETTINGS.servo_frequency


def _robot(host: str, **kw: object) -> UR10eRobot:
    robot = make_robot("ur10e", host=host, settings=kw.pop("settings", SETTINGS), frame=FRAME,
                       **kw)
    assert isinstance(robot, UR10eRobot)
    return robot


@pytest.fixture
def emulator(request: pytest.FixtureRequest) -> Iterator[EmulatorHandle]:
    cfg = EmulatorConfig(**getattr(request, "param", {}))
    handle = EmulatorHandle(cfg)
    try:
        yield handle
    finally:
        handle.close()


@pytest.fixture
def robot(emulator: EmulatorHandle) -> Iterator[UR10eRobot]:
    r = _robot(emulator.host)
    r.connect()
    try:
        yield r
    finally:
        r.disconnect()


def emulated(**cfg: object) -> pytest.MarkDecorator:
    """Configure the test's emulator (EmulatorConfig fields)."""
    return pytest.mark.parametrize("emulator", [cfg], indirect=True, ids=["emu"])


# -- the dig-plane frame (pure) -------------------------------------------------------------


def test_frame_maps_dig_plane_position_through_origin_and_yaw() -> None:
    frame = DigPlaneFrame(origin=(0.5, -0.2, 0.1), yaw=0.7)
    tcp = frame.pose_to_tcp(BucketPose(0.3, -0.05, 0.0))
    expected = [0.5 + 0.3 * math.cos(0.7), -0.2 + 0.3 * math.sin(0.7), 0.1 - 0.05]
    np.testing.assert_allclose(tcp[:3], expected, atol=1e-12)


def test_frame_positive_theta_turns_the_forward_axis_up() -> None:
    frame = DigPlaneFrame(yaw=0.3, tool_rotvec=(0.2, -0.4, 1.0))
    theta = 0.5
    tcp = frame.pose_to_tcp(BucketPose(0.0, 0.0, theta))
    at_zero = Rotation.from_rotvec(frame.pose_to_tcp(BucketPose(0.0, 0.0, 0.0))[3:])
    rel = Rotation.from_rotvec(tcp[3:]) * at_zero.inv()  # the curl, in base-frame axes
    fwd = np.array([math.cos(0.3), math.sin(0.3), 0.0])
    np.testing.assert_allclose(rel.apply(fwd), math.cos(theta) * fwd
                               + math.sin(theta) * np.array([0, 0, 1.0]), atol=1e-12)


def test_frame_round_trips_dig_plane_poses() -> None:
    frame = DigPlaneFrame(origin=(0.4, 0.1, 0.2), yaw=-1.1, tool_rotvec=(math.pi, 0.0, 0.0))
    for pose in (BucketPose(0.2, -0.1, 0.0), BucketPose(-0.3, 0.4, 1.2, y=0.15),
                 BucketPose(0.0, 0.0, -0.7)):
        back = frame.from_tcp(frame.pose_to_tcp(pose))
        np.testing.assert_allclose(back.as_array(), pose.as_array(), atol=1e-12)


def test_too_fast_scoop_is_refused_before_anything_is_sent() -> None:
    robot = _robot("127.0.0.1")
    traj = scoop_trajectory(np.array([0.1, 1.0, 0.0]), (0.0, 0.1), 0.0, 1.5, n=50)
    with pytest.raises(InputError, match="too fast"):
        robot.plan_scoop(traj, 0.2)


# -- through ur_rtde against the emulator ----------------------------------------------------


def test_drag_moves_the_bucket_forward_at_constant_height(
    robot: UR10eRobot, emulator: EmulatorHandle
) -> None:
    np.testing.assert_allclose(robot.bucket_pose().as_array(), START.as_array(), atol=1e-9)
    robot.penetrate(0.03)
    robot.drag(0.05)
    pose = robot.bucket_pose()
    np.testing.assert_allclose([pose.x, pose.z, pose.theta], [0.05, 0.07, 0.0], atol=1e-6)
    codes = [c for _, c in emulator.snapshot()["commands"]]
    assert codes.count(3) == 2  # two moveL


def test_scoop_streams_servo_samples_along_the_parabola_with_force_mode(
    robot: UR10eRobot, emulator: EmulatorHandle
) -> None:
    u = np.array([0.04, 0.12, 0.02])
    duration = 0.4
    n = round(duration / DT) + 1
    traj = scoop_trajectory(u, (START.x, START.z), 0.0, 1.0, n=n)
    report = robot.scoop(traj, duration)
    snap = emulator.snapshot()
    log = snap["servo_log"]
    assert report.samples == n == len(log)
    assert report.clamped == 0
    times = np.array([e[0] for e in log])
    poses = np.array([e[1] for e in log])
    assert all(e[2] == pytest.approx(DT) for e in log)  # servoL's time argument: one period
    # Paced at the servo period: the stream cannot have run faster than (n - 1) periods.
    assert times[-1] - times[0] >= 0.9 * (n - 1) * DT
    # Positions on the parabola (frame: yaw 0, origin (0.6, 0, 0.3)).
    x = poses[:, 0] - 0.6
    z = poses[:, 2] - 0.3
    t = x / u[1]
    a, b = parabola_coefficients(u[0], u[2])
    np.testing.assert_allclose(z, START.z + a * t**2 + b * t, atol=1e-9)
    np.testing.assert_allclose(t, np.linspace(0, 1, n), atol=1e-9)
    np.testing.assert_allclose(poses[:, 1], 0.0, atol=1e-12)
    theta = [FRAME.from_tcp(p).theta for p in poses]
    np.testing.assert_allclose(theta, np.linspace(0.0, 1.0, n), atol=1e-9)
    # Force-mode compliance along the digging direction, ended after the stream.
    (fm,) = snap["force_log"]
    assert fm["selection"] == [1, 0, 0, 0, 0, 0]
    assert fm["wrench"][0] == SETTINGS.dig_force_n and fm["type"] == 2
    np.testing.assert_allclose(fm["task_frame"], [0.6, 0.0, 0.4, 0.0, 0.0, 0.0], atol=1e-9)
    codes = [c for _, c in snap["commands"]]
    assert codes.index(16) < codes.index(7)  # servoStop, then forceModeStop
    assert snap["force_mode"] is None and not snap["servoing"]


@emulated()
def test_scoop_targets_respect_the_workspace_clamp(emulator: EmulatorHandle) -> None:
    z_min = 0.08  # the scoop dips to 0.1 - 0.04 = 0.06
    robot = _robot(emulator.host, workspace=Workspace(z_min=z_min))
    u = np.array([0.04, 0.12, 0.02])
    n = 201
    traj = scoop_trajectory(u, (START.x, START.z), 0.0, 1.0, n=n)
    with robot:
        report = robot.scoop(traj, 0.4)
    z = np.array([e[1][2] for e in emulator.snapshot()["servo_log"]]) - 0.3
    assert len(z) == n
    assert z.min() >= z_min - 1e-12
    expected_clamped = int(np.sum(traj.z < z_min))
    assert expected_clamped > 0
    assert report.clamped == expected_clamped
    assert int(np.sum(np.isclose(z, z_min, atol=1e-12))) == expected_clamped


@emulated(payload=0.0, tool_mass=3.0)
def test_weigh_reads_the_payload_from_the_wrist_sensor(
    robot: UR10eRobot, emulator: EmulatorHandle
) -> None:
    robot.tare()
    assert emulator.snapshot()["ft_zero"][2] == pytest.approx(-3.0 * 9.80665, abs=0.5)
    emulator.call("set_payload", 1.75)
    assert robot.weigh() == pytest.approx(1.75, abs=0.01)


def test_weigh_before_tare_is_refused(robot: UR10eRobot) -> None:
    with pytest.raises(DeviceError, match="tare"):
        robot.weigh()


@emulated(pstop_after_servo=60)
def test_protective_stop_mid_scoop_raises_stops_the_arm_and_the_trial_is_logged_aborted(
    robot: UR10eRobot, emulator: EmulatorHandle, tmp_path: object
) -> None:
    traj = scoop_trajectory(np.array([0.04, 0.12, 0.02]), (START.x, START.z), 0.0, 1.0, n=201)
    with TrialStore(f"{tmp_path}/log.db") as store:
        tid = store.begin_trial(config={"robot": "ur10e"}, target=0.65)
        with pytest.raises(DeviceError, match="protective stop") as err:
            robot.scoop(traj, 0.4)
        store.end_trial(tid, "aborted", faults=[err.value.message])
        row = store.trial(tid)
    assert row.status == "aborted" and "protective stop" in row.faults[0]
    assert robot.is_protective_stopped()
    snap = emulator.snapshot()
    assert len(snap["servo_log"]) == 60  # nothing was executed after the stop
    assert snap["servo_after_pstop"] <= 25  # the client noticed within a few periods
    assert not snap["moving"] and not snap["servoing"]
    time.sleep(0.1)
    assert emulator.snapshot()["servo_after_pstop"] == snap["servo_after_pstop"]  # stream over


@emulated(pstop_after_servo=30, unlock_delay_s=0.5)
def test_recovery_unlocks_the_protective_stop_and_the_arm_moves_again(
    robot: UR10eRobot, emulator: EmulatorHandle
) -> None:
    traj = scoop_trajectory(np.array([0.04, 0.12, 0.02]), (START.x, START.z), 0.0, 1.0, n=201)
    with pytest.raises(DeviceError):
        robot.scoop(traj, 0.4)
    before = robot.bucket_pose()
    robot.recover()
    snap = emulator.snapshot()
    assert not snap["pstopped"] and snap["script_running"]
    assert snap["scripts_received"] == 2  # the control script was re-uploaded
    assert not robot.is_protective_stopped()
    robot.drag(0.02)
    assert robot.bucket_pose().x == pytest.approx(before.x + 0.02, abs=1e-6)


def test_connecting_to_a_protectively_stopped_arm_says_so_and_uploads_nothing(
    emulator: EmulatorHandle
) -> None:
    # the control script cannot start while the arm is stopped: the library's own error would
    # be "Failed to start control script" after its 5 s timeout
    emulator.call("protective_stop")
    robot = _robot(emulator.host)
    with pytest.raises(DeviceError, match="in a protective stop; find its cause") as err:
        robot.connect()
    assert "\n" not in err.value.message
    assert not robot.is_connected
    snap = emulator.snapshot()
    assert snap["scripts_received"] == 0 and snap["commands"] == []


def _free_host() -> str:
    rnd = random.Random()
    return f"127.{rnd.randint(1, 254)}.{rnd.randint(0, 255)}.{rnd.randint(1, 254)}"


def test_unreachable_controller_is_reported_within_its_timeout() -> None:
    robot = _robot(_free_host(), settings=UR10eSettings(connect_timeout_s=1.0))
    t0 = time.monotonic()
    with pytest.raises(DeviceError, match="not reachable on port 29999"):
        robot.connect()
    assert time.monotonic() - t0 < 5.0
    assert not robot.is_connected


def test_silent_controller_is_reported_within_its_timeout() -> None:
    # Ports that accept connections but never speak: the library's constructors would block.
    host = _free_host()
    listeners = []
    for port in (29999, 30004, 30003):
        s = socket.socket()
        s.bind((host, port))
        s.listen(4)
        listeners.append(s)
    try:
        robot = _robot(host, settings=UR10eSettings(connect_timeout_s=1.0))
        t0 = time.monotonic()
        with pytest.raises(DeviceError, match="within 1 s"):
            robot.connect()
        assert time.monotonic() - t0 < 5.0
    finally:
        for s in listeners:
            s.close()

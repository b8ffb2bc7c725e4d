"""The ``sim`` camera and robot backends: one world shared through a SimRig."""

from __future__ import annotations

import numpy as np
import pytest

from bucketfill.client.backends.replay import deproject
from bucketfill.core.devices import make_camera, make_robot, transform_points
from bucketfill.core.errors import DeviceError, InputError
from bucketfill.core.geometry import BucketPose, scoop_trajectory
from bucketfill.sim.devices import SimDepthCamera, SimRig, SimRobot


@pytest.fixture()
def rig() -> SimRig:
    return SimRig(seed=4)


@pytest.fixture()
def devices(rig: SimRig) -> tuple[SimDepthCamera, SimRobot]:
    camera = make_camera("sim", rig=rig)
    robot = make_robot("sim", rig=rig)
    assert isinstance(camera, SimDepthCamera) and isinstance(robot, SimRobot)
    camera.connect()
    robot.connect()
    return camera, robot


def _scoop(robot: SimRobot, u: np.ndarray, n: int = 40):  # type: ignore[no-untyped-def]
    pose = robot.bucket_pose()
    return scoop_trajectory(u, (pose.x, pose.z), pose.theta, robot.rig.params.theta_end, n=n)


def test_registry_builds_camera_and_robot_on_the_same_world(devices) -> None:
    camera, robot = devices
    assert camera.rig is robot.rig
    assert camera.rig.world is robot.world


def test_camera_points_lie_on_the_soil_surface_the_world_holds(devices, rig: SimRig) -> None:
    camera, _ = devices
    cap = camera.capture()
    w = rig.world
    c = w.params.cell
    pts = cap.points
    i = np.floor(pts[:, 0] / c).astype(int)
    j = np.floor((pts[:, 1] + w.params.bin_width / 2) / c).astype(int)
    on_bed = (i >= 0) & (i < w.nx) & (j >= 0) & (j < w.ny) & (pts[:, 0] > 0.3)
    err = pts[on_bed, 2] - w.heights()[i[on_bed], j[on_bed]]
    assert on_bed.sum() > 1000
    assert abs(float(np.median(err))) < 0.002


def test_capture_depth_deprojects_through_intrinsics_and_extrinsics_to_its_points(devices) -> None:
    camera, _ = devices
    cap = camera.capture()
    assert cap.depth.dtype == np.float32 and cap.depth.shape == (96, 128)
    pts = transform_points(deproject(cap.depth, camera.intrinsics), camera.extrinsics)
    assert pts.shape == cap.points.shape
    np.testing.assert_allclose(pts, cap.points, atol=1e-5)


def test_camera_follows_the_rig_into_a_fresh_world(devices, rig: SimRig) -> None:
    camera, robot = devices
    robot.penetrate(0.04)
    for _ in range(6):
        robot.drag(0.03)
    dug = camera.capture().points
    rig.reset(seed=9)
    fresh = camera.capture().points
    # the trench and surcharge of the dug world are gone: fewer low points in the strip
    def low(pts: np.ndarray) -> int:
        strip = (np.abs(pts[:, 1]) < 0.05) & (pts[:, 0] > 0.15) & (pts[:, 0] < 0.4)
        return int((pts[strip, 2] < 0.14).sum())
    assert low(dug) > low(fresh) + 50


def test_penetrate_and_drag_move_the_world_bucket(devices, rig: SimRig) -> None:
    _, robot = devices
    start = robot.bucket_pose()
    robot.penetrate(0.03)
    down = robot.bucket_pose()
    robot.drag(0.06)
    after = robot.bucket_pose()
    assert down.z < start.z - 0.02
    assert after.x == pytest.approx(down.x + 0.06)
    assert after.z == pytest.approx(down.z)
    assert rig.world.bucket_pose() == after
    assert robot.motions == [("penetrate", 0.03), ("drag", 0.06)]


def test_scoop_runs_the_world_scoop_of_the_sampled_action(devices, rig: SimRig) -> None:
    _, robot = devices
    robot.penetrate(0.03)
    robot.drag(0.09)
    u = np.array([0.02, 0.05, 0.03])
    reference = rig.world.copy()
    reference.scoop(u, settle=False)
    traj = _scoop(robot, u)
    np.testing.assert_allclose(robot.scoop_action(traj), u, atol=1e-9)
    report = robot.scoop(traj, 2.5)
    assert report.samples == 40 and report.duration_s == 2.5
    assert rig.world.fill_factor() == pytest.approx(reference.fill_factor(), rel=1e-12)


def test_shallow_scoop_recovers_the_zero_action(devices) -> None:
    _, robot = devices
    robot.penetrate(0.02)
    np.testing.assert_allclose(robot.scoop_action(_scoop(robot, np.zeros(3))), 0.0, atol=1e-12)


def test_weighing_through_the_force_sensor_equals_the_fill_mass(devices, rig: SimRig) -> None:
    _, robot = devices
    robot.tare()
    robot.penetrate(0.035)
    for _ in range(5):
        robot.drag(0.03)
    robot.scoop(_scoop(robot, np.array([0.025, 0.04, 0.04])), 3.0)
    mass = robot.weigh()
    true = rig.world.soil_mass()
    assert true > 0.3
    # 20 readings of 0.04 N noise: the mean is good to ~1 g; allow 10 g
    assert mass == pytest.approx(true, abs=0.01)


def test_weigh_needs_a_tare_in_the_current_world(devices, rig: SimRig) -> None:
    _, robot = devices
    robot.tare()
    rig.reset(seed=1)
    with pytest.raises(DeviceError, match="tare"):
        robot.weigh()


def test_refused_drag_raises_device_error_and_leaves_the_world_unchanged(devices, rig) -> None:
    _, robot = devices
    robot.penetrate(0.03)
    before = rig.world.heights()
    pose = robot.bucket_pose()
    with pytest.raises(DeviceError, match="drag refused"):
        robot.drag(rig.params.stroke + 0.1)
    np.testing.assert_array_equal(rig.world.heights(), before)
    assert robot.bucket_pose() == pose
    assert robot.motions == [("penetrate", 0.03)]


def test_drag_before_penetrating_is_refused(devices) -> None:
    _, robot = devices
    with pytest.raises(DeviceError, match="penetrated"):
        robot.drag(0.03)


def test_a_path_that_is_not_a_scoop_parabola_is_refused_without_moving(devices, rig) -> None:
    _, robot = devices
    robot.penetrate(0.03)
    traj = _scoop(robot, np.array([0.02, 0.04, 0.03]))
    bent = type(traj)(t=traj.t, x=traj.x + 0.01 * np.sin(np.pi * traj.t), z=traj.z,
                      theta=traj.theta)
    before = rig.world.heights()
    with pytest.raises(InputError, match="parabola"):
        robot.scoop(bent, 3.0)
    np.testing.assert_array_equal(rig.world.heights(), before)


def test_a_scoop_from_another_pose_is_refused(devices) -> None:
    _, robot = devices
    robot.penetrate(0.03)
    pose = robot.bucket_pose()
    traj = scoop_trajectory(np.array([0.01, 0.02, 0.02]), (pose.x + 0.05, pose.z), 0.0,
                            robot.rig.params.theta_end)
    with pytest.raises(InputError, match="current pose"):
        robot.scoop(traj, 3.0)


def test_commands_before_connect_raise_device_error(rig: SimRig) -> None:
    robot = SimRobot(rig=rig)
    camera = SimDepthCamera(rig=rig)
    with pytest.raises(DeviceError, match="not connected"):
        robot.penetrate(0.02)
    with pytest.raises(DeviceError, match="not connected"):
        camera.capture()
    assert robot.motions == []


def test_move_to_elsewhere_is_refused_and_stop_is_counted(devices) -> None:
    _, robot = devices
    here = robot.bucket_pose()
    robot.move_to(here)
    with pytest.raises(DeviceError, match="move_to"):
        robot.move_to(BucketPose(here.x + 0.1, here.z, here.theta))
    robot.stop()
    robot.stop()
    assert robot.stop_calls == 2


def test_bad_rig_argument_raises_input_error() -> None:
    with pytest.raises(InputError, match="rig"):
        make_robot("sim", rig="not a rig")
    with pytest.raises(InputError, match="seed"):
        SimRig(seed=-1)


def test_a_stated_action_is_run_exactly_and_a_false_one_is_fitted_from_the_samples(
        devices) -> None:
    import dataclasses

    _, robot = devices
    robot.tare()
    robot.penetrate(0.02)
    u = np.array([0.0123, 0.0456, 0.0234])
    traj = _scoop(robot, u)
    fitted = robot.scoop_action(traj)
    assert not np.array_equal(fitted, u)  # the fit's round-off
    np.testing.assert_allclose(fitted, u, atol=1e-12)
    assert robot.scoop_action(dataclasses.replace(traj, action=u.copy())).tolist() == u.tolist()
    other = dataclasses.replace(traj, action=u + np.array([0.001, 0.0, 0.0]))  # not these samples
    np.testing.assert_array_equal(robot.scoop_action(other), fitted)
    outside = dataclasses.replace(_scoop(robot, np.array([0.0, 0.07, 0.0])),
                                  action=np.array([0.0, 0.07, 0.0]))
    with pytest.raises(InputError, match="outside the box"):
        robot.scoop_action(outside)

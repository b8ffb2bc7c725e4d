"""The ``sim`` camera and robot backends: the simulated rig of :mod:`bucketfill.sim`.

They implement the device interfaces of :mod:`bucketfill.core.devices` and register under the
name ``sim`` (the entry point ``sim`` of the group ``bucketfill.backends`` names this module), so
the edge client builds them by name (``make_robot("sim")``) and never imports the simulator.

Both backends act on one :class:`SimRig`, which holds the current
:class:`~bucketfill.sim.World` (soil bin, bucket, depth camera, wrist force sensor). Build the rig
once and hand it to both, so the camera sees what the robot does::

    rig = SimRig(seed=3)
    camera = make_camera("sim", rig=rig)
    robot = make_robot("sim", rig=rig)

A backend built without a rig makes a private one (``seed``, ``params``). :meth:`SimRig.reset`
starts a fresh world (a new trial: flat soil, the bucket at its start pose in the air); the
backends follow it.

Semantics on the simulated arm (the same contract as :class:`~bucketfill.core.devices.Robot`,
with the world's rules):

- :meth:`SimRobot.penetrate` lowers the bucket until its cutting edge is ``depth`` m below the soil
  surface in front of it (on the real arm the start pose puts the edge on the surface, so "down
  by ``depth``" is the same thing).
- :meth:`SimRobot.scoop` accepts the sampled parabola of
  :func:`bucketfill.core.geometry.scoop_trajectory` from the current pose, rotating from the
  current angle to the world's ``theta_end``; it recovers ``u`` from the samples (a least-squares
  fit of the parabola, exact for the parabola's own samples) and runs ``World.scoop(u)``. Any
  other path is refused.
- A command the world refuses (out of the workspace, into the bin floor, outside the scoop box)
  raises :class:`~bucketfill.core.errors.DeviceError` and leaves the world unchanged, as a fault
  of the real arm would leave it stopped.
- Motions are instantaneous (simulated); :meth:`SimRobot.stop` never raises and is counted
  (``stop_calls``) so tests can check that the arm was stopped. ``motions`` lists the motion
  commands executed since the rig's last reset.
- Weighing goes through the world's wrist force sensor: :meth:`SimRobot.tare` zeroes it,
  :meth:`SimRobot.weigh` averages ``weigh_samples`` tared readings of ``-Fz / g`` (kg).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from bucketfill.core.devices import (
    Camera,
    CameraIntrinsics,
    Capture,
    Robot,
    ScoopReport,
    check_distance,
    check_pose,
    check_trajectory,
    register_camera,
    register_robot,
)
from bucketfill.core.errors import DeviceError, InputError, WorldError
from bucketfill.core.geometry import (
    BucketGeometry,
    BucketPose,
    ScoopTrajectory,
    scoop_trajectory,
)
from bucketfill.core.rig import RigSpec
from bucketfill.sim.params import WorldParams
from bucketfill.sim.world import World


@dataclass(frozen=True)
class SimSettings:
    """Numerical settings of the simulated backends.

    - ``weigh_samples``: tared force readings averaged by one weighing.
    - ``pose_tolerance``: how far (m, rad) a scoop's first sample may be from the current pose.
    - ``path_tolerance``: largest residual (m, rad) of the parabola / linear-rotation fit of a
      scoop path; beyond it the path is not a scoop the world can run.
    - ``box_tolerance``: recovered actions within this (m) outside the scoop box are clipped
      onto it (round-off of the fit); farther outside they are refused.
    """

    weigh_samples: int = 20
    pose_tolerance: float = 1e-6
    path_tolerance: float = 1e-6
    box_tolerance: float = 1e-7

    def __post_init__(self) -> None:
        if isinstance(self.weigh_samples, bool) or not isinstance(self.weigh_samples, int) \
                or self.weigh_samples < 1:
            raise InputError(f"weigh_samples must be an integer >= 1, got {self.weigh_samples!r}",
                             field="weigh_samples")
        for name in ("pose_tolerance", "path_tolerance", "box_tolerance"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
                raise InputError(f"{name} must be a finite number >= 0", field=name)


def _check_seed(seed: Any) -> int:
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed!r}", field="seed")
    return int(seed)


class SimRig:
    """The simulated rig: one :class:`~bucketfill.sim.World` shared by the sim camera and robot.

    ``seed`` seeds the first world; ``params`` are its :class:`~bucketfill.sim.WorldParams`.
    """

    def __init__(self, seed: int = 0, params: WorldParams | None = None) -> None:
        if params is not None and not isinstance(params, WorldParams):
            raise InputError("params must be a WorldParams", field="params")
        self.params = params if params is not None else WorldParams()
        self.seed = _check_seed(seed)
        self.world = World(seed=self.seed, params=self.params)
        self.motions: list[tuple[str, Any]] = []
        self.resets = 0

    def reset(self, seed: int) -> World:
        """Start a fresh world seeded ``seed`` (a new trial); returns it."""
        self.seed = _check_seed(seed)
        self.world = World(seed=self.seed, params=self.params)
        self.motions = []
        self.resets += 1
        return self.world

    @property
    def bucket(self) -> BucketGeometry:
        """The bucket geometry of the world."""
        return self.params.bucket

    @property
    def density(self) -> float:
        """Bulk density of the soil (kg/m^3)."""
        return float(self.params.density)

    def stroke(self) -> float:
        """The full drag stroke of the workspace (m)."""
        return float(self.params.stroke)

    def rig_spec(self) -> RigSpec:
        """The rig this world simulates (:meth:`WorldParams.rig_spec`, default depth-map grid)."""
        return self.params.rig_spec()


def _rig(rig: SimRig | None, seed: int, params: WorldParams | None) -> SimRig:
    if rig is None:
        return SimRig(seed=seed, params=params)
    if not isinstance(rig, SimRig):
        raise InputError(f"rig must be a SimRig, got {type(rig).__name__}", field="rig")
    return rig


@register_camera("sim")
class SimDepthCamera(Camera):
    """The world's fixed depth camera over the bin (see :class:`bucketfill.sim.camera.SimCamera`).

    :meth:`capture` returns the noisy depth image (H, W) in metres (0 where missing) and its
    valid pixels deprojected into world-frame points (N, 3).
    """

    def __init__(self, *, rig: SimRig | None = None, seed: int = 0,
                 params: WorldParams | None = None) -> None:
        self.rig = _rig(rig, seed, params)
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        self._connected = True

    def disconnect(self) -> None:
        self._connected = False

    @property
    def intrinsics(self) -> CameraIntrinsics:
        c = self.rig.params.camera
        return CameraIntrinsics(width=int(c.width), height=int(c.height), fx=float(c.fx),
                                fy=float(c.fy), ppx=float(c.cx), ppy=float(c.cy))

    @property
    def extrinsics(self) -> np.ndarray:
        cam = self.rig.world.camera
        t = np.eye(4)
        t[:3, :3] = cam.rotation
        t[:3, 3] = cam.eye
        return t

    def capture(self) -> Capture:
        self._require_connected()
        cam = self.rig.world.camera
        depth = cam.capture_depth()
        points = cam.backproject(depth)
        image = np.nan_to_num(depth, nan=0.0).astype(np.float32)
        return Capture(points=points, depth=image, timestamp=time.time())


@register_robot("sim")
class SimRobot(Robot):
    """The simulated arm carrying the bucket in the rig's world (see the module docstring)."""

    def __init__(self, *, rig: SimRig | None = None, seed: int = 0,
                 params: WorldParams | None = None,
                 settings: SimSettings | None = None) -> None:
        self.rig = _rig(rig, seed, params)
        if settings is not None and not isinstance(settings, SimSettings):
            raise InputError("settings must be a SimSettings", field="settings")
        self.settings = settings or SimSettings()
        self._connected = False
        self._tared_world: World | None = None
        self.stop_calls = 0

    @property
    def world(self) -> World:
        """The rig's current world."""
        return self.rig.world

    @property
    def motions(self) -> list[tuple[str, Any]]:
        """Motion commands executed since the rig's last reset: ``(name, argument)``."""
        return self.rig.motions

    # -- connection -------------------------------------------------------------------------

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        self._connected = True

    def disconnect(self) -> None:
        if self._connected:
            self.stop()
        self._connected = False

    # -- state ------------------------------------------------------------------------------

    def bucket_pose(self) -> BucketPose:
        self._require_connected()
        return self.world.bucket_pose()

    def is_protective_stopped(self) -> bool:
        return False

    def recover(self) -> None:
        self._require_connected()

    def stop(self) -> None:
        self.stop_calls += 1

    # -- motion -----------------------------------------------------------------------------

    def _refused(self, what: str, err: WorldError) -> DeviceError:
        return DeviceError(f"sim: {what} refused: {err.message}", field=err.field)

    def move_to(self, pose: BucketPose) -> None:
        """Only the current pose (a no-op): the simulated bucket moves by penetrate, drag and
        scoop; :meth:`SimRig.reset` brings it back to the start pose."""
        self._require_connected()
        target = check_pose(pose)
        cur = self.world.bucket_pose()
        tol = self.settings.pose_tolerance
        if np.max(np.abs(target.as_array() - cur.as_array())) > tol:
            raise DeviceError("sim: move_to other than the current pose is not simulated (reset "
                              "the rig for a new trial)", field="pose")

    def penetrate(self, depth: float) -> None:
        d = check_distance(depth, "depth")
        self._require_connected()
        try:
            self.world.penetrate(d)
        except WorldError as err:
            raise self._refused("penetrate", err) from None
        self.motions.append(("penetrate", d))

    def drag(self, length: float) -> None:
        v = check_distance(length, "length")
        self._require_connected()
        try:
            self.world.drag(v)
        except WorldError as err:
            raise self._refused("drag", err) from None
        self.motions.append(("drag", v))

    def scoop_action(self, trajectory: ScoopTrajectory) -> np.ndarray:
        """Recover the scoop action ``u`` (3,) (m) of a sampled parabola from the current pose.

        Raises :class:`InputError` if the path does not start at the current pose, is not a
        parabola with a linear rotation to the world's ``theta_end``, or leaves the scoop box.
        """
        check_trajectory(trajectory)
        s = self.settings
        t = np.asarray(trajectory.t, dtype=float)
        x = np.asarray(trajectory.x, dtype=float)
        z = np.asarray(trajectory.z, dtype=float)
        th = np.asarray(trajectory.theta, dtype=float)
        pose = self.world.bucket_pose()
        if abs(t[0]) > s.path_tolerance or abs(t[-1] - 1.0) > s.path_tolerance:
            raise InputError("sim: a scoop's phase must run from 0 to 1", field="trajectory")
        start_err = max(abs(x[0] - pose.x), abs(z[0] - pose.z), abs(th[0] - pose.theta))
        if start_err > s.pose_tolerance:
            raise InputError(f"sim: the scoop must start at the current pose (off by "
                             f"{start_err:.3g})", field="trajectory")
        theta_end = self.rig.params.theta_end
        if abs(th[-1] - theta_end) > s.path_tolerance:
            raise InputError(f"sim: the scoop must end at theta_end={theta_end} rad, got "
                             f"{th[-1]:.6g}", field="trajectory")
        box = self.rig.params.scoop_box_array
        stated = self._stated_action(trajectory, theta_end)
        if stated is not None:
            return stated
        lin = np.max(np.abs(th - (th[0] + (th[-1] - th[0]) * t)))
        u2 = float(x[-1] - x[0])
        xlin = np.max(np.abs(x - (x[0] + u2 * t)))
        design = np.stack([t**2, t], axis=1)
        (a, b), *_ = np.linalg.lstsq(design, z - z[0], rcond=None)
        zres = np.max(np.abs(design @ np.array([a, b]) - (z - z[0])))
        if max(lin, xlin, zres) > s.path_tolerance:
            raise InputError("sim: the path is not a scoop parabola with constant angular "
                             "velocity", field="trajectory")
        u1 = float(b * b / (4.0 * a)) if a > 0 and b < 0 else 0.0
        u = np.array([u1, u2, float(a + b)])
        near = (u >= box[:, 0] - s.box_tolerance) & (u <= box[:, 1] + s.box_tolerance)
        if not np.all(near):
            raise InputError(f"sim: scoop action {u.tolist()} is outside the box "
                             f"{box.tolist()}", field="trajectory")
        return np.clip(u, box[:, 0], box[:, 1])

    def _stated_action(self, trajectory: ScoopTrajectory, theta_end: float) -> np.ndarray | None:
        """The action the trajectory states, when its samples are exactly that action's parabola
        from their first sample (then it is run as stated, without the fit's round-off); None
        otherwise. An action outside the scoop box is refused like a fitted one."""
        if trajectory.action is None:
            return None
        u = np.asarray(trajectory.action, dtype=float)
        if u.shape != (3,) or not np.all(np.isfinite(u)):
            return None
        x, z, th = (np.asarray(a, dtype=float) for a in
                    (trajectory.x, trajectory.z, trajectory.theta))
        try:
            again = scoop_trajectory(u, (float(x[0]), float(z[0])), float(th[0]), theta_end,
                                     n=len(x))
        except InputError:
            return None
        if not all(np.array_equal(a, b) for a, b in ((again.t, trajectory.t), (again.x, x),
                                                     (again.z, z), (again.theta, th))):
            return None
        box = self.rig.params.scoop_box_array
        if np.any(u < box[:, 0] - self.settings.box_tolerance) or \
                np.any(u > box[:, 1] + self.settings.box_tolerance):
            raise InputError(f"sim: scoop action {u.tolist()} is outside the box "
                             f"{box.tolist()}", field="trajectory")
        return np.clip(u, box[:, 0], box[:, 1])

    def scoop(self, trajectory: ScoopTrajectory, duration: float) -> ScoopReport:
        self._require_connected()
        if isinstance(duration, bool) or not isinstance(duration, int | float) \
                or not math.isfinite(duration) or duration <= 0:
            raise InputError(f"scoop duration must be > 0 s, got {duration!r}", field="duration")
        t0 = time.monotonic()
        u = self.scoop_action(trajectory)
        try:
            self.world.scoop(u, settle=False)
        except WorldError as err:
            raise self._refused("scoop", err) from None
        self.motions.append(("scoop", u.tolist()))
        return ScoopReport(samples=len(trajectory.t), clamped=0, duration_s=float(duration),
                           elapsed_s=time.monotonic() - t0)

    # -- weighing ---------------------------------------------------------------------------

    def tare(self) -> None:
        self._require_connected()
        self.world.tare()
        self._tared_world = self.world

    def _tared_in(self, world: World) -> bool:
        return self._tared_world is not None and self._tared_world is world

    def weigh(self) -> float:
        """Mass (kg) in the bucket since :meth:`tare`: mean of ``weigh_samples`` ``-Fz / g``."""
        self._require_connected()
        world = self.world
        if not self._tared_in(world):
            raise DeviceError("sim: weigh() before tare() in this world; tare the empty bucket "
                              "first")
        return self.weighed_mass(world)

    def weighed_mass(self, world: World) -> float:
        """What a weighing of ``world`` reads (kg): the mean of ``weigh_samples`` tared readings
        ``-Fz / g`` of its wrist sensor (drawing from that world's sensor stream)."""
        g = self.rig.params.force.gravity
        fz = np.mean([world.wrist_force()[2] for _ in range(self.settings.weigh_samples)])
        return float(-fz / g)

"""The ``ur10e`` robot backend: a UR10e carrying the bucket, through the ``ur_rtde`` library.

``ur_rtde`` (``pip install 'bucketfill[robot]'``) is imported only in :meth:`UR10eRobot.connect`.

The bucket centre is the TCP: configure the TCP offset on the controller (the installation) to the
bucket centre before use. Dig-plane poses map to UR base-frame TCP poses with
:class:`DigPlaneFrame`:

- position ``p = origin + Rz(yaw) @ [x, y, z]``: the dig plane's origin sits at ``origin`` in the
  base frame, its forward axis is the base x axis turned by ``yaw`` about the base z axis, and its
  up axis is the base z axis (the base must be mounted level);
- orientation ``R = Rz(yaw) @ Ry(-theta) @ R_tool``: ``R_tool`` (rotation vector ``tool_rotvec``,
  in dig-frame axes) is the TCP orientation at ``theta = 0``; a positive ``theta`` (curl) turns the
  forward axis toward up, i.e. a rotation by ``-theta`` about the dig frame's lateral axis
  ``y = z x x``.

Motions: ``move_to``, ``penetrate`` and ``drag`` are asynchronous ``moveL`` commands watched by our
own watchdog (the pose reaching the target, the controller still connected, no protective stop,
a deadline from the distance and speed). The scoop is a paced ``servoL`` stream at the servo
frequency (``initPeriod``/``waitPeriod``) with ``forceMode`` compliance along the digging
direction, ended with ``servoStop`` and ``forceModeStop`` in ``finally``. Every target passes the
pure clamp of :mod:`bucketfill.client.safety` before conversion and sending. On any fault the arm
is stopped and :class:`~bucketfill.core.errors.DeviceError` raised; :meth:`UR10eRobot.recover`
unlocks a protective stop (after the controller's mandatory wait) and re-uploads the control
script.

Connecting never blocks forever: before the library's constructors (which have no timeout and,
being pybind11 calls holding the GIL, cannot be interrupted from Python), the three ports are
probed with timed sockets (dashboard: its greeting line; RTDE: a protocol-version handshake;
script port: a TCP connect), raising ``DeviceError`` within ``connect_timeout_s``.
"""

from __future__ import annotations

import math
import socket
import struct
import time
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, Literal

import numpy as np
from scipy.spatial.transform import Rotation

from bucketfill.client.safety import Workspace, check_speed, clamp_path, clamp_pose
from bucketfill.core.devices import (
    Robot,
    ScoopReport,
    check_distance,
    check_pose,
    check_trajectory,
    register_robot,
)
from bucketfill.core.errors import DeviceError, InputError
from bucketfill.core.geometry import BucketPose, ScoopTrajectory

DASHBOARD_PORT = 29999
RTDE_PORT = 30004
SCRIPT_PORT = 30003


@dataclass(frozen=True)
class DigPlaneFrame:
    """Where the dig plane sits in the UR base frame (see the module docstring).

    ``origin`` (m, base frame), ``yaw`` (rad), ``tool_rotvec`` (rotation vector, rad).
    """

    origin: tuple[float, float, float] = (0.6, 0.0, 0.3)
    yaw: float = 0.0
    tool_rotvec: tuple[float, float, float] = (math.pi, 0.0, 0.0)

    def __post_init__(self) -> None:
        vals = [*self.origin, self.yaw, *self.tool_rotvec]
        if len(self.origin) != 3 or len(self.tool_rotvec) != 3:
            raise InputError("frame origin and tool_rotvec need 3 components", field="frame")
        if not all(math.isfinite(float(v)) for v in vals):
            raise InputError("frame values must be finite", field="frame")

    def _rz(self) -> Rotation:
        return Rotation.from_rotvec([0.0, 0.0, self.yaw])

    def to_tcp(
        self, x: np.ndarray, z: np.ndarray, theta: np.ndarray, y: float = 0.0
    ) -> np.ndarray:
        """Map dig-plane samples (each (n,)) at lateral offset ``y`` to UR TCP poses (n, 6):
        position (m) and rotation vector (rad)."""
        x, z, theta = (np.atleast_1d(np.asarray(a, dtype=float)) for a in (x, z, theta))
        local = np.stack([x, np.full_like(x, float(y)), z], axis=1)
        pos = np.asarray(self.origin) + self._rz().apply(local)
        curl = Rotation.from_rotvec(np.stack([np.zeros_like(theta), -theta,
                                              np.zeros_like(theta)], axis=1))
        rot = self._rz() * curl * Rotation.from_rotvec(self.tool_rotvec)
        return np.concatenate([pos, rot.as_rotvec()], axis=1)

    def pose_to_tcp(self, pose: BucketPose) -> list[float]:
        """One dig-plane pose as a UR TCP pose [x, y, z, rx, ry, rz]."""
        out: list[float] = self.to_tcp(np.array([pose.x]), np.array([pose.z]),
                                       np.array([pose.theta]), pose.y)[0].tolist()
        return out

    def from_tcp(self, tcp: Any) -> BucketPose:
        """The bucket pose of a UR TCP pose (any tilt out of the dig plane is ignored)."""
        t = np.asarray(tcp, dtype=float)
        if t.shape != (6,) or not np.all(np.isfinite(t)):
            raise DeviceError(f"controller reported a malformed TCP pose {tcp!r}")
        local = self._rz().inv().apply(t[:3] - np.asarray(self.origin))
        m = (self._rz().inv() * Rotation.from_rotvec(t[3:])
             * Rotation.from_rotvec(self.tool_rotvec).inv()).as_matrix()
        # m = Ry(-theta): m[0, 2] = sin(-theta), m[0, 0] = cos(theta)
        theta = -math.atan2(m[0, 2], m[0, 0])
        return BucketPose(float(local[0]), float(local[2]), theta, y=float(local[1]))

    def task_frame(self, x: float, z: float) -> list[float]:
        """A force-mode task frame at (x, z) whose x axis is the digging (forward) direction."""
        pos = np.asarray(self.origin) + self._rz().apply([x, 0.0, z])
        return [*pos.tolist(), 0.0, 0.0, float(self.yaw)]


@dataclass(frozen=True)
class UR10eSettings:
    """Every numerical setting of the backend (SI units: m, m/s, m/s², N, s, Hz, kg)."""

    connect_timeout_s: float = 5.0
    rtde_frequency: float = -1.0  # -1: the library picks 500 Hz on e-Series, 125 Hz on CB3
    move_speed: float = 0.1
    move_acceleration: float = 0.5
    penetrate_speed: float = 0.05
    drag_speed: float = 0.1
    servo_frequency: float = 500.0
    servo_lookahead_s: float = 0.1
    servo_gain: float = 300.0
    dig_force_n: float = 20.0  # force-mode wrench along the digging direction
    compliance_speed_limit: float = 0.1  # m/s on the compliant (digging) axis
    compliance_deviation: float = 0.05  # m / rad allowed on the other axes
    force_mode_settle_cycles: int = 5  # servo periods between forceMode and the servo stream
    stop_deceleration: float = 2.0
    position_tolerance: float = 5e-4
    angle_tolerance: float = 2e-3
    rest_speed: float = 1e-3  # m/s: a move has ended when the TCP is this slow at its target
    motion_margin_s: float = 5.0
    diagnose_s: float = 0.2  # how long to look for the cause of a refused command
    weigh_samples: int = 100
    settle_s: float = 0.05  # wait before sampling the wrist sensor
    gravity: float = 9.80665
    protective_stop_wait_s: float = 5.0  # the controller refuses an unlock sooner than 5 s
    recovery_timeout_s: float = 15.0

    def __post_init__(self) -> None:
        for f in fields(self):
            val = getattr(self, f.name)
            if not isinstance(val, int | float) or not math.isfinite(val):
                raise InputError(f"setting {f.name} must be a finite number", field=f.name)
            if f.name != "rtde_frequency" and val < 0:
                raise InputError(f"setting {f.name} must be >= 0", field=f.name)
        for name in ("connect_timeout_s", "move_speed", "penetrate_speed", "drag_speed",
                     "servo_frequency", "move_acceleration", "gravity"):
            if getattr(self, name) <= 0:
                raise InputError(f"setting {name} must be > 0", field=name)
        if int(self.weigh_samples) < 1:
            raise InputError("weigh_samples must be >= 1", field="weigh_samples")


def _coerce(cls: Any, value: Any, field: str) -> Any:
    if value is None:
        return cls()
    if isinstance(value, cls):
        return value
    if isinstance(value, Mapping):
        try:
            return cls(**value)
        except TypeError as err:
            raise InputError(f"bad {field}: {err}", field=field) from None
    raise InputError(f"{field} must be a {cls.__name__} or a mapping", field=field)


def probe_controller(host: str, timeout: float) -> None:
    """Check within ``timeout`` seconds that a UR controller answers on ``host``.

    Dashboard: reads its greeting line; RTDE: negotiates protocol version 2; script port: TCP
    connect. Raises :class:`DeviceError` naming the port that failed.
    """
    deadline = time.monotonic() + timeout

    def left() -> float:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise TimeoutError("timed out")
        return remaining

    for port in (DASHBOARD_PORT, RTDE_PORT, SCRIPT_PORT):
        try:
            with socket.create_connection((host, port), timeout=left()) as sock:
                if port == DASHBOARD_PORT:
                    buf = b""
                    while b"\n" not in buf:
                        sock.settimeout(left())
                        chunk = sock.recv(256)
                        if not chunk:
                            raise ConnectionError("closed before its greeting")
                        buf += chunk
                elif port == RTDE_PORT:
                    sock.sendall(struct.pack(">HBH", 5, ord("V"), 2))
                    head = b""
                    while len(head) < 4:
                        sock.settimeout(left())
                        chunk = sock.recv(4 - len(head))
                        if not chunk:
                            raise ConnectionError("closed during the RTDE handshake")
                        head += chunk
                    if head[2] != ord("V") or head[3] != 1:
                        raise ConnectionError("refused RTDE protocol version 2")
        except (OSError, TimeoutError, ConnectionError) as err:
            raise DeviceError(
                f"ur10e controller {host} not reachable on port {port} within {timeout:g} s: "
                f"{err}"
            ) from None


@register_robot("ur10e")
class UR10eRobot(Robot):
    """A UR10e through ur_rtde. ``host``: the controller's address.

    ``settings``: :class:`UR10eSettings` (or a mapping of its fields); ``frame``:
    :class:`DigPlaneFrame` (or mapping); ``workspace``: :class:`Workspace` (or mapping);
    ``force_source``: ``"tcp"`` (``actual_TCP_force``, base frame) or ``"raw"``
    (``ft_raw_wrench``; then hold the bucket with the sensor's z axis vertical when weighing).
    """

    def __init__(
        self,
        host: str,
        *,
        settings: UR10eSettings | Mapping[str, Any] | None = None,
        frame: DigPlaneFrame | Mapping[str, Any] | None = None,
        workspace: Workspace | Mapping[str, Any] | None = None,
        force_source: Literal["tcp", "raw"] = "tcp",
    ) -> None:
        if not isinstance(host, str) or not host.strip():
            raise InputError("ur10e host must be a non-empty string", field="host")
        if force_source not in ("tcp", "raw"):
            raise InputError("force_source must be 'tcp' or 'raw'", field="force_source")
        self.host = host.strip()
        self.settings: UR10eSettings = _coerce(UR10eSettings, settings, "settings")
        self.frame: DigPlaneFrame = _coerce(DigPlaneFrame, frame, "frame")
        self.workspace: Workspace = _coerce(Workspace, workspace, "workspace")
        self.force_source = force_source
        self._ctrl: Any = None
        self._recv: Any = None
        self._dash: Any = None
        self._tare_fz: float | None = None
        self._pstop_seen_at: float | None = None
        self.last_clamped = 0

    # -- connection -------------------------------------------------------------------------

    @property
    def is_connected(self) -> bool:
        return self._ctrl is not None and self._recv is not None

    def connect(self) -> None:
        if self.is_connected:
            return
        s = self.settings
        probe_controller(self.host, s.connect_timeout_s)
        try:
            import dashboard_client
            import rtde_control
            import rtde_receive
        except ImportError as err:
            raise DeviceError(
                f"ur_rtde is not installed ({err}); "
                "install it with: pip install 'bucketfill[robot]'"
            ) from None
        try:
            self._dash = dashboard_client.DashboardClient(self.host)
            self._dash.connect(timeout_ms=int(s.connect_timeout_s * 1000))
            self._recv = rtde_receive.RTDEReceiveInterface(self.host, frequency=s.rtde_frequency)
            stopped = self._safety_stop()
        except Exception as err:
            self.disconnect()
            raise DeviceError(f"ur10e {self.host}: connection failed: {err}") from None
        if stopped:
            # the control script cannot start while the arm is stopped; say why at once
            self.disconnect()
            raise DeviceError(f"ur10e {self.host}: the arm is in {stopped}; find its cause, "
                              "release it on the teach pendant, then run again")
        try:
            self._ctrl = rtde_control.RTDEControlInterface(
                self.host,
                frequency=s.rtde_frequency,
                flags=rtde_control.RTDEControlInterface.FLAG_UPLOAD_SCRIPT,
            )
        except Exception as err:
            self.disconnect()
            raise DeviceError(f"ur10e {self.host}: connection failed: {err}") from None
        if not self._ctrl.isProgramRunning():
            self.disconnect()
            raise DeviceError(f"ur10e {self.host}: the control script did not start")

    def _safety_stop(self) -> str | None:
        """``"a protective stop"`` or ``"an emergency stop"`` when the controller reports one
        (through the receive interface), else None."""
        if self._recv.isEmergencyStopped():
            return "an emergency stop"
        if self._recv.isProtectiveStopped():
            return "a protective stop"
        return None

    def disconnect(self) -> None:
        ctrl, recv, dash = self._ctrl, self._recv, self._dash
        self._ctrl = self._recv = self._dash = None
        for dev in (ctrl, recv, dash):
            if dev is None:
                continue
            try:
                dev.disconnect()
            except Exception:  # best effort: release every handle
                continue

    # -- state ------------------------------------------------------------------------------

    def _check_alive(self, what: str) -> None:
        if not (self._ctrl.isConnected() and self._recv.isConnected()):
            raise DeviceError(f"ur10e {self.host}: connection lost during {what}")
        if self._recv.isProtectiveStopped():
            self._pstop_seen_at = self._pstop_seen_at or time.monotonic()
            raise DeviceError(f"ur10e {self.host}: protective stop during {what}")
        if self._recv.isEmergencyStopped():
            raise DeviceError(f"ur10e {self.host}: emergency stop during {what}")

    def _fault(self, what: str, err: DeviceError | None = None) -> DeviceError:
        """Stop the arm and build the error to raise."""
        try:
            self.stop()
        except Exception:  # stopping is best effort; the fault is what we report
            pass
        if err is not None:
            return err
        # A refused command: the receive interface's state (its own RTDE connection) may lag
        # the control interface's by a period or two; look for the cause for a moment.
        deadline = time.monotonic() + self.settings.diagnose_s
        while True:
            try:
                self._check_alive(what)
            except DeviceError as e:
                return e
            if time.monotonic() > deadline:
                return DeviceError(f"ur10e {self.host}: the controller refused {what}")
            time.sleep(0.002)

    def bucket_pose(self) -> BucketPose:
        self._require_connected()
        return self.frame.from_tcp(self._recv.getActualTCPPose())

    def is_protective_stopped(self) -> bool:
        self._require_connected()
        stopped = bool(self._recv.isProtectiveStopped())
        if stopped and self._pstop_seen_at is None:
            self._pstop_seen_at = time.monotonic()
        return stopped

    # -- motion -----------------------------------------------------------------------------

    def _move_linear(self, target: BucketPose, speed: float, what: str) -> None:
        self._require_connected()
        s = self.settings
        pose, _ = clamp_pose(target, self.workspace)
        tcp = self.frame.pose_to_tcp(pose)
        start = np.asarray(self._recv.getActualTCPPose(), dtype=float)
        dist = float(np.linalg.norm(np.asarray(tcp[:3]) - start[:3]))
        try:
            self._check_alive(what)
        except DeviceError as err:
            raise self._fault(what, err) from None
        if not self._ctrl.moveL(tcp, speed, s.move_acceleration, asynchronous=True):
            raise self._fault(what)
        deadline = time.monotonic() + dist / speed + 2 * speed / s.move_acceleration \
            + s.motion_margin_s
        goal = np.asarray(tcp)
        goal_rot = Rotation.from_rotvec(goal[3:])
        while True:
            try:
                self._check_alive(what)
            except DeviceError as err:
                raise self._fault(what, err) from None
            now = np.asarray(self._recv.getActualTCPPose(), dtype=float)
            ang = (Rotation.from_rotvec(now[3:]) * goal_rot.inv()).magnitude()
            at_rest = np.linalg.norm(self._recv.getActualTCPSpeed()[:3]) < s.rest_speed
            if np.linalg.norm(now[:3] - goal[:3]) < s.position_tolerance \
                    and ang < s.angle_tolerance and at_rest:
                return
            if time.monotonic() > deadline:
                raise self._fault(what, DeviceError(
                    f"ur10e {self.host}: {what} did not reach its target in time (watchdog)"))
            time.sleep(0.002)

    def move_to(self, pose: BucketPose) -> None:
        self._move_linear(check_pose(pose), self.settings.move_speed, "move_to")

    def penetrate(self, depth: float) -> None:
        d = check_distance(depth, "depth")
        cur = self.bucket_pose()
        target = BucketPose(cur.x, cur.z - d, cur.theta, y=cur.y)
        self._move_linear(target, self.settings.penetrate_speed, "penetrate")

    def drag(self, length: float) -> None:
        d = check_distance(length, "length")
        cur = self.bucket_pose()
        target = BucketPose(cur.x + d, cur.z, cur.theta, y=cur.y)
        self._move_linear(target, self.settings.drag_speed, "drag")

    def plan_scoop(
        self, trajectory: ScoopTrajectory, duration: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """The servo stream of a scoop: TCP poses (n, 6) at the servo frequency, after the
        workspace clamp, and the mask (n,) of the samples the clamp changed. Pure."""
        check_trajectory(trajectory)
        if not isinstance(duration, int | float) or not math.isfinite(duration) or duration <= 0:
            raise InputError(f"scoop duration must be > 0 s, got {duration!r}", field="duration")
        f = self.settings.servo_frequency
        n = round(duration * f) + 1
        t = np.asarray(trajectory.t, dtype=float)
        if len(t) == n:
            x, z, th = (np.asarray(a, dtype=float) for a in
                        (trajectory.x, trajectory.z, trajectory.theta))
        else:  # resample in phase (linear: chords of the sampled path)
            tn = np.linspace(float(t[0]), float(t[-1]), n)
            x, z, th = (np.interp(tn, t, np.asarray(a, dtype=float)) for a in
                        (trajectory.x, trajectory.z, trajectory.theta))
        cx, cz, ct, changed = clamp_path(x, z, th, self.workspace)
        check_speed(cx, cz, ct, 1.0 / f, self.workspace)
        return self.frame.to_tcp(cx, cz, ct), changed

    def scoop(self, trajectory: ScoopTrajectory, duration: float) -> ScoopReport:
        self._require_connected()
        s = self.settings
        poses, changed = self.plan_scoop(trajectory, duration)
        start = self.frame.from_tcp(poses[0])
        self._move_linear(start, s.move_speed, "scoop approach")
        dt = 1.0 / s.servo_frequency
        dev = s.compliance_deviation
        t0 = time.monotonic()
        cycle = self._ctrl.initPeriod()
        if not self._ctrl.forceMode(self.frame.task_frame(start.x, start.z), [1, 0, 0, 0, 0, 0],
                                    [s.dig_force_n, 0.0, 0.0, 0.0, 0.0, 0.0], 2,
                                    [s.compliance_speed_limit, dev, dev, dev, dev, dev]):
            raise self._fault("scoop (forceMode)")
        # forceMode is a real-time command: the script polls the command register once per
        # cycle, so give it a few cycles before the servo stream overwrites the register.
        for _ in range(int(s.force_mode_settle_cycles)):
            self._ctrl.waitPeriod(cycle)
            cycle = self._ctrl.initPeriod()
        sent = 0
        try:
            for pose in poses:
                cycle = self._ctrl.initPeriod()
                ok = self._ctrl.servoL(pose.tolist(), 0.5, 0.5, dt, s.servo_lookahead_s,
                                       s.servo_gain)
                self._check_alive(f"scoop (servoL sample {sent})")
                if not ok:
                    raise self._fault(f"scoop (servoL sample {sent})")
                sent += 1
                self._ctrl.waitPeriod(cycle)
        except DeviceError as err:
            raise self._fault("scoop", err) from None
        finally:
            try:
                self._ctrl.servoStop(s.stop_deceleration)
            finally:
                self._ctrl.forceModeStop()
        self.last_clamped = int(changed.sum())
        return ScoopReport(samples=sent, clamped=self.last_clamped, duration_s=float(duration),
                           elapsed_s=time.monotonic() - t0)

    def stop(self) -> None:
        if not self.is_connected:
            return
        a = self.settings.stop_deceleration
        for call in (lambda: self._ctrl.servoStop(a), lambda: self._ctrl.stopL(a)):
            try:
                call()
            except Exception:  # a stopped arm refuses; keep stopping
                continue

    # -- weighing ---------------------------------------------------------------------------

    def _force_z(self, n: int) -> float:
        read = self._recv.getActualTCPForce if self.force_source == "tcp" \
            else self._recv.getFtRawWrench
        total = 0.0
        period = 1.0 / max(self.settings.servo_frequency, 1.0)
        for _ in range(n):
            total += float(read()[2])
            time.sleep(period)
        return total / n

    def tare(self) -> None:
        self._require_connected()
        if not self._ctrl.zeroFtSensor():
            raise self._fault("tare (zeroFtSensor)")
        time.sleep(self.settings.settle_s)
        self._tare_fz = self._force_z(int(self.settings.weigh_samples))

    def weigh(self) -> float:
        """Mass (kg) added to the bucket since :meth:`tare`: the drop of the mean vertical wrist
        force over ``weigh_samples`` readings, divided by g."""
        self._require_connected()
        if self._tare_fz is None:
            raise DeviceError("ur10e: weigh() before tare(); tare the empty bucket first")
        try:
            self._check_alive("weigh")
        except DeviceError as err:
            raise self._fault("weigh", err) from None
        time.sleep(self.settings.settle_s)
        fz = self._force_z(int(self.settings.weigh_samples))
        return (self._tare_fz - fz) / self.settings.gravity

    # -- recovery ---------------------------------------------------------------------------

    def recover(self) -> None:
        """Unlock a protective stop and restart the control script; raises DeviceError if the
        arm is not back within ``recovery_timeout_s`` after the mandatory wait."""
        self._require_connected()
        s = self.settings
        if self._recv.isProtectiveStopped():
            seen = self._pstop_seen_at or time.monotonic()
            wait = s.protective_stop_wait_s - (time.monotonic() - seen)
            if wait > 0:
                time.sleep(wait)
        deadline = time.monotonic() + s.recovery_timeout_s
        last = ""
        while self._recv.isProtectiveStopped():
            try:
                self._dash.unlockProtectiveStop()
            except Exception as err:
                last = str(err)
            if time.monotonic() > deadline:
                raise DeviceError(f"ur10e {self.host}: protective stop not unlocked: {last}")
            time.sleep(0.05)
        self._pstop_seen_at = None
        try:
            self._dash.closeSafetyPopup()
        except Exception:  # no popup is fine
            pass
        if not self._ctrl.isProgramRunning():
            if not self._ctrl.reuploadScript():
                raise DeviceError(f"ur10e {self.host}: re-uploading the control script failed")
            while not self._ctrl.isProgramRunning():
                if time.monotonic() > deadline:
                    raise DeviceError(f"ur10e {self.host}: control script did not restart")
                time.sleep(0.01)

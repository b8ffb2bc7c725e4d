"""Device interfaces and the registry of their backends, shared by the edge client and the
simulator.

Layering as in LeRobot: an abstract device (``connect``/``disconnect``, context manager, features
readable while disconnected), one module per backend, and pure safety clamps
(:mod:`bucketfill.client.safety`) between planning and sending. The real backends live in
:mod:`bucketfill.client.backends`, the simulated ones with the simulator
(:mod:`bucketfill.sim.devices`); nobody imports a backend module by hand: a backend is found by
its name. Hardware SDKs (``ur_rtde``, ``pyrealsense2``) are imported only inside their backend
modules, lazily, so this module and everything that uses it run without them.

Frames and units (metres, radians, kilograms, seconds):

- The *world* frame: x forward (the drag direction), y lateral, z up; the camera backends return
  points in it.
- The *dig plane* is the world's x-z plane; a bucket pose is
  :class:`bucketfill.core.geometry.BucketPose` ``(x, z, theta, y=0)`` (re-exported here): the
  bucket centre and its rotation, ``theta`` positive when the opening turns upward (the curl of
  a scoop).

Backends register themselves by name with :func:`register_camera` / :func:`register_robot` when
their module is imported; :func:`make_camera` / :func:`make_robot` build one from a name and
keyword configuration. The modules that hold backends are declared as Python entry points of the
group :data:`ENTRY_POINT_GROUP` (``[project.entry-points."bucketfill.backends"]`` in
``pyproject.toml``; entry name = backend name, value = module); the registry imports the module of
a name the first time that name is asked for, and all of them when the known names are listed.
"""

from __future__ import annotations

import functools
import inspect
import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata
from types import TracebackType
from typing import Any, ClassVar, TypeVar

import numpy as np

from bucketfill.core.errors import DeviceError, InputError
from bucketfill.core.geometry import BucketPose, ScoopTrajectory

# ---------------------------------------------------------------------------------------------
# Value types


def check_pose(pose: Any, field: str = "pose") -> BucketPose:
    """Validate a :class:`~bucketfill.core.geometry.BucketPose` (finite x, y, z, theta)."""
    if not isinstance(pose, BucketPose):
        raise InputError(f"{field} must be a BucketPose, got {type(pose).__name__}", field=field)
    if not np.all(np.isfinite(pose.as_array())):
        raise InputError(f"{field} must be finite, got {pose!r}", field=field)
    return pose


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of a depth image: size, focal lengths and principal point (pixels)."""

    width: int
    height: int
    fx: float
    fy: float
    ppx: float
    ppy: float

    def __post_init__(self) -> None:
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise InputError(f"image size must be positive, got {self.width}x{self.height}",
                             field="intrinsics")
        vals = (self.fx, self.fy, self.ppx, self.ppy)
        if not all(math.isfinite(float(v)) for v in vals) or self.fx <= 0 or self.fy <= 0:
            raise InputError(f"intrinsics must be finite with fx, fy > 0, got {vals}",
                             field="intrinsics")

    def as_array(self) -> np.ndarray:
        """Return ``[fx, fy, ppx, ppy]`` (4,)."""
        return np.array([self.fx, self.fy, self.ppx, self.ppy], dtype=float)


def check_extrinsics(extrinsics: Any) -> np.ndarray:
    """Validate a camera-to-world rigid transform: (4, 4), finite, rotation orthonormal, last row
    ``[0, 0, 0, 1]``. Returns it as float64. Raises :class:`InputError` otherwise."""
    t = np.asarray(extrinsics, dtype=float)
    if t.shape != (4, 4):
        raise InputError(f"extrinsics must be a 4x4 matrix, got shape {t.shape}",
                         field="extrinsics")
    if not np.all(np.isfinite(t)):
        raise InputError("extrinsics must be finite", field="extrinsics")
    if not np.allclose(t[3], [0.0, 0.0, 0.0, 1.0]):
        raise InputError("extrinsics last row must be [0, 0, 0, 1]", field="extrinsics")
    r = t[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
        raise InputError("extrinsics rotation must be a proper rotation matrix", field="extrinsics")
    return t


def transform_points(points_cam: np.ndarray, extrinsics: np.ndarray) -> np.ndarray:
    """Map points (N, 3) from the camera frame into the world frame with a 4x4 camera-to-world."""
    return points_cam @ extrinsics[:3, :3].T + extrinsics[:3, 3]


@dataclass(frozen=True)
class Capture:
    """One camera capture.

    ``points`` (N, 3) float64: valid (non-zero depth) points in the WORLD frame, metres.
    ``depth`` (H, W) float32: the depth image in metres along the optical axis, 0 where invalid.
    ``timestamp`` seconds (backend clock).
    """

    points: np.ndarray
    depth: np.ndarray
    timestamp: float


@dataclass(frozen=True)
class ScoopReport:
    """What a robot did for one scoop: samples streamed, samples the safety clamp changed, the
    commanded duration (s) and the measured wall time (s)."""

    samples: int
    clamped: int
    duration_s: float
    elapsed_s: float


# ---------------------------------------------------------------------------------------------
# Device interfaces


class Device(ABC):
    """A device: ``connect``/``disconnect`` and a context manager that always disconnects.

    Features (``name`` and each backend's configuration) are readable while disconnected.
    """

    name: ClassVar[str] = "device"

    @property
    @abstractmethod
    def is_connected(self) -> bool:
        """Whether :meth:`connect` has succeeded and :meth:`disconnect` has not run since."""

    @abstractmethod
    def connect(self) -> None:
        """Open the device; raise :class:`DeviceError` within the backend's timeout on failure."""

    @abstractmethod
    def disconnect(self) -> None:
        """Release the device. Safe to call twice and after a failed connect."""

    def _require_connected(self) -> None:
        if not self.is_connected:
            raise DeviceError(f"{self.name}: not connected (call connect() first)")

    def __enter__(self: _D) -> _D:
        self.connect()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.disconnect()


_D = TypeVar("_D", bound=Device)


class Camera(Device):
    """A depth camera that sees the soil; :meth:`capture` returns world-frame points."""

    name: ClassVar[str] = "camera"

    @property
    @abstractmethod
    def intrinsics(self) -> CameraIntrinsics:
        """The depth image's pinhole intrinsics (readable while disconnected)."""

    @property
    @abstractmethod
    def extrinsics(self) -> np.ndarray:
        """The camera-to-world rigid transform (4, 4) (readable while disconnected)."""

    @abstractmethod
    def capture(self) -> Capture:
        """Capture one frame: world-frame points (N, 3) and the depth image (H, W) in metres."""


class Robot(Device):
    """An arm carrying the bucket, commanded in the dig plane (see the module docstring).

    Motion commands block until the motion ends and raise :class:`DeviceError` if the arm
    faults (protective stop, lost connection, watchdog); the arm is stopped before raising.
    """

    name: ClassVar[str] = "robot"

    @abstractmethod
    def bucket_pose(self) -> BucketPose:
        """The current bucket pose in the dig plane."""

    @abstractmethod
    def move_to(self, pose: BucketPose) -> None:
        """Move the bucket centre in a straight line to ``pose`` (after the workspace clamp)."""

    @abstractmethod
    def penetrate(self, depth: float) -> None:
        """Move straight down by ``depth`` metres (>= 0) at the current x and theta."""

    @abstractmethod
    def drag(self, length: float) -> None:
        """Move forward by ``length`` metres (>= 0) at constant height and rotation."""

    @abstractmethod
    def scoop(self, trajectory: ScoopTrajectory, duration: float) -> ScoopReport:
        """Run a sampled scoop (from :func:`bucketfill.core.geometry.scoop_trajectory`) over
        ``duration`` seconds."""

    @abstractmethod
    def tare(self) -> None:
        """Zero the weighing (empty bucket, or the state to weigh against)."""

    @abstractmethod
    def weigh(self) -> float:
        """The mass (kg) in the bucket relative to the last :meth:`tare`."""

    @abstractmethod
    def stop(self) -> None:
        """Stop any motion now. Never raises for an arm that is already stopped."""

    @abstractmethod
    def is_protective_stopped(self) -> bool:
        """Whether the arm is in a protective stop."""

    @abstractmethod
    def recover(self) -> None:
        """Bring the arm back from a protective stop so it accepts commands again."""


def check_trajectory(trajectory: ScoopTrajectory) -> None:
    """Validate a sampled scoop (shapes equal, >= 2 samples, finite). Raises :class:`InputError`."""
    if not isinstance(trajectory, ScoopTrajectory):
        raise InputError("trajectory must be a ScoopTrajectory", field="trajectory")
    arrays = [np.asarray(a, dtype=float) for a in
              (trajectory.t, trajectory.x, trajectory.z, trajectory.theta)]
    n = arrays[0].shape
    if len(n) != 1 or n[0] < 2 or any(a.shape != n for a in arrays):
        raise InputError("trajectory arrays must be 1-D, equally long, with >= 2 samples",
                         field="trajectory")
    if not all(np.all(np.isfinite(a)) for a in arrays):
        raise InputError("trajectory must be finite", field="trajectory")


def check_distance(value: float, field: str) -> float:
    """Validate a non-negative finite distance in metres."""
    if not isinstance(value, int | float | np.floating | np.integer) or not math.isfinite(
        float(value)
    ) or value < 0:
        raise InputError(f"{field} must be a finite number >= 0 (metres), got {value!r}",
                         field=field)
    return float(value)


# ---------------------------------------------------------------------------------------------
# Registry

_CAMERAS: dict[str, type[Camera]] = {}
_ROBOTS: dict[str, type[Robot]] = {}

#: The entry-point group that names the backend modules (they register themselves on import;
#: importing one never imports a hardware SDK).
ENTRY_POINT_GROUP = "bucketfill.backends"
_imported: set[str] = set()
_all_loaded = False

_C = TypeVar("_C", bound=type[Camera])
_R = TypeVar("_R", bound=type[Robot])


@functools.cache
def _entry_points() -> dict[str, metadata.EntryPoint]:
    """Backend name -> its entry point, over every installed distribution's metadata (so that a
    stale copy of a distribution's metadata earlier on the path, such as an old ``*.egg-info``
    in a source tree, does not hide the installed one's); the first of a name wins."""
    found: dict[str, metadata.EntryPoint] = {}
    for dist in metadata.distributions():
        for ep in dist.entry_points:
            if ep.group == ENTRY_POINT_GROUP:
                found.setdefault(ep.name, ep)
    return found


def backend_modules() -> dict[str, str]:
    """Backend name -> the module that registers it, from the installed entry points."""
    return {name: ep.value for name, ep in sorted(_entry_points().items())}


def _import_backend(name: str) -> None:
    """Import the module of backend ``name`` (once); a module that is not installed is skipped."""
    if name in _imported:
        return
    _imported.add(name)
    ep = _entry_points().get(name)
    if ep is None:
        return
    try:
        ep.load()
    except ModuleNotFoundError as err:
        if err.name != ep.value:
            raise


def _load_all() -> None:
    global _all_loaded
    if _all_loaded:
        return
    _all_loaded = True
    for name in backend_modules():
        _import_backend(name)


def _register(table: dict[str, Any], base: type, kind: str, name: str, cls: Any) -> None:
    if not (isinstance(cls, type) and issubclass(cls, Device) and issubclass(cls, base)):
        raise TypeError(f"{cls!r} is not a {base.__name__} subclass")
    if name in table and table[name] is not cls:
        raise ValueError(f"{kind} backend {name!r} is already registered")
    cls.name = name
    table[name] = cls


def register_camera(name: str) -> Callable[[_C], _C]:
    """Class decorator: register a :class:`Camera` backend under ``name``."""

    def deco(cls: _C) -> _C:
        _register(_CAMERAS, Camera, "camera", name, cls)
        return cls

    return deco


def register_robot(name: str) -> Callable[[_R], _R]:
    """Class decorator: register a :class:`Robot` backend under ``name``."""

    def deco(cls: _R) -> _R:
        _register(_ROBOTS, Robot, "robot", name, cls)
        return cls

    return deco


def available_cameras() -> list[str]:
    """Names of the registered camera backends, sorted."""
    _load_all()
    return sorted(_CAMERAS)


def available_robots() -> list[str]:
    """Names of the registered robot backends, sorted."""
    _load_all()
    return sorted(_ROBOTS)


def _build(kind: str, table: dict[str, type[Any]], name: str, cfg: dict[str, Any]) -> Any:
    if isinstance(name, str) and name not in table:
        _import_backend(name)
    if not isinstance(name, str) or name not in table:
        _load_all()
        known = ", ".join(sorted(table)) or "none"
        hint = "" if backend_modules() else (
            f"; no {ENTRY_POINT_GROUP!r} entry points are installed: reinstall bucketfill")
        raise InputError(f"unknown {kind} backend {name!r} (known: {known}){hint}", field=kind)
    cls = table[name]
    try:
        inspect.signature(cls).bind(**cfg)
    except TypeError as err:
        raise InputError(f"bad configuration for {kind} {name!r}: {err}", field=kind) from None
    return cls(**cfg)


def make_camera(name: str, **cfg: Any) -> Camera:
    """Build the camera backend ``name`` with keyword configuration ``cfg`` (not connected).

    Raises :class:`InputError` for an unknown name (listing the known ones) or bad configuration.
    """
    camera: Camera = _build("camera", _CAMERAS, name, cfg)
    return camera


def make_robot(name: str, **cfg: Any) -> Robot:
    """Build the robot backend ``name`` with keyword configuration ``cfg`` (not connected).

    Raises :class:`InputError` for an unknown name (listing the known ones) or bad configuration.
    """
    robot: Robot = _build("robot", _ROBOTS, name, cfg)
    return robot

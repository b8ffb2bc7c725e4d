"""The ``realsense`` camera backend: an Intel RealSense depth camera through ``pyrealsense2``.

``pyrealsense2`` (``pip install 'bucketfill[camera]'``; it needs Debian's ``libusb-1.0-0``) is
imported only when a source starts. The camera reads z16 depth frames from a *source*:

- :class:`DeviceSource` (the default): a real camera through ``rs.pipeline`` (optionally the one
  with serial number ``serial``);
- :class:`SoftwareSource`: an ``rs.software_device`` fed with depth images (uint16 depth units),
  so the SDK's own pipeline code (frames, depth units, ``rs.pointcloud`` deprojection) runs
  without a camera — used by the tests and to push recorded depth through the SDK.

:meth:`RealSenseCamera.capture` deprojects the frame with ``rs.pointcloud`` (camera optical
frame: x right, y down, z forward, metres), drops zero-depth points and maps the rest into the
world frame with the camera's extrinsics (4x4 camera-to-world).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from typing import Any, Protocol

import numpy as np

from bucketfill.core.devices import (
    Camera,
    CameraIntrinsics,
    Capture,
    check_extrinsics,
    register_camera,
    transform_points,
)
from bucketfill.core.errors import DeviceError, InputError

#: Horizontal field of view of a D435's depth stream (rad), for nominal intrinsics before connect.
D435_DEPTH_HFOV = math.radians(87.0)


def _rs() -> Any:
    try:
        import pyrealsense2 as rs
    except ImportError as err:
        raise DeviceError(
            f"pyrealsense2 is not importable ({err}); install it with "
            "pip install 'bucketfill[camera]' (and apt-get install libusb-1.0-0)"
        ) from None
    return rs


def nominal_intrinsics(width: int, height: int, hfov: float = D435_DEPTH_HFOV) -> CameraIntrinsics:
    """Pinhole intrinsics of an ideal camera of ``width`` x ``height`` px and horizontal FOV."""
    f = 0.5 * width / math.tan(0.5 * hfov)
    return CameraIntrinsics(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0)


class DepthSource(Protocol):
    """Where depth frames come from."""

    def start(self) -> tuple[float, CameraIntrinsics]:
        """Start streaming; return the depth scale (metres per unit) and the intrinsics."""

    def wait_depth_frame(self, timeout_ms: int) -> Any:
        """The next ``rs.depth_frame`` (raise on timeout)."""

    def stop(self) -> None:
        """Stop streaming. Safe to call twice."""


class DeviceSource:
    """A real RealSense camera through ``rs.pipeline``: a z16 depth stream."""

    def __init__(self, width: int, height: int, fps: int, serial: str | None = None) -> None:
        self.width, self.height, self.fps, self.serial = width, height, fps, serial
        self._pipe: Any = None

    def start(self) -> tuple[float, CameraIntrinsics]:
        rs = _rs()
        cfg = rs.config()
        if self.serial:
            cfg.enable_device(self.serial)
        cfg.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, self.fps)
        pipe = rs.pipeline()
        profile = pipe.start(cfg)
        self._pipe = pipe
        scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        intr = profile.get_stream(rs.stream.depth).as_video_stream_profile().get_intrinsics()
        return scale, CameraIntrinsics(intr.width, intr.height, intr.fx, intr.fy, intr.ppx,
                                       intr.ppy)

    def wait_depth_frame(self, timeout_ms: int) -> Any:
        frames = self._pipe.wait_for_frames(timeout_ms)
        return frames.get_depth_frame()

    def stop(self) -> None:
        pipe, self._pipe = self._pipe, None
        if pipe is not None:
            pipe.stop()


class SoftwareSource:
    """An ``rs.software_device`` with one z16 depth stream; :meth:`feed` injects a frame.

    ``intrinsics``: the stream's pinhole intrinsics (no distortion); ``depth_units``: metres per
    z16 unit (a D435's default is 0.001).
    """

    def __init__(self, intrinsics: CameraIntrinsics, depth_units: float = 0.001,
                 fps: int = 30) -> None:
        if not (math.isfinite(depth_units) and depth_units > 0):
            raise InputError("depth_units must be > 0 (metres per unit)", field="depth_units")
        self.intrinsics, self.depth_units, self.fps = intrinsics, float(depth_units), fps
        self._dev: Any = None
        self._sensor: Any = None
        self._profile: Any = None
        self._queue: Any = None
        self._frame_number = 0
        self._keep: list[np.ndarray] = []

    def start(self) -> tuple[float, CameraIntrinsics]:
        rs = _rs()
        k = self.intrinsics
        intr = rs.intrinsics()
        intr.width, intr.height = int(k.width), int(k.height)
        intr.fx, intr.fy, intr.ppx, intr.ppy = k.fx, k.fy, k.ppx, k.ppy
        intr.model = rs.distortion.none
        intr.coeffs = [0.0] * 5
        stream = rs.video_stream()
        stream.type, stream.index, stream.uid = rs.stream.depth, 0, 0
        stream.width, stream.height, stream.fps = intr.width, intr.height, self.fps
        stream.bpp, stream.fmt, stream.intrinsics = 2, rs.format.z16, intr
        dev = rs.software_device()
        sensor = dev.add_sensor("Depth")
        sensor.add_read_only_option(rs.option.depth_units, self.depth_units)
        profile = sensor.add_video_stream(stream, True)
        queue = rs.frame_queue(8, keep_frames=True)
        sensor.open(profile)
        sensor.start(queue)
        self._dev, self._sensor, self._profile, self._queue = dev, sensor, profile, queue
        return self.depth_units, self.intrinsics

    def feed(self, depth_units_image: np.ndarray, timestamp_ms: float | None = None) -> None:
        """Inject one depth image (H, W) of z16 units (0 = invalid) into the SDK."""
        if self._sensor is None:
            raise DeviceError("software source not started (connect the camera first)")
        img = np.ascontiguousarray(depth_units_image, dtype=np.uint16)
        k = self.intrinsics
        if img.shape != (k.height, k.width):
            raise InputError(f"depth image must be {(k.height, k.width)}, got {img.shape}",
                             field="depth")
        rs = _rs()
        frame = rs.software_video_frame()
        frame.pixels = img
        frame.stride, frame.bpp = 2 * k.width, 2
        frame.timestamp = time.time() * 1000.0 if timestamp_ms is None else timestamp_ms
        frame.domain = rs.timestamp_domain.system_time
        frame.frame_number = self._frame_number
        frame.depth_units = self.depth_units
        frame.profile = self._profile.as_video_stream_profile()
        self._frame_number += 1
        self._keep = [*self._keep[-7:], img]  # the SDK may read the buffer after we return
        self._sensor.on_video_frame(frame)

    def feed_metres(self, depth_m: np.ndarray) -> None:
        """Inject a depth image (H, W) in metres (0 or non-finite = invalid), rounded to units."""
        d = np.asarray(depth_m, dtype=float)
        units = np.where(np.isfinite(d) & (d > 0), np.rint(d / self.depth_units), 0)
        if units.max(initial=0) > np.iinfo(np.uint16).max:
            raise InputError("depth beyond the z16 range for these depth units", field="depth")
        self.feed(units.astype(np.uint16))

    def wait_depth_frame(self, timeout_ms: int) -> Any:
        return self._queue.wait_for_frame(timeout_ms).as_depth_frame()

    def stop(self) -> None:
        sensor, self._sensor = self._sensor, None
        if sensor is not None:
            sensor.stop()
            sensor.close()
        self._dev = self._profile = self._queue = None


@register_camera("realsense")
class RealSenseCamera(Camera):
    """An Intel RealSense depth camera (D4xx) reading z16 depth.

    ``width``/``height``/``fps``: the depth stream; ``serial``: pick one camera; ``extrinsics``:
    4x4 camera-to-world (metres; default identity); ``intrinsics``: the nominal intrinsics
    reported before connect (default: an ideal D435 depth camera of this size), replaced by the
    device's calibration once connected; ``timeout_ms``: per frame; ``source``: a
    :class:`DepthSource` (default: :class:`DeviceSource`).
    """

    def __init__(
        self,
        *,
        width: int = 848,
        height: int = 480,
        fps: int = 30,
        serial: str | None = None,
        extrinsics: Any = None,
        intrinsics: CameraIntrinsics | Mapping[str, Any] | None = None,
        timeout_ms: int = 5000,
        source: DepthSource | None = None,
    ) -> None:
        for name, val in (("width", width), ("height", height), ("fps", fps),
                          ("timeout_ms", timeout_ms)):
            if isinstance(val, bool) or not isinstance(val, int) or val <= 0:
                raise InputError(f"{name} must be a positive integer, got {val!r}", field=name)
        self.width, self.height, self.fps, self.serial = width, height, fps, serial
        self.timeout_ms = timeout_ms
        self._extrinsics = check_extrinsics(np.eye(4) if extrinsics is None else extrinsics)
        if isinstance(intrinsics, Mapping):
            intrinsics = CameraIntrinsics(**intrinsics)
        self._intrinsics = intrinsics or nominal_intrinsics(width, height)
        self._source: DepthSource = source or DeviceSource(width, height, fps, serial)
        self._scale: float | None = None

    @property
    def source(self) -> DepthSource:
        return self._source

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intrinsics

    @property
    def extrinsics(self) -> np.ndarray:
        return self._extrinsics.copy()

    @property
    def depth_scale(self) -> float | None:
        """Metres per z16 unit (known once connected)."""
        return self._scale

    @property
    def is_connected(self) -> bool:
        return self._scale is not None

    def connect(self) -> None:
        if self.is_connected:
            return
        try:
            scale, intr = self._source.start()
        except DeviceError:
            raise
        except Exception as err:
            self.disconnect()
            raise DeviceError(f"realsense: cannot start the depth stream: {err}") from None
        self._scale, self._intrinsics = scale, intr

    def disconnect(self) -> None:
        self._scale = None
        try:
            self._source.stop()
        except Exception:  # a camera unplugged mid-run cannot be stopped; it is released
            pass

    def capture(self) -> Capture:
        self._require_connected()
        rs = _rs()
        try:
            frame = self._source.wait_depth_frame(self.timeout_ms)
        except RuntimeError as err:
            raise DeviceError(f"realsense: no depth frame within {self.timeout_ms} ms: {err}") \
                from None
        if not frame:
            raise DeviceError("realsense: the frame set held no depth frame")
        scale = float(frame.get_units()) if hasattr(frame, "get_units") else float(self._scale or 0)
        depth = (np.asanyarray(frame.get_data()).astype(np.float32) * np.float32(scale))
        cloud = rs.pointcloud().calculate(frame)
        verts = np.asanyarray(cloud.get_vertices()).view(np.float32).reshape(-1, 3)
        valid = verts[:, 2] > 0
        points = transform_points(verts[valid].astype(np.float64), self._extrinsics)
        return Capture(points=points, depth=depth, timestamp=frame.get_timestamp() / 1000.0)

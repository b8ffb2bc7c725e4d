"""The ``replay`` camera backend: recorded depth frames played back (no SDK, numpy only).

Recording format: one ``.npz`` file (:func:`save_recording`, :func:`record`) holding

- ``format``: the string ``"bucketfill-depth-replay"``; ``version``: ``1``;
- ``depth``: (n, H, W) float32, depth along the optical axis in metres, 0 where invalid;
- ``intrinsics``: (6,) float64 ``[width, height, fx, fy, ppx, ppy]`` (pixels, pinhole, no
  distortion; the optical frame is x right, y down, z forward as for a RealSense);
- ``extrinsics``: (4, 4) float64 camera-to-world rigid transform (metres);
- ``timestamps``: (n,) float64 seconds.

:meth:`ReplayCamera.capture` returns the frames in order (``loop=True`` starts again after the
last), deprojecting each with the pinhole model into world-frame points.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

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

FORMAT = "bucketfill-depth-replay"
VERSION = 1


def deproject(depth: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """Pinhole deprojection of a depth image (H, W) metres to camera-frame points (N, 3) of the
    valid (> 0) pixels, in row-major pixel order."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w]
    z = depth.astype(np.float64)
    valid = z > 0
    x = (u[valid] - intrinsics.ppx) / intrinsics.fx * z[valid]
    y = (v[valid] - intrinsics.ppy) / intrinsics.fy * z[valid]
    return np.stack([x, y, z[valid]], axis=1)


def save_recording(
    path: str | Path,
    depth: np.ndarray,
    intrinsics: CameraIntrinsics,
    extrinsics: np.ndarray,
    timestamps: np.ndarray | None = None,
) -> Path:
    """Write a recording (see the module docstring); ``depth`` (n, H, W) or (H, W) metres."""
    d = np.asarray(depth, dtype=np.float32)
    if d.ndim == 2:
        d = d[None]
    if d.ndim != 3 or d.shape[0] == 0:
        raise InputError(f"depth must be (n, H, W), got shape {d.shape}", field="depth")
    if d.shape[1:] != (intrinsics.height, intrinsics.width):
        raise InputError("depth frames do not match the intrinsics' image size", field="depth")
    if not np.all(np.isfinite(d)) or np.any(d < 0):
        raise InputError("depth must be finite and >= 0 (0 = invalid)", field="depth")
    ts = np.arange(d.shape[0], dtype=float) if timestamps is None else np.asarray(
        timestamps, dtype=float)
    if ts.shape != (d.shape[0],):
        raise InputError("timestamps must have one entry per frame", field="timestamps")
    k = intrinsics
    out = Path(path)
    with out.open("wb") as fh:
        np.savez_compressed(
            fh, format=np.array(FORMAT), version=np.array(VERSION), depth=d,
            intrinsics=np.array([k.width, k.height, k.fx, k.fy, k.ppx, k.ppy], dtype=float),
            extrinsics=check_extrinsics(extrinsics), timestamps=ts,
        )
    return out


def record(camera: Camera, path: str | Path, frames: int = 1) -> Path:
    """Capture ``frames`` frames from a connected ``camera`` and save them as a recording."""
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
        raise InputError("frames must be a positive integer", field="frames")
    caps = [camera.capture() for _ in range(frames)]
    return save_recording(path, np.stack([c.depth for c in caps]), camera.intrinsics,
                          camera.extrinsics, np.array([c.timestamp for c in caps]))


@register_camera("replay")
class ReplayCamera(Camera):
    """Plays back a recording at ``path``; ``loop`` restarts after the last frame;
    ``extrinsics`` (4x4) overrides the recorded one."""

    def __init__(self, path: str | Path, *, loop: bool = False, extrinsics: Any = None) -> None:
        self.path = Path(path)
        self.loop = bool(loop)
        try:
            with np.load(self.path, allow_pickle=False) as z:
                fmt = str(z["format"]) if "format" in z else ""
                if fmt != FORMAT or int(z["version"]) != VERSION:
                    raise InputError(f"{self.path} is not a {FORMAT} v{VERSION} recording",
                                     field="path")
                self._depth = np.asarray(z["depth"], dtype=np.float32)
                k = np.asarray(z["intrinsics"], dtype=float)
                ext = z["extrinsics"]
                self._timestamps = np.asarray(z["timestamps"], dtype=float)
        except (OSError, ValueError, KeyError) as err:
            raise InputError(f"cannot read recording {self.path}: {err}", field="path") from None
        if k.shape != (6,) or self._depth.ndim != 3:
            raise InputError(f"{self.path}: malformed recording arrays", field="path")
        self._intrinsics = CameraIntrinsics(int(k[0]), int(k[1]), k[2], k[3], k[4], k[5])
        if self._depth.shape[1:] != (self._intrinsics.height, self._intrinsics.width):
            raise InputError(f"{self.path}: depth frames do not match the intrinsics",
                             field="path")
        self._extrinsics = check_extrinsics(ext if extrinsics is None else extrinsics)
        self._next = 0
        self._connected = False

    @property
    def frames(self) -> int:
        """Number of recorded frames."""
        return int(self._depth.shape[0])

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intrinsics

    @property
    def extrinsics(self) -> np.ndarray:
        return self._extrinsics.copy()

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        self._connected = True
        self._next = 0

    def disconnect(self) -> None:
        self._connected = False

    def capture(self) -> Capture:
        self._require_connected()
        if self._next >= self.frames:
            if not self.loop:
                raise DeviceError(f"replay {self.path}: all {self.frames} frames played")
            self._next = 0
        i = self._next
        self._next += 1
        depth = self._depth[i].copy()
        points = transform_points(deproject(depth, self._intrinsics), self._extrinsics)
        return Capture(points=points, depth=depth, timestamp=float(self._timestamps[i]))

"""The simulated depth camera: z-buffered point splatting of the scene, stereo-like noise.

The scene (bed cells, bucket plates, the soil the bucket holds) comes as world points from the
world; each is projected through the pinhole intrinsics, the nearest point per pixel wins (a
z-buffer, so the bucket occludes the soil behind it), then depth noise growing with the square of
the range is added and a random fraction of pixels is dropped (stereo matching failures).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from bucketfill.sim.params import CameraParams


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Camera-to-world rotation (3, 3): columns are the camera x (right), y (down), z (axis)."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


class SimCamera:
    """A fixed depth camera over the bin (see :class:`CameraParams` for its parameters)."""

    def __init__(self, params: CameraParams, scene: Callable[[], np.ndarray],
                 rng: np.random.Generator) -> None:
        self.params = params
        self._scene = scene
        self._rng = rng
        self.eye = np.asarray(params.eye, dtype=float)
        self.rotation = look_at(self.eye, np.asarray(params.target, dtype=float),
                                np.asarray(params.up, dtype=float))
        self.last_depth: np.ndarray | None = None

    @property
    def intrinsics(self) -> np.ndarray:
        """The 3x3 intrinsic matrix K (pixels)."""
        p = self.params
        return np.array([[p.fx, 0.0, p.cx], [0.0, p.fy, p.cy], [0.0, 0.0, 1.0]])

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World points (N, 3) -> pixel column u (N,), row v (N,), depth along the axis (N,) (m)."""
        pc = (points - self.eye) @ self.rotation
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.params.fx * pc[:, 0] / z + self.params.cx
            v = self.params.fy * pc[:, 1] / z + self.params.cy
        return u, v, z

    def render(self, points: np.ndarray) -> np.ndarray:
        """Noise-free depth image (height, width) of scene points (N, 3); NaN where empty."""
        p = self.params
        u, v, z = self.project(points)
        iu = np.rint(u)
        iv = np.rint(v)
        ok = (z > p.min_range) & (z < p.max_range) & (iu >= 0) & (iu < p.width) \
            & (iv >= 0) & (iv < p.height)
        pix = (iv[ok] * p.width + iu[ok]).astype(np.int64)
        depth = np.full(p.width * p.height, np.inf)
        np.minimum.at(depth, pix, z[ok])  # the z-buffer: nearest point per pixel
        depth[np.isinf(depth)] = np.nan
        return depth.reshape(p.height, p.width)

    def capture_depth(self) -> np.ndarray:
        """A noisy depth image (height, width) in metres along the optical axis; NaN = missing."""
        p = self.params
        depth = self.render(self._scene())
        valid = np.isfinite(depth)
        sigma = p.noise_base + p.noise_quadratic * np.where(valid, depth, 0.0) ** 2
        noisy = depth + self._rng.normal(size=depth.shape) * sigma
        drop = self._rng.random(depth.shape) < p.dropout
        noisy[drop | ~valid] = np.nan
        self.last_depth = noisy
        return noisy

    def backproject(self, depth: np.ndarray) -> np.ndarray:
        """World points (N, 3) of the valid pixels of a depth image (height, width)."""
        p = self.params
        rows, cols = np.nonzero(np.isfinite(depth))
        z = depth[rows, cols]
        xc = (cols - p.cx) / p.fx * z
        yc = (rows - p.cy) / p.fy * z
        pc = np.stack([xc, yc, z], axis=1)
        return self.eye + pc @ self.rotation.T

    def capture(self) -> np.ndarray:
        """A point cloud (N, 3) in the world frame (m) from one noisy depth capture."""
        return self.backproject(self.capture_depth())

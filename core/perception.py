"""Depth perception: a point cloud and the bucket pose -> the soil depth map in the bucket frame.

Steps (METHOD.md §1): transform the cloud (N, 3) from the world frame into the bucket frame
of ``bucket_pose``; crop to the :class:`~bucketfill.core.geometry.DepthMapSpec` region (inside
and in front of the bucket); project orthographically onto its (x, y) grid keeping the highest
point per cell (the surface seen from above); fill the cells no point fell in with OpenCV
inpainting (Navier-Stokes: OpenCV 5.1's Telea variant corrupts float images, checked). The
value of a cell is the surface height relative to the bucket centre (m, up positive). Nothing
here knows the simulator: the same code serves a RealSense cloud (the edge client) and the
simulated camera (data collection in :mod:`bucketfill.sim`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from bucketfill.core.errors import InputError
from bucketfill.core.geometry import BucketPose, DepthMapSpec, world_to_bucket


@dataclass(frozen=True)
class PerceptionSettings:
    """Numerical settings of :func:`depth_map`.

    - ``inpaint_radius``: OpenCV inpainting neighbourhood radius (cells).
    - ``z_min``, ``z_max``: points outside this height band in the bucket frame (m) are dropped
      (the arm above the bucket, outliers below the bin).
    - ``min_coverage``: the least fraction of cells that must hold a point; below it the cloud
      does not show the region and the map is refused.
    """

    inpaint_radius: float = 3.0
    z_min: float = -0.3
    z_max: float = 0.3
    min_coverage: float = 0.05


def _check_pose(bucket_pose: object) -> BucketPose:
    if isinstance(bucket_pose, BucketPose):
        return bucket_pose
    return BucketPose.from_array(bucket_pose)


def depth_map(
    points: np.ndarray,
    bucket_pose: BucketPose | np.ndarray,
    spec: DepthMapSpec,
    settings: PerceptionSettings | None = None,
) -> np.ndarray:
    """The depth map (rows, cols) of ``spec`` from a world-frame cloud ``points`` (N, 3) (m).

    ``bucket_pose`` is a BucketPose or ``[x, y, z, theta]``. Raises InputError on a malformed
    cloud or pose, or when too few points fall in the region.
    """
    if not isinstance(spec, DepthMapSpec):
        raise InputError("spec must be a DepthMapSpec", field="spec")
    s = settings or PerceptionSettings()
    pose = _check_pose(bucket_pose)
    pb = world_to_bucket(points, pose)
    keep = (pb[:, 2] >= s.z_min) & (pb[:, 2] <= s.z_max)
    r = np.floor((pb[:, 0] - spec.x_min) / spec.cell_x)
    c = np.floor((pb[:, 1] - spec.y_min) / spec.cell_y)
    keep &= (r >= 0) & (r < spec.rows) & (c >= 0) & (c < spec.cols)
    flat = np.full(spec.rows * spec.cols, -np.inf)
    idx = (r[keep] * spec.cols + c[keep]).astype(np.int64)
    np.maximum.at(flat, idx, pb[keep, 2])
    grid = flat.reshape(spec.rows, spec.cols)
    holes = ~np.isfinite(grid)
    coverage = 1.0 - holes.mean()
    if coverage < s.min_coverage:
        raise InputError(
            f"only {coverage:.1%} of the depth-map cells hold a point (need "
            f"{s.min_coverage:.0%}): the cloud does not show the bucket region", field="points")
    if not holes.any():
        return grid
    offset = float(grid[~holes].mean())
    # inpaint in millimetres about the mean, for float32 resolution
    src = np.where(holes, 0.0, (grid - offset) * 1000.0).astype(np.float32)
    filled = cv2.inpaint(src, holes.astype(np.uint8), s.inpaint_radius, cv2.INPAINT_NS)
    out = np.where(holes, filled.astype(float) / 1000.0 + offset, grid)
    return out

"""Geometry shared by the world, the robot, the heuristic and the service.

Frames and units: metres and radians. The *dig plane* is x (forward, the drag direction) and z
(up). A bucket pose in that plane is its centre (x, z) and its rotation angle ``theta`` (radians,
positive = the opening turns upward, i.e. the curl of a scoop).

The scoop trajectory (METHOD.md §1): the bucket rotates about its centre at constant angular
velocity while the centre follows a parabola parameterised by ``u = [u1, u2, u3]``:

- ``u1 >= 0``: how far the centre moves down below its start height,
- ``u2 >= 0``: how far the centre moves forward,
- ``u3 >= -u1``: the height, relative to the start, that the centre reaches at the end.

With phase ``t in [0, 1]`` (time over the scoop duration) the centre is
``x(t) = x0 + u2 t`` and ``z(t) = z0 + A t^2 + B t`` with ``A = (sqrt(u1) + sqrt(u1 + u3))^2`` and
``B = -2 sqrt(A u1)``, the unique parabola that starts at the start point, bottoms out ``u1``
below it and ends at ``u3``. ``u = 0`` is the shallow scoop (pure rotation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bucketfill.core.errors import InputError


def _check_action(u: np.ndarray) -> tuple[float, float, float]:
    u = np.asarray(u, dtype=float)
    if u.shape != (3,):
        raise InputError(f"scoop action must have 3 components, got shape {u.shape}", field="u")
    if not np.all(np.isfinite(u)):
        raise InputError("scoop action must be finite", field="u")
    u1, u2, u3 = (float(v) for v in u)
    if u1 < 0 or u2 < 0:
        raise InputError(f"scoop action needs u1 >= 0 and u2 >= 0, got {u1}, {u2}", field="u")
    if u3 < -u1:
        raise InputError(f"scoop action needs u3 >= -u1, got u3={u3}, u1={u1}", field="u")
    return u1, u2, u3


def parabola_coefficients(u1: float, u3: float) -> tuple[float, float]:
    """Return ``(A, B)`` of ``z(t) = A t^2 + B t`` for a dip ``u1`` and end height ``u3``."""
    a = (math.sqrt(u1) + math.sqrt(u1 + u3)) ** 2
    b = -2.0 * math.sqrt(a * u1)
    return a, b


@dataclass(frozen=True)
class ScoopTrajectory:
    """A sampled scoop: phase ``t`` (n,), centre ``x``, ``z`` (n,) in metres, ``theta`` (n,) rad.

    ``action``: the scoop action u (3,) (m) the samples were drawn from, when the sender states
    it (the exploration trial does): a simulated arm then runs exactly that action, after
    checking that it gives these samples, instead of fitting it back from them (the fit's
    round-off is ~1e-17 m). A real arm follows the samples and ignores it.
    """

    t: np.ndarray
    x: np.ndarray
    z: np.ndarray
    theta: np.ndarray
    action: np.ndarray | None = None


def scoop_trajectory(
    u: np.ndarray,
    start: tuple[float, float],
    theta_start: float,
    theta_end: float,
    n: int = 50,
) -> ScoopTrajectory:
    """Sample the scoop parabola ``u`` from centre ``start = (x0, z0)`` at ``n`` phases.

    The rotation goes from ``theta_start`` to ``theta_end`` at constant angular velocity.
    """
    u1, u2, u3 = _check_action(np.asarray(u, dtype=float))
    if n < 2:
        raise InputError(f"a trajectory needs at least 2 samples, got {n}", field="n")
    a, b = parabola_coefficients(u1, u3)
    t = np.linspace(0.0, 1.0, n)
    x = start[0] + u2 * t
    z = start[1] + a * t**2 + b * t
    theta = theta_start + (theta_end - theta_start) * t
    return ScoopTrajectory(t=t, x=x, z=z, theta=theta)


# --------------------------------------------------------------------------------------------
# Bucket geometry, poses and the depth-map grid
# --------------------------------------------------------------------------------------------


def _finite_array(value: object, shape_tail: tuple[int, ...], field: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{field} must be numeric: {exc}", field=field) from exc
    if arr.ndim != len(shape_tail) + 1 or arr.shape[1:] != shape_tail:
        raise InputError(
            f"{field} must have shape (n, {', '.join(map(str, shape_tail))}), got {arr.shape}",
            field=field,
        )
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{field} must be finite", field=field)
    return arr


def polygon_area(vertices: np.ndarray) -> float:
    """Signed area (m^2) of a closed polygon ``vertices`` (n, 2); positive when anticlockwise."""
    x, z = vertices[:, 0], vertices[:, 1]
    return 0.5 * float(np.sum(x * np.roll(z, -1) - np.roll(x, -1) * z))


def clip_below(vertices: np.ndarray, level: float) -> np.ndarray:
    """The part of the convex-or-not simple polygon ``vertices`` (n, 2) with ``z <= level``.

    Sutherland-Hodgman clipping against one half-plane; returns the clipped vertices (m, 2)
    (m = 0 when nothing lies below).
    """
    out: list[tuple[float, float]] = []
    n = len(vertices)
    for i in range(n):
        p = vertices[i]
        q = vertices[(i + 1) % n]
        p_in = p[1] <= level
        q_in = q[1] <= level
        if p_in:
            out.append((float(p[0]), float(p[1])))
        if p_in != q_in:
            t = (level - p[1]) / (q[1] - p[1])
            out.append((float(p[0] + t * (q[0] - p[0])), float(level)))
    return np.array(out, dtype=float).reshape(-1, 2)


@dataclass(frozen=True)
class BucketPose:
    """Pose of the bucket: centre ``(x, y, z)`` in the world frame (m) and rotation ``theta``.

    ``theta`` (rad) turns the bucket about the world y axis through its centre; positive curls
    the opening upward (a point ``(xb, zb)`` of the bucket frame goes to
    ``(x + xb cos θ - zb sin θ, z + xb sin θ + zb cos θ)``). The bucket frame's y axis is the
    world's, offset by ``y``.
    """

    x: float
    z: float
    theta: float
    y: float = 0.0

    def as_array(self) -> np.ndarray:
        """``[x, y, z, theta]`` (4,)."""
        return np.array([self.x, self.y, self.z, self.theta], dtype=float)

    @classmethod
    def from_array(cls, arr: object) -> BucketPose:
        """Inverse of :meth:`as_array`; raises InputError on a malformed pose."""
        a = np.asarray(arr, dtype=float)
        if a.shape != (4,) or not np.all(np.isfinite(a)):
            raise InputError(f"a bucket pose is 4 finite numbers [x, y, z, theta], got {a!r}",
                             field="bucket_pose")
        return cls(x=float(a[0]), y=float(a[1]), z=float(a[2]), theta=float(a[3]))


def world_to_bucket(points: np.ndarray, pose: BucketPose) -> np.ndarray:
    """Transform world points (N, 3) (m) into the bucket frame of ``pose`` (N, 3)."""
    p = _finite_array(points, (3,), "points")
    c, s = math.cos(pose.theta), math.sin(pose.theta)
    dx = p[:, 0] - pose.x
    dy = p[:, 1] - pose.y
    dz = p[:, 2] - pose.z
    return np.stack([c * dx + s * dz, dy, -s * dx + c * dz], axis=1)


def bucket_to_world(points: np.ndarray, pose: BucketPose) -> np.ndarray:
    """Transform bucket-frame points (N, 3) (m) into the world frame (N, 3)."""
    p = _finite_array(points, (3,), "points")
    c, s = math.cos(pose.theta), math.sin(pose.theta)
    xb, yb, zb = p[:, 0], p[:, 1], p[:, 2]
    return np.stack([pose.x + c * xb - s * zb, pose.y + yb, pose.z + s * xb + c * zb], axis=1)


def rotate_profile(profile: np.ndarray, theta: float) -> np.ndarray:
    """Rotate bucket-frame profile points (n, 2) ``(xb, zb)`` by ``theta`` (rad) about 0."""
    c, s = math.cos(theta), math.sin(theta)
    return np.stack([c * profile[:, 0] - s * profile[:, 1],
                     s * profile[:, 0] + c * profile[:, 1]], axis=1)


@dataclass(frozen=True, eq=False)
class BucketGeometry:
    """A bucket: a side profile in the bucket frame extruded over its width.

    ``profile`` (n, 2) holds the inner outline ``(xb, zb)`` in metres, in order: the cutting edge
    first, along the floor to the heel (``profile[heel_index]``), up the back to the top of the
    back last. The *struck line* runs from the top of the back back to the cutting edge and closes
    the polygon; the interior below it, times ``width`` (m), is the struck capacity (m^3). The
    walls are thin (zero thickness). The bucket centre (the pivot of the scoop rotation) is the
    frame origin. At ``theta = 0`` (the drag attitude) the floor is level and the opening faces
    forward (+x).
    """

    profile: np.ndarray
    width: float
    heel_index: int = 1

    def __post_init__(self) -> None:
        prof = _finite_array(self.profile, (2,), "profile")
        if len(prof) < 3:
            raise InputError("a bucket profile needs at least 3 vertices", field="profile")
        if not (math.isfinite(self.width) and self.width > 0):
            raise InputError(f"bucket width must be > 0 m, got {self.width}", field="width")
        if not 0 < self.heel_index < len(prof) - 1:
            raise InputError(f"heel_index must be an inner vertex, got {self.heel_index}",
                             field="heel_index")
        if abs(polygon_area(prof)) < 1e-8:
            raise InputError("the bucket profile encloses no area", field="profile")
        object.__setattr__(self, "profile", prof)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, BucketGeometry):
            return NotImplemented
        return (self.width == other.width and self.heel_index == other.heel_index
                and self.profile.shape == other.profile.shape
                and bool(np.array_equal(self.profile, other.profile)))

    def __hash__(self) -> int:
        return hash((self.width, self.heel_index, self.profile.tobytes()))

    @classmethod
    def lab(cls) -> BucketGeometry:
        """The lab bucket of the simulator: 0.15 m wide, 0.135 m floor, 0.1245 m back (≈1.26 L)."""
        return cls(
            profile=np.array([[0.090, -0.0415], [-0.045, -0.0415], [-0.045, 0.083]]),
            width=0.15,
            heel_index=1,
        )

    @property
    def cutting_edge(self) -> np.ndarray:
        """``(xb, zb)`` of the cutting edge (2,)."""
        return self.profile[0].copy()

    @property
    def back_top(self) -> np.ndarray:
        """``(xb, zb)`` of the top of the back (2,), the rear end of the struck line."""
        return self.profile[-1].copy()

    @property
    def heel(self) -> np.ndarray:
        """``(xb, zb)`` of the heel (2,), where the floor meets the back."""
        return self.profile[self.heel_index].copy()

    @property
    def struck_area(self) -> float:
        """Cross-section area of the interior below the struck line (m^2)."""
        return abs(polygon_area(self.profile))

    @property
    def struck_capacity(self) -> float:
        """Struck capacity (m^3): struck area times width."""
        return self.struck_area * self.width

    def contains(self, x: object, z: object) -> np.ndarray:
        """Whether bucket-frame points ``(x, z)`` (same shape, m) lie in the interior (bool)."""
        xa = np.asarray(x, dtype=float)
        za = np.asarray(z, dtype=float)
        if xa.shape != za.shape:
            raise InputError(f"x and z must have the same shape, got {xa.shape}, {za.shape}",
                             field="x")
        inside = np.zeros(xa.shape, dtype=bool)
        prof = self.profile
        n = len(prof)
        for i in range(n):
            x1, z1 = prof[i]
            x2, z2 = prof[(i + 1) % n]
            crosses = (z1 > za) != (z2 > za)
            with np.errstate(divide="ignore", invalid="ignore"):
                x_at = x1 + (za - z1) * (x2 - x1) / (z2 - z1)
            inside ^= crosses & (xa < x_at)
        return inside

    def profile_at(self, theta: float) -> np.ndarray:
        """The profile (n, 2) rotated by ``theta`` (rad) about the bucket centre."""
        return rotate_profile(self.profile, theta)

    def to_dict(self) -> dict[str, object]:
        """JSON-ready description (for data-set manifests and bundles)."""
        return {"profile": self.profile.tolist(), "width": self.width,
                "heel_index": self.heel_index, "struck_capacity": self.struck_capacity}

    @classmethod
    def from_dict(cls, d: dict[str, object]) -> BucketGeometry:
        """Inverse of :meth:`to_dict`; raises InputError on a malformed description."""
        try:
            return cls(profile=np.asarray(d["profile"], dtype=float),
                       width=float(d["width"]),  # type: ignore[arg-type]
                       heel_index=int(d.get("heel_index", 1)))  # type: ignore[call-overload]
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"malformed bucket geometry: {exc}", field="bucket") from exc


@dataclass(frozen=True)
class DepthMapSpec:
    """The fixed depth-map grid in the bucket frame (m).

    Rows run along x (forward; row 0 at ``x_min``, behind the cutting edge inside the bucket),
    columns along y (across the width; column 0 at ``y_min``). Each cell holds the height (m, up
    positive) of the observed surface relative to the bucket centre.
    """

    x_min: float = -0.03
    x_max: float = 0.21
    y_min: float = -0.096
    y_max: float = 0.096
    rows: int = 24
    cols: int = 32

    def __post_init__(self) -> None:
        for name in ("x_min", "x_max", "y_min", "y_max"):
            if not math.isfinite(getattr(self, name)):
                raise InputError(f"{name} must be finite", field=name)
        if self.x_max <= self.x_min or self.y_max <= self.y_min:
            raise InputError("depth-map extent must have x_max > x_min and y_max > y_min",
                             field="extent")
        if self.rows < 2 or self.cols < 2:
            raise InputError(f"depth map needs at least 2x2 cells, got {self.rows}x{self.cols}",
                             field="rows")

    @property
    def shape(self) -> tuple[int, int]:
        """``(rows, cols)``."""
        return (self.rows, self.cols)

    @property
    def cell_x(self) -> float:
        """Cell length along x (m)."""
        return (self.x_max - self.x_min) / self.rows

    @property
    def cell_y(self) -> float:
        """Cell length along y (m)."""
        return (self.y_max - self.y_min) / self.cols

    def x_centres(self) -> np.ndarray:
        """Cell-centre x (rows,) in the bucket frame (m)."""
        return self.x_min + (np.arange(self.rows) + 0.5) * self.cell_x

    def y_centres(self) -> np.ndarray:
        """Cell-centre y (cols,) in the bucket frame (m)."""
        return self.y_min + (np.arange(self.cols) + 0.5) * self.cell_y

    def cell_centres(self) -> np.ndarray:
        """Cell centres (rows, cols, 2) as ``(x, y)`` in the bucket frame (m)."""
        xx, yy = np.meshgrid(self.x_centres(), self.y_centres(), indexing="ij")
        return np.stack([xx, yy], axis=-1)

    def to_dict(self) -> dict[str, float | int]:
        """JSON-ready description."""
        return {"x_min": self.x_min, "x_max": self.x_max, "y_min": self.y_min,
                "y_max": self.y_max, "rows": self.rows, "cols": self.cols}

    @classmethod
    def from_dict(cls, d: dict[str, object]) -> DepthMapSpec:
        """Inverse of :meth:`to_dict`; raises InputError on a malformed description."""
        try:
            return cls(x_min=float(d["x_min"]), x_max=float(d["x_max"]),  # type: ignore[arg-type]
                       y_min=float(d["y_min"]), y_max=float(d["y_max"]),  # type: ignore[arg-type]
                       rows=int(d["rows"]), cols=int(d["cols"]))  # type: ignore[call-overload]
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"malformed depth-map spec: {exc}", field="depth_map") from exc

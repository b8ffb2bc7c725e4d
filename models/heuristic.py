"""The baseline heuristic of Singh & Simmons (1992): fill = soil volume swept by the bucket.

The predicted fill factor of a scoop ``u`` is the volume of soil that the bucket interior (the
region below its struck line) sweeps through along the scoop trajectory, divided by the struck
capacity. The soil is what the depth map shows: each map cell is a column of soil from below up
to the observed surface height (Homma et al.'s grid model of the soil). It needs no training; it
knows only the bucket geometry, the depth-map grid and the scoop rotation.

The dig plane is discretised into (map row x) × (height level z) cells. For a depth map, the
*soil weight* of a cell is the soil cross-section it holds across the bucket width,
``W[r, k] = Σ_c [z_k < h(x_r, y_c)] · Δy · Δz`` over the map columns within the bucket width; the
swept volume is ``Δx Σ W[r, k] · occ(x_r, z_k)`` with ``occ`` whether any pose of the trajectory
holds that point inside the interior. :meth:`SweptVolumeHeuristic.swept_volume` computes it
exactly for the grid (hard containment); the optimiser uses a smooth occupancy (the signed distance
to the union of the posed convex interiors through a sigmoid of width ``tau``) so that autograd
gradients exist.

Units: metres, radians; fill factor as a fraction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from bucketfill.core.errors import InputError
from bucketfill.core.geometry import (
    BucketGeometry,
    DepthMapSpec,
    scoop_trajectory,
)
from bucketfill.models.control import (
    ControlSettings,
    ScoopResult,
    check_bounds,
    check_target,
    optimise_scoop,
)


@dataclass(frozen=True)
class HeuristicSettings:
    n_poses: int = 16
    """Poses sampled along the scoop trajectory."""
    tau: float = 0.002
    """Width (m) of the smooth occupancy used for gradients."""
    candidate_grid: int = 9
    """Candidate actions per axis of the box (candidate_grid³), scored exactly in one product
    with precomputed occupancies; the best starts the smooth optimiser."""
    refine: bool = False
    """Refine the best candidate with the projected-Newton optimiser on the smooth sweep (off by
    default: the smooth sweep costs about a second per call on two cores, and the candidate
    grid resolves the fill to a few per cent)."""
    refine_iter: int = 6
    tolerance: float = 0.03
    """The heuristic controller scoops once some scoop is predicted within this of the target."""


class SweptVolumeHeuristic:
    """Volume-swept fill prediction from a depth map (rows, cols) and a scoop action u (3,)."""

    def __init__(
        self,
        bucket: BucketGeometry,
        spec: DepthMapSpec,
        theta_end: float,
        theta_start: float = 0.0,
        z_range: tuple[float, float] | None = None,
        settings: HeuristicSettings | None = None,
    ) -> None:
        self.bucket = bucket
        self.spec = spec
        self.theta_start = float(theta_start)
        self.theta_end = float(theta_end)
        self.settings = settings or HeuristicSettings()
        prof = bucket.profile
        radius = float(np.sqrt((prof**2).sum(axis=1)).max())
        lo, hi = z_range if z_range is not None else (-radius - 0.1, radius + 0.1)
        self.dz = spec.cell_x
        self.z = np.arange(lo + 0.5 * self.dz, hi, self.dz)
        self.x = spec.x_centres()
        y = spec.y_centres()
        self.in_width = np.abs(y) <= 0.5 * bucket.width
        # convex interior as half-planes n·p <= c (counter-clockwise vertices)
        poly = prof if _signed_area(prof) > 0 else prof[::-1]
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        if not _is_convex(poly):
            raise InputError("the heuristic needs a convex bucket interior", field="bucket")
        self._normals = torch.as_tensor(normals)
        self._offsets = torch.as_tensor((normals * poly).sum(axis=1))
        xx, zz = np.meshgrid(self.x, self.z, indexing="ij")
        self._points = torch.as_tensor(np.stack([xx.ravel(), zz.ravel()], axis=1))  # (R*K, 2)
        self._cache: dict[tuple[float, ...], tuple[np.ndarray, np.ndarray]] = {}

    # -- soil -------------------------------------------------------------------------------

    @property
    def n_weights(self) -> int:
        return self.x.size * self.z.size

    def soil_weights(self, maps: Any) -> np.ndarray:
        """Soil cross-section per dig-plane cell (b, rows*levels), m², from maps (b, rows, cols)."""
        m = np.asarray(maps, dtype=np.float64)
        if m.ndim == 2:
            m = m[None]
        if m.ndim != 3 or m.shape[1:] != self.spec.shape:
            raise InputError(
                f"depth maps must have shape (b, {self.spec.rows}, {self.spec.cols}),"
                f" got {m.shape}",
                field="depth_map",
            )
        if not np.all(np.isfinite(m)):
            raise InputError("depth map contains NaN or infinite values", field="depth_map")
        h = m[:, :, self.in_width]  # (b, R, C')
        below = self.z[None, None, :, None] < h[:, :, None, :]  # (b, R, K, C')
        W = below.sum(axis=-1) * self.spec.cell_y * self.dz
        return W.reshape(m.shape[0], -1)

    # -- exact (hard) sweep --------------------------------------------------------------------

    def swept_volume(self, depth_map: Any, u: Any) -> float:
        """Soil volume (m³) swept by the interior along ``u`` (hard containment on the grid)."""
        W = self.soil_weights(depth_map)[0]
        occ = self._occupancy(self._points.numpy(), np.asarray(u, dtype=float))
        return float((W * occ).sum() * self.spec.cell_x)

    def predict(self, depth_map: Any, u: Any) -> float:
        """Predicted fill factor (fraction) of scoop ``u`` from ``depth_map`` (hard sweep)."""
        return self.swept_volume(depth_map, u) / self.bucket.struck_capacity

    # -- smooth sweep, batched, in torch ----------------------------------------------------------

    def soft_fill(self, W: torch.Tensor, U: torch.Tensor) -> torch.Tensor:
        """Smooth swept fill fraction (b,) for soil weights W (b, rows*levels), actions U (b, 3)."""
        st = self.settings
        t = torch.linspace(0.0, 1.0, st.n_poses, dtype=U.dtype)
        u1 = U[:, 0].clamp_min(0.0)
        u3 = torch.maximum(U[:, 2], -u1)
        A = (torch.sqrt(u1 + 1e-12) + torch.sqrt(u1 + u3 + 1e-12)) ** 2
        B = -2.0 * torch.sqrt(A * u1 + 1e-12)
        cx = U[:, 1:2] * t[None, :]  # (b, T)
        cz = A[:, None] * t[None, :] ** 2 + B[:, None] * t[None, :]
        th = self.theta_start + (self.theta_end - self.theta_start) * t  # (T,)
        c, s = torch.cos(th), torch.sin(th)
        keep = (W > 0).any(dim=0)  # cells holding soil in some map of the batch
        W = W[:, keep]
        px = self._points[keep, 0]
        pz = self._points[keep, 1]
        dx = px[None, None, :] - cx[:, :, None]  # (b, T, P)
        dz = pz[None, None, :] - cz[:, :, None]
        xb = c[None, :, None] * dx + s[None, :, None] * dz
        zb = -s[None, :, None] * dx + c[None, :, None] * dz
        n = self._normals
        sd_edges = xb[..., None] * n[:, 0] + zb[..., None] * n[:, 1] - self._offsets  # (b,T,P,E)
        sd = sd_edges.amax(dim=-1)  # signed distance to the convex interior (b, T, P)
        sd_union = sd.amin(dim=1)  # to the union of the poses (b, P)
        occ = torch.sigmoid(-sd_union / st.tau)
        vol = (W * occ).sum(dim=1) * self.spec.cell_x
        return vol / self.bucket.struck_capacity

    # -- the controller ---------------------------------------------------------------------------

    def _occupancy(self, points: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Hard occupancy (P,) of dig-plane ``points`` (P, 2) swept along action ``u``."""
        traj = scoop_trajectory(
            u, (0.0, 0.0), self.theta_start, self.theta_end, n=self.settings.n_poses
        )
        occ = np.zeros(len(points), dtype=bool)
        for xk, zk, tk in zip(traj.x, traj.z, traj.theta, strict=True):
            c, s = math.cos(tk), math.sin(tk)
            dx, dz = points[:, 0] - xk, points[:, 1] - zk
            occ |= self.bucket.contains(c * dx + s * dz, -s * dx + c * dz)
        return occ

    def candidates(self, bounds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Candidate actions (n, 3) on a grid over ``bounds`` and their occupancies (n, P)."""
        key = tuple(np.round(np.asarray(bounds, dtype=float).ravel(), 12))
        if key not in self._cache:
            g = self.settings.candidate_grid
            axes = [np.linspace(lo, hi, g) for lo, hi in bounds]
            grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
            pts = self._points.numpy()
            occ = np.stack([self._occupancy(pts, u) for u in grid]).astype(np.float64)
            self._cache[key] = (grid, occ)
        return self._cache[key]

    def optimise_scoop(
        self,
        depth_maps: Any,
        y_d: float,
        bounds: Any,
        settings: ControlSettings | None = None,
    ) -> list[ScoopResult]:
        """The scoop minimising ``(ŷ − y_d)²`` for each map (b, rows, cols).

        Every candidate action of a grid over the box is scored exactly (one matrix product
        with the precomputed occupancies); the best one starts the projected-Newton optimiser
        of the GP controller on the smooth sweep (``settings.refine``).
        """
        y_d = check_target(y_d)
        bounds = check_bounds(bounds)
        W = self.soil_weights(depth_maps)
        grid, occ = self.candidates(bounds)
        pred = (W @ occ.T) * self.spec.cell_x / self.bucket.struck_capacity  # (b, n)
        best = np.argmin((pred - y_d) ** 2, axis=1)
        if not self.settings.refine:
            return [
                ScoopResult(
                    action=grid[k].copy(),
                    mean=float(pred[i, k]),
                    var=0.0,
                    cost=float((pred[i, k] - y_d) ** 2),
                    status="converged",
                    iterations=0,
                )
                for i, k in enumerate(best)
            ]
        cs = settings or ControlSettings()
        cs = ControlSettings(**{**cs.__dict__, "max_iter": self.settings.refine_iter})
        return optimise_scoop(
            _HeuristicModel(self), W, y_d, bounds, settings=cs, starts=grid[best][:, None, :]
        )

    def decide(
        self, depth_map: Any, y_d: float, remaining_stroke: float, drag_step: float, bounds: Any
    ) -> tuple[str, ScoopResult]:
        """Scoop when some scoop is predicted within ``tolerance`` of the target, or the stroke
        is spent; otherwise drag one step. Returns ``("scoop"|"drag", best scoop now)``."""
        best = self.optimise_scoop(depth_map, y_d, bounds)[0]
        reachable = abs(best.mean - y_d) <= self.settings.tolerance
        decision = "scoop" if reachable or remaining_stroke < drag_step else "drag"
        return decision, best


class _HeuristicModel:
    """Adapter giving the heuristic the model interface of :func:`optimise_scoop`.

    Its "soil state" is the soil-weight vector of :meth:`SweptVolumeHeuristic.soil_weights`; its
    prediction is deterministic (zero variance).
    """

    def __init__(self, heuristic: SweptVolumeHeuristic) -> None:
        self.h = heuristic
        self.n_soil = heuristic.n_weights

    def latent(self, X: torch.Tensor) -> Any:
        W, U = X[:, : self.n_soil], X[:, self.n_soil :]
        a = self.h.soft_fill(W, U)
        zero = torch.zeros_like(a)
        return _Moments(a=a, c2=zero, mu=zero - 80.0, s2=zero)


@dataclass(frozen=True)
class _Moments:
    a: torch.Tensor
    c2: torch.Tensor
    mu: torch.Tensor
    s2: torch.Tensor


def _signed_area(poly: np.ndarray) -> float:
    x, z = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(z, -1)) - np.dot(z, np.roll(x, -1)))


def _is_convex(poly: np.ndarray) -> bool:
    e = np.roll(poly, -1, axis=0) - poly
    cross = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
    return bool(np.all(cross >= -1e-12))


__all__ = ["HeuristicSettings", "SweptVolumeHeuristic"]
